"""A whole SO-101 rollout with a mocked Feetech bus and a fake RealSense, through LeRobot's own rollout code.

An ``attention_dp3`` checkpoint is trained by ``lerobot-train`` (tiny preset, 2 steps) on the synthetic
dataset, then prepared for the robot as the examples do: ``attention-dp3-configure`` gives it a camera
whose depth and colour streams have the same size (as LeRobot's RealSense delivers them, unaligned) and
the HSV segmenter, ``attention-dp3-safety`` adds the safety steps. The synthetic 6-d state / action
stand in for the SO-101's six motors (the bus mock is an ideal servo: present position = last goal).

Ticks are driven either by LeRobot's ``lerobot-rollout`` entry point itself (base strategy, sync
inference, real flags) or, to place faults on exact ticks, by LeRobot's per-tick functions in the order
``BaseStrategy.run`` calls them: ``robot.get_observation`` -> ``_process_observation_and_notify`` ->
``send_next_action``. The camera is a stand-in class for ``RealSenseCamera`` (pyrealsense2 is not
installed) with its ``read_latest`` / ``read_latest_depth`` contract: uint16 ``(H, W, 1)`` depth and a
``TimeoutError`` for a frame older than 500 ms.
"""

import json
import math
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path
from unittest.mock import MagicMock, patch

import numpy as np
import pytest
from safetensors.torch import load_file

import lerobot_attention_dp3  # noqa: F401  (registers the policy and its steps)
from lerobot_attention_dp3.perception.calibration import CameraCalibration, CameraIntrinsics
from lerobot_attention_dp3.robot.configure import configure_checkpoint
from lerobot_attention_dp3.robot.safety import ACTION_STEP, GUARD_STEP, add_safety_to_checkpoint
from lerobot_attention_dp3.tools.synthetic import TASK, Scene, make_calibration, render

pytestmark = pytest.mark.slow

MOTORS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
N_ACTION_STEPS = 8  # the config's default: a new chunk every 8 ticks
MAX_REPEATED_DEPTH = 3
MAX_REPEATED_RGB = 2
BIN = Path(sys.executable).parent


def rollout_calibration() -> CameraCalibration:
    """The synthetic camera with its depth stream at the colour size, as LeRobot's RealSense gives it."""
    calib = make_calibration()
    scale = calib.color.width / calib.depth.width
    K = calib.depth.K.copy()
    K[:2] *= scale
    depth = CameraIntrinsics(calib.color.width, calib.color.height, K, calib.depth.dist)
    return CameraCalibration(
        calib.camera, calib.color, depth, calib.depth_unit_m, calib.T_color_depth, calib.T_base_color
    )


@pytest.fixture(scope="module")
def checkpoint(synthetic_dataset, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("rollout_train") / "run"
    script = BIN / "lerobot-train"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "lerobot.scripts.lerobot_train"]
    cmd += [
        "--policy.type=attention_dp3", f"--policy.calibration_file={synthetic_dataset / 'calibration.json'}",
        "--policy.workspace_min=[0.0,-0.3,0.002]", "--policy.workspace_max=[0.45,0.3,0.3]",
        "--policy.unet_preset=tiny", "--policy.num_points=256", "--policy.num_inference_steps=4",
        "--dataset.repo_id=local/synthetic_rgbd", f"--dataset.root={synthetic_dataset}",
        "--policy.push_to_hub=false", "--policy.device=cpu", f"--output_dir={out}", "--steps=2",
        "--batch_size=4", "--num_workers=0", "--save_freq=2",
    ]
    env = dict(
        os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled", TQDM_DISABLE="1"
    )
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-4000:] + result.stderr[-4000:]
    calib_file = out.parent / "rollout_camera.json"
    rollout_calibration().save(calib_file)
    robot_ckpt = configure_checkpoint(
        out / "checkpoints" / "000002" / "pretrained_model", out.parent / "robot_ckpt", calib_file,
        mask_source="hsv", segmenter={"color": "purple"},
    )
    add_safety_to_checkpoint(
        robot_ckpt, max_repeated_depth_frames=MAX_REPEATED_DEPTH, max_repeated_rgb_frames=MAX_REPEATED_RGB
    )
    return robot_ckpt


def safety_limits(checkpoint: Path) -> dict[str, np.ndarray]:
    post = json.loads((checkpoint / "policy_postprocessor.json").read_text())
    config = next(s["config"] for s in post["steps"] if s["registry_name"] == ACTION_STEP)
    limits = {k: np.array(config[k]) for k in ("joint_min", "joint_max", "max_speed")}
    limits["max_step"] = limits["max_speed"] / config["fps"]
    return limits


class FakeBus:
    """The parts of LeRobot's MagicMock bus pattern we need, plus an ideal servo (present = last goal)."""

    def __init__(self, motors, start: np.ndarray):
        self.mock = MagicMock(name="FeetechMotorsBus")
        self.mock.motors = motors
        self.mock.is_connected = False
        self.start = start
        self.present = dict(zip(MOTORS, start.tolist(), strict=True))
        self.nan_reads = 0  # the next this-many reads return NaN for elbow_flex

        def connect(*args, **kwargs):
            self.mock.is_connected = True

        def disconnect(disable_torque=True):
            self.mock.is_connected = False

        def sync_read(name, *args, **kwargs):
            assert name == "Present_Position"
            values = dict(self.present)
            if self.nan_reads:
                self.nan_reads -= 1
                values["elbow_flex"] = math.nan
            return values

        def sync_write(name, values, *args, **kwargs):
            assert name == "Goal_Position"
            self.present.update(values)

        @contextmanager
        def torque_disabled(*args, **kwargs):
            yield

        self.mock.connect.side_effect = connect
        self.mock.disconnect.side_effect = disconnect
        self.mock.sync_read.side_effect = sync_read
        self.mock.sync_write.side_effect = sync_write
        self.mock.torque_disabled.side_effect = torque_disabled

    def goals(self) -> list[dict[str, float]]:
        return [c.args[1] for c in self.mock.sync_write.call_args_list if c.args[0] == "Goal_Position"]


class Frames:
    """What the fake RealSense serves: rendered RGB-D with 1 mm sensor noise, or a scripted fault."""

    def __init__(self):
        self.calib = rollout_calibration()
        self.scene = Scene.sample(np.random.default_rng(3), 2)
        self.base = render(self.scene, self.calib)
        self.rng = np.random.default_rng(0)
        self.mode = "ok"  # ok | frozen | frozen_rgb | blank | stalled
        self.target_visible = True  # False: the colour image shows no target (the cube painted grey)
        self.depth = self._noisy()
        self.rgb = self._noisy_rgb()

    def _noisy(self) -> np.ndarray:
        depth = self.base["depth"].astype(np.int32)
        noise = self.rng.integers(-1, 2, size=depth.shape) * (depth > 0)
        return (depth + noise).astype(np.uint16)

    def _noisy_rgb(self) -> np.ndarray:
        rgb = self.base["rgb"] if self.target_visible else np.full_like(self.base["rgb"], 128)
        noise = self.rng.integers(-1, 2, size=rgb.shape)
        return np.clip(rgb.astype(np.int16) + noise, 0, 255).astype(np.uint8)

    def next_rgb(self) -> np.ndarray:
        if self.mode in ("ok", "blank"):
            self.rgb = self._noisy_rgb()
        return self.rgb

    def next_depth(self) -> np.ndarray:
        if self.mode in ("ok", "frozen_rgb"):
            self.depth = self._noisy()
        elif self.mode == "blank":
            return np.zeros_like(self.depth)
        return self.depth


class FakeRealSenseCamera:
    """Stands in for ``lerobot.cameras.realsense.camera_realsense.RealSenseCamera``."""

    frames: Frames

    def __init__(self, config):
        self.config = config
        self.width, self.height, self.fps = config.width, config.height, config.fps
        self.use_rgb, self.use_depth = config.use_rgb, config.use_depth
        self.is_connected = False

    def connect(self, warmup: bool = True):
        self.is_connected = True

    def disconnect(self):
        self.is_connected = False

    def _check_age(self, max_age_ms):
        if self.frames.mode == "stalled":
            raise TimeoutError(f"{self} latest frame is too old: 600.0 ms (max allowed: {max_age_ms} ms).")

    def read_latest(self, max_age_ms: int = 500):
        self._check_age(max_age_ms)
        return self.frames.next_rgb()

    def read_latest_depth(self, max_age_ms: int = 500):
        self._check_age(max_age_ms)
        return self.frames.next_depth()


@pytest.fixture
def hardware(checkpoint):
    """Patches LeRobot's SO-101 bus and RealSense class; yields ({"bus": FakeBus}, frames).

    The arm starts in the middle of the checkpoint's joint limits.
    """
    frames = Frames()
    holder = {}
    limits = safety_limits(checkpoint)
    start = (limits["joint_min"] + limits["joint_max"]) / 2

    def make_bus(*args, **kwargs):
        holder["bus"] = FakeBus(kwargs["motors"], start)
        return holder["bus"].mock

    camera_class = type("FakeRealSenseCamera", (FakeRealSenseCamera,), {"frames": frames})
    with (
        patch("lerobot.robots.so_follower.so_follower.FeetechMotorsBus", side_effect=make_bus),
        patch("lerobot.cameras.realsense.camera_realsense.RealSenseCamera", camera_class),
    ):
        yield holder, frames


def robot_flags(tmp_path: Path) -> list[str]:
    return [
        "--robot.type=so101_follower", "--robot.port=/dev/null", "--robot.id=test_arm",
        f"--robot.calibration_dir={tmp_path / 'calib'}",
        "--robot.cameras={front: {type: intelrealsense, serial_number_or_name: '0123456789', "
        "width: 160, height: 120, fps: 30, use_depth: true}}",
    ]


def build_context(checkpoint: Path, tmp_path: Path, monkeypatch):
    """LeRobot's RolloutConfig and build_rollout_context, parsed from lerobot-rollout's own flags."""
    from threading import Event

    import lerobot.cameras.realsense  # registers the camera and robot config types
    import lerobot.robots.so_follower  # noqa: F401
    from lerobot.configs import parser
    from lerobot.rollout import RolloutConfig, build_rollout_context

    @parser.wrap()
    def parse(cfg: RolloutConfig) -> RolloutConfig:
        return cfg

    args = [f"--policy.path={checkpoint}", *robot_flags(tmp_path), f"--task={TASK}", "--device=cpu",
            "--fps=30", "--return_to_initial_position=false"]
    monkeypatch.setattr(sys, "argv", ["lerobot-rollout", *args])
    return build_rollout_context(parse(), Event())


class Ticks:
    """Drives ticks exactly as ``BaseStrategy.run`` does, and records chunk sampling and guard holds."""

    def __init__(self, ctx):
        from lerobot.rollout.configs import BaseStrategyConfig
        from lerobot.rollout.strategies import BaseStrategy

        self.ctx = ctx
        self.strategy = BaseStrategy(BaseStrategyConfig())
        self.strategy.setup(ctx)
        self.tick = 0
        self.chunk_ticks: list[int] = []
        policy = ctx.policy.policy
        original = policy.predict_action_chunk

        def counted(*args, **kwargs):
            self.chunk_ticks.append(self.tick)
            return original(*args, **kwargs)

        policy.predict_action_chunk = counted
        self.guard = next(s for s in ctx.policy.preprocessor.steps if type(s).__name__.endswith("GuardStep"))
        self.action_step = ctx.policy.postprocessor.steps[-1]

    def run(self, count: int) -> None:
        from lerobot.rollout.strategies.core import send_next_action

        for _ in range(count):
            robot = self.ctx.hardware.robot_wrapper
            obs = robot.get_observation()
            processed = self.strategy._process_observation_and_notify(self.ctx.processors, obs)
            send_next_action(processed, obs, self.ctx, self.strategy._interpolator)
            self.tick += 1

    def teardown(self) -> None:
        self.strategy.teardown(self.ctx)


def as_array(goal: dict[str, float]) -> np.ndarray:
    return np.array([goal[m] for m in MOTORS])


def assert_safe(goals: list[dict[str, float]], limits: dict[str, np.ndarray], start: np.ndarray) -> None:
    previous = start
    for i, goal in enumerate(goals):
        assert list(goal) == MOTORS, f"goal {i} keys {list(goal)}: not in motor order"
        values = as_array(goal)
        assert np.isfinite(values).all(), f"goal {i} is not finite: {values}"
        assert (
            (values >= limits["joint_min"] - 1e-6).all() and (values <= limits["joint_max"] + 1e-6).all()
        ), f"goal {i} {values} outside [{limits['joint_min']}, {limits['joint_max']}]"
        assert (np.abs(values - previous) <= limits["max_step"] + 1e-6).all(), (
            f"goal {i} moves {np.abs(values - previous)} > max_speed / fps {limits['max_step']}"
        )
        previous = values


def test_checkpoint_has_the_safety_steps(checkpoint):
    pre = json.loads((checkpoint / "policy_preprocessor.json").read_text())
    names = [s["registry_name"] for s in pre["steps"]]
    assert names[:2] == ["rename_observations_processor", GUARD_STEP], names
    post = json.loads((checkpoint / "policy_postprocessor.json").read_text())
    assert [s["registry_name"] for s in post["steps"]][-1] == ACTION_STEP
    assert pre["steps"][1]["config"]["channel"] == post["steps"][-1]["config"]["channel"]
    limits = safety_limits(checkpoint)
    # From the checkpoint's action statistics: range widened by 5 % each side, the range per second at 30 Hz.
    unnormalizer = next(s for s in post["steps"] if s["registry_name"] == "unnormalizer_processor")
    stats = load_file(checkpoint / unnormalizer["state_file"])
    lo, hi = stats["action.min"].numpy(), stats["action.max"].numpy()
    np.testing.assert_allclose(limits["joint_min"], lo - 0.05 * (hi - lo), atol=1e-6)
    np.testing.assert_allclose(limits["joint_max"], hi + 0.05 * (hi - lo), atol=1e-6)
    np.testing.assert_allclose(limits["max_speed"], np.maximum(hi - lo, 1e-3), atol=1e-6)
    np.testing.assert_allclose(limits["max_step"], np.maximum(hi - lo, 1e-3) / 30, atol=1e-6)
    assert limits["joint_min"][5] == pytest.approx(-0.05) and limits["joint_max"][5] == pytest.approx(1.05)


def test_actions_reach_the_bus_in_motor_order_within_limits_at_chunk_cadence(
    checkpoint, hardware, tmp_path, monkeypatch
):
    holder, _ = hardware
    ticks = Ticks(build_context(checkpoint, tmp_path, monkeypatch))
    bus = holder["bus"]
    sent = []
    step_action = ticks.action_step.action

    def spy(action):
        out = step_action(action)
        sent.append(out[0].clone())
        return out

    ticks.action_step.action = spy
    ticks.run(2 * N_ACTION_STEPS + 1)
    assert ticks.chunk_ticks == [0, N_ACTION_STEPS, 2 * N_ACTION_STEPS]
    goals = bus.goals()
    assert len(goals) == 2 * N_ACTION_STEPS + 1
    for goal, action in zip(goals, sent, strict=True):  # action dimension i drives motor i
        np.testing.assert_allclose(as_array(goal), action.numpy(), atol=1e-6)
    assert_safe(goals, safety_limits(checkpoint), bus.start)
    assert ticks.guard.holds == 0 and ticks.action_step.holds == 0
    ticks.teardown()
    bus.mock.disconnect.assert_called_once_with(True)  # LeRobot releases torque on disconnect
    assert not bus.mock.is_connected


@pytest.mark.parametrize("fault", ["nan_state", "blank_depth", "frozen_depth", "frozen_rgb"])
def test_bad_frames_hold_the_arm(fault, checkpoint, hardware, tmp_path, monkeypatch):
    holder, frames = hardware
    ticks = Ticks(build_context(checkpoint, tmp_path, monkeypatch))
    bus = holder["bus"]
    ticks.run(5)
    held_at = as_array(bus.present)
    fault_ticks = 6
    if fault == "nan_state":
        bus.nan_reads = fault_ticks
    else:
        frames.mode = {"blank_depth": "blank", "frozen_depth": "frozen", "frozen_rgb": "frozen_rgb"}[fault]
    ticks.run(fault_ticks)
    frames.mode = "ok"
    ticks.run(N_ACTION_STEPS)
    goals = bus.goals()
    assert len(goals) == 5 + fault_ticks + N_ACTION_STEPS
    # A frozen stream is accepted for MAX_REPEATED_DEPTH (MAX_REPEATED_RGB) repeats, then the arm holds.
    repeats = {"frozen_depth": MAX_REPEATED_DEPTH, "frozen_rgb": MAX_REPEATED_RGB}.get(fault, 0)
    first_hold = 5 + repeats
    if repeats:
        held_at = as_array(goals[first_hold - 1])
    for i in range(first_hold, 5 + fault_ticks):
        np.testing.assert_allclose(as_array(goals[i]), held_at, atol=1e-6, err_msg=f"tick {i} did not hold")
    assert ticks.guard.holds == 5 + fault_ticks - first_hold
    assert ticks.action_step.holds == ticks.guard.holds
    assert_safe(goals, safety_limits(checkpoint), bus.start)
    assert ticks.chunk_ticks == [0, 8, 16]  # the policy kept its cadence through the fault


@pytest.mark.parametrize("fault", ["nothing_found", "segmenter_error"])
def test_segmentation_faults_reuse_the_mask_then_hold_until_it_recovers(
    fault, checkpoint, hardware, tmp_path, monkeypatch
):
    from lerobot_attention_dp3.perception.segmentation import HsvSegmenter

    holder, frames = hardware
    ticks = Ticks(build_context(checkpoint, tmp_path, monkeypatch))
    segmentation = next(s for s in ticks.ctx.policy.preprocessor.steps if hasattr(s, "mask_fault"))
    segmentation.mask_fault.max_ticks = 3
    if fault == "segmenter_error":
        original = HsvSegmenter._segment

        def flaky(self, *args):
            if not frames.target_visible:
                raise RuntimeError("CUDA out of memory (simulated)")
            return original(self, *args)

        monkeypatch.setattr(HsvSegmenter, "_segment", flaky)
    bus = holder["bus"]
    ticks.run(5)
    frames.target_visible = False  # ticks 5-16; the policy next reads a frame on tick 7
    ticks.run(12)
    frames.target_visible = True
    ticks.run(N_ACTION_STEPS)
    goals = bus.goals()
    assert len(goals) == 17 + N_ACTION_STEPS
    # Ticks 7-9 reuse the last good mask and move on; from tick 10 the arm holds until tick 17 finds
    # the target again.
    for i in range(10, 17):
        np.testing.assert_allclose(as_array(goals[i]), as_array(goals[9]), atol=1e-6, err_msg=f"tick {i}")
    assert ticks.action_step.holds == 7 and ticks.guard.holds == 0
    assert (segmentation.mask_fault.reused, segmentation.mask_fault.held) == (3, 7)
    assert not segmentation.mask_fault.failing
    assert ticks.chunk_ticks == [0, 8, 16, 24]  # the policy kept its cadence through the hold
    assert_safe(goals, safety_limits(checkpoint), bus.start)


def test_policy_exception_ends_stock_rollout_and_holds_with_the_wrapper(
    checkpoint, hardware, tmp_path, monkeypatch
):
    from lerobot_attention_dp3.robot.rollout import make_holding

    holder, _ = hardware
    ctx = build_context(checkpoint, tmp_path, monkeypatch)
    ticks = Ticks(ctx)
    counted = ctx.policy.policy.predict_action_chunk

    def failing(*args, **kwargs):
        raise RuntimeError("simulated inference failure")

    ticks.run(3)
    ctx.policy.policy.predict_action_chunk = failing
    ticks.run(N_ACTION_STEPS - 3)  # the chunk in flight needs no inference
    with pytest.raises(RuntimeError, match="simulated inference failure"):
        ticks.run(1)  # stock lerobot-rollout: the exception leaves the loop (then LeRobot tears down)
    bus = holder["bus"]
    assert len(bus.goals()) == N_ACTION_STEPS  # nothing was sent on the failing tick

    make_holding(ctx)
    ticks.strategy._engine = ctx.policy.inference
    held_at = as_array(bus.present)
    ticks.run(2)
    for goal in bus.goals()[-2:]:
        np.testing.assert_allclose(as_array(goal), held_at, atol=1e-5)
    assert ctx.policy.inference.faults == 2
    ctx.policy.policy.predict_action_chunk = counted
    ticks.run(3)
    # After a fault the policy was reset: a fresh chunk comes on the first good tick.
    assert ticks.chunk_ticks == [0, N_ACTION_STEPS + 2]
    assert_safe(bus.goals(), safety_limits(checkpoint), bus.start)


def test_lost_camera_frame_holds_with_the_wrapper(checkpoint, hardware, tmp_path, monkeypatch):
    from lerobot_attention_dp3.robot.rollout import make_holding

    holder, frames = hardware
    ctx = build_context(checkpoint, tmp_path, monkeypatch)
    stock_robot = ctx.hardware.robot_wrapper
    make_holding(ctx)
    ticks = Ticks(ctx)
    ticks.run(4)
    frames.mode = "stalled"
    with pytest.raises(TimeoutError, match="too old"):
        stock_robot.get_observation()  # stock lerobot-rollout: this raises out of the loop
    bus = holder["bus"]
    held_at = as_array(bus.present)
    ticks.run(3)
    for goal in bus.goals()[-3:]:
        np.testing.assert_allclose(as_array(goal), held_at, atol=1e-6)
    assert ctx.hardware.robot_wrapper.faults == 3 and ticks.guard.holds == 3
    frames.mode = "ok"
    ticks.run(2)
    assert ticks.guard.holds == 3
    assert_safe(bus.goals(), safety_limits(checkpoint), bus.start)


@pytest.mark.parametrize("entry", ["lerobot-rollout", "attention-dp3-rollout"])
def test_rollout_command_runs_the_arm_and_releases_torque(entry, checkpoint, hardware, tmp_path, monkeypatch):
    """The real entry points with the README's flags: base strategy, 10 fps for 3 s, back to start."""
    from lerobot.scripts import lerobot_rollout

    from lerobot_attention_dp3 import AttentionDP3Policy
    from lerobot_attention_dp3.robot import rollout as attention_rollout

    holder, _ = hardware
    chunks = []
    original = AttentionDP3Policy.predict_action_chunk

    def counted(self, *args, **kwargs):
        chunks.append(len(holder["bus"].goals()))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(AttentionDP3Policy, "predict_action_chunk", counted)
    args = [f"--policy.path={checkpoint}", *robot_flags(tmp_path), f"--task={TASK}", "--device=cpu",
            "--strategy.type=base", "--fps=10", "--duration=3", "--return_to_initial_position=true",
            "--robot.max_relative_target=5.0"]
    monkeypatch.setattr(sys, "argv", [entry, *args])
    (lerobot_rollout.rollout if entry == "lerobot-rollout" else attention_rollout.rollout)()
    bus = holder["bus"]
    goals = bus.goals()
    policy_ticks = len(goals) - 150  # LeRobot returns to the start pose in 150 steps (3 s, 50 Hz)
    assert policy_ticks >= 5, f"only {len(goals)} goals"
    print(f"{entry}: {policy_ticks} policy ticks, chunks at {chunks}")
    assert chunks == [N_ACTION_STEPS * i for i in range(len(chunks))]
    assert len(chunks) == math.ceil(policy_ticks / N_ACTION_STEPS)
    assert_safe(goals[:policy_ticks], safety_limits(checkpoint), bus.start)
    np.testing.assert_allclose(as_array(goals[-1]), bus.start, atol=1e-6)
    bus.mock.disconnect.assert_called_once_with(True)
