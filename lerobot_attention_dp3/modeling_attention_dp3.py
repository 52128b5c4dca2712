"""Attention-DP3 and DP3 policies.

``AttentionDP3Policy`` (a thin LeRobot policy: queues, ``select_action``, ``forward``, EMA) sits over
``AttentionDP3Model`` (an ``nn.Module``: global conditioning, ``conditional_sample``, ``compute_loss``)
built from DP3's components:

- ``PointNetEncoder``: per-point ``Linear-LayerNorm-ReLU`` x3, max-pool, ``Linear-LayerNorm`` (DP3).
- ``StateEncoder``: ``Linear-ReLU-Linear`` (DP3).
- ``TriFieldEncoder``: the attention branch (paper 3.3): one PointNet-style encoder per field, fused by
  a linear layer into ``z_attn``; or one shared encoder; or nothing (``early`` fusion / ``dp3``).
- LeRobot's ``DiffusionConditionalUnet1d`` (FiLM conditional U-Net 1D) and diffusers' DDIM scheduler.

The U-Net is conditioned on ``c = [z_pc, z_state, z_attn]`` for each of the ``n_obs_steps`` frames.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from contextlib import contextmanager
from pathlib import Path

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.training_utils import EMAModel
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.policies.diffusion.modeling_diffusion import (
    DiffusionConditionalResidualBlock1d,
    DiffusionConditionalUnet1d,
)
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from .configuration_attention_dp3 import (
    FIELD_CHANNELS,
    OBS_ATTENTION_FIELDS,
    OBS_POINT_CLOUD,
    AttentionDP3Config,
    DP3Config,
)

logger = logging.getLogger(__name__)

# The live (trained) weights of a checkpoint kept with an EMA, next to model.safetensors (the EMA weights).
LIVE_WEIGHTS_FILE = "live_model.safetensors"


class CheckpointMismatchError(RuntimeError):
    """A checkpoint's weights do not match the policy built from its config."""


class PointNetEncoder(nn.Module):
    """DP3's point encoder: shared per-point MLP with LayerNorm, max-pool over points, projection.

    ``(B, N, C) -> (B, out_dim)``; with DP3's defaults ``C=3`` (normalised xyz), hidden (64, 128, 256),
    out 64 (about 59 k parameters).
    """

    def __init__(self, in_channels: int, hidden_dims: list[int], out_dim: int):
        super().__init__()
        layers: list[nn.Module] = []
        width = in_channels
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.ReLU()]
            width = hidden
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: Tensor) -> Tensor:
        return self.head(self.mlp(points).max(dim=-2).values)


class StateEncoder(nn.Module):
    """DP3's state MLP ``Linear(S, 64)-ReLU-Linear(64, 64)``: ``(B, S) -> (B, out_dim)``."""

    def __init__(self, state_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))

    def forward(self, state: Tensor) -> Tensor:
        return self.mlp(state)


class TriFieldEncoder(nn.Module):
    """The attention branch: per-point fields ``(B, N, k)`` (+ xyz ``(B, N, 3)``) -> ``z_attn (B, out_dim)``.

    ``late`` fusion (the paper's best): one :class:`PointNetEncoder` per field, their outputs
    concatenated and fused by ``Linear(k * d, out_dim)``. ``shared``: one encoder over the k stacked
    fields. With ``geometric=True`` (our extension) every encoder also sees the normalised xyz, so a
    pooled feature can say *where* the target is, not only whether it is visible.
    """

    def __init__(self, num_fields: int, fusion: str, geometric: bool, hidden_dims: list[int], out_dim: int):
        super().__init__()
        self.fusion = fusion
        self.geometric = geometric
        xyz = 3 if geometric else 0
        if fusion == "late":
            self.encoders = nn.ModuleList(
                PointNetEncoder(1 + xyz, hidden_dims, out_dim) for _ in range(num_fields)
            )
            self.fuse = nn.Linear(num_fields * out_dim, out_dim)
        else:
            self.encoders = nn.ModuleList([PointNetEncoder(num_fields + xyz, hidden_dims, out_dim)])
            self.fuse = nn.Identity()

    def forward(self, fields: Tensor, xyz: Tensor) -> Tensor:
        if self.fusion == "late":
            inputs = [fields[..., i : i + 1] for i in range(fields.shape[-1])]
        else:
            inputs = [fields]
        if self.geometric:
            inputs = [torch.cat([xyz, x], dim=-1) for x in inputs]
        return self.fuse(torch.cat([enc(x) for enc, x in zip(self.encoders, inputs, strict=True)], dim=-1))


def _mkl_packed_linear(rows: Tensor, packed: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkl._mkl_linear(rows.contiguous(), packed, weight, bias, rows.shape[0])


def _onednn_packed_linear(rows: Tensor, packed: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
    return torch.ops.mkldnn._linear_pointwise(rows.contiguous(), packed, bias, "none", [], "")


# Pre-packed GEMMs of this torch build, by dtype: ``(pack(weight, rows), product(rows, packed, weight,
# bias))``. x86 wheels have MKL's (float32) and oneDNN's (bfloat16, where the CPU has bf16 support);
# ARM and macOS builds have neither and use the plain product.
_PACKED_GEMMS = {}
if torch.backends.mkl.is_available() and hasattr(torch.ops.mkl, "_mkl_reorder_linear_weight"):
    _PACKED_GEMMS[torch.float32] = (torch.ops.mkl._mkl_reorder_linear_weight, _mkl_packed_linear)
if (torch.backends.mkldnn.is_available() and hasattr(torch.ops.mkldnn, "_reorder_linear_weight")
        and getattr(torch.ops.mkldnn, "_is_mkldnn_bf16_supported", lambda: False)()):
    _PACKED_GEMMS[torch.bfloat16] = (torch.ops.mkldnn._reorder_linear_weight, _onednn_packed_linear)


class _GemmInference:
    """Matrix product of the convolutions below, with a pre-packed weight for CPU inference.

    At batch 1 the U-Net's products are ``(4..16, K) x (K, N)`` with weights of up to 84 MB: PyTorch's
    ``addmm`` repacks the whole weight on every call and streams it at about 13 GB/s on this project's
    CPU, while MKL's pre-packed GEMM (what ``torch.compile`` uses on CPU) reaches about 19-21 GB/s; for
    bfloat16 weights oneDNN's pre-packed product streams about 12 % faster than the plain one. The packed
    copy is built on the first inference call, rebuilt whenever the weight changes (an optimiser step,
    ``load_state_dict``, ``.to()``) or the row count does, and is never saved or deep-copied. It costs
    memory (about the weight's size again), so ``pack_weights=False`` turns it off. Weights under
    ``PACK_MIN_WEIGHTS`` elements (4 MB in float32, the size of this CPU's L2) are left alone: the small
    presets run from cache, where packing measured slower.
    """

    PACK_MIN_WEIGHTS = 2**20
    pack_weights: bool = False
    _packed: tuple[tuple, Tensor] | None = None

    def _matmul(self, rows: Tensor, weight: Tensor, bias: Tensor | None) -> Tensor:
        """``rows (M, K) @ weight (N, K)^T + bias``: ``(M, N)``."""
        gemm = _PACKED_GEMMS.get(rows.dtype)
        if not (self.pack_weights and gemm is not None and not torch.is_grad_enabled()
                and weight.numel() >= self.PACK_MIN_WEIGHTS):
            return nn.functional.linear(rows, weight, bias)
        pack, product = gemm
        key = (rows.shape[0], rows.dtype, self.weight.data_ptr(), self.weight._version)
        if self._packed is None or self._packed[0] != key:
            self._packed = None  # free the stale copy before packing a new one
            self._packed = (key, pack(weight.contiguous(), rows.shape[0]))
        return product(rows, self._packed[1], weight, bias)

    def __getstate__(self):
        state = super().__getstate__()
        return {**state, "_packed": None}


class MatmulConv1d(_GemmInference, nn.Conv1d):
    """``nn.Conv1d`` that runs as unfold + one matrix product on CPU (same parameters and state dict).

    Written here because no library offers it: PyTorch's CPU ``conv1d`` has no fast bfloat16 path at
    DP3's shapes (batch 1, 4-16 time steps, up to 2048 x 2048 x 5 kernels: 2.5 s per 10-step chunk of the
    default U-Net on this project's CPU, against 0.45 s through the GEMM, which uses the CPU's bf16
    matrix units), and a GEMM can use a pre-packed weight (see :class:`_GemmInference`). Results match
    ``nn.Conv1d``.
    """

    def forward(self, x: Tensor) -> Tensor:
        if x.device.type != "cpu" or self.groups != 1 or self.dilation != (1,) or self.padding_mode != "zeros":
            return super().forward(x)
        (k,), (stride,), (pad,) = self.kernel_size, self.stride, self.padding
        columns = nn.functional.pad(x, (pad, pad)).unfold(2, k, stride)  # (B, C, L_out, k)
        length = columns.shape[2]
        columns = columns.permute(0, 2, 1, 3).reshape(x.shape[0] * length, -1)  # (B * L_out, C * k)
        out = self._matmul(columns, self.weight.reshape(self.out_channels, -1), self.bias)
        return out.reshape(x.shape[0], length, self.out_channels).transpose(1, 2)


class MatmulConvTranspose1d(_GemmInference, nn.ConvTranspose1d):
    """``nn.ConvTranspose1d`` as one matrix product + ``fold`` on CPU (same parameters and state dict).

    Written here for the same reason as :class:`MatmulConv1d`: PyTorch's CPU transposed convolution
    (``slow_conv_transpose2d``) reads the U-Net's 1024 x 1024 x 4 up-sampling kernels at about 4 GB/s.
    Every input step ``s`` contributes ``x[:, s] @ W`` (``C_out x k`` values) to output steps
    ``s * stride - padding + 0..k-1``; ``fold`` sums those overlapping contributions.
    """

    def forward(self, x: Tensor, output_size: list[int] | None = None) -> Tensor:
        if (x.device.type != "cpu" or output_size is not None or self.groups != 1 or self.dilation != (1,)
                or self.padding_mode != "zeros"):
            return super().forward(x, output_size)
        (k,), (stride,), (pad,), (extra,) = self.kernel_size, self.stride, self.padding, self.output_padding
        batch, _, length = x.shape
        rows = x.transpose(1, 2).reshape(batch * length, self.in_channels)  # (B * L, C_in)
        weight = self.weight.reshape(self.in_channels, self.out_channels * k).t()  # (C_out * k, C_in)
        contributions = self._matmul(rows, weight, None).reshape(batch, length, -1).transpose(1, 2)
        full = (length - 1) * stride + k
        out = nn.functional.fold(contributions, (1, full + extra), (1, k), stride=(1, stride))  # (B, C_out, 1, .)
        out = out[:, :, 0, pad : full + extra - pad]
        return out + self.bias[:, None] if self.bias is not None else out


def _use_matmul_convs(module: nn.Module, pack_weights: bool) -> None:
    """Replace every ``nn.Conv1d`` / ``nn.ConvTranspose1d`` below ``module`` by its GEMM form (same weights)."""
    for name, child in module.named_children():
        if type(child) is nn.Conv1d:
            fast = MatmulConv1d(
                child.in_channels, child.out_channels, child.kernel_size, child.stride, child.padding,
                child.dilation, child.groups, child.bias is not None, child.padding_mode,
            )
        elif type(child) is nn.ConvTranspose1d:
            fast = MatmulConvTranspose1d(
                child.in_channels, child.out_channels, child.kernel_size, child.stride, child.padding,
                child.output_padding, child.groups, child.bias is not None, child.dilation, child.padding_mode,
            )
        else:
            _use_matmul_convs(child, pack_weights)
            continue
        fast.load_state_dict(child.state_dict())
        fast.pack_weights = pack_weights
        setattr(module, name, fast)


class FiLMSchedule:
    """The U-Net conditioning vectors ``(S, B, D)`` of one sampling run's ``S`` steps (None where no
    encoder uses them); ``step`` is the step of the next U-Net call, set by the sampling loop."""

    def __init__(self, conds: Tensor | None):
        self.conds = conds
        self.step = 0
        self._valid: bool | None = None

    def serves(self, cond: Tensor) -> bool:
        """Whether the precomputed rows answer ``cond`` ``(B, D)``, the U-Net's conditioning this call.

        The first call compares values (once per run: on a GPU each comparison waits for the device);
        if the U-Net built its vector differently, the whole run falls back to computing as usual.
        """
        if self._valid is None:
            self._valid = cond.shape == self.conds[self.step].shape and torch.equal(cond, self.conds[self.step])
            if not self._valid:
                logger.warning("The U-Net's FiLM conditioning differs from the precomputed one; computing it per step.")
        return self._valid


class FiLMEncoder(nn.Sequential):
    """A residual block's FiLM encoder (LeRobot's ``Mish`` + ``Linear``, same state dict) that can serve a
    whole sampling run from one matrix product.

    DDIM step ``s`` conditions every block on ``c_s = [step_embedding(t_s), global_cond]``, all known
    before sampling starts. Inside :func:`film_schedule` each encoder evaluates every ``c_s`` at once (one
    pass over its weight per chunk instead of one per step: 44 MB a step at DP3's U-Net) and step ``s``
    takes its row.
    """

    schedule: FiLMSchedule | None = None
    _rows: Tensor | None = None

    def forward(self, cond: Tensor) -> Tensor:
        if self.schedule is not None and self.schedule.serves(cond):
            return self._rows[self.schedule.step]
        return super().forward(cond)


@contextmanager
def film_schedule(unet: nn.Module, global_cond: Tensor, timesteps: list[Tensor]):
    """Within the block, ``unet``'s FiLM encoders answer step ``schedule.step`` of a sampling run over
    ``timesteps`` (each ``(B,)``) from rows computed here, one product per encoder. Yields the
    :class:`FiLMSchedule`. A U-Net without FiLM encoders (the compiled copy) gets nothing computed."""
    encoders = [m for m in unet.modules() if isinstance(m, FiLMEncoder)]
    # Every step's conditioning ``(S, B, D)``, built as the U-Net's forward builds it.
    conds = (torch.stack([torch.cat([unet.diffusion_step_encoder(t), global_cond], dim=-1) for t in timesteps])
             if encoders else None)
    schedule = FiLMSchedule(conds)
    for encoder in encoders:
        encoder._rows = nn.Sequential.forward(encoder, conds.flatten(0, 1)).unflatten(0, conds.shape[:2])
        encoder.schedule = schedule
    try:
        yield schedule
    finally:
        for encoder in encoders:
            encoder.schedule, encoder._rows = None, None


def _use_film_encoders(unet: nn.Module) -> None:
    """Make every residual block's ``cond_encoder`` a :class:`FiLMEncoder` (same modules and weights)."""
    for block in unet.modules():
        if isinstance(block, DiffusionConditionalResidualBlock1d):
            block.cond_encoder = FiLMEncoder(*block.cond_encoder)


def _inference_copy(unet: nn.Module, dtype: torch.dtype) -> nn.Module:
    """An eval-mode copy of ``unet`` for sampling: its float tensors cast to ``dtype`` (bfloat16: a copy of
    half the size), or shared with ``unet`` (float32: no second copy of the weights)."""
    tensors = (*unet.parameters(), *unet.buffers())
    if dtype == torch.float32:
        memo = {id(t): t for t in tensors}
    else:
        # Deep-copy with every float tensor already cast, so no second float32 copy is ever made.
        memo = {id(t): t.detach().to(dtype) if t.is_floating_point() else t.detach().clone() for t in tensors}
        memo.update({id(p): nn.Parameter(memo[id(p)], requires_grad=False) for p in unet.parameters()})
    copied = copy.deepcopy(unet, memo).eval()
    if dtype != torch.float32:
        # LeRobot's sinusoidal step embedding always returns float32: cast it for the layers below.
        copied.diffusion_step_encoder.insert(1, _CastTo(dtype))
    return copied


def _compile_for_inference(unet: nn.Module, example: tuple[Tensor, Tensor, Tensor]) -> nn.Module | None:
    """``unet``, an inference copy (see :func:`_inference_copy`), with its forward compiled by
    ``torch.compile`` with frozen weights; compiled now on ``example``
    ``(sample (B, horizon, A), timestep (B,), global_cond (B, D))``.

    Inductor's ``freezing`` treats the weights as constants: it packs every matrix product's weight and
    fuses the element-wise operations between them, which eager PyTorch runs one call at a time (about
    17,000 per chunk at DP3's U-Net). The compiled graph computes the FiLM encoders itself and packs its
    own weights, so the copy's FiLM schedule and eager packing are turned off. Freezing is switched on
    around each call rather than through ``torch.compile(options=...)``, which in torch 2.11 compiles
    without it (plain ``addmm``); a call with a new batch size recompiles frozen too. Returns None,
    after a warning, where compiling fails (for example without a C++ compiler).
    """
    import torch._inductor.config as inductor_config

    for module in unet.modules():
        if isinstance(module, DiffusionConditionalResidualBlock1d):
            module.cond_encoder = nn.Sequential(*module.cond_encoder)
        elif isinstance(module, _GemmInference):
            module.pack_weights = False
    compiled = torch.compile(unet.forward, dynamic=False)

    def frozen_forward(*args, **kwargs):
        with inductor_config.patch(freezing=True):
            return compiled(*args, **kwargs)

    unet.forward = frozen_forward
    logger.info("compile_model: compiling the U-Net (35-60 s at DP3's U-Net on a 2-core CPU).")
    sample, timestep, global_cond = example
    try:
        unet(sample, timestep, global_cond=global_cond)
    except Exception as exc:  # noqa: BLE001 -- any compiler failure: run eagerly instead
        logger.warning(
            "compile_model: torch.compile failed (%s: %s); running the U-Net eagerly. Install a C++ "
            "compiler (for example g++) or set --policy.compile_model=false.", type(exc).__name__, exc,
        )
        return None
    return unet


class AttentionDP3Model(nn.Module):
    """Observation encoders + conditional U-Net + DDIM: the whole denoising model.

    Batch keys (after the preprocessor and the normalizer): ``observation.state`` ``(B, T, S)``
    normalised to [-1, 1]; ``observation.point_cloud`` ``(B, T, N, 3)`` metres in the robot base frame
    (normalised here by the workspace box to [-1, 1], as DP3 min-max normalises xyz);
    ``observation.attention_fields`` ``(B, T, N, 3)``; in training ``action`` ``(B, horizon, A)``.
    """

    def __init__(self, config: AttentionDP3Config):
        super().__init__()
        self.config = config
        state_dim = config.robot_state_feature.shape[0]
        self.field_channels = [FIELD_CHANNELS[f] for f in config.fields] if config.uses_attention else []
        early = config.uses_attention and config.fusion == "early"
        extra_point_channels = len(self.field_channels) if early else 0
        self.point_encoder = PointNetEncoder(
            3 + extra_point_channels, config.pointnet_hidden_dims, config.encoder_output_dim
        )
        self.state_encoder = StateEncoder(state_dim, config.state_hidden_dim, config.state_output_dim)
        self.field_encoder = None
        cond_per_step = config.encoder_output_dim + config.state_output_dim
        if config.uses_attention and not early:
            self.field_encoder = TriFieldEncoder(
                len(self.field_channels),
                config.fusion,
                config.field_encoder == "geometric",
                config.field_hidden_dims,
                config.field_feature_dim,
            )
            cond_per_step += config.field_feature_dim
        self.global_cond_dim = cond_per_step * config.n_obs_steps
        self.unet = DiffusionConditionalUnet1d(config, global_cond_dim=self.global_cond_dim)
        _use_matmul_convs(self.unet, config.cpu_packed_weights)
        _use_film_encoders(self.unet)
        self.noise_scheduler = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            set_alpha_to_one=True,
            steps_offset=0,
            prediction_type=config.prediction_type,
        )
        # The crop box doubles as the point-cloud normaliser. Persistent buffers: a checkpoint keeps
        # the box it was trained with even when a user crops differently at rollout.
        self.register_buffer("workspace_min", torch.tensor(config.workspace_min, dtype=torch.float32))
        self.register_buffer("workspace_max", torch.tensor(config.workspace_max, dtype=torch.float32))
        # Number of EMA updates behind these weights: saved with them, so a resumed run continues the
        # EMA warm-up schedule instead of restarting it.
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))

    def _prepare_global_conditioning(self, batch: dict[str, Tensor]) -> Tensor:
        """``(B, n_obs_steps * cond_per_step)`` from the last ``n_obs_steps`` observation frames."""
        state = batch[OBS_STATE][:, : self.config.n_obs_steps]
        points = batch[OBS_POINT_CLOUD][:, : self.config.n_obs_steps]
        b, t = state.shape[:2]
        xyz = 2 * (points - self.workspace_min) / (self.workspace_max - self.workspace_min) - 1
        xyz = xyz.flatten(0, 1)
        features = [self.state_encoder(state.flatten(0, 1))]
        fields = None
        if self.field_channels:
            fields = batch[OBS_ATTENTION_FIELDS][:, : self.config.n_obs_steps].flatten(0, 1)[..., self.field_channels]
        if self.field_encoder is None and fields is not None:
            features.insert(0, self.point_encoder(torch.cat([xyz, fields], dim=-1)))
        else:
            features.insert(0, self.point_encoder(xyz))
        if self.field_encoder is not None:
            features.append(self.field_encoder(fields, xyz))
        return torch.cat(features, dim=-1).reshape(b, t, -1).flatten(1)

    def conditional_sample(
        self, batch_size: int, global_cond: Tensor, noise: Tensor | None = None, unet: nn.Module | None = None
    ) -> Tensor:
        """DDIM sampling of a normalised action trajectory ``(B, horizon, A)``, in ``unet``'s dtype.

        ``unet`` defaults to ``self.unet``; the policy passes its bf16 or compiled inference copy.
        """
        unet = self.unet if unet is None else unet
        global_cond = global_cond.to(next(unet.parameters()).dtype)
        shape = (batch_size, self.config.horizon, self.config.action_feature.shape[0])
        sample = (
            torch.randn(shape, device=global_cond.device, dtype=global_cond.dtype)
            if noise is None
            else noise.to(device=global_cond.device, dtype=global_cond.dtype)
        )
        scheduler = copy.copy(self.noise_scheduler)
        scheduler.set_timesteps(self.config.num_inference_steps)
        timesteps = [torch.full((batch_size,), int(t), dtype=torch.long, device=sample.device)
                     for t in scheduler.timesteps]
        with film_schedule(unet, global_cond, timesteps) as film:
            for step, (t, timestep) in enumerate(zip(scheduler.timesteps, timesteps, strict=True)):
                film.step = step
                model_output = unet(sample, timestep, global_cond=global_cond)
                sample = scheduler.step(model_output, t, sample).prev_sample
        return sample

    def generate_actions(
        self, batch: dict[str, Tensor], noise: Tensor | None = None, unet: nn.Module | None = None
    ) -> Tensor:
        """The executed part of a sampled chunk: ``(B, n_action_steps, A)`` float32, from index
        ``n_obs_steps - 1``; sampled with ``unet`` (see :meth:`conditional_sample`)."""
        global_cond = self._prepare_global_conditioning(batch)
        trajectory = self.conditional_sample(global_cond.shape[0], global_cond, noise=noise, unet=unet)
        start = self.config.n_obs_steps - 1
        return trajectory[:, start : start + self.config.n_action_steps].float()

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """DP3's objective: MSE of the x0 (or epsilon) prediction over the whole horizon.

        With ``do_mask_loss_for_padding`` the mean runs over the steps where ``batch["action_is_pad"]``
        ``(B, horizon)`` is false only: the copies LeRobot pads past an episode's ends add nothing.
        """
        global_cond = self._prepare_global_conditioning(batch)
        trajectory = batch[ACTION]
        noise = torch.randn_like(trajectory)
        timesteps = torch.randint(
            0, self.noise_scheduler.config.num_train_timesteps, (trajectory.shape[0],), device=trajectory.device
        )
        noisy = self.noise_scheduler.add_noise(trajectory, noise, timesteps)
        prediction = self.unet(noisy, timesteps, global_cond=global_cond)
        target = trajectory if self.config.prediction_type == "sample" else noise
        if not self.config.do_mask_loss_for_padding:
            return nn.functional.mse_loss(prediction, target)
        if "action_is_pad" not in batch:
            raise KeyError(
                "do_mask_loss_for_padding=true needs 'action_is_pad' (B, horizon) in the batch, which "
                "LeRobotDataset adds for delta timestamps. Pass it, or set "
                "--policy.do_mask_loss_for_padding=false."
            )
        valid = (~batch["action_is_pad"]).unsqueeze(-1).to(prediction.dtype)  # (B, horizon, 1)
        squared = nn.functional.mse_loss(prediction, target, reduction="none") * valid
        return squared.sum() / (valid.sum() * prediction.shape[-1]).clamp_min(1)


class _CastTo(nn.Module):
    def __init__(self, dtype: torch.dtype):
        super().__init__()
        self.dtype = dtype

    def forward(self, x: Tensor) -> Tensor:
        return x.to(self.dtype)


def _check_finite(batch: dict[str, Tensor], keys: list[str]) -> None:
    for key in keys:
        if key in batch and not torch.isfinite(batch[key]).all():
            raise ValueError(
                f"'{key}' contains NaN or inf. Check the robot's readings (a disconnected motor or camera) "
                "or the dataset; the policy will not act on non-finite input."
            )


class AttentionDP3Policy(PreTrainedPolicy):
    """Attention-DP3 (paper: DP3 + geometry-aligned tri-field attention), as a LeRobot policy."""

    config_class = AttentionDP3Config
    name = "attention_dp3"

    def __init__(self, config: AttentionDP3Config, dataset_stats=None, **kwargs):
        super().__init__(config)
        if config.type != self.name:
            raise TypeError(
                f"{type(self).__name__} got a '{config.type}' config. Load a '{config.type}' checkpoint with "
                f"its own class (DP3Policy for dp3, AttentionDP3Policy for attention_dp3)."
            )
        config.validate_features()
        self.model = AttentionDP3Model(config)
        # EMA of the weights (DP3: power 0.75, max 0.9999). The EMA copy is what inference uses and what
        # model.safetensors holds; diffusers' EMAModel (given no parameters of its own) supplies the decay.
        # The first update has decay 0 (EMA = weights), so the copy is made then: a policy loaded for
        # inference holds one copy of the weights. A training checkpoint also holds the live weights
        # (live_model.safetensors), which get_optim_params restores when training resumes.
        self.ema_model: AttentionDP3Model | None = None
        self._ema_schedule = EMAModel([], decay=config.ema_max_decay, use_ema_warmup=True, power=config.ema_power)
        # Derived inference weights (the bf16 or compiled U-Net copy, with the key of the weights it was
        # made from), kept out of the module tree and the state dict.
        self._inference_cache: dict[str, tuple[tuple, nn.Module]] = {}
        self._compile_failed = False
        # A training checkpoint's live weights, restored by get_optim_params (see _load_as_safetensor).
        self._pending_live_weights: Path | None = None
        self.reset()

    @property
    def _observation_keys(self) -> list[str]:
        return [OBS_STATE, OBS_POINT_CLOUD] + ([OBS_ATTENTION_FIELDS] if self.config.uses_attention else [])

    def get_optim_params(self) -> dict:
        """The live weights the optimizer trains (``lerobot-train`` calls this once, before the first step).

        A policy loaded from a training checkpoint holds only the EMA weights until here; this is where
        the checkpoint's live weights (``live_model.safetensors``) replace them in ``policy.model`` and the
        EMA weights move to ``policy.ema_model``, so a policy loaded for inference keeps one set.
        """
        pending, self._pending_live_weights = self._pending_live_weights, None
        if pending is not None:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
            self.model.load_state_dict(self._read_weights(self, str(pending)), strict=True)
        return self.model.parameters()

    def reset(self):
        """Clear the observation and action queues (call at every episode start)."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self._observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)

    def _inference_model(self) -> AttentionDP3Model:
        return self.ema_model if self.ema_model is not None else self.model

    def _unet_for_inference(self, model: AttentionDP3Model, batch_size: int) -> nn.Module:
        """The U-Net that samples a batch of ``batch_size``: ``model.unet``, or a copy made from its current
        weights for ``inference_dtype="bfloat16"`` (cast) and ``compile_model`` (compiled).

        The copy is rebuilt whenever a U-Net weight changes (an optimiser or EMA step,
        ``load_state_dict``, ``.to()``): it is keyed on every tensor's storage and version counter.
        """
        dtype = getattr(torch, self.config.inference_dtype)  # validated: float32 or bfloat16
        compile_unet = self.config.compile_model and not self._compile_failed
        if dtype == torch.float32 and not compile_unet:
            return model.unet
        key = tuple((t.data_ptr(), t._version) for t in (*model.unet.parameters(), *model.unet.buffers()))
        cached = self._inference_cache.get("unet")
        if cached is None or cached[0] != key:
            self._inference_cache.pop("unet", None)  # free the stale copy first
            unet = _inference_copy(model.unet, dtype)
            if compile_unet:
                device, action_dim = next(model.unet.parameters()).device, self.config.action_feature.shape[0]
                example = (
                    torch.zeros(batch_size, self.config.horizon, action_dim, dtype=dtype, device=device),
                    torch.zeros(batch_size, dtype=torch.long, device=device),
                    torch.zeros(batch_size, model.global_cond_dim, dtype=dtype, device=device),
                )
                unet = _compile_for_inference(unet, example)
                if unet is None:
                    self._compile_failed = True
                    return self._unet_for_inference(model, batch_size)
            self._inference_cache["unet"] = (key, unet)
        return self._inference_cache["unet"][1]

    # `lerobot-rollout --use_torch_compile=true` sets `compile_model` and also wraps this method in
    # torch.compile. The compile that pays is the frozen U-Net's (see `_compile_for_inference`); tracing
    # this method would only add graph breaks (the finiteness checks, the weight-keyed copy) and a second,
    # longer compile, so the wrapper runs it as it is.
    @torch.compiler.disable
    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """``(B, n_action_steps, A)`` normalised actions from stacked observations ``(B, n_obs_steps, ...)``.

        Online (queues filled by ``select_action``) the queues are stacked; offline (a direct call with a
        preprocessed batch) a key without the time axis is repeated over ``n_obs_steps`` frames.
        """
        if any(len(self._queues[k]) for k in self._observation_keys):
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._observation_keys}
        else:
            batch = {k: self._with_time_axis(k, batch[k]) for k in self._observation_keys}
        _check_finite(batch, self._observation_keys)
        model = self._inference_model()
        unet = self._unet_for_inference(model, batch[OBS_STATE].shape[0])
        actions = model.generate_actions(batch, noise=noise, unet=unet)
        if not torch.isfinite(actions).all():
            raise FloatingPointError("The policy produced a non-finite action; refusing to return it.")
        return actions

    def _with_time_axis(self, key: str, value: Tensor) -> Tensor:
        frame_ndim = 1 if key == OBS_STATE else 2
        if value.ndim == frame_ndim + 1:
            return value.unsqueeze(1).expand(-1, self.config.n_obs_steps, *value.shape[1:])
        return value

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action ``(B, A)``; a new chunk is sampled every ``n_action_steps`` calls."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        for key in self._observation_keys:
            if key not in batch:
                raise KeyError(
                    f"select_action needs '{key}'; run the policy's preprocessor on the observation first "
                    "(make_pre_post_processors(config, pretrained_path=...))."
                )
        _check_finite(batch, self._observation_keys)
        self._queues = populate_queues(self._queues, batch)
        if len(self._queues[ACTION]) == 0:
            self._queues[ACTION].extend(self.predict_action_chunk(batch, noise=noise).transpose(0, 1))
        return self._queues[ACTION].popleft()

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        _check_finite(batch, self._observation_keys + [ACTION])
        loss = self.model.compute_loss(batch)
        return loss, {"loss": loss.item()}

    def update(self) -> None:
        """Called by ``lerobot-train`` after each optimizer step: advance the EMA weights."""
        if not self.config.use_ema:
            return
        self.model.ema_updates += 1
        decay = self._ema_schedule.get_decay(int(self.model.ema_updates))
        if self.ema_model is None:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
        with torch.no_grad():
            ema, live = list(self.ema_model.parameters()), list(self.model.parameters())
            torch._foreach_lerp_(ema, live, 1.0 - decay)
            self.ema_model.ema_updates.copy_(self.model.ema_updates)
        self._inference_cache.clear()  # stale now: free it rather than wait for the next inference call

    def _apply(self, fn, *args, **kwargs):
        # A device or dtype move makes the derived inference weights stale: free them.
        getattr(self, "_inference_cache", {}).clear()
        return super()._apply(fn, *args, **kwargs)

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Write the config and the weights, both sets under the ``model.`` prefix.

        ``model.safetensors`` holds the EMA weights (the live ones while no EMA exists): what rollout,
        evaluation and the Hub load, in the format of every earlier checkpoint. While an EMA is kept,
        ``live_model.safetensors`` holds the live weights the optimizer trains, so that
        ``lerobot-train --resume`` continues from them rather than from the EMA.
        """
        self.config._save_pretrained(save_directory)
        source = state_dict if state_dict is not None else self.state_dict()

        def save(prefix: str, file_name: str) -> None:
            weights = {
                "model." + k[len(prefix) :]: v.detach().contiguous().cpu()
                for k, v in source.items()
                if k.startswith(prefix)
            }
            save_file(weights, str(save_directory / file_name), metadata={"format": "pt"})

        if self.ema_model is None:
            save("model.", SAFETENSORS_SINGLE_FILE)
            # A stale live set from an earlier save into this folder would replace these weights on loading.
            (save_directory / LIVE_WEIGHTS_FILE).unlink(missing_ok=True)
        else:
            save("ema_model.", SAFETENSORS_SINGLE_FILE)
            save("model.", LIVE_WEIGHTS_FILE)

    @classmethod
    def _load_as_safetensor(cls, model: AttentionDP3Policy, model_file: str, map_location: str, strict: bool):
        """Load a checkpoint's weights; any missing, extra or reshaped key is an error.

        ``policy.model`` gets the weights of ``model_file`` (the EMA weights of a training checkpoint), which
        inference uses. With ``live_model.safetensors`` next to it (a checkpoint written while training with
        EMA) and ``use_ema``, the live weights are restored when training starts (:meth:`get_optim_params`):
        a resumed run trains on from where it stopped, and rollout or evaluation hold one set of weights.
        """
        model.model.load_state_dict(cls._read_weights(model, model_file), strict=True)
        live_file = Path(model_file).with_name(LIVE_WEIGHTS_FILE)
        model._pending_live_weights = live_file if model.config.use_ema and live_file.is_file() else None
        model.to(map_location)
        return model

    @staticmethod
    def _read_weights(model: AttentionDP3Policy, weights_file: str) -> dict[str, Tensor]:
        """The ``model.*`` tensors of ``weights_file``, without the prefix, checked against ``model.model``."""
        try:
            weights = load_file(weights_file, device="cpu")
        except Exception as e:  # safetensors raises its own error types for truncated or corrupt files
            raise CheckpointMismatchError(
                f"{weights_file} cannot be read ({e}). The file is truncated or corrupt: download or copy the "
                "checkpoint again."
            ) from e
        expected = {"model." + k: v for k, v in model.model.state_dict().items()}
        missing = sorted(set(expected) - set(weights))
        unexpected = sorted(set(weights) - set(expected))
        wrong = sorted(
            k
            for k in set(expected) & set(weights)
            if expected[k].shape != weights[k].shape
            or expected[k].dtype.is_floating_point != weights[k].dtype.is_floating_point
        )
        if missing or unexpected or wrong:
            hint = "The checkpoint was trained with a different configuration."
            if any(k.startswith("model.field_encoder.") for k in missing) and not any(
                k.startswith("model.field_encoder.") for k in weights
            ):
                hint = "The checkpoint has no attention branch: it is a dp3 checkpoint; load it as dp3."
            elif any(k.startswith("model.field_encoder.") for k in unexpected):
                hint = "The checkpoint has an attention branch: load it as attention_dp3."
            raise CheckpointMismatchError(
                f"{weights_file} does not match a {model.name} policy built from its config: "
                f"{len(missing)} missing (e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]}), "
                f"{len(wrong)} with wrong shapes or dtypes (e.g. {wrong[:3]}). {hint}"
            )
        return {k[len("model.") :]: v for k, v in weights.items()}

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """LeRobot's model card plus what a user must provide to run this checkpoint."""
        card = super().generate_model_card(dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta)
        card.text += "\n" + self.requirements_markdown(dataset_meta)
        return card

    def requirements_markdown(self, dataset_meta=None) -> str:
        """Markdown: camera keys, calibration, crop box and prompt this checkpoint expects."""
        c = self.config
        calib = c.calibration or {}
        color, depth = calib.get("color", {}), calib.get("depth", {})
        tasks = [str(t) for t in dataset_meta.tasks.index] if dataset_meta is not None else []
        lines = [
            "## Running this policy",
            "",
            f"Install the plugin (`pip install lerobot_policy_attention_dp3`); this is a `{c.type}` policy.",
            "",
            f"- RGB-D camera `{c.camera}`: `{c.depth_key}` (uint16 raw depth, "
            f"{depth.get('width')}x{depth.get('height')} at calibration time, unit {depth.get('unit_m')} m)"
            + (f", `{c.rgb_key}` ({color.get('width')}x{color.get('height')})" if c.uses_attention else ""),
            f"- `observation.state`: {c.robot_state_feature.shape[0] if c.robot_state_feature else '?'} values; "
            f"`action`: {c.action_feature.shape[0] if c.action_feature else '?'} values",
            "- The camera calibration is stored in this checkpoint (config.json and policy_preprocessor.json); "
            "for another camera or an online segmenter run `attention-dp3-configure --checkpoint <this folder> --calibration-file <new.json> --mask-source grounded_sam2`.",
            f"- Workspace crop (robot base frame, metres): min {list(c.workspace_min)}, max {list(c.workspace_max)}; "
            f"{c.num_points} points",
        ]
        if c.uses_attention:
            lines.append(
                f"- Target mask `{c.mask_key}` from a segmenter, prompted with the task"
                + (f" (trained on: {', '.join(repr(t) for t in tasks)})" if tasks else "")
                + f"; fields {c.fields}, {c.fusion} fusion, {c.field_encoder} field encoder"
            )
        return "\n".join(lines) + "\n"


class DP3Policy(AttentionDP3Policy):
    """DP3 (Ze et al., 2024) as a LeRobot policy: point cloud + state, no attention branch."""

    config_class = DP3Config
    name = "dp3"
