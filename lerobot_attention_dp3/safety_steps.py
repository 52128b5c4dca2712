"""Safety steps for running ``attention_dp3`` / ``dp3`` on a real arm with the stock ``lerobot-rollout``.

Two registered processor steps, saved in the checkpoint with their limits, share one
:class:`SafetyChannel`: the guard of a pipeline and the action step built after it (or before it) with
the same ``channel`` id pair up, so two loads of one checkpoint keep separate state::

    preprocessor:  rename -> attention_dp3_observation_guard -> batch -> device -> segmentation -> points
                   -> normalizer
    postprocessor: unnormalizer -> device(cpu) -> attention_dp3_action_safety

``lerobot-rollout`` with sync inference runs, every control tick,
``robot.get_observation`` -> preprocessor -> ``policy.select_action`` -> postprocessor ->
``robot.send_action`` (which clips again to ``--robot.max_relative_target`` against the motors' present
position). The guard sees each raw observation, the action step each action about to be sent.

Action units are the dataset's: on an SO-101 recorded with ``lerobot-record``, degrees for the five body
joints (``use_degrees=true``, LeRobot's default) and 0-100 for the gripper, in motor order
``shoulder_pan, shoulder_lift, elbow_flex, wrist_flex, wrist_roll, gripper`` (the order of
``observation.state`` too).

What happens in each case (all at rollout; training batches, which carry an action, pass untouched):

- **Every action** is clamped to ``[joint_min, joint_max]`` (default: the training actions' min / max
  widened by ``limit_margin`` of each joint's range), then to within ``max_speed / fps`` of the previous
  command (of the measured position before the first command), row by row of a batch. ``max_speed`` is
  in action units per second (degrees per second, gripper percent per second; default: each joint's
  whole training range in one second) and ``fps`` the control rate (``lerobot-rollout --fps``; 30, the
  rate ``lerobot-record`` records at, by default). So no command leaves the joint limits seen in
  training, and none moves a joint faster than ``max_speed``, whatever the policy outputs.
- **Non-finite action** (NaN / inf from the model): the arm holds (see below), counted in ``holds``.
- **Non-finite state** (a motor read gone wrong): the guard substitutes the last finite state for the
  policy and the arm holds where it was last sent.
- **Missing depth key, or a depth frame with fewer than ``min_valid_depth_fraction`` valid pixels**
  (a lost frame): the guard substitutes the last good depth (and RGB) and the arm holds.
- **Stale depth**: the same depth frame (byte-identical) for more than ``max_repeated_depth_frames``
  consecutive ticks (a frozen stream: real depth is never identical twice) makes the arm hold until a
  new frame arrives. ``0`` disables the check (noise-free simulated depth of a static scene repeats).
- **Frozen colour**: the same RGB frame for more than ``max_repeated_rgb_frames`` ticks while the
  depth changes (a stalled colour stream; the mask would describe an old scene): the arm holds.
- **Segmentation fails or a depth frame has no point in the workspace box**: the segmentation and
  observation steps reuse their last good mask / point cloud for ``fault_reuse_s`` seconds, then report
  to the channel of this guard, which it publishes in each rollout transition, and the arm holds until
  the input recovers (:mod:`lerobot_attention_dp3.faults`). A segmenter error never becomes an
  empty mask.
- **Depth in another camera's unit**: the first rollout frame whose median depth is implausible for
  the calibrated camera and workspace box is refused before the arm moves.
- **Depth timestamp too old / camera lost / an exception in preprocessing or in the policy**: LeRobot
  raises inside ``lerobot-rollout`` (``read_latest_depth`` raises ``TimeoutError`` for a frame older
  than 500 ms) before any step of ours can act; the loop ends, LeRobot returns the arm to its start pose
  (``--return_to_initial_position``, skipped if the camera is unreadable) and disconnects, which
  releases torque (``disable_torque_on_disconnect``, default true). To hold instead of ending the
  rollout, use ``attention-dp3-rollout`` (:mod:`lerobot_attention_dp3.robot.rollout`), the same command with
  a thin wrapper that turns these exceptions into holds.
- **Fault on the very first tick** (no earlier good observation to hold with): the guard raises
  :class:`UnsafeObservationError`, LeRobot ends the rollout before any command reaches the motors.

"Hold" means: the command is the joint position measured on the hold's first tick (the last command
when that reading is not finite, the last finite reading before any command), rate-limited like any
command, and it stays that position until the hold ends, so the arm stops where it is. Sending each
tick's reading instead lets a joint that carries load creep: a position servo settles a little short of
its target under load, and re-sending the reading makes each tick's shortfall the next target (in the
simulator the shoulder sank 7.5 degrees in a half-second hold at an episode's start, and the chunk
planned from that pose never opened the gripper). The policy keeps its observation history (the
substituted frames); after a hold the guard or a perception step asked for, it plans a new chunk
(``ChunkSchedule.holding``).

``attention-dp3-safety --checkpoint DIR [--max-speed ... --fps 30]`` adds or retunes the steps in a saved
checkpoint (:mod:`lerobot_attention_dp3.robot.safety`; limits are read from the checkpoint's own action
statistics).
"""

from __future__ import annotations

import hashlib
import logging
import uuid
from collections import defaultdict, deque
from dataclasses import dataclass, field
from typing import Any

import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyActionProcessorStep,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.utils.constants import ACTION, OBS_STATE
from torch import Tensor

from .faults import SAFETY_CHANNEL_KEY, log_to_rerun
from .keys import camera_keys

logger = logging.getLogger(__name__)

GUARD_STEP = "attention_dp3_observation_guard"
ACTION_STEP = "attention_dp3_action_safety"
# The preprocessor steps whose reuse bounds count control ticks (registry names).
DEFAULT_LIMIT_MARGIN = 0.05
# Default speed limit: this share of each joint's training range per second.
DEFAULT_RANGE_PER_SECOND = 1.0
DEFAULT_FPS = 30.0
DEFAULT_MAX_REPEATED_DEPTH_FRAMES = 10
DEFAULT_MAX_REPEATED_RGB_FRAMES = 10
DEFAULT_MIN_VALID_DEPTH_FRACTION = 0.05


class UnsafeObservationError(ValueError):
    """A rollout observation is unusable and there is no earlier good one to hold with."""


@dataclass
class SafetyChannel:
    """What the guard tells the action step about the current tick.

    ``hold_reason`` is ``None`` on a good tick; ``measured`` ``(B, S)`` holds each row's last finite
    ``observation.state`` (action units) and ``measured_now`` ``(B,)`` whether that row was read on
    this tick.
    """

    hold_reason: str | None = None
    measured: Tensor | None = None
    measured_now: Tensor | None = None

    def hold(self, reason: str) -> None:
        """Hold the arm on this tick for ``reason`` too (the preprocessor's later steps report here)."""
        self.hold_reason = reason if self.hold_reason is None else f"{self.hold_reason}; {reason}"


# Channels opened by one step of a pair and not yet joined by the other, by role and channel id.
_WAITING: dict[str, dict[str, deque[SafetyChannel]]] = {
    "guard": defaultdict(deque), "action": defaultdict(deque)
}


def _digest(frame: Tensor) -> bytes:
    """A 16-byte fingerprint of a frame's bytes: equal only for byte-identical frames."""
    return hashlib.blake2b(frame.detach().cpu().contiguous().numpy().tobytes(), digest_size=16).digest()


def pair_channel(channel: str, role: str) -> SafetyChannel:
    """The :class:`SafetyChannel` of a new step (``role``: ``"guard"`` or ``"action"``) with id ``channel``.

    The first step of a pair opens a channel, the next step of the other role with the same id joins
    it: loading a checkpoint builds its guard and its action step one after the other, so each load
    gets its own channel even though every load stores the same id.
    """
    other = "action" if role == "guard" else "guard"
    waiting = _WAITING[other][channel]
    if waiting:
        return waiting.popleft()
    opened = SafetyChannel()
    _WAITING[role][channel].append(opened)
    return opened


@dataclass
@ProcessorStepRegistry.register(name=GUARD_STEP)
class AttentionDP3ObservationGuardStep(ObservationProcessorStep):
    """Checks each rollout observation before anything else touches it (see the module docstring).

    Reads ``observation.state`` (B, S) and ``observation.images.<camera>_depth`` (B, 1, H, W) raw uint16
    (or float) depth; ``observation.images.<camera>`` is substituted along with the depth on a lost
    frame. Counters: ``holds`` (ticks flagged), ``last_reason``. It logs one line when a hold starts or
    its cause changes, and one when the observation is good again; not one per held tick.
    """

    camera: str = "front"
    channel: str = "attention_dp3"
    max_repeated_depth_frames: int = DEFAULT_MAX_REPEATED_DEPTH_FRAMES
    min_valid_depth_fraction: float = DEFAULT_MIN_VALID_DEPTH_FRACTION
    max_repeated_rgb_frames: int = DEFAULT_MAX_REPEATED_RGB_FRAMES

    def __post_init__(self):
        for name in ("max_repeated_depth_frames", "max_repeated_rgb_frames"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name}={getattr(self, name)}: give a tick count >= 0 (0 disables).")
        if not 0.0 <= self.min_valid_depth_fraction < 1.0:
            raise ValueError(
                f"min_valid_depth_fraction={self.min_valid_depth_fraction}: give a share of pixels in [0, 1)."
            )
        self.depth_key = camera_keys(self.camera).depth
        self.rgb_key = camera_keys(self.camera).rgb
        self.shared = pair_channel(self.channel, "guard")
        self.holds = 0
        self.last_reason: str | None = None
        self.reset()

    def get_config(self) -> dict[str, Any]:
        return {
            "camera": self.camera,
            "channel": self.channel,
            "max_repeated_depth_frames": self.max_repeated_depth_frames,
            "min_valid_depth_fraction": self.min_valid_depth_fraction,
            "max_repeated_rgb_frames": self.max_repeated_rgb_frames,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features

    def reset(self) -> None:
        self._good: dict[str, Any] = {}
        self._depth_digest: bytes | None = None
        self._repeats = 0
        self._rgb_digest: bytes | None = None
        self._rgb_repeats = 0
        self._held_kinds: tuple[str, ...] = ()  # what the current hold is for; () on good ticks
        self._held_ticks = 0
        self.shared.hold_reason = None
        self.shared.measured = None
        self.shared.measured_now = None

    def _depth_fault(self, depth: Tensor) -> str | None:
        depth_f = depth.float()
        valid = float((torch.isfinite(depth_f) & (depth_f > 0)).float().mean())
        if valid < self.min_valid_depth_fraction:
            return (
                f"lost depth frame: {valid:.1%} valid pixels in '{self.depth_key}' "
                f"(min_valid_depth_fraction={self.min_valid_depth_fraction})"
            )
        if self.max_repeated_depth_frames == 0 and self.max_repeated_rgb_frames == 0:
            return None
        digest = _digest(depth)
        self._repeats = self._repeats + 1 if digest == self._depth_digest else 0
        self._depth_digest = digest
        if self.max_repeated_depth_frames and self._repeats > self.max_repeated_depth_frames:
            return (
                f"stale depth: '{self.depth_key}' unchanged for {self._repeats + 1} ticks "
                f"(max_repeated_depth_frames={self.max_repeated_depth_frames})"
            )
        return None

    def _rgb_fault(self, rgb) -> str | None:
        """A colour stream frozen while depth moves on (the depth check passed on this tick)."""
        if self.max_repeated_rgb_frames == 0:
            return None
        digest = _digest(torch.as_tensor(rgb))
        depth_moved = self._repeats == 0
        self._rgb_repeats = self._rgb_repeats + 1 if digest == self._rgb_digest and depth_moved else 0
        self._rgb_digest = digest
        if self._rgb_repeats > self.max_repeated_rgb_frames:
            return (
                f"frozen colour stream: '{self.rgb_key}' unchanged for {self._rgb_repeats + 1} ticks while "
                f"the depth changed (max_repeated_rgb_frames={self.max_repeated_rgb_frames}); check the "
                f"camera's colour stream (USB bandwidth, exposure settings)"
            )
        return None

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        if self._current_transition.get(TransitionKey.ACTION) is not None:
            return observation  # a training / offline batch
        if OBS_STATE not in observation:
            raise KeyError(
                f"The observation has no '{OBS_STATE}' (keys: {sorted(observation)}); the safety guard "
                "needs the robot's joint positions. Use a robot whose joints LeRobot reads as '<motor>.pos'."
            )
        faults = []
        channel = self.shared
        # The later steps of this pipeline (segmentation, point cloud) report their faults to the channel.
        complementary = dict(self._current_transition.get(TransitionKey.COMPLEMENTARY_DATA) or {})
        complementary[SAFETY_CHANNEL_KEY] = channel
        self._current_transition[TransitionKey.COMPLEMENTARY_DATA] = complementary
        state = torch.as_tensor(observation[OBS_STATE])
        rows = state.reshape(-1, state.shape[-1]).detach().float().cpu()  # (B, S)
        finite = torch.isfinite(rows).all(dim=-1)
        if channel.measured is None or channel.measured.shape != rows.shape:
            channel.measured = torch.where(finite[:, None], rows, torch.nan)
        else:
            channel.measured = torch.where(finite[:, None], rows, channel.measured)
        channel.measured_now = finite
        if bool(finite.all()):
            self._good[OBS_STATE] = state
        else:
            faults.append((f"non-finite '{OBS_STATE}': {state.tolist()}", [OBS_STATE]))
        if self.depth_key not in observation:
            faults.append((f"missing '{self.depth_key}'", [self.depth_key, self.rgb_key]))
        else:
            depth = torch.as_tensor(observation[self.depth_key])
            reason = self._depth_fault(depth)
            if reason is None and self.rgb_key in observation:
                reason = self._rgb_fault(observation[self.rgb_key])
            if reason is None:
                self._good[self.depth_key] = depth
                if self.rgb_key in observation:
                    self._good[self.rgb_key] = observation[self.rgb_key]
            else:
                faults.append((reason, [self.depth_key, self.rgb_key]))
        if not faults:
            channel.hold_reason = None
            if self._held_kinds:
                logger.warning("The observation is good again after %d held tick%s; the arm moves on.",
                               self._held_ticks, "" if self._held_ticks == 1 else "s")
            self._held_kinds, self._held_ticks = (), 0
            return observation
        reason = "; ".join(r for r, _ in faults)
        missing = [k for _, keys in faults for k in keys if k not in self._good and k != self.rgb_key]
        if missing or not bool(torch.isfinite(channel.measured).all()):
            raise UnsafeObservationError(
                f"{reason}, and no earlier good observation to hold with. Check the robot's motors and "
                f"camera '{self.camera}' (use_depth=true) before starting the rollout."
            )
        for _, keys in faults:
            for key in keys:
                if key in self._good:
                    observation[key] = self._good[key]
        channel.hold_reason = reason
        self.holds += 1
        kinds = tuple(r.split(":", 1)[0] for r, _ in faults)  # each reason without its changing figures
        if kinds != self._held_kinds:
            logger.warning("Holding the arm: %s.", reason)
        self._held_kinds, self._held_ticks = kinds, self._held_ticks + 1
        self.last_reason = reason
        return observation


@dataclass
@ProcessorStepRegistry.register(name=ACTION_STEP)
class AttentionDP3ActionSafetyStep(PolicyActionProcessorStep):
    """Finite, in-limit, speed-limited actions; the hold position when the guard flagged the tick.

    ``joint_min`` / ``joint_max`` / ``max_speed``: one value per action dimension, in action units
    (degrees for SO-101 body joints, 0-100 for its gripper); ``max_speed`` per second, so each command
    moves at most ``max_speed / fps`` from the previous one at the control rate ``fps``. Input and output:
    ``(B, A)`` unnormalised actions, each row limited against its own previous command, or ``(B, T, A)``
    chunks (real-time chunking) whose steps are limited in order from the position measured at the
    chunk's observation. Counters: ``holds``, ``clamped`` (ticks where a limit changed the action).

    Under real-time chunking the arm runs the previous chunk's actions while the next is sampled and then
    switches to the new chunk ``d`` steps in: each chunk moves within ``max_speed`` from the arm's
    measured position, and RTC's guidance keeps the switch close, but the step across the switch is not
    limited here, since the engine, not the pipeline, decides when it comes. For a per-command bound at
    execution set the follower's own ``--robot.max_relative_target``.

    ``max_delta`` (per tick) is what checkpoints saved before ``max_speed`` hold: given alone it means
    ``max_speed = max_delta * fps``.
    """

    joint_min: list[float] = field(default_factory=list)
    joint_max: list[float] = field(default_factory=list)
    max_speed: list[float] = field(default_factory=list)
    fps: float = DEFAULT_FPS
    channel: str = "attention_dp3"
    max_delta: list[float] | None = None

    def __post_init__(self):
        if not self.fps > 0:
            raise ValueError(
                f"fps={self.fps}: give the rollout's control rate in Hz (lerobot-rollout --fps)."
            )
        if self.max_delta is not None:
            if self.max_speed:
                raise ValueError("Give max_speed (per second) or the older max_delta (per tick), not both.")
            self.max_speed = [float(d) * self.fps for d in self.max_delta]
            self.max_delta = None
        sizes = {len(self.joint_min), len(self.joint_max), len(self.max_speed)}
        if len(sizes) != 1 or 0 in sizes:
            raise ValueError(
                f"joint_min ({len(self.joint_min)}), joint_max ({len(self.joint_max)}) and max_speed "
                f"({len(self.max_speed)}) need one value per action dimension each."
            )
        if any(lo > hi for lo, hi in zip(self.joint_min, self.joint_max, strict=True)):
            raise ValueError(f"joint_min {self.joint_min} must not exceed joint_max {self.joint_max}.")
        if any(not v > 0 for v in self.max_speed):
            raise ValueError(f"max_speed {self.max_speed} must be positive (action units per second).")
        self._lo = torch.tensor(self.joint_min, dtype=torch.float32)
        self._hi = torch.tensor(self.joint_max, dtype=torch.float32)
        self._step = torch.tensor(self.max_speed, dtype=torch.float32) / float(self.fps)
        self.shared = pair_channel(self.channel, "action")
        self.holds = 0
        self.clamped = 0
        self.reset()

    @property
    def max_step(self) -> Tensor:
        """``(A,)`` the largest change of each action dimension per tick: ``max_speed / fps``."""
        return self._step.clone()

    def get_config(self) -> dict[str, Any]:
        return {
            "joint_min": list(self.joint_min),
            "joint_max": list(self.joint_max),
            "max_speed": list(self.max_speed),
            "fps": self.fps,
            "channel": self.channel,
        }

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features

    def reset(self) -> None:
        self._last: Tensor | None = None
        self._hold_at: Tensor | None = None  # (B, A) each held row's hold position, NaN for the others

    def _hold_position(self, hold: Tensor, measured: Tensor | None, measured_now: Tensor | None) -> Tensor:
        """``(B, A)`` where each row in ``hold`` (``(B,)`` bool) holds: the position of its hold's first
        tick (this tick's reading, else where the arm was last sent, else the last reading), kept while
        the hold lasts; NaN for the rows that do not hold."""
        if measured is None:
            position = self._last
        elif self._last is None:
            position = measured
        else:
            position = torch.where(measured_now[:, None], measured, self._last)
        if position is None:
            return torch.full((hold.shape[0], len(self.max_speed)), torch.nan)
        if self._hold_at is not None and self._hold_at.shape == position.shape:
            started = torch.isfinite(self._hold_at).all(dim=-1)
            position = torch.where(started[:, None], self._hold_at, position)
        self._hold_at = torch.where(hold[:, None], position, torch.nan)
        return self._hold_at

    def action(self, action: PolicyAction) -> PolicyAction:
        if action.shape[-1] != len(self.max_speed):
            raise ValueError(
                f"The action has {action.shape[-1]} dimensions but the safety limits have "
                f"{len(self.max_speed)}. "
                "Retune them for this policy with attention-dp3-safety --checkpoint <pretrained_model>."
            )
        if action.ndim == 3:
            # A whole chunk (B, T, A): LeRobot's RTC engine postprocesses each chunk at once and replaces
            # its queue with it, so most of the previous chunk was never sent. The chunk's first step is
            # the tick of the observation it was sampled from: it starts from the position the guard
            # measured then, and its steps are limited in order (time is not a batch axis).
            measured = self.shared.measured
            if measured is not None and measured.shape == action.shape[::2]:
                self._last = None
            return torch.stack([self.action(action[:, t]) for t in range(action.shape[1])], dim=1)
        if action.ndim != 2:
            raise ValueError(
                "attention_dp3_action_safety takes (B, A) actions or (B, T, A) chunks; "
                f"got {tuple(action.shape)}."
            )
        channel = self.shared
        target = action.detach().float().cpu().clone()  # (B, A)
        if self._last is not None and self._last.shape != target.shape:
            self._last = None  # another batch size: a new set of arms
        measured = channel.measured
        if measured is not None and measured.shape != target.shape:
            measured = None  # read for another batch size
        finite = torch.isfinite(target).all(dim=-1)  # (B,)
        hold = ~finite if channel.hold_reason is None else torch.ones_like(finite)
        if bool(hold.any()):
            reason = channel.hold_reason or "non-finite action from the policy"
            position = self._hold_position(hold, measured, channel.measured_now)
            if not bool(torch.isfinite(position[hold]).all()):
                raise FloatingPointError(f"{reason} and no measured position to hold; not sending it.")
            target[hold] = position[hold]
            self.holds += 1
        else:
            self._hold_at = None
        before = target.clone()
        target = torch.clamp(target, self._lo, self._hi)
        reference = self._last if self._last is not None else measured
        if reference is not None:
            known = torch.isfinite(reference)
            low = torch.where(known, reference - self._step, -torch.inf)
            high = torch.where(known, reference + self._step, torch.inf)
            target = torch.clamp(target, low, high)
        if not torch.equal(before, target):
            self.clamped += 1
        self._last = target.clone()
        counters = {"holding": float(bool(hold.any())), "holds": self.holds, "clamped": self.clamped}
        log_to_rerun("safety", counters)
        return target.to(device=action.device, dtype=action.dtype)


def limits_from_stats(
    action_min: Tensor,
    action_max: Tensor,
    joint_min: list[float] | None = None,
    joint_max: list[float] | None = None,
    limit_margin: float = DEFAULT_LIMIT_MARGIN,
    max_speed: list[float] | None = None,
) -> dict[str, list[float]]:
    """``joint_min`` / ``joint_max`` / ``max_speed`` for :class:`AttentionDP3ActionSafetyStep`.

    Explicit values win; otherwise the training actions' range ``[min, max]`` widened by ``limit_margin``
    of the range on each side, and ``max_speed`` = :data:`DEFAULT_RANGE_PER_SECOND` of the range per
    second (at least 1e-3): at 30 Hz a joint crosses its whole training range in 30 ticks, not faster.
    """
    lo, hi = action_min.float().flatten(), action_max.float().flatten()
    span = (hi - lo).clamp_min(0.0)
    out = {
        "joint_min": joint_min if joint_min is not None else (lo - limit_margin * span).tolist(),
        "joint_max": joint_max if joint_max is not None else (hi + limit_margin * span).tolist(),
        "max_speed": (
            max_speed
            if max_speed is not None
            else (DEFAULT_RANGE_PER_SECOND * span).clamp_min(1e-3).tolist()
        ),
    }
    for name, values in out.items():
        if len(values) != lo.numel():
            raise ValueError(f"{name} has {len(values)} values; the action has {lo.numel()} dimensions.")
    return out


def make_safety_steps(
    config, dataset_stats: dict[str, dict[str, Tensor]] | None
) -> tuple[AttentionDP3ObservationGuardStep, AttentionDP3ActionSafetyStep | None]:
    """The guard and the action step for a policy ``config`` (reads its ``safety_*`` fields).

    The action step needs the action range: from ``dataset_stats["action"]`` (training) or from explicit
    ``safety_joint_min`` / ``safety_joint_max`` / ``safety_max_speed``; with neither (a pipeline built
    without stats) it is ``None``. Its control rate is ``safety_fps``.
    """
    channel = uuid.uuid4().hex
    guard = AttentionDP3ObservationGuardStep(
        camera=config.camera,
        channel=channel,
        max_repeated_depth_frames=config.safety_max_repeated_depth_frames,
        min_valid_depth_fraction=config.safety_min_valid_depth_fraction,
        max_repeated_rgb_frames=config.safety_max_repeated_rgb_frames,
    )
    stats = (dataset_stats or {}).get(ACTION, {})
    explicit = [config.safety_joint_min, config.safety_joint_max, config.safety_max_speed]
    if "min" in stats and "max" in stats:
        limits = limits_from_stats(
            torch.as_tensor(stats["min"]), torch.as_tensor(stats["max"]), config.safety_joint_min,
            config.safety_joint_max, config.safety_limit_margin, config.safety_max_speed,
        )
    elif all(v is not None for v in explicit):
        limits = dict(zip(("joint_min", "joint_max", "max_speed"), explicit, strict=True))
    else:
        return guard, None
    return guard, AttentionDP3ActionSafetyStep(**limits, fps=config.safety_fps, channel=channel)
