"""``attention-dp3-rollout``: ``lerobot-rollout`` whose arm holds on exceptions instead of ending the run.

Same flags as ``lerobot-rollout`` (LeRobot's ``RolloutConfig``, strategies, teardown); the context is
built by LeRobot's ``build_rollout_context`` and two thin wrappers are put around it:

- :class:`HoldingRobot` around the robot: when ``get_observation`` raises (a camera frame older than
  500 ms, a dead camera thread), the motors are read alone and the last observation is returned with
  those positions and an all-zero depth frame, which the checkpoint's ``attention_dp3_observation_guard``
  treats as a lost frame: the arm holds (see :mod:`lerobot_attention_dp3.safety_steps`).
- :class:`HoldingInferenceEngine` around the sync inference engine: when preprocessing, the policy or
  the postprocessor raises, the command for that tick is the joint position measured on the first
  failing tick (the arm holds there, as the safety steps hold) and the policy and its processors are
  reset, so the next good tick samples a fresh chunk from fresh observations.

Either wrapper re-raises after ``MAX_FAULT_TICKS`` consecutive faults (or when the motors themselves
cannot be read): the rollout then ends as in ``lerobot-rollout``, returning to the start pose if
``--return_to_initial_position=true`` and releasing torque on disconnect.
"""

import logging
from typing import Any

import numpy as np
import torch
from lerobot.configs import parser
from lerobot.rollout import RolloutConfig, build_rollout_context, create_strategy
from lerobot.rollout.inference import InferenceEngine
from lerobot.rollout.robot_wrapper import ThreadSafeRobot
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.import_utils import register_third_party_plugins
from lerobot.utils.process import ProcessSignalHandler
from lerobot.utils.utils import init_logging
from lerobot.utils.visualization_utils import init_visualization, shutdown_visualization

logger = logging.getLogger(__name__)

MAX_FAULT_TICKS = 30  # consecutive ticks held before giving up (1 s at 30 fps)


class HoldingRobot(ThreadSafeRobot):
    """A :class:`ThreadSafeRobot` whose ``get_observation`` survives camera failures (see the module doc).

    Needs a robot with a motors ``bus`` (SO-100/101 and the other Feetech / Dynamixel arms).
    ``faults`` counts the observations rebuilt from the last good one.
    """

    def __init__(self, wrapped: ThreadSafeRobot, max_fault_ticks: int = MAX_FAULT_TICKS):
        super().__init__(wrapped.inner)
        self.max_fault_ticks = max_fault_ticks
        self.faults = 0
        self._consecutive = 0
        self._last: dict[str, Any] | None = None

    def get_observation(self) -> dict[str, Any]:
        try:
            observation = super().get_observation()
        except Exception as error:
            self._consecutive += 1
            if self._last is None or self._consecutive > self.max_fault_ticks:
                raise
            with self._lock:
                positions = self.inner.bus.sync_read("Present_Position")
            self.faults += 1
            logger.warning("Robot observation failed (%s); holding with the motors' positions.", error)
            observation = dict(self._last)
            observation.update({f"{motor}.pos": value for motor, value in positions.items()})
            for key in observation:
                if key.endswith("_depth"):
                    observation[key] = np.zeros_like(observation[key])
            return observation
        self._consecutive = 0
        self._last = observation
        return observation


class HoldingInferenceEngine(InferenceEngine):
    """Wraps an inference engine: an exception in ``get_action`` gives the hold command for that tick.

    The hold command is the ``observation.state`` (measured joint positions) of the first of the
    consecutive failing ticks, mapped to ``ordered_action_keys`` by name, or the last action returned
    when that state is not finite; it stays the same while the faults last, so a loaded joint does not
    creep (see :mod:`lerobot_attention_dp3.safety_steps`, "Hold"). ``faults`` counts the ticks held.
    """

    def __init__(
        self, engine: InferenceEngine, dataset_features: dict, ordered_action_keys: list[str],
        max_fault_ticks: int = MAX_FAULT_TICKS,
    ):
        state_names = list(dataset_features[OBS_STATE]["names"])
        missing = [k for k in ordered_action_keys if k not in state_names]
        if missing:
            raise ValueError(
                f"Action keys {missing} are not in '{OBS_STATE}' names {state_names}: the arm cannot hold "
                "at its measured position. Use lerobot-rollout for this robot."
            )
        self.engine = engine
        self.max_fault_ticks = max_fault_ticks
        self.faults = 0
        self._state_index = [state_names.index(k) for k in ordered_action_keys]
        self._consecutive = 0
        self._last: torch.Tensor | None = None
        self._hold_at: torch.Tensor | None = None

    def start(self) -> None:
        self.engine.start()

    def stop(self) -> None:
        self.engine.stop()

    def reset(self) -> None:
        self.engine.reset()

    def notify_observation(self, obs: dict) -> None:
        self.engine.notify_observation(obs)

    def pause(self) -> None:
        self.engine.pause()

    def resume(self) -> None:
        self.engine.resume()

    @property
    def ready(self) -> bool:
        return self.engine.ready

    @property
    def failed(self) -> bool:
        return self.engine.failed

    def get_action(self, obs_frame: dict | None) -> torch.Tensor | None:
        try:
            action = self.engine.get_action(obs_frame)
        except Exception as error:
            self._consecutive += 1
            if self._consecutive == 1:
                self._hold_at = self._hold(obs_frame)
            hold = self._hold_at
            if hold is None or self._consecutive > self.max_fault_ticks:
                raise
            self.faults += 1
            logger.warning("Inference failed (%s: %s); holding the arm and resetting the policy.",
                           type(error).__name__, error)
            self.engine.reset()
            return hold
        self._consecutive = 0
        if action is not None:
            self._last = action
        return action

    def _hold(self, obs_frame: dict | None) -> torch.Tensor | None:
        state = None if obs_frame is None else obs_frame.get(OBS_STATE)
        if state is not None and np.isfinite(state).all():
            return torch.as_tensor(np.asarray(state, dtype=np.float32)[self._state_index])
        return self._last


def make_holding(ctx) -> None:
    """Put :class:`HoldingRobot` and :class:`HoldingInferenceEngine` into a LeRobot ``RolloutContext``."""
    ctx.hardware.robot_wrapper = HoldingRobot(ctx.hardware.robot_wrapper)
    ctx.policy.inference = HoldingInferenceEngine(
        ctx.policy.inference, ctx.data.dataset_features, ctx.data.ordered_action_keys
    )


@parser.wrap()
def rollout(cfg: RolloutConfig):
    """``lerobot-rollout``'s entry point (LeRobot 0.6.1) with :func:`make_holding` applied to the context."""
    init_logging()
    if cfg.display_data:
        init_visualization(cfg.display_mode, session_name="rollout", ip=cfg.display_ip, port=cfg.display_port)
    shutdown_event = ProcessSignalHandler(use_threads=True, display_pid=False).shutdown_event
    ctx = build_rollout_context(cfg, shutdown_event)
    make_holding(ctx)
    strategy = create_strategy(cfg.strategy)
    try:
        strategy.setup(ctx)
        strategy.run(ctx)
    except KeyboardInterrupt:
        logger.info("Interrupted by user")
    finally:
        strategy.teardown(ctx)
        if cfg.display_data:
            shutdown_visualization(cfg.display_mode)


def main() -> None:
    register_third_party_plugins()
    rollout()


if __name__ == "__main__":
    main()
