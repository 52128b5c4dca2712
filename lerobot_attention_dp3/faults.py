"""Bounded reuse of a failed perception input at rollout, then a hold of the arm.

The mask (segmentation step) and the point cloud (observation step) can fail on a tick: the segmenter
raised, found no target, or a depth frame left no point in the workspace box. Each step keeps one
:class:`StaleInput` per input. For up to ``max_ticks`` control ticks the step reuses its last good value
and the arm keeps going; past that bound the step asks the safety channel to hold the arm (the action
step then sends the measured joint positions), logs one line that says what failed, since when and
what to check, and keeps holding until the input recovers, which it also logs.

The channel is the :class:`~lerobot_attention_dp3.safety_steps.SafetyChannel` of the pipeline's
observation guard: the guard publishes it in the transition's complementary data under
:data:`SAFETY_CHANNEL_KEY` on every rollout tick, and the observation step takes it out again before the
batch reaches the policy. A pipeline without safety steps has no channel; there the steps raise past the
bound instead of holding (``attention-dp3-rollout`` turns that into a hold, ``lerobot-rollout`` ends).

A reused mask shows the target where it was in the image, and the arm may have moved in front of it
since. So the segmentation step says which of a tick's masks are reused (under :data:`MASK_REUSED_KEY`
in the complementary data), and the observation step lifts a reused mask only onto the points that
lie where the target's points were when its mask was last good: the camera is fixed and the target
rests until it is grasped, while the gripper that now covers part of it in the image is elsewhere in
space.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

from lerobot.processor import TransitionKey

logger = logging.getLogger(__name__)

SAFETY_CHANNEL_KEY = "attention_dp3_safety_channel"
# (B,) bool, published by the segmentation step on rollout ticks: which masks are reused ones.
MASK_REUSED_KEY = "attention_dp3_mask_reused"
# Ends the error a step raises past its bound when the pipeline has no safety channel to hold with.
NO_SAFETY_STEPS = "There are no safety steps to hold the arm with (rollout_safety), so the rollout stops."


def safety_channel(transition: dict):
    """The safety channel the guard published in ``transition`` this tick, or ``None`` (no guard)."""
    return (transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}).get(SAFETY_CHANNEL_KEY)


def log_to_rerun(entity: str, counters: dict[str, float]) -> None:
    """Log ``counters`` as scalars ``attention_dp3/<entity>/<name>`` to the active rerun recording.

    ``lerobot-rollout --display_data=true`` opens that recording; without one (or without rerun
    installed) this does nothing, so the counters cost nothing when nobody watches.
    """
    try:
        import rerun as rr
    except ImportError:
        return
    if rr.get_data_recording() is None:
        return
    for name, value in counters.items():
        rr.log(f"attention_dp3/{entity}/{name}", rr.Scalars(float(value)))


def reuse_ticks(reuse_s: float, fps: float) -> float:
    """Control ticks in ``reuse_s`` seconds at ``fps`` Hz (``inf`` seconds: never hold)."""
    if not reuse_s >= 0 or not fps > 0:
        raise ValueError(
            f"fault_reuse_s={reuse_s}, fps={fps}: give a reuse time >= 0 s and a control rate > 0 Hz."
        )
    return math.inf if math.isinf(reuse_s) else round(reuse_s * fps)


@dataclass
class StaleInput:
    """Tracks how long one input has failed, in control ticks.

    Args:
        what: the input, for log lines ("target mask", "point cloud").
        check: what the user should check when the arm holds.
        max_ticks: ticks the last good value may stand in for a failed one before the arm holds.
        fps: the control rate, to report ticks as seconds.

    Counters: ``reused`` (ticks served by the last good value), ``held`` (ticks past the bound),
    ``faults`` (distinct episodes of failure); the rollout logs every change of state, and
    :meth:`publish` shows the counters in the rerun view.
    """

    what: str
    check: str
    max_ticks: float
    fps: float
    since: int | None = None
    reason: str | None = None
    reused: int = 0
    held: int = 0
    faults: int = 0
    _holding: bool = False

    @property
    def failing(self) -> bool:
        return self.since is not None

    def age(self, tick: int) -> int:
        """Ticks this input has failed for, including ``tick`` (0 when it is good)."""
        return 0 if self.since is None else tick - self.since + 1

    def fail(self, tick: int, reason: str, have_good: bool = True) -> bool:
        """Record a failure at ``tick``; True while the last good value may stand in for it (never when
        ``have_good`` says there is none yet)."""
        if self.since is None:
            self.since, self.faults = tick, self.faults + 1
            bound = "without limit" if math.isinf(self.max_ticks) else f"{self.max_ticks / self.fps:.2f} s"
            logger.warning("The %s failed (%s); the last good one may stand in for %s.", self.what, reason,
                           bound)
        self.reason = reason
        if have_good and self.age(tick) <= self.max_ticks:
            self.reused += 1
            return True
        return False

    def hold(self, tick: int, channel) -> str:
        """The arm holds on ``tick`` for this input: count it, log the first tick of each failure, ask
        ``channel`` (the guard's :class:`~lerobot_attention_dp3.safety_steps.SafetyChannel`, or None) to
        hold, and return the reason."""
        self.held += 1
        reason = (
            f"the {self.what} has failed for {self.age(tick) / self.fps:.2f} s (since tick {self.since}: "
            f"{self.reason}); check {self.check}"
        )
        if not self._holding:
            logger.warning("Holding the arm: %s.", reason)
            self._holding = True
        if channel is not None:
            channel.hold(reason)
        return reason

    def publish(self) -> None:
        """Show this input's counters in the rerun view (see :func:`log_to_rerun`)."""
        log_to_rerun(self.what.replace(" ", "_"), {
            "failing": float(self.failing), "reused": self.reused, "held": self.held, "faults": self.faults
        })

    def recover(self, tick: int) -> None:
        """The input is good again at ``tick``."""
        if self.since is not None:
            logger.warning("The %s recovered after %.2f s.", self.what, (tick - self.since) / self.fps)
        self.clear()

    def clear(self) -> None:
        """Forget a failure in progress without calling it a recovery (a new episode; ticks restart at 0).
        The counters are kept."""
        self.since, self.reason, self._holding = None, None, False
