"""Point-cloud datasets: the conversion equals the online step, training reads them, mismatches are caught."""

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.processor import TransitionKey

from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy
from lerobot_attention_dp3.configuration_attention_dp3 import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.convert import POINTS_META, convert_to_points
from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3ObservationProcessorStep

BOX = dict(workspace_min=[0.0, -0.3, 0.002], workspace_max=[0.45, 0.3, 0.3])


def step_for(calibration_file, **kwargs):
    return AttentionDP3ObservationProcessorStep(
        camera="front", calibration_file=str(calibration_file), num_points=128, cache_frames=0, **BOX, **kwargs
    )


@pytest.fixture(scope="module")
def converted(synthetic_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("points") / "synthetic_points"
    return convert_to_points("local/synthetic_rgbd", synthetic_dataset, out, step_for(synthetic_dataset / "calibration.json"))


def test_converted_points_equal_the_online_step(synthetic_dataset, converted):
    points = LeRobotDataset("local/synthetic_rgbd_points", root=converted)
    source = LeRobotDataset("local/synthetic_rgbd", root=synthetic_dataset)
    assert points.num_frames == source.num_frames and points.meta.total_episodes == source.meta.total_episodes
    assert not points.meta.camera_keys  # no images left to decode
    step = step_for(synthetic_dataset / "calibration.json")
    for index in (0, 17):
        item = source[index]
        raw = {step.depth_key: item[step.depth_key][None].round().to(torch.int32).to(torch.uint16),
               step.mask_key: item[step.mask_key][None]}
        online = step({TransitionKey.OBSERVATION: raw, TransitionKey.ACTION: None})[TransitionKey.OBSERVATION]
        assert torch.equal(points[index][OBS_POINT_CLOUD], online[OBS_POINT_CLOUD][0])
        assert torch.equal(points[index][OBS_ATTENTION_FIELDS], online[OBS_ATTENTION_FIELDS][0])
        assert torch.equal(points[index]["action"], item["action"])
    settings = json.loads((converted / POINTS_META).read_text())
    assert settings["num_points"] == 128 and settings["workspace_min"] == BOX["workspace_min"]


def test_point_dataset_keeps_points_away_from_the_normalizer(converted):
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    meta = LeRobotDatasetMetadata("local/synthetic_rgbd_points", root=converted)
    cfg = AttentionDP3Config(calibration_file=str(converted / "calibration.json"), num_points=128,
                             unet_preset="tiny", device="cpu", **BOX)
    policy = make_policy(cfg, ds_meta=meta)
    assert cfg.precomputed_points and OBS_POINT_CLOUD not in cfg.input_features
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    item = LeRobotDataset("local/synthetic_rgbd_points", root=converted)[3]
    two_frames = {k: v[None, None].expand(1, 2, *v.shape) for k, v in item.items() if k.startswith("observation.")}
    batch = pre(two_frames | {"action": item["action"][None, None].expand(1, 16, -1)})
    assert torch.equal(batch[OBS_POINT_CLOUD][0, 0], item[OBS_POINT_CLOUD])  # untouched by the normalizer
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


def test_mismatched_settings_are_refused(converted):
    from lerobot.datasets import LeRobotDatasetMetadata
    from lerobot.policies.factory import make_policy

    meta = LeRobotDatasetMetadata("local/synthetic_rgbd_points", root=converted)
    calib = str(converted / "calibration.json")
    with pytest.raises(ValueError, match="num_points"):
        make_policy(AttentionDP3Config(calibration_file=calib, num_points=256, unet_preset="tiny", device="cpu", **BOX),
                    ds_meta=meta)
    wider = dict(BOX, workspace_max=[0.5, 0.3, 0.3])
    with pytest.raises(ValueError, match="workspace_max"):
        make_policy(AttentionDP3Config(calibration_file=calib, num_points=128, unet_preset="tiny", device="cpu", **wider),
                    ds_meta=meta)


@pytest.mark.slow
def test_lerobot_train_on_points_and_the_checkpoint_runs_on_raw_depth(synthetic_dataset, converted, tmp_path):
    out = tmp_path / "run"
    subprocess.run([
        str(Path(sys.executable).with_name("lerobot-train")), "--policy.type=attention_dp3",
        f"--policy.calibration_file={converted / 'calibration.json'}", "--policy.num_points=128",
        "--policy.workspace_min=[0.0,-0.3,0.002]", "--policy.workspace_max=[0.45,0.3,0.3]", "--policy.unet_preset=tiny",
        "--policy.push_to_hub=false", "--policy.device=cpu", "--dataset.repo_id=local/synthetic_rgbd_points",
        f"--dataset.root={converted}", f"--output_dir={out}", "--steps=2", "--batch_size=4", "--num_workers=0",
        "--save_freq=2",
    ], check=True, capture_output=True)
    checkpoint = out / "checkpoints" / "last" / "pretrained_model"
    from lerobot.policies.factory import make_pre_post_processors

    policy = AttentionDP3Policy.from_pretrained(checkpoint)
    assert policy.config.precomputed_points
    pre, post = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    item = LeRobotDataset("local/synthetic_rgbd", root=synthetic_dataset)[5]
    obs = {
        "observation.images.front": item["observation.images.front"][None],
        "observation.images.front_depth": item["observation.images.front_depth"][None].round().to(torch.int32).to(torch.uint16),
        "observation.images.front_mask": item["observation.images.front_mask"][None],
        "observation.state": item["observation.state"][None],
    }
    batch = pre(obs)
    expected = LeRobotDataset("local/synthetic_rgbd_points", root=converted)[5][OBS_POINT_CLOUD]
    assert torch.equal(batch[OBS_POINT_CLOUD][0], expected)  # the robot sees what training saw
    action = post(policy.select_action(batch))
    assert action.shape == (1, 6) and torch.isfinite(action).all()
