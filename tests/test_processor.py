"""The observation step on rendered scenes with known geometry, and its handling of bad input."""

import numpy as np
import pytest
import torch
from lerobot.processor import PolicyProcessorPipeline, TransitionKey

from lerobot_attention_dp3.chunk_schedule import chunk_schedule
from lerobot_attention_dp3.faults import MASK_REUSED_KEY, SAFETY_CHANNEL_KEY
from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.perception import geometry
from lerobot_attention_dp3.perception.segmentation import SegmentationError, Segmenter
from lerobot_attention_dp3.processor_attention_dp3 import (
    AttentionDP3ObservationProcessorStep,
    EmptyPointCloudError,
)
from lerobot_attention_dp3.safety_steps import SafetyChannel
from lerobot_attention_dp3.tools.synthetic import CUBE_SIZE, Scene, make_calibration, render

DEPTH = "observation.images.front_depth"
MASK = "observation.images.front_mask"
BOX_MIN, BOX_MAX = [0.0, -0.3, 0.002], [0.45, 0.3, 0.3]


@pytest.fixture(scope="module")
def calib():
    return make_calibration(160, 120)


@pytest.fixture(scope="module")
def scene():
    centres = np.array([[0.22, 0.05, CUBE_SIZE / 2], [0.2, -0.08, CUBE_SIZE / 2]])
    return Scene(centres, np.array([[153, 77, 153], [40, 160, 60]], dtype=np.uint8))


@pytest.fixture(scope="module")
def frame(scene, calib):
    return render(scene, calib)


def make_step(calib, **kwargs):
    params = dict(camera="front", calibration=calib.to_dict(), workspace_min=BOX_MIN, workspace_max=BOX_MAX,
                  num_points=256, cache_frames=0)
    params.update(kwargs)
    return AttentionDP3ObservationProcessorStep(**params)


def rollout_obs(frame, batch=1):
    depth = torch.from_numpy(frame["depth"].astype(np.int32)).to(torch.uint16).permute(2, 0, 1)
    mask = torch.from_numpy(frame["mask"]).permute(2, 0, 1).float() / 255
    return {DEPTH: depth.expand(batch, -1, -1, -1).clone(), MASK: mask.expand(batch, -1, -1, -1).clone()}


def run(step, observation, action=None):
    transition = {TransitionKey.OBSERVATION: observation, TransitionKey.ACTION: action}
    return step(transition)[TransitionKey.OBSERVATION]


def cube_distance(points: torch.Tensor, centre: np.ndarray) -> torch.Tensor:
    """Chebyshev distance outside the cube (0 inside or on it), metres."""
    return ((points - torch.tensor(centre, dtype=torch.float32)).abs() - CUBE_SIZE / 2).clamp(min=0).amax(-1)


def test_points_lie_on_the_scene_and_fields_on_the_target(calib, scene, frame):
    out = run(make_step(calib), rollout_obs(frame))
    points, fields = out[OBS_POINT_CLOUD][0], out[OBS_ATTENTION_FIELDS][0]
    assert points.shape == (256, 3) and fields.shape == (256, 3)
    assert points.dtype == torch.float32 and fields.dtype == torch.float32
    assert (points >= torch.tensor(BOX_MIN)).all() and (points <= torch.tensor(BOX_MAX)).all()
    on_cube = [cube_distance(points, c) < 0.004 for c in scene.centres]
    # Every point is on a cube: the table (z = 0) is cropped away by z_min = 2 mm. 1 mm depth
    # quantisation and nearest-pixel rounding give a few mm of error.
    assert (on_cube[0] | on_cube[1]).all()
    target = fields[:, 0] == 1
    assert target.any() and (~target).any()
    assert (target <= on_cube[0]).all()  # mask-lifted points are on the target cube
    # and most target points are lifted
    assert (on_cube[0].float().mean() - target.float().mean()).abs() < 0.1
    assert torch.equal(fields[:, 2], 1 - fields[:, 0])
    assert (fields[:, 1] <= fields[:, 0]).all() and (fields[:, 1] >= 0).all() and fields[:, 1].max() <= 1
    assert fields[target, 1].max() > 0.3


def test_training_shapes_and_float_depth_equals_raw_depth(calib, frame):
    step = make_step(calib)
    raw = rollout_obs(frame)
    expected = run(step, raw)
    train = {
        DEPTH: raw[DEPTH].float().unsqueeze(1).expand(2, 2, -1, -1, -1).clone(),  # (B, T, 1, h, w) in mm
        MASK: raw[MASK].unsqueeze(1).expand(2, 2, -1, -1, -1).clone(),
    }
    out = run(step, train, action=torch.zeros(2, 16, 6))
    assert out[OBS_POINT_CLOUD].shape == (2, 2, 256, 3)
    assert out[OBS_ATTENTION_FIELDS].shape == (2, 2, 256, 3)
    assert torch.equal(out[OBS_POINT_CLOUD][1, 1], expected[OBS_POINT_CLOUD][0])
    in_metres = make_step(calib, dataset_depth_unit="m")
    metres = {DEPTH: raw[DEPTH].float() / 1000, MASK: raw[MASK]}
    assert torch.allclose(run(in_metres, metres)[OBS_POINT_CLOUD], expected[OBS_POINT_CLOUD], atol=1e-6)


def test_wrong_depth_unit_is_detected(calib, frame):
    raw = rollout_obs(frame)
    with pytest.raises(ValueError, match="dataset_depth_unit"):
        run(make_step(calib), {DEPTH: raw[DEPTH].float() / 1000, MASK: raw[MASK]})


@pytest.mark.parametrize(
    "depth, error, message",
    [
        (torch.zeros(1, 1, 10, 10, dtype=torch.uint16), ValueError, "expected"),
        (torch.zeros(1, 96, 128, 1, dtype=torch.uint16), ValueError, "expected"),
        (torch.zeros(1, 1, 96, 128, dtype=torch.uint8), TypeError, "uint16"),
    ],
)
def test_bad_depth_tensors(calib, frame, depth, error, message):
    with pytest.raises(error, match=message):
        run(make_step(calib), {DEPTH: depth, MASK: rollout_obs(frame)[MASK]})


def test_missing_keys_name_the_fix(calib, frame):
    with pytest.raises(KeyError, match="use_depth"):
        run(make_step(calib), {MASK: rollout_obs(frame)[MASK]})
    with pytest.raises(KeyError, match="annotate"):
        run(make_step(calib), {DEPTH: rollout_obs(frame)[DEPTH]})


def test_bad_masks(calib, frame):
    obs = rollout_obs(frame)
    with pytest.raises(ValueError, match="colour image's size"):
        run(make_step(calib), {DEPTH: obs[DEPTH], MASK: torch.zeros(1, 3, 96, 128)})
    with pytest.raises(TypeError, match="dtype"):
        run(make_step(calib), {DEPTH: obs[DEPTH], MASK: obs[MASK].to(torch.int32)})


def test_empty_and_full_masks(calib, frame):
    obs = rollout_obs(frame)
    empty = run(
        make_step(calib), {DEPTH: obs[DEPTH], MASK: torch.zeros_like(obs[MASK])}
    )[OBS_ATTENTION_FIELDS]
    assert torch.equal(empty[0], torch.tensor([[0.0, 0.0, 1.0]]).expand(256, 3))
    full = run(make_step(calib), {DEPTH: obs[DEPTH], MASK: torch.ones(1, 1, 120, 160, dtype=torch.bool)})
    fields = full[OBS_ATTENTION_FIELDS][0]
    assert torch.isfinite(fields).all()
    # every cube point is seen by the colour camera
    assert (fields[:, 0] == 1).all() and (fields[:, 2] == 0).all()
    assert 0 < fields[:, 1].max() <= 1


def test_all_invalid_depth_and_empty_crop(calib, frame):
    obs = rollout_obs(frame)
    step = make_step(calib)
    blank = {DEPTH: torch.zeros_like(obs[DEPTH]), MASK: obs[MASK]}
    with pytest.raises(EmptyPointCloudError, match="no valid depth pixel"):
        run(step, {k: v.unsqueeze(1) for k, v in blank.items()}, action=torch.zeros(1, 16, 6))
    with pytest.raises(EmptyPointCloudError, match="no valid depth pixel"):
        run(step, blank)  # rollout, but no previous frame to fall back on
    good = run(step, obs)
    held = run(step, blank)  # rollout: the previous frame is reused and counted
    assert torch.equal(held[OBS_POINT_CLOUD], good[OBS_POINT_CLOUD])
    assert torch.equal(held[OBS_ATTENTION_FIELDS], good[OBS_ATTENTION_FIELDS])
    assert step.empty_frames == 1
    far_box = make_step(calib, workspace_min=[2.0, 2.0, 2.0], workspace_max=[3.0, 3.0, 3.0])
    with pytest.raises(EmptyPointCloudError, match="none inside the workspace box"):
        run(far_box, {k: v.unsqueeze(1) for k, v in obs.items()}, action=torch.zeros(1, 16, 6))


def test_few_points_are_repeated_not_zero_padded(calib, frame):
    obs = rollout_obs(frame)
    step = make_step(calib, num_points=4096)
    points = run(step, obs)[OBS_POINT_CLOUD][0]
    assert points.shape == (4096, 3)
    assert not (points == 0).all(dim=-1).any()
    assert len(torch.unique(points, dim=0)) < 4096


def test_target_points_reserve_samples_on_the_target(calib, frame):
    obs = rollout_obs(frame)
    plain = run(make_step(calib), obs)[OBS_ATTENTION_FIELDS][0, :, 0].sum()
    reserved = run(make_step(calib, target_points=0.5), obs)[OBS_ATTENTION_FIELDS][0, :, 0].sum()
    assert reserved >= 128 and reserved > plain


def test_dp3_step_has_no_fields_and_needs_no_mask(calib, frame):
    out = run(make_step(calib, use_mask=False), {DEPTH: rollout_obs(frame)[DEPTH]})
    assert OBS_ATTENTION_FIELDS not in out and out[OBS_POINT_CLOUD].shape == (1, 256, 3)


def test_cache_returns_identical_output_in_training_and_stays_empty_at_rollout(calib, frame):
    step = make_step(calib, cache_frames=8)
    obs = {k: v.unsqueeze(1) for k, v in rollout_obs(frame).items()}
    action = torch.zeros(1, 16, 6)
    first = run(step, {k: v.clone() for k, v in obs.items()}, action=action)
    assert len(step._cache) == 1
    second = run(step, {k: v.clone() for k, v in obs.items()}, action=action)
    assert len(step._cache) == 1
    assert torch.equal(first[OBS_POINT_CLOUD], second[OBS_POINT_CLOUD])
    at_rollout = run(step, rollout_obs(frame))  # live frames never repeat: nothing is cached
    assert len(step._cache) == 1
    assert torch.equal(at_rollout[OBS_POINT_CLOUD][0], first[OBS_POINT_CLOUD][0, 0])


def test_calibration_camera_must_match(calib):
    with pytest.raises(ValueError, match="camera"):
        make_step(calib, camera="wrist")


def test_step_round_trips_through_a_saved_pipeline(calib, frame, tmp_path):
    step = make_step(calib)
    PolicyProcessorPipeline(steps=[step], name="policy_preprocessor").save_pretrained(tmp_path)
    loaded = PolicyProcessorPipeline.from_pretrained(tmp_path, config_filename="policy_preprocessor.json")
    obs = rollout_obs(frame)
    a = run(step, {k: v.clone() for k, v in obs.items()})
    b = run(loaded.steps[0], {k: v.clone() for k, v in obs.items()})
    assert torch.equal(a[OBS_POINT_CLOUD], b[OBS_POINT_CLOUD])
    assert torch.equal(a[OBS_ATTENTION_FIELDS], b[OBS_ATTENTION_FIELDS])


def segmentation_step(**kwargs):
    from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3SegmentationProcessorStep

    return AttentionDP3SegmentationProcessorStep(**{"camera": "front", **kwargs})


def rgb_obs(frame, batch=1):
    rgb = torch.from_numpy(frame["rgb"]).permute(2, 0, 1).float() / 255
    return {"observation.images.front": rgb.expand(batch, -1, -1, -1).clone()}


def test_observation_mask_source_passes_the_mask_through(frame):
    obs = {**rgb_obs(frame), MASK: rollout_obs(frame)[MASK]}
    assert run(segmentation_step(), dict(obs))[MASK] is obs[MASK]


def test_hsv_mask_source_segments_the_target(frame):
    step = segmentation_step(mask_source="hsv", segmenter={"hue": [285, 315], "saturation": [0.3, 1.0]})
    mask = run(step, rgb_obs(frame))[MASK]
    truth = torch.from_numpy(frame["mask"][..., 0] > 0)
    assert mask.shape == (1, 1, 120, 160) and mask.dtype == torch.bool
    iou = (mask[0, 0] & truth).sum() / (mask[0, 0] | truth).sum()
    assert iou > 0.9


def test_segmentation_runs_only_on_the_ticks_the_policy_consumes(frame):
    step = segmentation_step(mask_source="none", n_obs_steps=2, n_action_steps=8)
    calls = []
    original = step._segmenter.segment
    step._segmenter.segment = lambda *a, **k: calls.append(1) or original(*a, **k)
    ticks = []
    for tick in range(17):
        before = len(calls)
        run(step, rgb_obs(frame))
        if len(calls) > before:
            ticks.append(tick)
    # chunks are sampled on ticks 0, 8, 16 from the frames of ticks (0, 0), (7, 8), (15, 16)
    assert ticks == [0, 7, 8, 15, 16]
    step.reset()
    run(step, rgb_obs(frame))
    assert len(calls) == 6


def test_a_new_episode_resets_the_segmenter(frame):
    """The step's reset (a new episode) resets its segmenter, so a tracking one detects again."""
    step = segmentation_step(mask_source="none")
    resets = []
    step._segmenter.reset = lambda: resets.append(1)
    run(step, rgb_obs(frame))
    step.reset()
    assert resets == [1]


def test_segmentation_follows_the_policys_cadence_not_the_saved_one(frame):
    """A rollout with --policy.n_action_steps=4 on a checkpoint saved with 8: the policy says which ticks it
    reads, so the step segments those (chunks at 0, 4, 8, 12 from ticks (0, 0), (3, 4), (7, 8), (11, 12)).
    Under real-time chunking every call is read, and its ticks advance by the inference delay."""
    from lerobot_attention_dp3 import AttentionDP3Policy
    from tests.test_modeling import batch, config

    step = segmentation_step(mask_source="none", n_obs_steps=2, n_action_steps=8)
    policy = AttentionDP3Policy(config(n_obs_steps=2, n_action_steps=4))
    policy.eval()
    calls = []
    original = step._segmenter.segment
    step._segmenter.segment = lambda *a, **k: calls.append(1) or original(*a, **k)
    frames = {k: v[:, 0] for k, v in batch(b=1, t=1).items() if k != "action"}
    ticks = []
    for tick in range(13):
        before = len(calls)
        run(step, rgb_obs(frame))
        policy.select_action(frames)
        if len(calls) > before:
            ticks.append(tick)
    assert ticks == [0, 3, 4, 7, 8, 11, 12]
    step.reset()
    policy.reset()
    for _ in range(3):
        run(step, rgb_obs(frame))
        policy.predict_action_chunk(frames, inference_delay=3, prev_chunk_left_over=None)
    assert len(calls) == 7 + 3
    assert step._tick == 1 + 3 + 3  # the first call came before the policy said anything


def test_none_mask_source_gives_all_background_fields(calib, frame):
    masks = run(
        segmentation_step(mask_source="none"), {**rgb_obs(frame), **{DEPTH: rollout_obs(frame)[DEPTH]}}
    )
    fields = run(make_step(calib), masks)[OBS_ATTENTION_FIELDS][0]
    assert torch.equal(fields, torch.tensor([[0.0, 0.0, 1.0]]).expand(256, 3))


def test_segmenter_needs_a_prompt_or_task(frame, tmp_path):
    from tests.tiny_segmenters import save_tiny_grounded_sam2

    detector, sam = save_tiny_grounded_sam2(tmp_path)
    step = segmentation_step(
        mask_source="grounded_sam2", segmenter={"detector": str(detector), "sam": str(sam)}
    )
    with pytest.raises(ValueError, match="prompt"):
        run(step, rgb_obs(frame))
    transition = {
        TransitionKey.OBSERVATION: rgb_obs(frame),
        TransitionKey.ACTION: None,
        TransitionKey.COMPLEMENTARY_DATA: {"task": ["pick up the magenta cube"]},
    }
    mask = step(transition)[TransitionKey.OBSERVATION][MASK]
    assert mask.shape == (1, 1, 120, 160) and mask.dtype == torch.bool


def test_unknown_mask_source_is_rejected():
    with pytest.raises(ValueError, match="mask_source"):
        segmentation_step(mask_source="magic")


def test_rollout_depth_in_another_cameras_unit_is_refused_on_the_first_frame(calib, frame):
    obs = rollout_obs(frame)
    as_d405 = (obs[DEPTH].to(torch.int32) * 10).clamp(max=65535).to(torch.uint16)  # 0.1 mm read as 1 mm
    with pytest.raises(ValueError, match=r"median depth is .* depth.unit_m=0.001"):
        run(make_step(calib), {DEPTH: as_d405, MASK: obs[MASK]})
    as_tenth = (obs[DEPTH].to(torch.int32) // 10).to(torch.uint16)
    with pytest.raises(ValueError, match="another camera model's"):
        run(make_step(calib), {DEPTH: as_tenth, MASK: obs[MASK]})
    run(make_step(calib), obs)  # the right unit passes


def with_channel(observation, channel):
    return {
        TransitionKey.OBSERVATION: observation,
        TransitionKey.ACTION: None,
        TransitionKey.COMPLEMENTARY_DATA: {SAFETY_CHANNEL_KEY: channel},
    }


def test_empty_clouds_reuse_the_last_points_for_a_bounded_time_then_hold(calib, frame):
    obs = rollout_obs(frame)
    blank = {DEPTH: torch.zeros_like(obs[DEPTH]), MASK: obs[MASK]}
    step = make_step(calib, fault_reuse_s=0.1, fps=30.0)  # 3 ticks
    good = run(step, obs)
    for _ in range(3):
        assert torch.equal(run(step, blank)[OBS_POINT_CLOUD], good[OBS_POINT_CLOUD])
    with pytest.raises(EmptyPointCloudError, match=r"point cloud has failed for 0.13 s .* no safety steps"):
        run(step, blank)  # no guard in this pipeline: nothing can hold the arm

    step = make_step(calib, fault_reuse_s=0.1, fps=30.0)
    step(with_channel(obs, SafetyChannel()))
    reasons, holding = [], []
    for _ in range(5):
        channel = SafetyChannel()  # the guard gives every tick a fresh hold reason
        out = step(with_channel(blank, channel))
        assert SAFETY_CHANNEL_KEY not in out[TransitionKey.COMPLEMENTARY_DATA]  # never reaches the batch
        assert torch.equal(out[TransitionKey.OBSERVATION][OBS_POINT_CLOUD], good[OBS_POINT_CLOUD])
        reasons.append(channel.hold_reason)
        holding.append(chunk_schedule("front").holding)  # what the policy reads after the step
    assert reasons[:3] == [None] * 3
    assert all("point cloud has failed" in r and "workspace_min/max" in r for r in reasons[3:])
    assert holding == [False] * 3 + [True] * 2
    channel = SafetyChannel()
    step(with_channel(obs, channel))  # recovered: the arm goes on
    assert channel.hold_reason is None and step.cloud_fault.held == 2 and step.cloud_fault.reused == 3
    assert not chunk_schedule("front").holding


class ScriptedSegmenter(Segmenter):
    """Finds the target (a fixed square), finds nothing, or raises, as ``mode`` says."""

    kind = "scripted"
    mode = "found"

    def _segment(self, frames, prompts, given_masks):
        if self.mode == "error":
            raise RuntimeError("CUDA out of memory (simulated)")
        masks = np.zeros(frames.shape[:3], dtype=bool)
        if self.mode == "found":
            masks[:, 10:20, 10:20] = True
        return masks


def scripted_step(**kwargs):
    step = segmentation_step(mask_source="none", n_obs_steps=1, n_action_steps=1, fps=30.0, **kwargs)
    step._segmenter = ScriptedSegmenter()  # n_action_steps=1: every tick is segmented
    return step


@pytest.mark.parametrize("fault", ["nothing_found", "error"])
def test_segmentation_faults_reuse_the_last_good_mask_then_hold(frame, fault):
    step = scripted_step(fault_reuse_s=0.1)  # 3 ticks
    good = step(with_channel(rgb_obs(frame), SafetyChannel()))[TransitionKey.OBSERVATION][MASK]
    assert good.any()
    step._segmenter.mode = {"nothing_found": "nothing", "error": "error"}[fault]
    reasons = []
    for _ in range(5):
        channel = SafetyChannel()
        mask = step(with_channel(rgb_obs(frame), channel))[TransitionKey.OBSERVATION][MASK]
        if fault == "error" or len(reasons) < 3:
            assert torch.equal(mask, good)  # an error never becomes an empty mask
        else:
            assert not mask.any()  # nothing found, past the bound: the segmenter's answer (the arm holds)
        reasons.append(channel.hold_reason)
    assert reasons[:3] == [None] * 3
    assert all(r.startswith("the target mask has failed for") for r in reasons[3:])
    expected = "CUDA out of memory" if fault == "error" else "no target found in 1 of 1 images"
    assert expected in reasons[3]
    step._segmenter.mode = "found"
    channel = SafetyChannel()
    step(with_channel(rgb_obs(frame), channel))
    assert channel.hold_reason is None and not step.mask_fault.failing
    assert (step.failures, step.errors) == ((5, 0) if fault == "nothing_found" else (0, 5))


def test_observation_masks_take_the_fault_path_when_safety_steps_can_hold(frame):
    """An empty mask that comes with the observation (an external segmenter, the simulator's
    segmenter-like masks) is a missed mask: with a safety channel the last good one stands in for
    fault_reuse_s, on the ticks the policy consumes, then the arm holds; without one it passes."""
    step = segmentation_step(n_obs_steps=1, n_action_steps=2, fps=10.0, fault_reuse_s=0.2)  # 2 ticks
    good = rollout_obs(frame)[MASK]
    empty = torch.zeros_like(good)
    masks, reasons = [], []
    for tick, mask in enumerate([good, empty, empty, empty, empty, empty, empty, good]):
        channel = SafetyChannel()
        out = step(with_channel({**rgb_obs(frame), MASK: mask}, channel))[TransitionKey.OBSERVATION][MASK]
        masks.append("good" if torch.equal(out, good) else "empty" if not out.any() else "other")
        reasons.append(channel.hold_reason)
        if tick == 0:
            assert out.dtype == good.dtype and out.shape == good.shape
    # Consumed ticks 0, 2, 4, ... read the mask (and every tick while it fails); the fault starts at tick
    # 2, the good mask stands in on ticks 2-3, the arm holds from tick 4 until the mask returns on tick 7.
    assert masks == ["good", "good", "good", "good", "empty", "empty", "empty", "good"]
    assert reasons[:4] == [None] * 4 and reasons[7] is None
    assert all(r.startswith("the target mask has failed for") for r in reasons[4:7])
    assert (step.mask_fault.reused, step.mask_fault.held, step.mask_fault.faults) == (2, 3, 1)
    step.reset()
    assert not run(step, {**rgb_obs(frame), MASK: empty})[MASK].any()  # no safety steps: as it came


def test_a_reused_mask_is_lifted_only_where_the_target_was(calib, scene):
    """A mask reused after a miss shows the target where it was in the image; an object that has moved in
    front of it since (the gripper) must not become the target. On the tick whose mask was missed, a
    cube 17 cm in front of the target covers part of it in the image."""
    eye, target = calib.T_base_color[:3, 3], scene.centres[0]
    blocker = eye + 0.7 * (target - eye) + np.array([0.0, 0.015, 0.0])  # covering part of it
    covered = Scene(np.vstack([scene.centres, blocker]), np.vstack([scene.colours, [[40, 90, 200]]]))
    before, after = rollout_obs(render(scene, calib)), rollout_obs(render(covered, calib))
    after[MASK] = torch.zeros_like(after[MASK])  # the segmenter missed the target on this tick

    segment = segmentation_step(n_obs_steps=1, n_action_steps=1, fps=10.0, fault_reuse_s=1.0)
    lift = make_step(calib, fps=10.0)
    fields = []
    for observation in (before, after):
        out = lift(segment(with_channel({**rgb_obs(render(scene, calib)), **observation}, SafetyChannel())))
        assert MASK_REUSED_KEY not in out[TransitionKey.COMPLEMENTARY_DATA]  # never reaches the batch
        fields.append(out[TransitionKey.OBSERVATION][OBS_ATTENTION_FIELDS][0])
        points = out[TransitionKey.OBSERVATION][OBS_POINT_CLOUD][0]
    assert segment.mask_fault.reused == 1

    # The same depth with the old mask lifted in the image only, as before this rule: the blocker's points
    # fall inside the old mask and would be the target.
    image_only = run(make_step(calib), {DEPTH: after[DEPTH], MASK: before[MASK]})
    assert torch.equal(image_only[OBS_POINT_CLOUD][0], points)  # the same sampled cloud
    on_blocker = cube_distance(points, blocker) < 0.004
    on_target = cube_distance(points, target) < 0.004
    assert on_blocker.sum() >= 20 and on_target.sum() >= 5
    assert (image_only[OBS_ATTENTION_FIELDS][0][on_blocker, 0] == 1).sum() >= 10
    # Lifted where the target was: the blocker is background, what is seen of the target stays target.
    assert (fields[1][on_blocker] == torch.tensor([0.0, 0.0, 1.0])).all()
    lifted = fields[1][:, 0] == 1
    assert lifted.any() and (lifted <= on_target).all()
    assert torch.equal(fields[1][on_target], image_only[OBS_ATTENTION_FIELDS][0][on_target])


def test_near_points_hand_values():
    points = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.013], [0.2, 0.0, 0.0]])
    reference = torch.tensor([[0.0, 0.0, 0.002], [0.2, 0.006, 0.007]])  # 2, 11 and 9.2 mm away
    assert geometry.near_points(points, reference, 0.01).tolist() == [True, False, True]
    assert not geometry.near_points(points, reference[:0], 0.01).any()


def test_segmentation_errors_raise_where_nothing_can_hold(frame):
    step = scripted_step(fault_reuse_s=0.0)
    step._segmenter.mode = "error"
    with pytest.raises(SegmentationError, match="no earlier good mask"):
        run(step, rgb_obs(frame))  # the first tick: nothing to reuse
    assert step.mask_fault.reused == 0  # nothing stood in for the failed mask
    step._segmenter.mode = "found"
    run(step, rgb_obs(frame))
    step._segmenter.mode = "error"
    with pytest.raises(SegmentationError, match="no safety steps to hold the arm"):
        run(step, rgb_obs(frame))
    with pytest.raises(SegmentationError, match="CUDA out of memory"):  # training never reuses a mask
        run(step, {k: v.unsqueeze(1) for k, v in rgb_obs(frame).items()}, action=torch.zeros(1, 16, 6))
    step._segmenter.mode = "nothing"
    assert not run(step, rgb_obs(frame))[MASK].any()  # nothing found, no guard: the empty mask


def test_fault_counters_reach_the_rerun_view_only_when_one_is_open(frame, monkeypatch):
    import rerun as rr

    logged = {}
    monkeypatch.setattr(rr, "log", lambda path, value: logged.__setitem__(path, value))
    step = scripted_step(fault_reuse_s=0.1)
    run(step, rgb_obs(frame))
    assert logged == {}  # no recording open (lerobot-rollout without --display_data)
    monkeypatch.setattr(rr, "get_data_recording", lambda *a, **k: object())
    step._segmenter.mode = "nothing"
    for _ in range(5):
        step(with_channel(rgb_obs(frame), SafetyChannel()))
    assert set(logged) == {f"attention_dp3/target_mask/{k}" for k in ("failing", "reused", "held", "faults")}
    assert isinstance(logged["attention_dp3/target_mask/held"], rr.Scalars)
    assert (step.mask_fault.reused, step.mask_fault.held, step.mask_fault.faults) == (3, 2, 1)


def test_training_masks_changed_by_image_transforms_are_refused(calib, frame):
    from lerobot.transforms import ImageTransforms, ImageTransformsConfig

    obs = {k: v.unsqueeze(1) for k, v in rollout_obs(frame).items()}  # (B, T, ...) as in training
    action = torch.zeros(1, 16, 6)
    run(make_step(calib), obs, action=action)  # a stored mask is binary: accepted
    brighter = {DEPTH: obs[DEPTH], MASK: obs[MASK] * 0.8}  # ColorJitter(brightness=0.8) on the mask
    with pytest.raises(ValueError, match=r"not binary in 1 of 1 frames .*image_transforms.enable=false"):
        run(make_step(calib), brighter, action=action)
    # LeRobot's own transforms, all enabled, applied to the mask as lerobot-train applies them
    config = ImageTransformsConfig(enable=True, max_num_transforms=6)
    config.tfs = {k: v for k, v in config.tfs.items() if k in ("brightness", "contrast")}
    torch.manual_seed(0)
    mask3 = obs[MASK][:, 0].expand(-1, 3, -1, -1)
    jittered = torch.stack([ImageTransforms(config)(mask3[0]) for _ in range(8)])[:, None]
    with pytest.raises(ValueError, match="not binary"):
        run(make_step(calib), {DEPTH: obs[DEPTH].expand(8, -1, -1, -1, -1), MASK: jittered}, action=action)


def test_a_rollout_without_the_mask_names_the_configure_command(calib, frame):
    """A checkpoint trained on annotated masks (mask_source=observation) on an arm that sends none: the
    first tick stops before any action, naming the command that gives it a segmenter."""
    obs = rollout_obs(frame)
    del obs[MASK]
    with pytest.raises(KeyError, match="attention-dp3-configure --checkpoint <folder or Hub repo id>"):
        run(make_step(calib), obs)
    with pytest.raises(KeyError, match="Annotate the dataset"):  # in training the fix is the dataset
        run(make_step(calib), {DEPTH: obs[DEPTH]}, action=torch.zeros(1, 6))
