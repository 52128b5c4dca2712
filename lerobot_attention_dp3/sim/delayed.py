"""The simulated arm in a world that does not wait: each chunk takes ``inference_delay`` control ticks.

The simulator normally stops while the policy samples a chunk. A real arm does not: under LeRobot's
synchronous rollout it idles until the chunk is there, and under real-time chunking
(``lerobot-rollout --inference.type=rtc``) it goes on executing the previous chunk. A
:class:`DelayedArmPolicy` runs a checkpoint through the robot's pipeline (:class:`SimulatedArmPolicy`)
as if every chunk took ``d`` control ticks to compute (a fixed delay, so episodes stay reproducible):

- ``sync``: the chunk is sampled from the observation of the tick that asks for it; the arm holds its
  last command for ``d`` ticks, then executes the chunk from its first action (LeRobot's sync engine on a
  loop that blocks).
- ``rtc``: LeRobot's RTC engine with its own :class:`~lerobot.policies.rtc.ActionQueue`. An inference
  starts from the current observation with the queue's leftover (padded to ``execution_horizon`` as the
  engine does); ``d`` ticks later its chunk, postprocessed whole, replaces the queue, less the ``d``
  actions the arm executed meanwhile, and the next inference starts. The arm idles only while the queue
  is empty (at the episode start, or when ``d`` outlasts a chunk).

Counters over the episodes run so far: ``idle_ticks`` and ``ticks``, and the largest change of a body
joint (degrees; the gripper, which the demonstrations open and close in one step, is left out) between
consecutive commands, at the first command of each chunk (``boundary_jump``) and inside chunks
(``within_jump``), leaving out the move out of the start pose (the first command of an episode that is
not a hold, the same under every engine); under ``rtc`` also ``prefix_error``, the largest difference
(normalised action units, [-1, 1]) between a new chunk's first ``d`` actions and the leftover ones the
arm executes meanwhile (left out after a held chunk, whose leftover the arm does not execute), and
``held_chunks``, the chunks the safety steps held because their observation failed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.policies.rtc import ActionQueue
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import _normalize_prev_actions_length

from lerobot_attention_dp3.chunk_schedule import chunk_schedule
from lerobot_attention_dp3.sim.evaluate import SimulatedArmPolicy

EXECUTIONS = ("sync", "rtc")


class DelayedArmPolicy(SimulatedArmPolicy):
    """A checkpoint on the simulated arm with chunks that take ``inference_delay`` ticks (see the module).

    Args:
        checkpoint, device, n_action_steps: as :class:`SimulatedArmPolicy` (``n_action_steps`` is the sync
            engine's; under ``rtc`` each chunk is the rest of the trajectory, as LeRobot's engine takes it).
        execution: ``sync`` or ``rtc``.
        inference_delay: control ticks each chunk takes (>= 0).
        rtc_config: the RTC engine's settings (LeRobot's defaults when None).
        queue_threshold: the RTC engine's ``--inference.queue_threshold``: an inference starts when no
            other is in flight and at most this many actions are queued (LeRobot's 30 re-plans as soon
            as each chunk lands; ``chunk - n_action_steps`` re-plans as often as the sync engine).
    """

    def __init__(self, checkpoint: str | Path, execution: str = "rtc", inference_delay: int = 0,
                 device: str = "cpu", n_action_steps: int | None = None, rtc_config: RTCConfig | None = None,
                 queue_threshold: int = 30):
        if execution not in EXECUTIONS:
            raise ValueError(f"execution={execution!r}: use one of {EXECUTIONS}.")
        if inference_delay < 0:
            raise ValueError(f"inference_delay={inference_delay}: give the ticks a chunk takes, >= 0.")
        super().__init__(checkpoint, device=device, n_action_steps=n_action_steps)
        self.execution, self.delay = execution, int(inference_delay)
        self.rtc_config = rtc_config or RTCConfig()
        self.queue_threshold = int(queue_threshold)
        self.idle_ticks = self.ticks = 0
        self.boundary_jump = self.within_jump = self.prefix_error = 0.0
        self.held_chunks = 0

    def _load(self, env, calibration: dict) -> None:
        super()._load(env, calibration)
        self.policy.config.rtc_config = self.rtc_config  # as lerobot-rollout sets it

    def reset(self, env) -> None:
        super().reset(env)
        self._tick = 0
        self._last_command: np.ndarray | None = None
        self._commanded = False  # whether the arm has moved out of its start pose yet this episode
        self._executing_held = False  # whether the commands now executed are a hold (safety steps)
        self._chunk_start = False
        # sync: the chunk's first action, held back until the delay has passed, and whether it is a hold
        self._held_back: tuple[np.ndarray, bool] | None = None
        self._wait = 0
        # rtc: the engine's queue and the inference in flight (chunk, processed, ready tick, index before,
        # whether the safety steps held it)
        self._queue = ActionQueue(self.rtc_config)
        self._in_flight: tuple[torch.Tensor, torch.Tensor, int, int, bool] | None = None

    def needs_observation(self, step: int) -> bool:
        if self.execution == "rtc":  # the engine preprocesses only the observations it samples from
            return self._raw is None or self._starts_inference(step)
        if self._wait > 0 and not self._failing():
            return False
        return super().needs_observation(step)  # the ticks the policy says it reads (chunk_schedule)

    def act(self, observation: dict[str, Any] | None) -> np.ndarray:
        observation = self._tick_observation(observation)
        with torch.inference_mode():
            command = self._rtc_tick(observation) if self.execution == "rtc" else self._sync_tick(observation)
        if command is None:  # nothing to execute yet: the arm holds (its start position at first)
            self.idle_ticks += 1
            command = self._last_command if self._last_command is not None else self._env.state()
        else:
            if self._commanded:  # not the move out of the start pose
                jump = float(np.abs(command - self._last_command)[..., :-1].max())  # body joints, degrees
                if self._chunk_start:
                    self.boundary_jump = max(self.boundary_jump, jump)
                else:
                    self.within_jump = max(self.within_jump, jump)
            self._commanded = self._commanded or not self._executing_held
        self._chunk_start = False
        self.ticks += 1
        self._tick += 1
        self._last_command = np.asarray(command, dtype=np.float32)
        return self._last_command

    def _sync_tick(self, observation: dict[str, Any]) -> np.ndarray | None:
        if self._wait > 0:
            self._wait -= 1
            if self._wait > 0:
                return None
            (action, self._executing_held), self._held_back = self._held_back, None
            self._chunk_start = True
            return action
        new_chunk = len(self.policy._queues["action"]) == 0
        action = self.postprocessor(self.policy.select_action(self.preprocessor(dict(observation))))
        action = action.squeeze(0).float().cpu().numpy()
        held = chunk_schedule(self.policy.config.camera).holding
        if new_chunk and self.delay > 0:
            self._held_back, self._wait = (action, held), self.delay
            return None
        self._chunk_start, self._executing_held = new_chunk, held
        return action

    def _starts_inference(self, tick: int) -> bool:
        """Whether an inference starts at ``tick``: none in flight (after the one landing now is merged)
        and at most ``queue_threshold`` actions queued."""
        if self._in_flight is None:
            return self._queue.qsize() <= self.queue_threshold
        chunk, _, ready, _, _ = self._in_flight
        return ready <= tick and len(chunk) - min(self.delay, len(chunk)) <= self.queue_threshold

    def _rtc_tick(self, observation: dict[str, Any]) -> np.ndarray | None:
        starts = self._starts_inference(self._tick)
        if self._in_flight is not None and self._in_flight[2] <= self._tick:
            self._merge()
        if starts:
            self._start_inference(observation)
            if self.delay == 0:
                self._merge()
        action = self._queue.get()
        return None if action is None else action.float().cpu().numpy()

    def _start_inference(self, observation: dict[str, Any]) -> None:
        left_over = self._queue.get_left_over()
        if left_over is not None:  # padded or cut to the execution horizon by the engine's own function
            left_over = _normalize_prev_actions_length(left_over, self.rtc_config.execution_horizon)
        schedule = chunk_schedule(self.policy.config.camera)
        after_hold = schedule.holding  # the last chunk's observation failed: the arm held through it
        batch = self.preprocessor(dict(observation))
        self.held_chunks += int(schedule.holding)
        chunk = self.policy.predict_action_chunk(
            batch, inference_delay=self.delay, prev_chunk_left_over=left_over
        )
        committed = 0
        if left_over is not None and not after_hold:
            committed = min(self.delay, len(self._queue.get_left_over()))
        if committed:  # how closely the new chunk keeps the actions the arm executes meanwhile
            error = float((chunk[0, :committed] - left_over[:committed].to(chunk)).abs().max())
            self.prefix_error = max(self.prefix_error, error)
        processed = self.postprocessor(chunk).squeeze(0)
        index = self._queue.get_action_index()
        ready = self._tick + self.delay
        self._in_flight = (chunk.squeeze(0).clone(), processed, ready, index, schedule.holding)

    def _merge(self) -> None:
        chunk, processed, _, index, self._executing_held = self._in_flight
        self._queue.merge(chunk, processed, self.delay, index)
        self._in_flight = None
        self._chunk_start = True

    def counters(self) -> dict[str, float]:
        """Idle share and the largest joint jumps over the episodes so far."""
        return {
            "execution": self.execution,
            "inference_delay": self.delay,
            "queue_threshold": self.queue_threshold if self.execution == "rtc" else None,
            "ticks": self.ticks,
            "idle_ticks": self.idle_ticks,
            "idle_share": self.idle_ticks / max(self.ticks, 1),
            "boundary_jump": self.boundary_jump,
            "within_jump": self.within_jump,
            "prefix_error": self.prefix_error,
            "held_chunks": self.held_chunks,
        }
