"""The rerun view: .rrd files written headless for synthetic frames, read back and checked."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("rerun")
from rerun.experimental import RrdReader

from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config
from lerobot_attention_dp3.perception.geometry import FIELD_NAMES
from lerobot_attention_dp3.processor_attention_dp3 import (
    make_attention_dp3_pre_post_processors,
    make_dp3_pre_post_processors,
)
from lerobot_attention_dp3.tools.synthetic import STATE_NAMES, Scene, make_calibration, render
from lerobot_attention_dp3.tools.viz import PolicyView, ee_position_dims, main, open_recording

REPO_ID = "local/synthetic_rgbd"
WORKSPACE_MIN = [0.0, -0.3, 0.002]
WORKSPACE_MAX = [0.45, 0.3, 0.3]
NUM_POINTS = 64
STATIC = ["/world", "/world/base", "/world/workspace", "/world/camera", "/world/camera/color",
          "/world/camera/depth"]
IMAGES = ["/world/camera/color/rgb", "/world/camera/color/mask", "/world/camera/depth/image"]


def read_rrd(path: Path, timeline: str = "frame") -> dict[str, list[dict]]:
    """Entity path -> its logged rows, each ``{column name: value}``; ``t`` holds the time on ``timeline``
    (None for static rows)."""
    reader = RrdReader(path)
    assert len(reader.recordings()) == 1
    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in reader.store().stream():
        table = chunk.to_record_batch().to_pydict()
        for i in range(chunk.num_rows):
            row = {name: values[i] for name, values in table.items() if name != "rerun.controls.RowId"}
            row["t"] = row.get(timeline)
            rows[chunk.entity_path].append(row)
    return rows


def by_frame(rows: list[dict], column: str) -> dict[int, object]:
    return {row["t"]: row[column] for row in rows if row.get(column) is not None}


@pytest.fixture(scope="module")
def dataset(synthetic_dataset):
    from lerobot.datasets import LeRobotDataset

    return LeRobotDataset(REPO_ID, root=synthetic_dataset)


@pytest.fixture(scope="module")
def checkpoint(synthetic_dataset, dataset, tmp_path_factory) -> Path:
    """An untrained tiny attention_dp3 checkpoint laid out as lerobot-train writes it."""
    from lerobot.configs.types import FeatureType
    from lerobot.utils.feature_utils import dataset_to_policy_features

    config = AttentionDP3Config(
        calibration_file=str(synthetic_dataset / "calibration.json"), workspace_min=WORKSPACE_MIN,
        workspace_max=WORKSPACE_MAX, num_points=NUM_POINTS, unet_preset="tiny", device="cpu",
    )
    features = dataset_to_policy_features(dataset.meta.features)
    config.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    config.input_features = {k: f for k, f in features.items() if k not in config.output_features}
    out = tmp_path_factory.mktemp("viz_checkpoint")
    AttentionDP3Policy(config).save_pretrained(out)
    for pipeline in make_attention_dp3_pre_post_processors(config, dataset.meta.stats):
        pipeline.save_pretrained(out)
    return out


def test_cli_with_checkpoint_logs_what_the_policy_sees(synthetic_dataset, dataset, checkpoint, tmp_path):
    output = tmp_path / "view.rrd"
    main([
        "--dataset-repo-id", REPO_ID, "--dataset-root", str(synthetic_dataset), "--episode", "1",
        "--frames", "0:5", "--checkpoint", str(checkpoint), "--device", "cpu", "--output", str(output),
    ])
    assert output.is_file() and output.stat().st_size > 50_000
    rows = read_rrd(output)
    for path in STATIC:
        assert path in rows and all(row["t"] is None for row in rows[path]), path
    for path in IMAGES:
        assert sorted(r["t"] for r in rows[path]) == list(range(5)), path
    pinhole = by_frame(rows["/world/camera/color"], "Pinhole:resolution")
    assert np.allclose(pinhole[None], [160, 120])
    assert np.allclose(by_frame(rows["/world/camera/depth/image"], "DepthImage:meter")[0], 1000.0)

    for name in FIELD_NAMES:
        points = by_frame(rows[f"/world/points/{name}"], "Points3D:positions")
        values = by_frame(rows[f"/world/points/{name}"], name)
        assert sorted(points) == list(range(5))
        for frame in range(5):
            xyz = np.asarray(points[frame])
            assert xyz.shape == (NUM_POINTS, 3) and len(values[frame]) == NUM_POINTS
            # Base frame metres inside the crop box: the view shows the cloud unnormalised.
            assert np.all(xyz >= np.array(WORKSPACE_MIN) - 1e-5)
            assert np.all(xyz <= np.array(WORKSPACE_MAX) + 1e-5)
            assert np.all((np.asarray(values[frame]) >= 0) & (np.asarray(values[frame]) <= 1))
    targetness = np.asarray(by_frame(rows["/world/points/targetness"], "targetness")[0])
    background = np.asarray(by_frame(rows["/world/points/backgroundness"], "backgroundness")[0])
    assert 0 < targetness.sum() < NUM_POINTS and np.allclose(targetness + background, 1.0)

    # n_action_steps = 8 > 5 frames: one policy call at frame 0, its 8 actions at frames 0..7, in robot
    # units. The postprocessor ran: DP3 clips normalised samples to the action range, and the rollout
    # safety step then limits them to the range widened by its margin, approached from the measured state
    # (the synthetic expert starts outside the action range) at its maximum change per tick.
    stats, state = dataset.meta.stats["action"], dataset.meta.stats["observation.state"]
    for i, name in enumerate(STATE_NAMES):
        predicted = rows[f"/action/{name}/predicted"]
        assert sorted(r["t"] for r in predicted) == list(range(8)), name
        values = np.array([r["Scalars:scalars"] for r in predicted]).ravel()
        margin = 0.05 * (stats["max"][i] - stats["min"][i]) + 1e-5
        low, high = (
            min(stats["min"][i] - margin, state["min"][i]), max(stats["max"][i] + margin, state["max"][i])
        )
        assert np.all(values >= low) and np.all(values <= high), name
        assert sorted(r["t"] for r in rows[f"/action/{name}/dataset"]) == list(range(5)), name
    strips = by_frame(rows["/world/action_chunk"], "LineStrips3D:strips")
    assert list(strips) == [0] and np.asarray(strips[0][0]).shape == (8, 3)
    waypoints = by_frame(rows["/world/action_chunk/waypoints"], "Points3D:positions")
    assert np.asarray(waypoints[0]).shape == (8, 3)


def test_cli_without_checkpoint_needs_calibration_and_box(synthetic_dataset, tmp_path):
    output = tmp_path / "view.rrd"
    base = ["--dataset-repo-id", REPO_ID, "--dataset-root", str(synthetic_dataset), "--output", str(output)]
    with pytest.raises(SystemExit, match="--calibration-file"):
        main(base)
    main([
        *base,
        "--frames", "3:5", "--calibration-file", str(synthetic_dataset / "calibration.json"),
        "--num-points", "128",
        "--workspace-min", *map(str, WORKSPACE_MIN), "--workspace-max", *map(str, WORKSPACE_MAX),
    ])
    rows = read_rrd(output)
    points = by_frame(rows["/world/points/saliency"], "Points3D:positions")
    assert sorted(points) == [3, 4] and all(len(p) == 128 for p in points.values())
    assert not any(path.endswith("/predicted") for path in rows) and "/world/action_chunk" not in rows
    assert sorted(r["t"] for r in rows["/action/ee_z/dataset"]) == [3, 4]


def test_rollout_logging_with_raw_frames_and_a_dp3_preprocessor(tmp_path):
    """The per-call rollout API: raw uint16 depth and uint8 RGB as a robot delivers them, no fields."""
    from lerobot.configs.types import FeatureType, PolicyFeature

    calib = make_calibration()
    config = DP3Config(
        calibration=calib.to_dict(), workspace_min=WORKSPACE_MIN, workspace_max=WORKSPACE_MAX,
        num_points=NUM_POINTS, device="cpu",
    )
    config.input_features = {"observation.state": PolicyFeature(FeatureType.STATE, (6,))}
    config.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    preprocessor, _ = make_dp3_pre_post_processors(config)
    output = tmp_path / "rollout.rrd"
    view = PolicyView.from_preprocessor(
        preprocessor, open_recording(output), action_names=[f"joint_{i}" for i in range(6)], timeline="step"
    )
    frame = render(Scene.sample(np.random.default_rng(3), 2), calib)
    depth = torch.from_numpy(frame["depth"][..., 0].astype(np.int32)).to(torch.uint16)  # (h, w) raw mm
    for tick in (0, 8):
        batch = preprocessor({"observation.images.front_depth": depth[None, None],
                              "observation.state": torch.zeros(1, 6)})
        view.log_step(tick, batch, rgb=frame["rgb"], mask=frame["mask"], depth=frame["depth"],
                      action_chunk=torch.zeros(1, 8, 6))
    view.close()
    rows = read_rrd(output, timeline="step")
    cloud = rows["/world/points/cloud"]
    assert [r["t"] for r in cloud] == [0, 8]
    assert all(len(r["Points3D:positions"]) == NUM_POINTS for r in cloud)
    assert not any(f"/world/points/{name}" in rows for name in FIELD_NAMES)
    meter = by_frame(rows["/world/camera/depth/image"], "DepthImage:meter")
    assert np.allclose(meter[0], 1 / calib.depth_unit_m)
    assert sorted(by_frame(rows["/world/camera/color/mask"], "SegmentationImage:buffer")) == [0, 8]
    # Joint-space actions: time series only (chunks at steps 0 and 8 tile 0..15), no 3D strip.
    assert sorted(r["t"] for r in rows["/action/joint_0/predicted"]) == list(range(16))
    assert "/world/action_chunk" not in rows


def test_ee_position_dims_and_recording_needs_a_sink():
    assert ee_position_dims(STATE_NAMES) == (0, 1, 2)
    assert ee_position_dims(["gripper", "EE.Z.pos", "ee.x.pos", "ee.y.pos"]) == (2, 3, 1)
    assert ee_position_dims(["shoulder_pan.pos", "elbow_flex.pos", "gripper.pos"]) is None
    with pytest.raises(ValueError, match="output"):
        open_recording()
