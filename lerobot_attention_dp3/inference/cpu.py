"""Which CPU inference path to take, decided by timing it on the CPU that runs it: precision and packing.

Neither choice can be settled by one vendor's figures (BENCHMARKS.md): MKL's pre-packed float32 GEMM
is 1.3-1.5x faster than the plain product on an Intel Xeon and slower than it on an AMD EPYC, and
bfloat16 is 5x faster than float32 at DP3's U-Net on a CPU with bf16 units (the weights' traffic bounds
it) but slower than float32 for the small presets (their weights sit in cache, and bf16 costs
conversions). So the first chunk times the candidates (:func:`choose_path`) and keeps the fastest,
logging every time:

- precision: ``inference_dtype="auto"`` tries float32 and, on a CPU with native bf16 matrix
  instructions (:func:`native_bf16_cpu`), bfloat16; on CUDA it is float32. ``"float32"`` and
  ``"bfloat16"`` are taken as they are;
- packing: with ``cpu_packed_weights`` on, each precision is timed with pre-packed weights and without,
  where its layers are large enough to pack and this torch has the packed GEMM (:data:`.gemm.PACKED_GEMMS`).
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

# Pre-packed weights are kept when they make the call this factor faster than the plain product: they
# cost about the weights' size again in memory, and two timings on a busy CPU differ by a few per cent.
MIN_PACKING_SPEEDUP = 1.05
# bfloat16 replaces float32 only when its fastest path is this factor faster than float32's. A change of
# precision moves the actions (by up to 0.01 normalised at DP3's U-Net), so it is made only where it pays
# clearly and the same way on every run: bf16 was 4.5-5x faster at DP3's U-Net on an AMD EPYC with
# AVX-512 BF16, and 1.0-1.4x at the small preset, where timing noise alone could flip a closer rule.
MIN_BF16_SPEEDUP = 1.5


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


def candidate_dtypes(setting: str, device: torch.device, fast_inference: bool) -> list[torch.dtype]:
    """The precisions :func:`choose_path` may pick from for the config's ``inference_dtype`` on
    ``device``, the default first.

    ``"float32"`` and ``"bfloat16"`` are the one they name. ``"auto"`` is float32, plus bfloat16 on a CPU
    with native bf16 instructions where this torch has oneDNN's bf16 GEMM and the plugin's GEMM layers
    run (``fast_inference``; LeRobot's stock bf16 convolutions are slow on CPU). On CUDA it is float32.
    """
    if setting not in INFERENCE_DTYPES:
        raise ValueError(f"inference_dtype={setting!r}: use one of {', '.join(INFERENCE_DTYPES)}.")
    if setting != "auto":
        return [getattr(torch, setting)]
    bf16 = device.type == "cpu" and fast_inference and native_bf16_cpu() and torch.bfloat16 in PACKED_GEMMS
    return [torch.float32, torch.bfloat16] if bf16 else [torch.float32]


def packable_layers(unet: nn.Module) -> list[GemmInference]:
    """The GEMM layers of ``unet`` that pre-packing would change: large enough (see
    :attr:`GemmInference.PACK_MIN_WEIGHTS`) and of a dtype this torch has a packed GEMM for; empty for
    the small presets."""
    return [
        layer for layer in unet.modules()
        if isinstance(layer, GemmInference) and layer.weight.numel() >= layer.PACK_MIN_WEIGHTS
        and layer.weight.dtype in PACKED_GEMMS
    ]


def set_packing(layers: list[GemmInference], on: bool) -> None:
    """Turn pre-packed weights on or off for ``layers``; off frees their packed copies."""
    for layer in layers:
        layer.pack_weights = on
        if not on:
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


def choose_path(
    dtypes: list[torch.dtype],
    build: Callable[[torch.dtype], tuple[nn.Module, Callable[[], object]]],
    allow_packing: bool,
    repeats: int = 3,
) -> tuple[torch.dtype, bool]:
    """Time one U-Net call for each candidate path and return the fastest ``(dtype, packed)``.

    Args:
        dtypes: precisions to try, float32 first (:func:`candidate_dtypes`).
        build: makes, for a dtype, an inference copy whose convolutions are GEMM layers (packing off) and
            a function that calls it once on an example input.
        allow_packing: also time each copy with pre-packed weights (``cpu_packed_weights``).
        repeats: timed calls per path (plus one warm-up).

    Within a dtype, packing is kept when :data:`MIN_PACKING_SPEEDUP` times faster; a later dtype
    (bfloat16) replaces the first only when its path is :data:`MIN_BF16_SPEEDUP` times faster. With one
    dtype and nothing to pack, nothing is timed. Logs every time and the choice.
    """
    timings: dict[tuple[torch.dtype, bool], float] = {}
    fastest: dict[torch.dtype, tuple[torch.dtype, bool]] = {}
    for dtype in dtypes:
        unet, call = build(dtype)
        layers = packable_layers(unet) if allow_packing else []
        if len(dtypes) == 1 and not layers:
            return dtype, False
        set_packing(layers, False)
        timings[dtype, False] = fastest_call_s(call, repeats)
        fastest[dtype] = (dtype, False)
        if layers:
            set_packing(layers, True)
            timings[dtype, True] = fastest_call_s(call, repeats)
            if timings[dtype, True] * MIN_PACKING_SPEEDUP <= timings[dtype, False]:
                fastest[dtype] = (dtype, True)
        del unet, call, layers
    best = fastest[dtypes[0]]
    for dtype in dtypes[1:]:
        if timings[fastest[dtype]] * MIN_BF16_SPEEDUP <= timings[best]:
            best = fastest[dtype]
    logger.info(
        "CPU inference (%s): one U-Net call takes %s; using %s. --policy.inference_dtype=float32 or "
        "bfloat16 fixes the precision, --policy.cpu_packed_weights=false turns packing off.",
        platform.processor() or platform.machine(),
        ", ".join(f"{_name(d, p)} {s * 1e3:.1f} ms" for (d, p), s in timings.items()), _name(*best),
    )
    return best


def _name(dtype: torch.dtype, packed: bool) -> str:
    return f"{str(dtype).removeprefix('torch.')} {'with pre-packed weights' if packed else 'plain'}"
