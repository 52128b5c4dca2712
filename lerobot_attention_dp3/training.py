"""What makes a training step fast: convolutions as matrix products on CPU, and AdamW's fused step.

Neither changes the model or the update beyond rounding. At DP3's U-Net (batch 16, 2-core AMD EPYC) a
step took 5.3 s with PyTorch's CPU convolutions and torch's default AdamW on CPU (a loop over the
parameters: 1.2 s of the step), and 1.9 s with both below (BENCHMARKS.md, "Training at DP3's U-Net").
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import asdict, dataclass

import torch
from lerobot.optim import AdamWConfig, OptimizerConfig
from torch import Tensor, nn
from torch.overrides import TorchFunctionMode

from .inference.gemm import conv1d_as_matmul, conv_transpose1d_as_matmul

logger = logging.getLogger(__name__)

# Device types with torch's fused AdamW kernel (torch >= 2.5; this project needs 2.7).
FUSED_ADAMW_DEVICES = ("cpu", "cuda", "mps", "xpu")


@OptimizerConfig.register_subclass("adamw_fused")
@dataclass
class FusedAdamWConfig(AdamWConfig):
    """LeRobot's ``adamw`` with torch's fused step (``torch.optim.AdamW(fused=True)``) where every
    parameter's device has it, torch's default step elsewhere (logged).

    On CPU torch's default is a Python loop over the parameters, with several passes over memory per
    tensor: 0.92 s a step for 252 M parameters (DP3's U-Net has 255 M), against 0.13 s fused (AMD EPYC,
    2 cores). The update is the same to rounding. ``lerobot-train --optimizer.type=adamw`` (with
    ``--use_policy_training_preset=false``) trains with LeRobot's own.
    """

    def build(self, params) -> torch.optim.Optimizer:
        kwargs = asdict(self)
        kwargs.pop("grad_clip_norm")
        params = [{**g, "params": list(g["params"])} if isinstance(g, dict) else g for g in params]
        tensors = [p for group in params for p in (group["params"] if isinstance(group, dict) else [group])]
        devices = {t.device.type for t in tensors}
        fused = devices <= set(FUSED_ADAMW_DEVICES)
        if not fused:
            logger.info("AdamW: no fused step on %s; torch's default step.", sorted(devices))
        return torch.optim.AdamW(params, **kwargs, fused=True if fused else None)


# PyTorch's CPU convolutions are slow at DP3's U-Net in training: the 2048-channel convolutions over
# 4 time steps take 318 ms forward and backward at batch 16, against 138 ms as unfold + one matrix
# product (whose backward is two more products), with the same gradients to 1e-6. Below about 4 M
# weights PyTorch's are as fast or faster (512 channels over 16 steps: 15 against 18 ms).
MATMUL_CONV_MIN_WEIGHTS = 2**22


class MatmulConvolutions(TorchFunctionMode):
    """Within this mode, ``conv1d`` and ``conv_transpose1d`` on CPU with autograd on and a weight of at
    least ``min_weights`` elements run as :func:`~.inference.gemm.conv1d_as_matmul` and
    :func:`~.inference.gemm.conv_transpose1d_as_matmul` (zero padding, no dilation, one group; any
    other call runs as it is). The modules are untouched: LeRobot's U-Net, its state dict and its
    evaluation stay as they are."""

    def __init__(self, min_weights: int = MATMUL_CONV_MIN_WEIGHTS):
        super().__init__()
        self.min_weights = min_weights

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is torch.conv1d or func is torch.conv_transpose1d:
            call = _conv_args(func, args, kwargs)
            if call is not None and self._applies(call):
                if func is torch.conv1d:
                    return conv1d_as_matmul(
                        call["input"], call["weight"], call["bias"], call["stride"], call["padding"])
                return conv_transpose1d_as_matmul(
                    call["input"], call["weight"], call["bias"], call["stride"], call["padding"],
                    call["output_padding"])
        return func(*args, **kwargs)

    def _applies(self, call: dict) -> bool:
        x, weight = call["input"], call["weight"]
        return (
            torch.is_grad_enabled()
            and x.device.type == "cpu"
            and x.dim() == 3
            and weight.numel() >= self.min_weights
            and call["groups"] == 1
            and call["dilation"] == 1
        )


# The two functions' parameters in order (torch.nn.functional's documentation).
_CONV_PARAMS = {
    "conv1d": ("input", "weight", "bias", "stride", "padding", "dilation", "groups"),
    "conv_transpose1d": ("input", "weight", "bias", "stride", "padding", "output_padding", "groups",
                         "dilation"),
}
_CONV_DEFAULTS = {"bias": None, "stride": 1, "padding": 0, "output_padding": 0, "dilation": 1, "groups": 1}


def _conv_args(func, args: tuple, kwargs: dict) -> dict | None:
    """The call's arguments by name, each size an int; None where one is not (``padding="same"``)."""
    names = _CONV_PARAMS[func.__name__]
    call = {**_CONV_DEFAULTS, **dict(zip(names, args, strict=False)), **kwargs}
    for name in ("stride", "padding", "output_padding", "dilation"):
        value = call[name]
        if isinstance(value, (tuple, list)) and len(value) == 1:
            value = value[0]
        if not isinstance(value, int):
            return None
        call[name] = value
    return call


def matmul_convolutions(unet: nn.Module, x: Tensor) -> contextlib.AbstractContextManager:
    """:class:`MatmulConvolutions` for a training forward of ``unet`` on ``x``'s device, where it has a
    convolution that large (CPU only); a context that does nothing otherwise."""
    if x.device.type == "cpu" and torch.is_grad_enabled() and any(
        isinstance(m, (nn.Conv1d, nn.ConvTranspose1d)) and m.weight.numel() >= MATMUL_CONV_MIN_WEIGHTS
        for m in unet.modules()
    ):
        return MatmulConvolutions(MATMUL_CONV_MIN_WEIGHTS)
    return contextlib.nullcontext()
