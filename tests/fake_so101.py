"""A mocked SO-101 with a fake RealSense, driven tick by tick through LeRobot's own rollout code.

Used by ``tests/test_rollout.py`` and ``benchmarks/soak_rollout.py``. The bus is LeRobot's MagicMock
pattern for the Feetech bus with an ideal servo (present position = last goal); the camera stands in for
``RealSenseCamera`` (pyrealsense2 is not installed) with its ``read_latest`` / ``read_latest_depth``
contract: uint8 RGB and uint16 ``(H, W, 1)`` depth with 1-unit sensor noise, and a ``TimeoutError`` for a
frame older than 500 ms. :class:`Frames` scripts the faults.
"""

import json
import math
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from unittest.mock import MagicMock, patch

import numpy as np

from lerobot_attention_dp3.perception.calibration import CameraCalibration, CameraIntrinsics
from lerobot_attention_dp3.robot.checkpoint import add_safety_to_checkpoint, configure_checkpoint
from lerobot_attention_dp3.safety_steps import ACTION_STEP
from lerobot_attention_dp3.tools.synthetic import TASK, Scene, make_calibration, render

MOTORS = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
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



def make_robot_checkpoint(
    dataset: Path, out: Path, max_repeated_depth_frames: int = 3, max_repeated_rgb_frames: int = 2
) -> Path:
    """Train a tiny ``attention_dp3`` with ``lerobot-train`` (2 steps) on the synthetic ``dataset`` and
    prepare it for the fake robot as the examples do: ``attention-dp3-configure`` with the rollout camera
    and the HSV segmenter, ``attention-dp3-safety``. Returns the robot checkpoint folder."""
    run = out / "run"
    script = BIN / "lerobot-train"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "lerobot.scripts.lerobot_train"]
    cmd += [
        "--policy.type=attention_dp3", f"--policy.calibration_file={dataset / 'calibration.json'}",
        "--policy.workspace_min=[0.0,-0.3,0.002]", "--policy.workspace_max=[0.45,0.3,0.3]",
        "--policy.unet_preset=tiny", "--policy.num_points=256", "--policy.num_inference_steps=4",
        "--policy.inference_dtype=float32",  # one precision, nothing timed on the first chunk
        "--dataset.repo_id=local/synthetic_rgbd", f"--dataset.root={dataset}",
        "--policy.push_to_hub=false", "--policy.device=cpu", f"--output_dir={run}", "--steps=2",
        "--batch_size=4", "--num_workers=0", "--save_freq=2",
    ]
    env = dict(
        os.environ, HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled", TQDM_DISABLE="1"
    )
    result = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    if result.returncode != 0:
        raise RuntimeError(result.stdout[-4000:] + result.stderr[-4000:])
    calib_file = out / "rollout_camera.json"
    rollout_calibration().save(calib_file)
    robot_ckpt = configure_checkpoint(
        run / "checkpoints" / "000002" / "pretrained_model", out / "robot_ckpt", calib_file,
        mask_source="hsv", segmenter={"color": "purple"},
    )
    add_safety_to_checkpoint(
        robot_ckpt, max_repeated_depth_frames=max_repeated_depth_frames,
        max_repeated_rgb_frames=max_repeated_rgb_frames,
    )
    return robot_ckpt


def safety_limits(checkpoint: Path) -> dict[str, np.ndarray]:
    post = json.loads((checkpoint / "policy_postprocessor.json").read_text())
    config = next(s["config"] for s in post["steps"] if s["registry_name"] == ACTION_STEP)
    limits = {k: np.array(config[k]) for k in ("joint_min", "joint_max", "max_speed")}
    limits["max_step"] = limits["max_speed"] / config["fps"]
    return limits


class FakeBus:
    """The parts of LeRobot's MagicMock bus pattern we need, plus a servo that reaches each goal (less
    ``sag``: per motor, how far a loaded joint settles short of its goal)."""

    def __init__(self, motors, start: np.ndarray):
        self.mock = MagicMock(name="FeetechMotorsBus")
        self.mock.motors = motors
        self.mock.is_connected = False
        self.start = start
        self.present = dict(zip(MOTORS, start.tolist(), strict=True))
        self.nan_reads = 0  # the next this-many reads return NaN for elbow_flex
        self.sag: dict[str, float] = {}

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
            self.present.update({motor: goal - self.sag.get(motor, 0.0) for motor, goal in values.items()})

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



@contextmanager
def fake_hardware(checkpoint: Path):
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


def build_context(checkpoint: Path, tmp_path: Path, extra: tuple[str, ...] = ()):
    """LeRobot's RolloutConfig and build_rollout_context, parsed from lerobot-rollout's own flags (and
    ``extra`` ones, e.g. ``--inference.type=rtc``)."""
    from threading import Event

    import lerobot.cameras.realsense  # registers the camera and robot config types
    import lerobot.robots.so_follower  # noqa: F401
    from lerobot.configs import parser
    from lerobot.rollout import RolloutConfig, build_rollout_context

    @parser.wrap()
    def parse(cfg: RolloutConfig) -> RolloutConfig:
        return cfg

    args = [f"--policy.path={checkpoint}", *robot_flags(tmp_path), f"--task={TASK}", "--device=cpu",
            "--fps=30", "--return_to_initial_position=false", *extra]
    argv, sys.argv = sys.argv, ["lerobot-rollout", *args]
    try:
        return build_rollout_context(parse(), Event())
    finally:
        sys.argv = argv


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


# ----------------------------------------------------------------------------------------------------
# Soak: a long rollout with faults injected on a schedule (benchmarks/soak_rollout.py, and a miniature
# in tests/test_rollout.py).

# Each fault: how many ticks it lasts, and within how many ticks of its start the arm must hold
# (``None``: computed from the checkpoint's bounds, see :func:`soak`).
FAULTS: dict[str, tuple[int, int | None]] = {
    "lost_frames": (15, 0),
    "frozen_depth": (25, None),
    "frozen_rgb": (25, None),
    "empty_mask": (60, None),
    "segmenter_error": (60, None),
    "nan_state": (10, 0),
    "camera_unplugged": (20, 0),
}


def _rss_mb() -> float:
    import psutil

    return psutil.Process().memory_info().rss / 2**20


def soak(
    checkpoint: Path, workdir: Path, ticks: int, fault_every: int, memory_every: int = 600, progress=None
) -> dict:
    """Run ``ticks`` control ticks of ``attention-dp3-rollout`` (LeRobot's rollout context with our
    holding wrappers) on the fake SO-101, injecting the :data:`FAULTS` in turn, one every
    ``fault_every`` ticks, and report memory, every hold with its cause, and recovery times.

    A fault counts as held within its bound when the arm holds no later than the bound after the fault
    starts (lost frames, NaN state, camera: at once; frozen streams: after the guard's repeat limits;
    masks: after ``fault_reuse_s`` plus the ticks until the policy next reads a frame); its recovery is
    the ticks from its end to the first tick that does not hold. Holds outside every fault are counted
    as spurious. An exception reaching the loop ends the soak and is reported.
    """
    from lerobot_attention_dp3.perception.segmentation import HsvSegmenter
    from lerobot_attention_dp3.robot.rollout import make_holding

    pre = json.loads((checkpoint / "policy_preprocessor.json").read_text())
    configs = {s["registry_name"]: s.get("config", {}) for s in pre["steps"]}
    guard = configs["attention_dp3_observation_guard"]
    seg = configs["attention_dp3_segmentation_processor"]
    reuse = round(seg["fault_reuse_s"] * seg["fps"])
    bounds = {
        "frozen_depth": guard["max_repeated_depth_frames"] + 1,
        "frozen_rgb": guard["max_repeated_rgb_frames"] + 1,
        "empty_mask": reuse + seg["n_action_steps"] + 1,
        "segmenter_error": reuse + seg["n_action_steps"] + 1,
    }
    state = {"segmenter_error": False}
    original = HsvSegmenter._segment

    def flaky(self, *args):
        if state["segmenter_error"]:
            raise RuntimeError("CUDA out of memory (injected)")
        return original(self, *args)

    report: dict = {"ticks": 0, "memory_mb": [], "faults": [], "spurious_holds": [], "exception": None}
    kinds = list(FAULTS)
    with fake_hardware(checkpoint) as (holder, frames), patch.object(HsvSegmenter, "_segment", flaky):
        ctx = build_context(checkpoint, workdir)
        make_holding(ctx)
        runner = Ticks(ctx)
        bus = holder["bus"]
        channel = runner.guard.shared
        active: dict | None = None
        started = time.perf_counter()
        try:
            for tick in range(ticks):
                if tick % fault_every == fault_every // 2 and active is None:
                    kind = kinds[len(report["faults"]) % len(kinds)]
                    duration, bound = FAULTS[kind]
                    active = {"kind": kind, "start": tick, "end": tick + duration,
                              "bound": bounds.get(kind, bound), "held": [], "reasons": []}
                    if kind == "lost_frames":
                        frames.mode = "blank"
                    elif kind == "frozen_depth":
                        frames.mode = "frozen"
                    elif kind == "frozen_rgb":
                        frames.mode = "frozen_rgb"
                    elif kind == "empty_mask":
                        frames.target_visible = False
                    elif kind == "segmenter_error":
                        state["segmenter_error"] = True
                    elif kind == "nan_state":
                        bus.nan_reads = duration
                    elif kind == "camera_unplugged":
                        frames.mode = "stalled"
                if active is not None and tick == active["end"]:
                    frames.mode, frames.target_visible, state["segmenter_error"] = "ok", True, False
                holds = runner.action_step.holds + ctx.policy.inference.faults
                runner.run(1)
                held = runner.action_step.holds + ctx.policy.inference.faults > holds
                if held:
                    reason = channel.hold_reason or "inference fault (policy reset)"
                    if active is None:
                        report["spurious_holds"].append({"tick": tick, "reason": reason})
                    else:
                        active["held"].append(tick)
                        # Each new cause once (its first words), not every tick's wording of it.
                        if not active["reasons"] or active["reasons"][-1].split()[:4] != reason.split()[:4]:
                            active["reasons"].append(reason)
                if active is not None and tick >= active["end"] and not held:
                    first = active["held"][0] if active["held"] else None
                    report["faults"].append({
                        "kind": active["kind"], "start": active["start"],
                        "ticks": active["end"] - active["start"],
                        "first_hold_after": None if first is None else first - active["start"],
                        "bound": active["bound"],
                        "held_within_bound": first is not None and first - active["start"] <= active["bound"],
                        "held_ticks": len(active["held"]),
                        "recovery_ticks": tick - active["end"],
                        "reasons": [r[:200] for r in active["reasons"]],
                    })
                    active = None
                if tick % memory_every == 0:
                    # MagicMock records every call it gets: a test's record, not the robot code's memory.
                    bus.mock.reset_mock()
                    report["memory_mb"].append((tick, round(_rss_mb(), 1)))
                report["ticks"] = tick + 1
                if progress is not None:
                    progress(tick)
        except Exception as error:  # the soak's finding, not a crash of the script
            report["exception"] = f"tick {report['ticks']}: {type(error).__name__}: {error}"
        report["wall_s"] = round(time.perf_counter() - started, 1)
        report["memory_mb"].append((report["ticks"], round(_rss_mb(), 1)))
        runner.teardown()
    return report
