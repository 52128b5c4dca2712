"""One FiLM product per sampling run instead of one per DDIM step.

DDIM step ``s`` conditions every residual block of LeRobot's ``DiffusionConditionalUnet1d`` on
``c_s = [step_embedding(t_s), global_cond]``, and all of them are known before sampling starts: the
timesteps are fixed by the scheduler and ``global_cond`` by the observation. :class:`FiLMScheduledUnet`
wraps a U-Net copy so that, on the first call of a run, each block's FiLM encoder evaluates every
``c_s`` in one matrix product (one pass over its weight per chunk instead of one per step: 44 MB a step
at DP3's U-Net) and the ``s``-th call takes row ``s``. It uses only public torch.
"""

from __future__ import annotations

import logging

import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalResidualBlock1d
from torch import Tensor, nn

logger = logging.getLogger(__name__)


class FiLMSchedule:
    """The U-Net conditioning vectors ``(S, B, D)`` of one sampling run's ``S`` steps; ``step`` is the step
    of the next U-Net call."""

    def __init__(self, conds: Tensor):
        self.conds = conds
        self.step = 0
        self._valid: bool | None = None

    def serves(self, cond: Tensor) -> bool:
        """Whether the precomputed rows answer ``cond`` ``(B, D)``, the U-Net's conditioning this call.

        The first call compares values (once per run: on a GPU each comparison waits for the device);
        if the U-Net built its vector differently, the whole run falls back to computing as usual.
        """
        if self._valid is None:
            self._valid = (
                cond.shape == self.conds[self.step].shape and torch.equal(cond, self.conds[self.step])
            )
            if not self._valid:
                logger.warning(
                    "The U-Net's FiLM conditioning differs from the precomputed one; computing it per step."
                )
        return self._valid


class FiLMEncoder(nn.Sequential):
    """A residual block's FiLM encoder (LeRobot's ``Mish`` + ``Linear``, the same modules) that answers from
    a :class:`FiLMSchedule`'s precomputed rows while one is set, and computes as usual otherwise."""

    schedule: FiLMSchedule | None = None
    _rows: Tensor | None = None

    def forward(self, cond: Tensor) -> Tensor:
        if self.schedule is not None and self.schedule.serves(cond):
            return self._rows[self.schedule.step]
        return super().forward(cond)


class FiLMScheduledUnet(nn.Module):
    """``unet`` (a ``DiffusionConditionalUnet1d``, modified in place: its blocks' ``cond_encoder`` become
    :class:`FiLMEncoder` over the same modules) with the FiLM products of a whole sampling run done at
    once. Called as the U-Net is: ``(sample (B, horizon, A), timestep (B,), global_cond=(B, G))``.

    A run is the ``len(timesteps)`` calls that share one ``global_cond`` tensor, in the order of
    ``timesteps`` (DDIM's, as the model's ``conditional_sample`` makes them). The first call of a run
    computes every step's rows; a new ``global_cond`` tensor or a finished run starts the next one. The
    first call also checks the rows against the U-Net's own conditioning and, where they differ (another
    timestep order), the run computes step by step with a warning.

    Args:
        unet: the U-Net to wrap (an inference copy: it is changed in place).
        timesteps: the diffusion timesteps of one run, in calling order.
    """

    def __init__(self, unet: nn.Module, timesteps: list[int]):
        super().__init__()
        for block in unet.modules():
            if isinstance(block, DiffusionConditionalResidualBlock1d):
                block.cond_encoder = FiLMEncoder(*block.cond_encoder)
        self.unet = unet
        self.timesteps = [int(t) for t in timesteps]
        self._encoders = [m for m in unet.modules() if isinstance(m, FiLMEncoder)]
        self._run_cond: Tensor | None = None
        self._schedule: FiLMSchedule | None = None

    def _start_run(self, global_cond: Tensor) -> None:
        steps = torch.tensor(self.timesteps, device=global_cond.device)
        # Every step's conditioning (S, B, D), built as the U-Net's forward builds it.
        conds = torch.stack([
            torch.cat([self.unet.diffusion_step_encoder(t.expand(global_cond.shape[0])), global_cond], dim=-1)
            for t in steps
        ])
        self._schedule = FiLMSchedule(conds)
        for encoder in self._encoders:
            encoder._rows = nn.Sequential.forward(encoder, conds.flatten(0, 1)).unflatten(0, conds.shape[:2])
            encoder.schedule = self._schedule
        self._run_cond = global_cond

    def _end_run(self) -> None:
        for encoder in self._encoders:
            encoder.schedule, encoder._rows = None, None
        self._run_cond, self._schedule = None, None

    def forward(self, sample: Tensor, timestep: Tensor, global_cond: Tensor) -> Tensor:
        if torch.is_grad_enabled() or not self._encoders:
            return self.unet(sample, timestep, global_cond=global_cond)
        if global_cond is not self._run_cond:
            self._end_run()
            self._start_run(global_cond)
        try:
            return self.unet(sample, timestep, global_cond=global_cond)
        finally:
            self._schedule.step += 1
            if self._schedule.step == len(self.timesteps):
                self._end_run()
