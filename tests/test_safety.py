"""The rollout safety steps on their own: limits in physical units, batches, per-load state, feature names."""

import math

import pytest
import torch

from lerobot_attention_dp3 import AttentionDP3Config
from lerobot_attention_dp3.processor_attention_dp3 import make_attention_dp3_pre_post_processors
from lerobot_attention_dp3.safety_steps import (
    AttentionDP3ActionSafetyStep,
    AttentionDP3ObservationGuardStep,
    limits_from_stats,
)
from tests.test_modeling import config

JOINTS = ["shoulder_pan.pos", "shoulder_lift.pos", "elbow_flex.pos", "wrist_flex.pos", "wrist_roll.pos",
          "gripper.pos"]


def pair(channel: str, **limits):
    """A guard and the action step built after it, as loading one checkpoint builds them."""
    guard = AttentionDP3ObservationGuardStep(camera="front", channel=channel, max_repeated_depth_frames=0)
    values = {"joint_min": [-90.0, 0.0], "joint_max": [90.0, 100.0], "max_speed": [50.0, 100.0], "fps": 10.0}
    step = AttentionDP3ActionSafetyStep(**{**values, **limits}, channel=channel)
    return guard, step


def observe(guard, state):
    """Run the guard on one rollout observation with ``state`` (B, S) and a good depth frame."""
    state = torch.as_tensor(state, dtype=torch.float32)
    depth = torch.full((state.shape[0], 1, 4, 4), 500, dtype=torch.int32)
    guard._current_transition = {}
    return guard.observation({"observation.state": state, "observation.images.front_depth": depth})


def test_speed_limit_is_per_second_at_the_control_rate():
    guard, step = pair("speed")
    observe(guard, [[10.0, 50.0]])
    torch.testing.assert_close(step.max_step, torch.tensor([5.0, 10.0]))  # 50 deg/s and 100 %/s at 10 Hz
    first = step.action(torch.tensor([[200.0, 55.0]]))  # beyond the limit and the per-tick step
    torch.testing.assert_close(first, torch.tensor([[15.0, 55.0]]))
    second = step.action(torch.tensor([[200.0, 100.0]]))
    torch.testing.assert_close(second, torch.tensor([[20.0, 65.0]]))
    held = step.action(torch.tensor([[math.nan, 60.0]]))  # non-finite: hold at the measured position
    torch.testing.assert_close(held, torch.tensor([[15.0, 55.0]]))  # rate-limited on its way back
    assert step.holds == 1 and step.clamped == 3
    at_30hz = AttentionDP3ActionSafetyStep([-90.0, 0.0], [90.0, 100.0], [50.0, 100.0], fps=30.0, channel="x")
    torch.testing.assert_close(at_30hz.max_step, torch.tensor([50.0 / 30, 100.0 / 30]))


def test_every_row_of_a_batch_is_limited_and_held_on_its_own():
    guard, step = pair("batch")
    observe(guard, [[10.0, 50.0], [-40.0, 0.0]])
    out = step.action(torch.tensor([[20.0, 50.0], [-80.0, math.nan]]))
    # Row 0: 5 deg per tick from its own measured 10; row 1 (non-finite) holds at its own -40, 0.
    torch.testing.assert_close(out, torch.tensor([[15.0, 50.0], [-40.0, 0.0]]))
    out = step.action(torch.tensor([[20.0, 50.0], [-80.0, 20.0]]))
    torch.testing.assert_close(out, torch.tensor([[20.0, 50.0], [-45.0, 10.0]]))
    # A chunk (B, T, A), as the RTC engine postprocesses it: its steps are limited in order (not as rows),
    # starting from the position measured at its observation (12 and -44), not from the last command.
    observe(guard, [[12.0, 50.0], [-44.0, 10.0]])
    chunk = step.action(torch.tensor([[[30.0, 50.0], [30.0, 50.0]], [[-90.0, 0.0], [-90.0, 0.0]]]))
    torch.testing.assert_close(chunk[:, :, 0], torch.tensor([[17.0, 22.0], [-49.0, -54.0]]))
    torch.testing.assert_close(chunk[:, :, 1], torch.tensor([[50.0, 50.0], [0.0, 0.0]]))


def test_a_hold_keeps_the_position_of_its_first_tick():
    guard, step = pair("creep", max_speed=[100.0, 100.0])
    observe(guard, [[10.0, 50.0]])
    torch.testing.assert_close(step.action(torch.tensor([[12.0, 50.0]])), torch.tensor([[12.0, 50.0]]))
    # A three-tick hold while the loaded joint reads lower and lower (a servo settling short under load):
    # every held command is the first held tick's reading, not the tick's own.
    for reading in (11.0, 9.0, 7.0):
        observe(guard, [[reading, 50.0]])
        guard.shared.hold("the target mask has failed")
        torch.testing.assert_close(step.action(torch.tensor([[40.0, 0.0]])), torch.tensor([[11.0, 50.0]]))
    assert step.holds == 3
    # The hold ends: the policy's action, rate-limited from the held command (10 per tick at 10 Hz).
    observe(guard, [[7.0, 50.0]])
    torch.testing.assert_close(step.action(torch.tensor([[40.0, 50.0]])), torch.tensor([[21.0, 50.0]]))
    # A later hold starts again from its own first reading.
    observe(guard, [[20.0, 50.0]])
    guard.shared.hold("the point cloud has failed")
    torch.testing.assert_close(step.action(torch.tensor([[40.0, 50.0]])), torch.tensor([[20.0, 50.0]]))


def test_two_loads_of_one_checkpoint_keep_separate_state():
    # Both loads store the same channel id (it is saved in the checkpoint).
    guard_a, step_a = pair("same_checkpoint")
    guard_b, step_b = pair("same_checkpoint")
    assert step_a.shared is guard_a.shared and step_b.shared is guard_b.shared
    assert guard_a.shared is not guard_b.shared
    observe(guard_a, [[10.0, 50.0]])
    observe(guard_b, [[-60.0, 20.0]])
    torch.testing.assert_close(step_a.action(torch.tensor([[0.0, 50.0]])), torch.tensor([[5.0, 50.0]]))
    torch.testing.assert_close(step_b.action(torch.tensor([[0.0, 20.0]])), torch.tensor([[-55.0, 20.0]]))
    # A fault seen by one load's guard holds that load's arm only.
    state = torch.tensor([[math.nan, 50.0]])
    observe(guard_a, state)
    assert guard_a.shared.hold_reason is not None and guard_b.shared.hold_reason is None
    assert step_b.action(torch.tensor([[0.0, 20.0]])).tolist() == [[-50.0, 20.0]]
    # Built in the other order (postprocessor first), the steps pair up as well.
    step_c = AttentionDP3ActionSafetyStep([0.0], [1.0], [1.0], channel="post_first")
    guard_c = AttentionDP3ObservationGuardStep(camera="front", channel="post_first")
    assert step_c.shared is guard_c.shared


def test_checkpoints_with_a_per_tick_limit_still_load():
    step = AttentionDP3ActionSafetyStep([-90.0], [90.0], max_delta=[3.0], fps=30.0, channel="legacy")
    assert step.max_speed == [90.0] and step.get_config()["max_speed"] == [90.0]
    torch.testing.assert_close(step.max_step, torch.tensor([3.0]))
    with pytest.raises(ValueError, match="not both"):
        AttentionDP3ActionSafetyStep([-90.0], [90.0], [1.0], max_delta=[3.0], channel="legacy")
    with pytest.raises(ValueError, match="one value per action dimension"):
        AttentionDP3ActionSafetyStep([0.0], [1.0, 2.0], [1.0], channel="bad")
    with pytest.raises(ValueError, match="control rate"):
        AttentionDP3ActionSafetyStep([0.0], [1.0], [1.0], fps=0.0, channel="bad")


def test_default_speed_is_the_training_range_per_second():
    limits = limits_from_stats(torch.tensor([-30.0, 0.0]), torch.tensor([60.0, 100.0]))
    assert limits["max_speed"] == pytest.approx([90.0, 100.0])
    assert limits["joint_min"] == pytest.approx([-34.5, -5.0])
    assert limits["joint_max"] == pytest.approx([64.5, 105.0])


def stats():
    values = {"min": torch.full((6,), -1.0), "max": torch.ones(6), "mean": torch.zeros(6),
              "std": torch.ones(6)}
    return {key: dict(values) for key in ("observation.state", "action")}


@pytest.mark.parametrize(
    "state_names, action_names, expected",
    [
        (JOINTS, JOINTS, True),  # joint positions in, joint positions out (lerobot-record's SO-101)
        (JOINTS, ["x", "y", "z", "roll", "pitch", "grip"], False),  # same shape, end-effector actions
        (None, None, False),  # names unknown
    ],
)
def test_safety_steps_follow_the_feature_names_not_the_shapes(state_names, action_names, expected):
    cfg = config(AttentionDP3Config, safety_fps=10.0)
    cfg.set_dataset_feature_metadata(
        {"observation.state": {"names": state_names}, "action": {"names": action_names}}
    )
    pre, post = make_attention_dp3_pre_post_processors(cfg, dataset_stats=stats())
    names = [type(s).__name__ for s in (*pre.steps, *post.steps)]
    assert ("AttentionDP3ObservationGuardStep" in names) is expected
    assert ("AttentionDP3ActionSafetyStep" in names) is expected
    if expected:
        assert post.steps[-1].fps == 10.0 and cfg.commands_joint_positions


def test_configs_with_a_per_tick_limit_still_load():
    cfg = config(AttentionDP3Config, safety_max_delta=[3.0] * 6, safety_fps=10.0)
    assert cfg.safety_max_speed == [30.0] * 6 and cfg.safety_max_delta is None
    with pytest.raises(ValueError, match="not both"):
        config(AttentionDP3Config, safety_max_delta=[3.0] * 6, safety_max_speed=[30.0] * 6)


def test_a_hold_logs_one_line_when_it_starts_and_one_when_it_ends(caplog):
    guard = AttentionDP3ObservationGuardStep(camera="front", channel="log-lines", max_repeated_depth_frames=2)
    state = torch.zeros(1, 2)

    def tick(depth_value, state=state):
        depth = torch.full((1, 1, 4, 4), depth_value, dtype=torch.int32)
        guard._current_transition = {}
        guard.observation({"observation.state": state, "observation.images.front_depth": depth})

    with caplog.at_level("WARNING", logger="lerobot_attention_dp3.safety_steps"):
        for _ in range(6):  # the 4th, 5th and 6th copies of one frame are stale
            tick(500)
        tick(501)
        tick(502, state=torch.tensor([[math.nan, 0.0]]))
        tick(503)
    lines = [r.getMessage() for r in caplog.records]
    assert guard.holds == 4
    assert lines == [
        "Holding the arm: stale depth: 'observation.images.front_depth' unchanged for 4 ticks "
        "(max_repeated_depth_frames=2).",
        "The observation is good again after 3 held ticks; the arm moves on.",
        "Holding the arm: non-finite 'observation.state': [[nan, 0.0]].",
        "The observation is good again after 1 held tick; the arm moves on.",
    ]


def test_a_new_episode_forgets_a_failure_without_calling_it_a_recovery(caplog):
    """Ticks restart at 0 in a new episode: clearing a failure in progress logs nothing (a recovery
    would report minus the failure's start, "-8.90 s"), and the next failure counts from its own tick."""
    from lerobot_attention_dp3.faults import StaleInput

    fault = StaleInput(what="target mask", check="the prompt", max_ticks=2, fps=10)
    with caplog.at_level("WARNING", logger="lerobot_attention_dp3.faults"):
        assert fault.fail(89, "nothing found")
        fault.clear()  # the episode ended while the mask was failing
        assert not fault.failing and fault.age(3) == 0
        assert fault.fail(3, "nothing found") and fault.fail(4, "nothing found")
        assert not fault.fail(5, "nothing found")  # age 3 ticks > max_ticks: the arm holds
        fault.recover(7)
    assert [r.getMessage() for r in caplog.records] == [
        "The target mask failed (nothing found); the last good one may stand in for 0.20 s.",
        "The target mask failed (nothing found); the last good one may stand in for 0.20 s.",
        "The target mask recovered after 0.40 s.",
    ]
    assert (fault.faults, fault.reused) == (2, 3)
