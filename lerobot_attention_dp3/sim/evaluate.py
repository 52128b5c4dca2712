"""Policy-agnostic evaluation on the SO-101 clutter benchmark: success counts per distractor level.

    python -m lerobot_attention_dp3.sim.evaluate --policy-path OUT/checkpoints/last/pretrained_model \\
        --levels 0 1 2 3 4 5 --episodes 50 --out eval.json
    python -m lerobot_attention_dp3.sim.evaluate --expert --levels 0 3 --episodes 5

Every policy sees the same initial states: episode ``i`` of every level uses seed
``EVAL_SEED_BASE + i`` (:func:`evaluation_seeds`), so the cube starts at the same place at every level
and only the distractors (level ``L`` = ``L`` distractors from the ``eval`` set by default) change.

Observations reach a policy exactly as LeRobot's rollout hands them over
(``lerobot.policies.utils.prepare_observation_for_inference``): dataset keys, RGB and mask float32
(1, 3, H, W) in [0, 1], depth the raw uint16 (1, 1, H, W) millimetres as a RealSense gives it,
``observation.state`` float32 (1, 6), plus ``task`` and ``robot_type`` strings.

Rendering costs about 0.1 s per observation, so a LeRobot policy is rendered for only the steps whose
observation it uses. Policies with LeRobot's action-chunk queues (diffusion, DP3, ACT, ...) call
``select_action`` every step but read observations only when their action queue is empty: the last
``n_obs_steps`` observations before each chunk of ``n_action_steps`` actions. The steps in between get the
previous preprocessed observation again; those entries leave the ``n_obs_steps``-long observation queue
before the next chunk is predicted, so the actions are the same as with rendering every step (a test checks
this on LeRobot's diffusion policy). ``render_every_step=True`` turns this off for policies that read every
observation.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch
from lerobot.policies.utils import prepare_observation_for_inference
from tqdm import tqdm

from lerobot_attention_dp3.chunk_schedule import chunk_schedule
from lerobot_attention_dp3.perception.calibration import CameraCalibration
from lerobot_attention_dp3.processor_attention_dp3 import observation_is_consumed
from lerobot_attention_dp3.robot.checkpoint import (
    add_safety_to_checkpoint,
    configure_checkpoint,
    load_checkpoint_config,
    write_checkpoint,
)
from lerobot_attention_dp3.sim.env import (
    ACTION_SPACES,
    DEFAULT_ACTION_SPACE,
    FPS,
    ROBOT_TYPE,
    TASK,
    SO101ClutterPickEnv,
    check_action_space,
)
from lerobot_attention_dp3.sim.expert import PickCubeExpert
from lerobot_attention_dp3.sim.outcomes import EpisodeTrace, classify, outcome_counts
from lerobot_attention_dp3.sim.perception import PERCEPTION_CONDITIONS, PerceptionConfig, perception_condition
from lerobot_attention_dp3.sim.scene import DISTRACTOR_SETS, RGBDCameraConfig

EVAL_SEED_BASE = 2_000_000_000  # above every demonstration seed (the recorder stays below 10**9)
DEFAULT_LEVELS = (0, 1, 2, 3, 4, 5)


def evaluation_seeds(episodes: int) -> list[int]:
    """The fixed episode seeds of an evaluation with ``episodes`` episodes per level."""
    if episodes < 1:
        raise ValueError(f"episodes is {episodes}: evaluate at least one episode per level.")
    return [EVAL_SEED_BASE + i for i in range(episodes)]


def policy_observation(frame: dict[str, np.ndarray], device: str | torch.device = "cpu") -> dict[str, Any]:
    """A rendered frame (:meth:`SO101ClutterPickEnv.render_observation`) as LeRobot's rollout gives it to a
    policy's preprocessor: tensors with a batch dimension of 1, images (keys containing ``image``) CHW,
    uint8 images as float32 in [0, 1], the uint16 depth left raw, plus ``task`` and ``robot_type``."""
    return prepare_observation_for_inference(dict(frame), torch.device(device), TASK, ROBOT_TYPE)


@runtime_checkable
class EvalPolicy(Protocol):
    """What :func:`evaluate` drives. ``act`` is called once per control step."""

    def reset(self, env: SO101ClutterPickEnv) -> None:
        """Start an episode in ``env`` (already reset)."""

    def needs_observation(self, step: int) -> bool:
        """Whether ``act`` at control step ``step`` (0-based) reads the observation."""

    def act(self, observation: dict[str, Any] | None) -> np.ndarray:
        """The action for this step in the environment's action space ((6,) joint targets or (4,)
        native moves); ``observation`` (see :func:`policy_observation`) is ``None`` on the steps for
        which ``needs_observation`` was false."""


class LeRobotPolicy:
    """A LeRobot (policy, preprocessor, postprocessor) triple driven like ``lerobot-rollout`` does.

    Args:
        policy: a ``PreTrainedPolicy`` (``select_action`` returns (1, A) actions).
        preprocessor, postprocessor: its processor pipelines.
        render_every_step: render and preprocess every step even when the policy's queues would not read
            the observation (for policies without LeRobot's action-chunk queues).
    """

    def __init__(self, policy, preprocessor, postprocessor, render_every_step: bool = False):
        self.policy, self.preprocessor, self.postprocessor = policy, preprocessor, postprocessor
        cfg = policy.config
        self._n_obs = getattr(cfg, "n_obs_steps", None)
        self._n_act = getattr(cfg, "n_action_steps", None)
        self._every_step = render_every_step or not (
            isinstance(self._n_obs, int) and isinstance(self._n_act, int) and 1 <= self._n_obs <= self._n_act
        )
        self._last_batch: dict[str, Any] | None = None

    def reset(self, env: SO101ClutterPickEnv) -> None:
        self.policy.reset()
        self.preprocessor.reset()
        self.postprocessor.reset()
        self._last_batch = None

    def needs_observation(self, step: int) -> bool:
        """Every step, or the steps whose observations are in the queue when a chunk is predicted: with
        ``k = n_action_steps``, chunks are predicted at steps 0, k, 2k, ... from the last ``n_obs_steps``
        observations."""
        return self._every_step or observation_is_consumed(step, self._n_obs, self._n_act)

    def act(self, observation: dict[str, Any] | None) -> np.ndarray:
        with torch.inference_mode():
            if observation is not None:
                self._last_batch = self.preprocessor(observation)
            elif self._last_batch is None:
                raise RuntimeError("LeRobotPolicy.act got no observation at the first step of an episode.")
            action = self.postprocessor(self.policy.select_action(self._last_batch))
        return action.squeeze(0).float().cpu().numpy()


# The simulated arm's speed bound for the rollout safety steps of a policy run through the robot's
# pipeline (SimulatedArmPolicy): far above the scripted expert's 155 degrees per second, so the action
# step only holds (on a perception fault or a non-finite action) and never slows a policy down.
SIMULATED_ARM_MAX_SPEED = 1000.0


class SimulatedArmPolicy(LeRobotPolicy):
    """A LeRobot checkpoint run on the simulated arm as ``lerobot-rollout`` runs it on a real one.

    At the first :meth:`reset` the checkpoint is set up as a user sets it up for an arm, into a temporary
    copy: ``attention-dp3-configure`` with the simulated camera's calibration (two sensors, when the
    environment's perception has them), then ``attention-dp3-safety`` with the simulated arm's joint
    limits, its control rate (10 Hz) and :data:`SIMULATED_ARM_MAX_SPEED`, with the frozen-stream checks
    off (a simulated scene at rest renders byte-identical frames). The preprocessor then sees every
    control tick, so a missed mask or an empty cloud takes the robot's fault path
    (:mod:`lerobot_attention_dp3.faults`): the last good one stands in for ``fault_reuse_s``, then
    the arm holds at its measured joint positions until the input recovers.

    The camera is rendered on the ticks whose observation the policy says it reads next
    (:mod:`lerobot_attention_dp3.chunk_schedule`), and on every tick while a
    perception input is failing (the segmentation step then reads each tick's mask, as it re-segments
    each tick on the arm); the other ticks hand the preprocessor the last rendered images with the
    current joint state.

    Args:
        checkpoint: a LeRobot checkpoint's ``pretrained_model`` folder (``attention_dp3`` or ``dp3``).
        device: the policy's device.
        n_action_steps: actions executed per chunk (the checkpoint's when None); written into the
            configured copy's config, from which its segmentation step takes the same cadence.
    """

    def __init__(self, checkpoint: str | Path, device: str = "cpu", n_action_steps: int | None = None):
        self.checkpoint, self.device, self.n_action_steps = Path(checkpoint), device, n_action_steps
        self._calibration: dict | None = None
        self._env: SO101ClutterPickEnv | None = None
        self._raw: dict[str, Any] | None = None

    def reset(self, env: SO101ClutterPickEnv) -> None:
        calibration = env.camera_calibration().to_dict()
        if calibration != self._calibration:
            self._load(env, calibration)
        super().reset(env)
        self._env, self._raw = env, None

    def _load(self, env: SO101ClutterPickEnv, calibration: dict) -> None:
        box = env.joint_action_space
        with tempfile.TemporaryDirectory(prefix="attention_dp3_sim_arm_") as tmp:
            calibration_file = Path(tmp) / "calibration.json"
            CameraCalibration.from_dict(calibration, source="of the simulated camera").save(calibration_file)
            copy = configure_checkpoint(self.checkpoint, Path(tmp) / "arm", calibration_file=calibration_file)
            if self.n_action_steps is not None:
                config = load_checkpoint_config(copy)
                write_checkpoint(copy, replace(config, n_action_steps=self.n_action_steps))
            add_safety_to_checkpoint(
                copy, joint_min=box.low.tolist(), joint_max=box.high.tolist(),
                max_speed=[SIMULATED_ARM_MAX_SPEED] * box.shape[0], fps=float(FPS),
                max_repeated_depth_frames=0, max_repeated_rgb_frames=0,
            )
            policy, preprocessor, postprocessor = load_lerobot_policy(copy, self.device)
        super().__init__(policy, preprocessor, postprocessor, render_every_step=True)
        self._calibration = calibration

    def needs_observation(self, step: int) -> bool:
        # The ticks the policy said it reads (chunk_schedule), the ones its segmentation step segments.
        reads = chunk_schedule(self.policy.config.camera).next_read
        return self._raw is None or reads is not False or self._failing()

    def _failing(self) -> bool:
        """Whether a perception input (mask or point cloud) is failing: then every tick is rendered."""
        return any(
            getattr(getattr(s, name, None), "failing", False)
            for s in self.preprocessor.steps for name in ("mask_fault", "cloud_fault")
        )

    def _tick_observation(self, observation: dict[str, Any] | None) -> dict[str, Any]:
        """This tick's observation: the rendered one, or on an unrendered tick the last rendered images
        with the current joint state."""
        if observation is None:
            state = policy_observation({"observation.state": self._env.state()}, self.device)
            return {**self._raw, "observation.state": state["observation.state"]}
        self._raw = observation
        return observation

    def act(self, observation: dict[str, Any] | None) -> np.ndarray:
        observation = self._tick_observation(observation)
        with torch.inference_mode():
            action = self.postprocessor(self.policy.select_action(self.preprocessor(dict(observation))))
        return action.squeeze(0).float().cpu().numpy()


class CallablePolicy:
    """A plain function from a policy observation (:func:`policy_observation`) to an action, called
    with a freshly rendered observation every step. ``reset`` is called at every episode start if given."""

    def __init__(self, fn: Callable[[dict[str, Any]], Any], reset: Callable[[], None] | None = None):
        self.fn, self._reset = fn, reset

    def reset(self, env: SO101ClutterPickEnv) -> None:
        if self._reset is not None:
            self._reset()

    def needs_observation(self, step: int) -> bool:
        return True

    def act(self, observation: dict[str, Any] | None) -> np.ndarray:
        return np.asarray(torch.as_tensor(self.fn(observation)).float().cpu()).reshape(-1)


class ExpertPolicy:
    """The scripted expert as a policy (privileged: it reads the cube position from the simulator).

    Args:
        observe_every: render the observation every this many steps (a rendering check and a cost
            measure; the expert ignores it); ``None`` never renders.
    """

    def __init__(self, observe_every: int | None = None):
        self.observe_every = observe_every
        self.observations_seen = 0
        self._env: SO101ClutterPickEnv | None = None
        self._expert: PickCubeExpert | None = None

    def reset(self, env: SO101ClutterPickEnv) -> None:
        self._env, self._expert = env, env.expert()

    def needs_observation(self, step: int) -> bool:
        return self.observe_every is not None and step % self.observe_every == 0

    def act(self, observation: dict[str, Any] | None) -> np.ndarray:
        self.observations_seen += observation is not None
        return self._env.expert_action(self._expert.act(*self._env.expert_inputs()), commit=True)


def as_eval_policy(policy, render_every_step: bool = False) -> EvalPolicy:
    """Wrap a LeRobot ``(policy, preprocessor, postprocessor)`` tuple or a callable; pass an
    :class:`EvalPolicy` through."""
    if isinstance(policy, EvalPolicy):
        return policy
    if isinstance(policy, tuple) and len(policy) == 3:
        return LeRobotPolicy(*policy, render_every_step=render_every_step)
    if hasattr(policy, "select_action"):
        raise TypeError(
            "policy is a LeRobot policy without its processors: pass (policy, preprocessor, postprocessor), "
            "e.g. from load_lerobot_policy(path) or make_pre_post_processors(policy.config, ...)."
        )
    if callable(policy):
        return CallablePolicy(policy)
    raise TypeError(
        f"policy is a {type(policy).__name__}: pass an EvalPolicy, a LeRobot (policy, preprocessor, "
        "postprocessor) tuple or a function from a policy observation to an action."
    )


@dataclass
class LevelResult:
    """Outcome at one distractor level: ``successes`` of ``episodes``, per-episode seeds, successes,
    lengths (control steps), outcome classes and measurements (:mod:`~lerobot_attention_dp3.sim.outcomes`)."""

    level: int
    episodes: int
    successes: int
    seeds: list[int]
    episode_success: list[bool]
    episode_steps: list[int]
    episode_outcome: list[str] = field(default_factory=list)
    episode_trace: list[dict] = field(default_factory=list)

    @property
    def outcomes(self) -> dict[str, int]:
        """Episodes per outcome class."""
        return outcome_counts(self.episode_outcome)

    @property
    def success_rate(self) -> float:
        return self.successes / self.episodes


@dataclass
class EvalResult:
    """Per-level results plus cost counters (renders, control steps, seconds spent rendering and in the
    policy, wall time)."""

    levels: list[LevelResult] = field(default_factory=list)
    renders: int = 0
    steps: int = 0
    render_s: float = 0.0
    policy_s: float = 0.0
    wall_s: float = 0.0

    @property
    def successes(self) -> dict[int, int]:
        """Success count per level."""
        return {r.level: r.successes for r in self.levels}

    def to_dict(self) -> dict[str, Any]:
        out = asdict(self)
        for level, result in zip(out["levels"], self.levels, strict=True):
            level["success_rate"] = result.success_rate
            level["outcomes"] = result.outcomes
        return out


def evaluate(
    policy,
    levels: Sequence[int] = DEFAULT_LEVELS,
    episodes_per_level: int = 50,
    camera: RGBDCameraConfig = RGBDCameraConfig(),  # noqa: B008 (frozen dataclass)
    distractor_set: str = "eval",
    max_episode_steps: int = 100,
    mask_dropout_p: float = 0.0,
    mask_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    perception: PerceptionConfig | None = None,
    device: str = "cpu",
    render_every_step: bool = False,
    progress: bool = True,
    action_space: str | None = None,
    seeds: Sequence[int] | None = None,
) -> EvalResult:
    """Run ``episodes_per_level`` episodes at each distractor level and count successes.

    Reproducible: every episode runs with torch's RNG seeded by its episode seed (the policy's sampling
    noise), so the same policy gives the same result on every run, whatever ran before in the process.

    Args:
        policy: an :class:`EvalPolicy`, a LeRobot ``(policy, preprocessor, postprocessor)`` tuple, or a
            function from a policy observation to a (4,) action (see :func:`as_eval_policy`).
        levels: distractor counts to evaluate.
        episodes_per_level: episodes per level, seeds from :func:`evaluation_seeds`.
        camera, distractor_set, max_episode_steps, mask_dropout_p, mask_fn, perception: the environment
            (:class:`SO101ClutterPickEnv`); use the camera the policy was trained with. For a perception
            condition with a second depth sensor or perception faults, evaluate a
            :class:`SimulatedArmPolicy`, which takes the environment's calibration and the robot's fault
            path.
        device: device for observations of a LeRobot policy.
        render_every_step: render every step even for a LeRobot policy with action-chunk queues.
        progress: show a progress bar.
        action_space: the environment's action space, the one the policy was trained in (``joint`` or
            ``ee_delta``; :data:`~lerobot_attention_dp3.sim.env.ACTION_SPACES`). ``None``: read from a
            LeRobot policy's action feature (6 values: joint, 4: ee_delta), else the default (joint).
        seeds: episode seeds instead of :func:`evaluation_seeds` (``episodes_per_level`` is then ignored),
            e.g. the demonstrations' own seeds, to tell a policy that cannot repeat its training episodes
            from one that does not generalise to new cube positions.
    """
    levels = [int(level) for level in levels]
    if not levels or min(levels) < 0:
        raise ValueError(f"levels is {levels}: pass non-negative distractor counts, e.g. 0 1 2 3 4 5.")
    if distractor_set not in DISTRACTOR_SETS:
        raise ValueError(f"distractor_set is {distractor_set!r}: use one of {sorted(DISTRACTOR_SETS)}.")
    seeds = evaluation_seeds(episodes_per_level) if seeds is None else [int(s) for s in seeds]
    if not seeds:
        raise ValueError("seeds is empty: pass at least one episode seed.")
    runner = as_eval_policy(policy, render_every_step=render_every_step)
    if action_space is None:
        action_space = _policy_action_space(runner)
    env = SO101ClutterPickEnv(
        camera=camera,
        distractor_set=distractor_set,
        max_distractors=max(levels),
        max_episode_steps=max_episode_steps,
        mask_dropout_p=mask_dropout_p,
        mask_fn=mask_fn,
        perception=perception,
        action_space=check_action_space(action_space),
    )
    result = EvalResult()
    start = time.perf_counter()
    try:
        with tqdm(total=len(levels) * len(seeds), desc="evaluation", unit="ep", disable=not progress) as bar:
            for level in levels:
                success, lengths, traces = [], [], []
                for seed in seeds:
                    trace = _run_episode(env, runner, seed, level, device, result)
                    success.append(trace.success)
                    lengths.append(env.steps)
                    traces.append(trace)
                    bar.update(1)
                    bar.set_postfix(level=level, success=f"{sum(success)}/{len(success)}")
                result.levels.append(
                    LevelResult(
                        level, len(seeds), sum(success), list(seeds), success, lengths,
                        [classify(t) for t in traces], [t.to_dict() for t in traces],
                    )
                )
    finally:
        env.close()
    result.wall_s = time.perf_counter() - start
    return result


def _policy_action_space(runner: EvalPolicy) -> str:
    """The action space whose action size matches a LeRobot policy's action feature (else the default)."""
    feature = getattr(getattr(getattr(runner, "policy", None), "config", None), "action_feature", None)
    if feature is None:
        return DEFAULT_ACTION_SPACE
    size = feature.shape[0]
    matches = [name for name, names in ACTION_SPACES.items() if len(names) == size]
    if not matches:
        raise ValueError(
            f"The policy's action has {size} values; the simulator takes {len(ACTION_SPACES['joint'])} joint "
            f"targets or {len(ACTION_SPACES['ee_delta'])} end-effector moves. Train it on a dataset recorded "
            "by attention-dp3-sim-record."
        )
    return matches[0]


def _run_episode(
    env, runner: EvalPolicy, seed: int, level: int, device: str, result: EvalResult
) -> EpisodeTrace:
    env.reset(seed=seed, options={"num_distractors": level})
    runner.reset(env)
    trace = EpisodeTrace()
    trace.start(env)
    # The policy's sampling noise comes from torch's RNG: seeded by the episode (in a forked state, so the
    # caller's RNG is left as it was), an episode's result depends only on the policy and its seed, not on
    # what ran before it in the process.
    devices = [torch.device(device).index or 0] if torch.device(device).type == "cuda" else []
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        _run_steps(env, runner, device, result, trace)
    return trace


def _run_steps(env, runner: EvalPolicy, device: str, result: EvalResult, trace: EpisodeTrace) -> None:
    for step in range(env.max_episode_steps):
        observation = None
        if runner.needs_observation(step):
            t = time.perf_counter()
            observation = policy_observation(env.render_observation(), device)
            result.render_s += time.perf_counter() - t
            result.renders += 1
        t = time.perf_counter()
        action = runner.act(observation)
        result.policy_s += time.perf_counter() - t
        _, _, terminated, truncated, info = env.step(action)
        result.steps += 1
        trace.update(env, info["is_success"])
        if terminated or truncated:
            break


def load_lerobot_policy(path: str | Path, device: str = "cpu", n_action_steps: int | None = None):
    """Load a LeRobot checkpoint folder (``.../pretrained_model``) as a (policy, preprocessor,
    postprocessor) triple; third-party policy plugins (such as this project's) are registered first.
    ``n_action_steps`` overrides the actions executed per chunk, as ``--policy.n_action_steps`` does in
    ``lerobot-rollout`` (the checkpoint's when None)."""
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors
    from lerobot.utils.import_utils import register_third_party_plugins

    path = Path(path)
    if not (path / "config.json").is_file():
        raise FileNotFoundError(
            f"--policy-path {path} has no config.json: pass a checkpoint's pretrained_model folder, e.g. "
            "OUTPUT_DIR/checkpoints/last/pretrained_model."
        )
    register_third_party_plugins()
    cfg = PreTrainedConfig.from_pretrained(path)
    cfg.pretrained_path = path
    cfg.device = device
    if n_action_steps is not None:
        limit = cfg.horizon - cfg.n_obs_steps + 1
        if not 1 <= n_action_steps <= limit:
            raise ValueError(
                f"n_action_steps={n_action_steps}: use 1 to horizon - n_obs_steps + 1 = {limit}."
            )
        cfg.n_action_steps = n_action_steps
    policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        cfg, pretrained_path=str(path), preprocessor_overrides={"device_processor": {"device": device}}
    )
    return policy, preprocessor, postprocessor


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--policy-path", type=Path, help="a LeRobot checkpoint's pretrained_model folder")
    source.add_argument("--expert", action="store_true", help="evaluate the scripted (privileged) expert")
    parser.add_argument(
        "--levels", type=int, nargs="+", default=list(DEFAULT_LEVELS), help="distractor counts"
    )
    parser.add_argument("--episodes", type=int, default=50, help="episodes per level")
    parser.add_argument("--distractor-set", default="eval", choices=sorted(DISTRACTOR_SETS))
    parser.add_argument("--width", type=int, default=RGBDCameraConfig.width, help="image width in pixels")
    parser.add_argument("--height", type=int, default=RGBDCameraConfig.height, help="image height in pixels")
    parser.add_argument("--max-episode-steps", type=int, default=100)
    parser.add_argument("--mask-dropout", type=float, default=0.0, help="probability of an empty target mask")
    parser.add_argument(
        "--perception", default="clean", choices=sorted(PERCEPTION_CONDITIONS),
        help="the camera's and segmenter's errors (lerobot_attention_dp3.sim.perception); with any but "
        "clean, or with --mask-dropout, a policy runs through the robot's pipeline (calibration of the "
        "simulated camera, rollout safety steps, the fault path of missed masks)",
    )
    parser.add_argument(
        "--action-space", default=None, choices=sorted(ACTION_SPACES),
        help="the action space the policy was trained in (default: read from the policy's action size; "
        f"{DEFAULT_ACTION_SPACE} for the expert)",
    )
    parser.add_argument(
        "--n-action-steps", type=int,
        help="actions executed per chunk, as lerobot-rollout --policy.n_action_steps sets it (default: the "
        "checkpoint's); at most horizon - n_obs_steps + 1",
    )
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--render-every-step", action="store_true", help="render even unused observations")
    parser.add_argument("--out", type=Path, help="write the results as JSON here")
    args = parser.parse_args(argv)
    try:
        robot_path = args.perception != "clean" or args.mask_dropout > 0
        if args.expert:
            policy = ExpertPolicy()
        elif robot_path:
            policy = SimulatedArmPolicy(args.policy_path, args.device, n_action_steps=args.n_action_steps)
        else:
            policy = load_lerobot_policy(args.policy_path, args.device, n_action_steps=args.n_action_steps)
        result = evaluate(
            policy,
            levels=args.levels,
            episodes_per_level=args.episodes,
            camera=RGBDCameraConfig(width=args.width, height=args.height),
            distractor_set=args.distractor_set,
            max_episode_steps=args.max_episode_steps,
            mask_dropout_p=args.mask_dropout,
            perception=perception_condition(args.perception),
            device=args.device,
            render_every_step=args.render_every_step,
            action_space=args.action_space,
        )
    except (FileNotFoundError, ValueError) as e:
        parser.exit(2, f"error: {e}\n")
    for level in result.levels:
        failures = ", ".join(f"{k} {v}" for k, v in level.outcomes.items() if v and k != "success")
        print(f"{level.level} distractors: {level.successes}/{level.episodes} ({level.success_rate:.0%})"
              + (f"; failures: {failures}" if failures else ""))
    print(f"{result.renders} renders in {result.render_s:.1f} s, policy {result.policy_s:.1f} s, ", end="")
    print(f"wall {result.wall_s:.1f} s")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(result.to_dict(), indent=2) + "\n")
        print(f"Wrote {args.out}")


if __name__ == "__main__":
    main()
