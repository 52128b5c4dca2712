"""The U-Net copy that samples actions: cast, run through the CPU kernels, optionally compiled, cached.

Private torch APIs used here: ``Tensor._version`` (the cache key notices in-place weight updates) and
``torch._inductor.config.freezing`` (compiled copies treat the weights as constants), both present in
torch 2.7-2.11. A failed compile falls back to the eager copy with a warning.
"""

from __future__ import annotations

import copy
import logging

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalResidualBlock1d
from torch import Tensor, nn

from .cpu import choose_packing, inference_dtype
from .film import FiLMEncoder, FiLMScheduledUnet
from .gemm import INDUCTOR_GEMMS, register_compiled_layers, use_matmul_convs

logger = logging.getLogger(__name__)


class _CastTo(nn.Module):
    def __init__(self, dtype: torch.dtype):
        super().__init__()
        self.dtype = dtype

    def forward(self, x: Tensor) -> Tensor:
        return x.to(self.dtype)


def inference_copy(unet: nn.Module, dtype: torch.dtype) -> nn.Module:
    """An eval-mode copy of ``unet`` for sampling: its float tensors cast to ``dtype`` (bfloat16: a copy of
    half the size), or shared with ``unet`` (float32: no second copy of the weights). Its modules are new,
    so the kernels below can change them without touching the U-Net that trains."""
    tensors = (*unet.parameters(), *unet.buffers())
    if dtype == torch.float32:
        memo = {id(t): t for t in tensors}
    else:
        # Deep-copy with every float tensor already cast, so no second float32 copy is ever made. The
        # casts run outside inference mode: LeRobot's sync rollout and the simulated evaluation call the
        # policy under torch.inference_mode(), whose tensors have no version counter, and the packed
        # GEMM's copy is keyed on the weight's (gemm.GemmInference.packed_product).
        with torch.inference_mode(False):
            memo = {
                id(t): t.detach().to(dtype) if t.is_floating_point() else t.detach().clone() for t in tensors
            }
            memo.update({id(p): nn.Parameter(memo[id(p)], requires_grad=False) for p in unet.parameters()})
    copied = copy.deepcopy(unet, memo).eval()
    if dtype != torch.float32:
        # LeRobot's sinusoidal step embedding always returns float32: cast it for the layers below.
        copied.diffusion_step_encoder.insert(1, _CastTo(dtype))
    return copied


def compile_for_inference(unet: nn.Module, example: tuple[Tensor, Tensor, Tensor]) -> nn.Module | None:
    """``unet``, an inference copy, with its forward compiled by ``torch.compile`` with frozen weights;
    compiled now on ``example`` ``(sample (B, horizon, A), timestep (B,), global_cond (B, D))``.

    Inductor's ``freezing`` treats the weights as constants: it fuses the element-wise operations between
    the matrix products, which eager PyTorch runs one call at a time (about 17,000 per chunk at DP3's
    U-Net), and packs the weights of the products it sees for its own GEMM (:data:`.gemm.INDUCTOR_GEMMS`).
    The GEMM layers that ``unet`` packs for another (the one the first chunk timed fastest) stay theirs:
    the graph calls them through :func:`.gemm.packed_linear`. The graph computes the FiLM encoders
    itself, so a compiled copy gets no FiLM schedule. Freezing is switched on around each call rather
    than through ``torch.compile(options=...)``, which in torch 2.11 compiles
    without it (plain ``addmm``); a call with a new batch size recompiles frozen too. Returns None,
    after a warning, where compiling fails (for example without a C++ compiler).
    """
    import torch._inductor.config as inductor_config

    for module in unet.modules():
        if (
            isinstance(module, DiffusionConditionalResidualBlock1d)
            and isinstance(module.cond_encoder, FiLMEncoder)
        ):
            module.cond_encoder = nn.Sequential(*module.cond_encoder)
    register_compiled_layers(unet)
    compiled = torch.compile(unet.forward, dynamic=False)

    def frozen_forward(*args, **kwargs):
        with inductor_config.patch(freezing=True):
            return compiled(*args, **kwargs)

    unet.forward = frozen_forward
    logger.info("compile_model: compiling the U-Net (35-60 s at DP3's U-Net on a 2-core CPU).")
    sample, timestep, global_cond = example
    try:
        unet(sample, timestep, global_cond=global_cond)
    except Exception as exc:  # any compiler failure: run eagerly instead
        logger.warning(
            "compile_model: torch.compile failed (%s: %s); running the U-Net eagerly. Install a C++ "
            "compiler (for example g++) or set --policy.compile_model=false.", type(exc).__name__, exc,
        )
        return None
    return unet


class InferenceUnets:
    """The U-Net a policy samples with, derived from the model's U-Net and cached (the entry point).

    Args:
        config: the policy's config; each call reads its inference settings:
            ``inference_dtype`` (``"auto"``: bfloat16 for a large U-Net on a CPU with bf16 units,
            float32 otherwise, :func:`.cpu.inference_dtype`; or ``"float32"``, ``"bfloat16"``),
            ``fast_inference`` (run the copy's convolutions as GEMMs, :mod:`.gemm`, and its FiLM products
            once per run, :mod:`.film`; false: LeRobot's stock layers), ``cpu_packed_weights`` (let the
            GEMM layers use the pre-packed GEMM that times fastest, :func:`.cpu.choose_packing`, on the
            first call)
            and ``compile_model`` (compile the copy, :func:`compile_for_inference`; eager after one
            failure), and ``horizon`` and ``action_feature`` for the compile's example input.

    The copy is kept out of the policy's module tree and state dict, and rebuilt whenever a U-Net
    weight changes (an optimiser or EMA step, ``load_state_dict``, ``.to()``: it is keyed on every
    tensor's storage and version counter) or a setting does. With everything off, :meth:`get` returns
    the model's U-Net itself.
    """

    def __init__(self, config):
        self.config = config
        self._cached: tuple[tuple, nn.Module] | None = None
        self.compile_failed = False
        # The path (dtype, packing) each batch size samples with: the precision, and the pre-packed GEMM's
        # name or None for the plain product, timed once on its first copy; keyed on (batch size, device
        # and the settings that decide it).
        self.paths: dict[tuple, tuple[torch.dtype, str | None]] = {}

    def __deepcopy__(self, memo):
        copied = InferenceUnets(self.config)
        copied.paths = dict(self.paths)
        return copied

    def _example(self, dtype: torch.dtype, device: torch.device, timesteps: list[int], batch_size: int,
                 global_cond_dim: int) -> tuple[Tensor, Tensor, Tensor]:
        """A U-Net input ``(sample (B, horizon, A), timestep (B,), global_cond (B, D))`` of zeros."""
        c = self.config
        return (
            torch.zeros(batch_size, c.horizon, c.action_feature.shape[0], dtype=dtype, device=device),
            torch.full((batch_size,), timesteps[0], dtype=torch.long, device=device),
            torch.zeros(batch_size, global_cond_dim, dtype=dtype, device=device),
        )

    def path(self, unet: nn.Module, timesteps: list[int], batch_size: int, global_cond_dim: int
             ) -> tuple[torch.dtype, str | None]:
        """The ``(dtype, packing)`` a batch of ``batch_size`` samples with: the precision
        :func:`.cpu.inference_dtype` gives, and on a CPU the pre-packed GEMM (or None, the plain product)
        timed fastest on the first call (:func:`.cpu.choose_packing`), remembered."""
        c = self.config
        device = next(unet.parameters()).device
        key = (batch_size, device, c.inference_dtype, c.fast_inference, c.cpu_packed_weights)
        if key in self.paths:
            return self.paths[key]
        weight_bytes = sum(p.numel() * 4 for p in unet.parameters())  # as float32
        dtype, reason = inference_dtype(c.inference_dtype, device, c.fast_inference, weight_bytes)
        logger.info("Inference precision (%s).", reason)
        choice = (dtype, None)
        if device.type == "cpu" and c.fast_inference and c.cpu_packed_weights:
            # Timed eagerly, also for a copy to compile: its graph calls the same GEMM.
            copy_ = inference_copy(unet, dtype)
            use_matmul_convs(copy_, None)
            sample, timestep, global_cond = self._example(
                dtype, device, timesteps, batch_size, global_cond_dim)
            choice = (dtype, choose_packing(
                dtype, copy_, lambda: copy_(sample, timestep, global_cond=global_cond)))
            del copy_
        self.paths[key] = choice
        return choice

    def clear(self) -> None:
        """Free the cached copy (it is stale after a weight update)."""
        self._cached = None

    def get(self, unet: nn.Module, timesteps: list[int], batch_size: int, global_cond_dim: int) -> nn.Module:
        """The module to sample a batch of ``batch_size`` with, called as ``unet`` is (``global_cond``
        ``(B, global_cond_dim)``), over one run's ``timesteps`` (see :class:`~.film.FiLMScheduledUnet`)."""
        c = self.config
        if any(p.is_inference() for p in unet.parameters()):
            raise RuntimeError(
                "The policy's weights were made under torch.inference_mode(), which gives tensors no version "
                "counter, so its sampling copy could not notice a weight update: build or load the policy "
                "outside inference mode (calling it inside is fine)."
            )
        device = next(unet.parameters()).device
        compile_unet = c.compile_model and not self.compile_failed
        dtype, packing = self.path(unet, timesteps, batch_size, global_cond_dim)
        if dtype == torch.float32 and not c.fast_inference and not compile_unet:
            return unet
        settings = (dtype, packing, c.fast_inference, compile_unet, tuple(timesteps))
        key = (settings, tuple((t.data_ptr(), t._version) for t in (*unet.parameters(), *unet.buffers())))
        if self._cached is None or self._cached[0] != key:
            self._cached = None  # free the stale copy first
            fast = inference_copy(unet, dtype)
            if c.fast_inference:
                # Inductor packs for its own GEMM itself (INDUCTOR_GEMMS); other GEMMs stay the layers'.
                inductors = compile_unet and packing == INDUCTOR_GEMMS.get(dtype)
                use_matmul_convs(fast, None if inductors else packing)
            if compile_unet:
                example = self._example(dtype, device, timesteps, batch_size, global_cond_dim)
                fast = compile_for_inference(fast, example)
                if fast is None:
                    self.compile_failed = True
                    return self.get(unet, timesteps, batch_size, global_cond_dim)
            elif c.fast_inference:
                fast = FiLMScheduledUnet(fast, timesteps)
            self._cached = (key, fast)
        return self._cached[1]
