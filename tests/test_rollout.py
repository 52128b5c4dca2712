"""A whole SO-101 rollout with a mocked Feetech bus and a fake RealSense, through LeRobot's own rollout code.

An ``attention_dp3`` checkpoint is trained by ``lerobot-train`` (tiny preset, 2 steps) on the synthetic
dataset, then prepared for the robot as the examples do: ``attention-dp3-configure`` gives it a camera
whose depth and colour streams have the same size (as LeRobot's RealSense delivers them, unaligned) and
the HSV segmenter, ``attention-dp3-safety`` adds the safety steps. The synthetic 6-d state / action
stand in for the SO-101's six motors (the bus mock is an ideal servo: present position = last goal).

Ticks are driven either by LeRobot's ``lerobot-rollout`` entry point itself (base strategy, sync
inference, real flags) or, to place faults on exact ticks, by LeRobot's per-tick functions in the order
``BaseStrategy.run`` calls them: ``robot.get_observation`` -> ``_process_observation_and_notify`` ->
``send_next_action``. The fake robot and camera are in ``tests/fake_so101.py``.
"""

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.torch import load_file

import lerobot_attention_dp3  # noqa: F401  (registers the policy and its steps)
from lerobot_attention_dp3.safety_steps import ACTION_STEP, GUARD_STEP
from tests.fake_so101 import (
    MOTORS,
    TASK,
    Ticks,
    as_array,
    build_context,
    fake_hardware,
    make_robot_checkpoint,
    robot_flags,
    safety_limits,
)

pytestmark = pytest.mark.slow

N_ACTION_STEPS = 8  # the config's default: a new chunk every 8 ticks
MAX_REPEATED_DEPTH = 3
MAX_REPEATED_RGB = 2


@pytest.fixture(scope="module")
def checkpoint(synthetic_dataset, tmp_path_factory) -> Path:
    return make_robot_checkpoint(
        synthetic_dataset, tmp_path_factory.mktemp("rollout_train"), MAX_REPEATED_DEPTH, MAX_REPEATED_RGB
    )


@pytest.fixture
def hardware(checkpoint):
    """The fake SO-101 and RealSense (see tests/fake_so101.py): yields ({"bus": FakeBus}, frames)."""
    with fake_hardware(checkpoint) as hw:
        yield hw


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


def test_safety_retune_sets_the_reuse_bounds_of_the_perception_steps(checkpoint, tmp_path):
    import shutil

    from lerobot_attention_dp3.robot.checkpoint import OBSERVATION_STEP, SEGMENTATION_STEP
    from lerobot_attention_dp3.robot.safety import main as safety_main

    def perception(folder):
        pre = json.loads((folder / "policy_preprocessor.json").read_text())
        names = (SEGMENTATION_STEP, OBSERVATION_STEP)
        return [s["config"] for s in pre["steps"] if s["registry_name"] in names]

    assert [(c["fps"], c["fault_reuse_s"]) for c in perception(checkpoint)] == [(30.0, 1.0)] * 2
    copy = shutil.copytree(checkpoint, tmp_path / "retuned")
    safety_main(["--checkpoint", str(copy), "--fps", "15", "--fault-reuse-s", "0.5"])
    assert [(c["fps"], c["fault_reuse_s"]) for c in perception(copy)] == [(15.0, 0.5)] * 2
    saved = json.loads((copy / "config.json").read_text())  # the config owns the settings
    assert (saved["safety_fps"], saved["fault_reuse_s"]) == (15.0, 0.5)
    # Settings not given keep the checkpoint's (the fake robot's checkpoint was made with 2).
    guard = json.loads((copy / "policy_preprocessor.json").read_text())["steps"][1]["config"]
    assert guard["max_repeated_rgb_frames"] == saved["safety_max_repeated_rgb_frames"] == 2


def test_actions_reach_the_bus_in_motor_order_within_limits_at_chunk_cadence(
    checkpoint, hardware, tmp_path, monkeypatch
):
    holder, _ = hardware
    ticks = Ticks(build_context(checkpoint, tmp_path))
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


def test_rtc_engine_runs_the_pipeline_once_per_chunk_and_limits_each_chunk_along_time(
    checkpoint, hardware, tmp_path
):
    """lerobot-rollout --inference.type=rtc: the engine's thread preprocesses (guard, segmentation, cloud)
    once per chunk, passes the leftover to the policy and postprocesses whole chunks; every command is
    within the joint limits, and consecutive commands of one chunk within max_speed / fps."""
    import time

    import torch

    holder, _ = hardware
    ctx = build_context(checkpoint, tmp_path, ("--inference.type=rtc", "--inference.rtc.execution_horizon=8",
                                               "--inference.queue_threshold=10"))
    ticks = Ticks(ctx)
    engine = ticks.strategy._engine
    assert type(engine).__name__ == "RTCInferenceEngine"
    calls = []
    policy = ctx.policy.policy
    counted = policy.predict_action_chunk

    def spy(batch, **kwargs):
        calls.append(kwargs)
        return counted(batch, **kwargs)

    policy.predict_action_chunk = spy
    chunks = []
    queue = engine.action_queue
    merge = queue.merge

    def record(original, processed, delay, index=None):
        chunks.append(processed.clone())
        return merge(original, processed, delay, index)

    queue.merge = record
    segmentation = next(s for s in ctx.policy.preprocessor.steps if hasattr(s, "mask_fault"))
    segmented = []
    segment = segmentation._segment_at_rollout
    segmentation._segment_at_rollout = lambda frames: segmented.append(1) or segment(frames)
    engine.resume()
    deadline = time.monotonic() + 120
    while len(chunks) < 4 and time.monotonic() < deadline and not engine.failed:
        ticks.run(1)
        time.sleep(1 / 30)
    engine.pause()
    ticks.teardown()
    assert not engine.failed and len(chunks) >= 4
    assert calls[0] == {"inference_delay": 0, "prev_chunk_left_over": None}
    assert all(isinstance(c["prev_chunk_left_over"], torch.Tensor) for c in calls[1:len(chunks)])
    assert all(c["prev_chunk_left_over"].shape == (8, 6) for c in calls[1:len(chunks)])
    assert len(segmented) >= len(chunks)  # every chunk's observation was segmented
    assert all(chunk.shape == (16 - 2 + 1, 6) for chunk in chunks)  # the rest of the horizon
    limits = safety_limits(checkpoint)
    for chunk in chunks:
        values = chunk.numpy()
        assert np.isfinite(values).all()
        assert (values >= limits["joint_min"] - 1e-6).all() and (values <= limits["joint_max"] + 1e-6).all()
        assert (np.abs(np.diff(values, axis=0)) <= limits["max_step"] + 1e-5).all()
    goals = np.array([as_array(g) for g in holder["bus"].goals()])
    assert len(goals) > 0 and np.isfinite(goals).all()


@pytest.mark.parametrize("fault", ["nan_state", "blank_depth", "frozen_depth", "frozen_rgb"])
def test_bad_frames_hold_the_arm(fault, checkpoint, hardware, tmp_path, monkeypatch):
    holder, frames = hardware
    ticks = Ticks(build_context(checkpoint, tmp_path))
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
    # The policy kept its cadence through the hold (a chunk at tick 8), then dropped the rest of that
    # chunk and planned again on the first tick after the hold.
    assert ticks.chunk_ticks == [0, 8, 5 + fault_ticks]


@pytest.mark.parametrize("fault", ["nothing_found", "segmenter_error"])
def test_segmentation_faults_reuse_the_mask_then_hold_until_it_recovers(
    fault, checkpoint, hardware, tmp_path, monkeypatch
):
    from lerobot_attention_dp3.perception.segmentation import HsvSegmenter

    holder, frames = hardware
    ticks = Ticks(build_context(checkpoint, tmp_path))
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
    ticks.run(5)
    bus.sag = {"shoulder_lift": 0.02}  # from tick 10 the shoulder settles 0.02 short of each goal
    ticks.run(7)
    sagged = bus.present["shoulder_lift"]
    frames.target_visible = True
    ticks.run(N_ACTION_STEPS)
    goals = bus.goals()
    assert len(goals) == 17 + N_ACTION_STEPS
    # Ticks 7-9 reuse the last good mask and move on; from tick 10 the arm holds until tick 17 finds
    # the target again, at the position read on tick 10 (tick 9's goal, reached): the sagging shoulder
    # does not pull the held command down with it.
    for i in range(10, 17):
        np.testing.assert_allclose(as_array(goals[i]), as_array(goals[9]), atol=1e-6, err_msg=f"tick {i}")
    assert sagged == pytest.approx(goals[16]["shoulder_lift"] - 0.02)
    assert ticks.action_step.holds == 7 and ticks.guard.holds == 0
    assert (segmentation.mask_fault.reused, segmentation.mask_fault.held) == (3, 7)
    assert not segmentation.mask_fault.failing
    # The policy kept its cadence through the hold, then planned again on tick 17, the first after it.
    assert ticks.chunk_ticks == [0, 8, 16, 17]
    assert_safe(goals, safety_limits(checkpoint), bus.start)


def test_policy_exception_ends_stock_rollout_and_holds_with_the_wrapper(
    checkpoint, hardware, tmp_path, monkeypatch
):
    from lerobot_attention_dp3.robot.rollout import make_holding

    holder, _ = hardware
    ctx = build_context(checkpoint, tmp_path)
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
    bus.sag = {"shoulder_lift": 0.02, "elbow_flex": -0.01}  # loaded joints settle short of each goal
    ticks.run(2)
    bus.sag = {}  # the load is gone before the hold ends: the arm is back where the held command says
    ticks.run(1)
    for goal in bus.goals()[-3:]:  # every held tick sends the first one's reading, not its own
        np.testing.assert_allclose(as_array(goal), held_at, atol=1e-5)
    assert ctx.policy.inference.faults == 3
    ctx.policy.policy.predict_action_chunk = counted
    ticks.run(3)
    # After a fault the policy was reset: a fresh chunk comes on the first good tick.
    assert ticks.chunk_ticks == [0, N_ACTION_STEPS + 3]
    assert_safe(bus.goals(), safety_limits(checkpoint), bus.start)


def test_lost_camera_frame_holds_with_the_wrapper(checkpoint, hardware, tmp_path, monkeypatch):
    from lerobot_attention_dp3.robot.rollout import make_holding

    holder, frames = hardware
    ctx = build_context(checkpoint, tmp_path)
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


def test_our_rollout_command_offers_the_rtc_engine(checkpoint, hardware, tmp_path, monkeypatch):
    """attention-dp3-rollout --inference.type=rtc: LeRobot's RTC engine behind our holding wrappers; the
    arm moves on chunks sampled with RTC's arguments, within the joint limits, and returns to start."""
    from lerobot_attention_dp3 import AttentionDP3Policy
    from lerobot_attention_dp3.robot import rollout as attention_rollout

    holder, _ = hardware
    calls = []
    original = AttentionDP3Policy.predict_action_chunk

    def counted(self, *args, **kwargs):
        calls.append(sorted(kwargs))
        return original(self, *args, **kwargs)

    monkeypatch.setattr(AttentionDP3Policy, "predict_action_chunk", counted)
    args = [f"--policy.path={checkpoint}", *robot_flags(tmp_path), f"--task={TASK}", "--device=cpu",
            "--strategy.type=base", "--fps=10", "--duration=3", "--return_to_initial_position=true",
            "--inference.type=rtc", "--inference.rtc.execution_horizon=8", "--inference.queue_threshold=10"]
    monkeypatch.setattr(sys, "argv", ["attention-dp3-rollout", *args])
    attention_rollout.rollout()
    goals = holder["bus"].goals()
    policy_ticks = len(goals) - 150  # the return to the start pose: 150 steps
    assert policy_ticks >= 5 and len(calls) >= 2, (policy_ticks, len(calls))
    assert all(kwargs == ["inference_delay", "prev_chunk_left_over"] for kwargs in calls)
    limits = safety_limits(checkpoint)
    values = np.array([as_array(g) for g in goals[:policy_ticks]])
    assert np.isfinite(values).all()
    assert (values >= limits["joint_min"] - 1e-6).all() and (values <= limits["joint_max"] + 1e-6).all()
    np.testing.assert_allclose(as_array(goals[-1]), holder["bus"].start, atol=1e-6)


def test_soak_miniature_holds_every_fault_within_its_bound_and_recovers(checkpoint, tmp_path):
    """benchmarks/soak_rollout.py in miniature: each fault of the schedule once, in about 500 ticks."""
    from tests.fake_so101 import FAULTS, soak

    report = soak(checkpoint, tmp_path, ticks=70 * len(FAULTS), fault_every=70)
    assert report["exception"] is None, report["exception"]
    assert [f["kind"] for f in report["faults"]] == list(FAULTS)
    for fault in report["faults"]:
        assert fault["held_within_bound"], fault
        assert fault["recovery_ticks"] <= 1, fault  # the arm goes on at once when the input is back
    assert report["spurious_holds"] == []
    reasons = {f["kind"]: " ".join(f["reasons"]) for f in report["faults"]}
    assert "lost depth frame" in reasons["lost_frames"] and "stale depth" in reasons["frozen_depth"]
    assert "frozen colour stream" in reasons["frozen_rgb"]
    assert "no target found" in reasons["empty_mask"]
    assert "CUDA out of memory (injected)" in reasons["segmenter_error"]
    assert "non-finite 'observation.state'" in reasons["nan_state"]
    assert "lost depth frame" in reasons["camera_unplugged"]  # the wrapper's zeroed depth
