"""The training point-cloud cache: preprocessed batches identical to decoding every step, no camera image
decoded, a key that follows every setting that changes a frame, the off switch and the cases that fall
back, interrupted builds, DataLoader workers started with spawn, and the shape check of the pass-through."""

from __future__ import annotations

import logging
import os
import pickle
import shutil
import subprocess
import sys

import pytest
import torch
from lerobot.datasets import LeRobotDataset
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_attention_dp3 import AttentionDP3Config, DP3Config, point_cloud_cache
from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.point_cloud_cache import (
    CACHE_ATTRIBUTE,
    cache_key,
)
from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3ObservationProcessorStep

REPO_ID = "local/synthetic_rgbd"
CAMERA_KEYS = ["observation.images.front", "observation.images.front_depth", "observation.images.front_mask"]
# Episode starts and ends (clamped, padded observation frames) and frames in between; 3 x 12 frames.
INDICES = [0, 1, 5, 11, 12, 13, 23, 24, 30, 35]


def config(root, cache_dir, cls=AttentionDP3Config, **overrides):
    kwargs = {
        "calibration_file": str(root / "calibration.json"), "num_points": 64, "unet_preset": "tiny",
        "device": "cpu", "rollout_safety": False, "point_cloud_cache_dir": str(cache_dir), **overrides,
    }
    return cls(**kwargs)


def training_setup(root, cfg, episodes=None):
    """What lerobot-train builds: the dataset with the policy's delta timestamps (reading them prepares
    the cache), the policy (given the dataset's metadata) and the preprocessor."""
    delta = resolve_delta_timestamps(cfg, LeRobotDataset(REPO_ID, root=root).meta)
    dataset = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta, episodes=episodes)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    return dataset, policy, preprocessor


def batch(dataset, indices=INDICES):
    return torch.utils.data.default_collate([dataset[i] for i in indices])


def test_importing_patches_nothing_and_training_installs_the_reader_once(synthetic_dataset):
    """Importing the plugin leaves LeRobot's reader; reading a plugin config's delta indices (lerobot-train,
    right before it creates the dataset) installs the cache reader, over the backport, with one log line."""
    probe = (
        "import logging, sys\n"
        "logging.basicConfig(level=logging.INFO, stream=sys.stdout, format='LOG %(name)s: %(message)s')\n"
        "import lerobot_attention_dp3\n"
        "from lerobot.datasets import lerobot_dataset\n"
        "from lerobot.datasets.factory import resolve_delta_timestamps\n"
        "print(lerobot_dataset.DatasetReader.__name__)\n"
        "meta = lerobot_dataset.LeRobotDataset('local/synthetic_rgbd', root=sys.argv[1]).meta\n"
        "for _ in range(2):\n"
        "    resolve_delta_timestamps(lerobot_attention_dp3.DP3Config(device='cpu'), meta)\n"
        "print(*[c.__name__ for c in lerobot_dataset.DatasetReader.__mro__[:3]])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe, str(synthetic_dataset)], capture_output=True, timeout=300
    )
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    lines = [line for line in proc.stdout.decode().splitlines() if not line.startswith("LOG lerobot.")]
    assert [line.split(":")[0] for line in lines] == [
        "DatasetReader",
        "LOG lerobot_attention_dp3.point_cloud_cache",
        "PointCloudCacheDatasetReader ColumnViewDatasetReader DatasetReader",
    ]
    assert "point_cloud_cache=false" in lines[1] and "#2895" in lines[1]
    assert point_cloud_cache.reader_unavailable() is None


@pytest.mark.parametrize(
    "cls, n_obs_steps, episodes",
    [(AttentionDP3Config, 2, None), (AttentionDP3Config, 1, None), (DP3Config, 2, None),
     (AttentionDP3Config, 2, [0, 2])],
)
def test_cached_batches_equal_decoded_batches(synthetic_dataset, tmp_path, cls, n_obs_steps, episodes):
    decoded, _, pre_decoded = training_setup(
        synthetic_dataset, config(synthetic_dataset, tmp_path, cls, n_obs_steps=n_obs_steps,
                                  point_cloud_cache=False), episodes
    )
    cached, policy, pre_cached = training_setup(
        synthetic_dataset, config(synthetic_dataset, tmp_path, cls, n_obs_steps=n_obs_steps), episodes
    )
    assert getattr(decoded.meta, CACHE_ATTRIBUTE, None) is None
    assert getattr(cached.meta, CACHE_ATTRIBUTE) is not None
    indices = list(range(len(cached)))[:: max(1, len(cached) // 10)]
    raw_decoded, raw_cached = batch(decoded, indices), batch(cached, indices)
    assert set(raw_decoded) - set(raw_cached) == set(CAMERA_KEYS)
    expected_new = {OBS_POINT_CLOUD, OBS_ATTENTION_FIELDS} if cls is AttentionDP3Config else {OBS_POINT_CLOUD}
    assert set(raw_cached) - set(raw_decoded) == expected_new
    out_decoded, out_cached = pre_decoded(raw_decoded), pre_cached(raw_cached)
    shared = [k for k, v in out_decoded.items() if isinstance(v, torch.Tensor) and k in out_cached]
    assert {OBS_POINT_CLOUD, "observation.state", "action"} <= set(shared)
    for key in shared:
        assert torch.equal(out_decoded[key], out_cached[key]), key
    assert out_cached[OBS_POINT_CLOUD].shape == (len(indices), n_obs_steps, 64, 3)
    loss, _ = policy.forward(out_cached)
    assert torch.isfinite(loss)


def test_no_camera_image_is_decoded_once_built(synthetic_dataset, tmp_path, decodes):
    dataset, _, _ = training_setup(synthetic_dataset, config(synthetic_dataset, tmp_path))
    decodes[0] = 0
    batch(dataset)
    assert decodes[0] == 0


def test_a_second_run_reloads_the_cache(synthetic_dataset, tmp_path, caplog):
    with caplog.at_level(logging.INFO, logger=point_cloud_cache.__name__):
        training_setup(synthetic_dataset, config(synthetic_dataset, tmp_path))
        first = [r.getMessage() for r in caplog.records]
        caplog.clear()
        training_setup(synthetic_dataset, config(synthetic_dataset, tmp_path))
        second = [r.getMessage() for r in caplog.records]
    assert any("computing 36 frames" in m for m in first)
    assert not any("computing" in m for m in second)
    assert any("36 frames from" in m and "point_cloud_cache=false" in m for m in second)
    assert len(list(tmp_path.iterdir())) == 1


def step_for(root, **overrides):
    cfg = config(root, "unused", **overrides)
    return AttentionDP3ObservationProcessorStep(**cfg.observation_step_settings())


def test_key_follows_every_setting_that_changes_a_frame(synthetic_dataset, tmp_path):
    base, _ = cache_key(step_for(synthetic_dataset), synthetic_dataset)
    # Rollout-only settings leave the frames, and the key, unchanged.
    assert cache_key(step_for(synthetic_dataset, fault_reuse_s=3.0), synthetic_dataset)[0] == base
    assert cache_key(step_for(synthetic_dataset, point_cloud_cache_frames=5), synthetic_dataset)[0] == base
    changed = [
        {"num_points": 32}, {"workspace_max": [0.45, 0.35, 0.3]}, {"max_depth_m": 1.0},
        {"target_points": 0.25}, {"max_fps_input_points": 1000}, {"dataset_depth_unit": "m"},
    ]
    keys = {cache_key(step_for(synthetic_dataset, **c), synthetic_dataset)[0] for c in changed}
    assert len(keys) == len(changed) and base not in keys
    dp3_step = AttentionDP3ObservationProcessorStep(
        **config(synthetic_dataset, "unused", DP3Config).observation_step_settings()
    )
    assert cache_key(dp3_step, synthetic_dataset)[0] != base
    # Another calibration, and the same dataset with one file changed.
    step = step_for(synthetic_dataset)
    K = [row[:] for row in step.calibration["color"]["K"]]
    K[0][0] += 1.0
    step.calibration = {**step.calibration, "color": {**step.calibration["color"], "K": K}}
    assert cache_key(step, synthetic_dataset)[0] != base
    copy = tmp_path / "copy"
    shutil.copytree(synthetic_dataset, copy)
    copied, _ = cache_key(step_for(synthetic_dataset), copy)
    info = copy / "meta" / "info.json"
    os.utime(info, ns=(info.stat().st_atime_ns, info.stat().st_mtime_ns + 10**9))
    assert cache_key(step_for(synthetic_dataset), copy)[0] != copied


def test_off_switch_and_segmenter_masks_decode_as_before(synthetic_dataset, tmp_path, caplog):
    off_cfg = config(synthetic_dataset, tmp_path, point_cloud_cache=False)
    off, _, _ = training_setup(synthetic_dataset, off_cfg)
    assert set(CAMERA_KEYS) <= set(off[5])
    with caplog.at_level(logging.INFO, logger=point_cloud_cache.__name__):
        hsv, _, _ = training_setup(synthetic_dataset, config(synthetic_dataset, tmp_path, mask_source="hsv"))
    assert getattr(hsv.meta, CACHE_ATTRIBUTE, None) is None
    assert set(CAMERA_KEYS) <= set(hsv[5])
    assert any("mask_source='hsv'" in r.getMessage() for r in caplog.records)
    assert not any(tmp_path.iterdir())


def test_building_draws_no_random_numbers(synthetic_dataset, tmp_path):
    """Training after a build draws the same noise as after a reload."""
    meta = LeRobotDataset(REPO_ID, root=synthetic_dataset).meta
    cfg = config(synthetic_dataset, tmp_path)
    state = torch.get_rng_state()
    cache = point_cloud_cache.attach_point_cloud_cache(cfg, meta)
    assert cache is not None and cache.num_frames == 36
    assert torch.equal(torch.get_rng_state(), state)


def test_a_policy_built_without_a_dataset_attaches_nothing(synthetic_dataset, tmp_path):
    cfg = config(synthetic_dataset, tmp_path)
    assert point_cloud_cache.attach_point_cloud_cache(cfg, None) is None
    assert not any(tmp_path.iterdir())


def test_an_interrupted_build_is_rebuilt(synthetic_dataset, tmp_path, monkeypatch):
    cfg = config(synthetic_dataset, tmp_path)

    def interrupted(self, depth, mask):
        raise KeyboardInterrupt

    with monkeypatch.context() as patch:
        patch.setattr(AttentionDP3ObservationProcessorStep, "training_frames", interrupted)
        with pytest.raises(KeyboardInterrupt):
            training_setup(synthetic_dataset, cfg)
    assert not any((d / "cache.json").exists() for d in tmp_path.iterdir())
    dataset, _, _ = training_setup(synthetic_dataset, cfg)
    assert getattr(dataset.meta, CACHE_ATTRIBUTE).num_frames == 36


def test_a_spawned_worker_reads_the_cache(synthetic_dataset, tmp_path):
    """lerobot-train's workers start with spawn: the unpickled dataset must read the cache, not images."""
    dataset, _, _ = training_setup(synthetic_dataset, config(synthetic_dataset, tmp_path))
    expected = dataset[13]
    probe = (
        "import pickle, sys, torch\n"
        "dataset = pickle.loads(sys.stdin.buffer.read())\n"
        "print(type(dataset.reader).__name__)\n"
        "torch.save(dataset[13], sys.argv[1])\n"
    )
    out_file = tmp_path / "spawned_sample.pt"
    proc = subprocess.run(
        [sys.executable, "-c", probe, str(out_file)], input=pickle.dumps(dataset), capture_output=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    assert proc.stdout.decode().split() == ["PointCloudCacheDatasetReader"]
    sample = torch.load(out_file)
    assert set(sample) == set(expected) and not set(CAMERA_KEYS) & set(sample)
    assert all(torch.equal(sample[k], v) for k, v in expected.items() if isinstance(v, torch.Tensor))


def test_a_cached_cloud_of_the_wrong_size_names_the_fix(synthetic_dataset, tmp_path):
    dataset, _, preprocessor = training_setup(synthetic_dataset, config(synthetic_dataset, tmp_path))
    raw = batch(dataset, [3, 4])
    raw[OBS_POINT_CLOUD] = raw[OBS_POINT_CLOUD][..., :32, :]
    with pytest.raises(ValueError, match=r"point_cloud_cache_dir.*point_cloud_cache=false"):
        preprocessor(raw)
