"""Which CPU inference path to take: the precision by the CPU and the model's size, the matrix product by
timing it on the CPU that runs it.

Neither choice can be settled by one vendor's figures (BENCHMARKS.md): MKL's pre-packed float32 GEMM
is 1.3-1.5x faster than the plain product on an Intel Xeon and slower than it on an AMD EPYC, where
oneDNN's pre-packed float32 GEMM is 2.4-2.7x faster than the plain product and 2.8-3.2x faster than
MKL's. So:

- precision (:func:`inference_dtype`): ``inference_dtype="auto"`` is bfloat16 on a CPU with native bf16
  matrix instructions (:func:`native_bf16_cpu`) for a U-Net whose float32 weights exceed
  :data:`BF16_MIN_WEIGHT_BYTES`, float32 otherwise (CUDA included). Reading the weights bounds a large
  U-Net's call and bf16 halves that traffic (1.6-2x faster than the fastest float32 path at DP3's
  U-Net, 1 GB), while a small U-Net's weights sit in cache and bf16 gains 0.7-1.4x there, which timing
  noise could turn either way. The rule is fixed rather than timed because a change of precision moves
  the actions (by up to 0.01 normalised): the same checkpoint on the same CPU samples the same way on
  every run. ``"float32"`` and ``"bfloat16"`` are taken as they are;
- packing (:func:`choose_packing`): with ``cpu_packed_weights`` on, the first chunk times a U-Net call
  without pre-packed weights and with each pre-packed GEMM this torch has for the precision
  (:data:`.gemm.PACKED_GEMMS`: MKL's and oneDNN's in float32, oneDNN's in bfloat16), where its layers
  are large enough to pack, keeps the fastest and logs every time. Kernels of the same precision
  give the same actions to rounding (1e-5), so timing noise cannot change what the arm does.
"""

from __future__ import annotations

import logging
import platform
import subprocess
import time
from collections.abc import Callable
from functools import cache
from pathlib import Path

import torch
from torch import nn

from ..settings import INFERENCE_DTYPES
from .gemm import PACKED_GEMMS, GemmInference

logger = logging.getLogger(__name__)

# /proc/cpuinfo flags of native bfloat16 matrix instructions: x86's AVX-512 BF16 and AMX-BF16, Arm's
# FEAT_BF16 (listed as "bf16" under "Features").
_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})

# Pre-packed weights are kept when their fastest GEMM makes the call this factor faster than the plain
# product: they cost about the weights' size again in memory, and two timings on a busy CPU differ by a
# few per cent.
MIN_PACKING_SPEEDUP = 1.05
# "auto" takes bfloat16 (on a CPU with bf16 units) for U-Nets with more float32 weights than this: far
# beyond any CPU's cache, so reading them bounds the call. DP3's U-Net has 1.02 GB (bf16 1.6-2x faster
# than float32's fastest path on an AMD EPYC), the small preset 22 MB (bf16 0.7-1.4x) and the tiny one
# 1.4 MB (bf16 slower).
BF16_MIN_WEIGHT_BYTES = 256 * 2**20


def cpuinfo_has_bf16(cpuinfo: str) -> bool:
    """Whether a ``/proc/cpuinfo`` text lists a native bfloat16 flag on a ``flags`` (x86) or
    ``Features`` (Arm) line."""
    for line in cpuinfo.splitlines():
        name, _, value = line.partition(":")
        if name.strip().lower() in ("flags", "features") and _BF16_FLAGS & set(value.split()):
            return True
    return False


@cache
def native_bf16_cpu() -> bool:
    """Whether this machine's CPU has native bfloat16 matrix instructions (x86 AVX-512 BF16 or AMX-BF16,
    Arm BF16): read from ``/proc/cpuinfo`` on Linux and ``sysctl hw.optional.arm.FEAT_BF16`` on macOS.
    False where it cannot tell."""
    cpuinfo = Path("/proc/cpuinfo")
    if cpuinfo.is_file():
        return cpuinfo_has_bf16(cpuinfo.read_text(errors="replace"))
    if platform.system() == "Darwin":
        try:
            answer = subprocess.run(["sysctl", "-n", "hw.optional.arm.FEAT_BF16"], capture_output=True,
                                    text=True, timeout=5, check=False)
        except (OSError, subprocess.SubprocessError):
            return False
        return answer.stdout.strip() == "1"
    return False


def inference_dtype(setting: str, device: torch.device, fast_inference: bool, weight_bytes: int
                    ) -> tuple[torch.dtype, str]:
    """The precision to sample with for the config's ``inference_dtype`` on ``device``, for a U-Net of
    ``weight_bytes`` bytes of float32 weights, and why (for the log).

    ``"float32"`` and ``"bfloat16"`` are the one they name. ``"auto"`` is bfloat16 on a CPU with native
    bf16 instructions where this torch has oneDNN's bf16 GEMM, the plugin's GEMM layers run
    (``fast_inference``; LeRobot's stock bf16 convolutions are slow on CPU) and the U-Net is larger than
    :data:`BF16_MIN_WEIGHT_BYTES`; float32 otherwise, and on CUDA.
    """
    if setting not in INFERENCE_DTYPES:
        raise ValueError(f"inference_dtype={setting!r}: use one of {', '.join(INFERENCE_DTYPES)}.")
    if setting != "auto":
        return getattr(torch, setting), f"inference_dtype={setting}"
    if device.type != "cpu":
        return torch.float32, f"auto: float32 on {device.type}"
    if not fast_inference:
        return torch.float32, "auto: float32 with fast_inference=false"
    if not (native_bf16_cpu() and torch.bfloat16 in PACKED_GEMMS):
        return torch.float32, "auto: float32, no native bf16 GEMM on this CPU"
    size = f"{weight_bytes / 2**20:.0f} MB of float32 U-Net weights"
    if weight_bytes <= BF16_MIN_WEIGHT_BYTES:
        return torch.float32, f"auto: float32 for {size} (bf16 from {BF16_MIN_WEIGHT_BYTES >> 20} MB)"
    return torch.bfloat16, f"auto: bfloat16 for {size} on a CPU with native bf16 units"


def packable_layers(unet: nn.Module) -> list[GemmInference]:
    """The GEMM layers of ``unet`` that pre-packing would change: large enough (see
    :attr:`GemmInference.PACK_MIN_WEIGHTS`) and of a dtype this torch has a packed GEMM for; empty for
    the small presets."""
    return [
        layer for layer in unet.modules()
        if isinstance(layer, GemmInference) and layer.weight.numel() >= layer.PACK_MIN_WEIGHTS
        and layer.weight.dtype in PACKED_GEMMS
    ]


def set_packing(layers: list[GemmInference], packing: str | None) -> None:
    """Make ``layers`` use the pre-packed GEMM ``packing`` (a :data:`.gemm.PACKED_GEMMS` name), or the
    plain product (None, which frees their packed copies)."""
    for layer in layers:
        layer.packing = packing
        if packing is None:
            layer._packed = None


def fastest_call_s(call: Callable[[], object], repeats: int = 3) -> float:
    """Seconds of the fastest of ``repeats`` timed calls of ``call``, after one untimed warm-up call
    (which also packs the weights on a packed path), without autograd."""
    with torch.no_grad():
        call()
        best = float("inf")
        for _ in range(repeats):
            start = time.perf_counter()
            call()
            best = min(best, time.perf_counter() - start)
    return best


def choose_packing(
    dtype: torch.dtype,
    unet: nn.Module,
    call: Callable[[], object],
    repeats: int = 3,
) -> str | None:
    """Time one call of ``unet`` (an inference copy in ``dtype`` whose convolutions are GEMM layers,
    called once by ``call`` on an example input) without pre-packed weights and with each pre-packed
    GEMM of ``dtype`` (:data:`.gemm.PACKED_GEMMS`), and return the fastest GEMM's name, or None for the
    plain product.

    The fastest pre-packed GEMM is kept when :data:`MIN_PACKING_SPEEDUP` times faster than the plain
    product. One that raises (a CPU its kernels do not support) is skipped with a warning. Where no
    layer is large enough to pack, nothing is timed. Logs every time and the choice. Leaves ``unet``'s
    layers unpacked.
    """
    layers = packable_layers(unet)
    if not layers:
        return None
    set_packing(layers, None)
    timings = {None: fastest_call_s(call, repeats)}
    for packing in PACKED_GEMMS.get(dtype, {}):
        set_packing(layers, packing)
        try:
            timings[packing] = fastest_call_s(call, repeats)
        except RuntimeError as exc:
            logger.warning("CPU inference: %s fails on this CPU (%s); not using it.",
                           describe_path(dtype, packing), exc)
        finally:
            set_packing(layers, None)
    packed = {name: seconds for name, seconds in timings.items() if name is not None}
    best = min(packed, key=packed.get) if packed else None
    if best is not None and packed[best] * MIN_PACKING_SPEEDUP > timings[None]:
        best = None
    logger.info(
        "CPU inference (%s): one U-Net call takes %s; using %s. --policy.inference_dtype=float32 or "
        "bfloat16 fixes the precision, --policy.cpu_packed_weights=false turns packing off.",
        platform.processor() or platform.machine(),
        ", ".join(f"{describe_path(dtype, p)} {s * 1e3:.1f} ms" for p, s in timings.items()),
        describe_path(dtype, best),
    )
    return best


def describe_path(dtype: torch.dtype, packing: str | None) -> str:
    """``"float32 plain"``, ``"bfloat16 with oneDNN pre-packed weights"``, ...: a path's name in the logs."""
    precision = str(dtype).removeprefix("torch.")
    if packing is None:
        return f"{precision} plain"
    return f"{precision} with {_GEMM_NAMES.get(packing, packing)} pre-packed weights"


_GEMM_NAMES = {"mkl": "MKL", "onednn": "oneDNN"}
