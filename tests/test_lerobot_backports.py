"""The LeRobot 0.6.1 dataset backport: samples identical to stock LeRobot's, fewer images decoded, the
version and shape guards, the off switch, and DataLoader workers started with spawn. (Where it is
installed, and its log line: tests/test_point_cloud_cache.py.)"""

from __future__ import annotations

import pickle
import subprocess
import sys
from importlib import metadata

import pytest
import torch
from lerobot.datasets import LeRobotDataset, lerobot_dataset
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.factory import resolve_delta_timestamps

from lerobot_attention_dp3 import AttentionDP3Config, lerobot_backports
from lerobot_attention_dp3.lerobot_backports import (
    DATASET_BACKPORT_ENV,
    ColumnViewDatasetReader,
    backport_unavailable,
)

REPO_ID = "local/synthetic_rgbd"
# The synthetic fixture: 3 episodes x 12 frames. Episode starts and ends, and frames in between.
INDICES = [0, 1, 5, 10, 11, 12, 13, 23, 24, 30, 34, 35]
IMAGE_KEYS = 3  # colour, depth and mask of camera "front"


def policy_delta_timestamps(meta) -> dict[str, list[float]]:
    """What lerobot-train asks for with the policy's defaults: observations at [-0.1, 0] s, 16 actions."""
    delta = resolve_delta_timestamps(AttentionDP3Config(), meta)
    assert delta["observation.state"] == [-0.1, 0.0] and len(delta["action"]) == 16
    return delta


def make(root, reader_cls, monkeypatch, **kwargs) -> LeRobotDataset:
    """A LeRobotDataset built with ``reader_cls`` as its reader class (LeRobot's or the backport's)."""
    delta = policy_delta_timestamps(LeRobotDataset(REPO_ID, root=root).meta)
    monkeypatch.setattr(lerobot_dataset, "DatasetReader", reader_cls)
    dataset = LeRobotDataset(REPO_ID, root=root, delta_timestamps=delta, **kwargs)
    assert type(dataset.reader) is reader_cls
    return dataset


@pytest.fixture
def fresh_version_check():
    """The LeRobot checks are cached per process: clear them around a test that fakes LeRobot."""
    lerobot_backports._why_not_applicable.cache_clear()
    yield
    lerobot_backports._why_not_applicable.cache_clear()


def test_active_on_lerobot_0_6_1():
    if metadata.version("lerobot") != "0.6.1":
        pytest.skip(f"LeRobot {metadata.version('lerobot')} installed; the backport targets 0.6.1")
    assert backport_unavailable() is None


@pytest.mark.parametrize("episodes", [None, [0, 2]], ids=["all_episodes", "episode_subset"])
def test_samples_equal_stock_lerobot(synthetic_dataset, monkeypatch, episodes):
    stock = make(synthetic_dataset, DatasetReader, monkeypatch, episodes=episodes)
    backport = make(synthetic_dataset, ColumnViewDatasetReader, monkeypatch, episodes=episodes)
    indices = [i for i in INDICES if i < len(stock)]
    assert len(backport) == len(stock) and len(indices) >= 8
    padded = 0
    for i in indices:
        expected, actual = stock[i], backport[i]
        assert set(actual) == set(expected), i
        for key, value in expected.items():
            if isinstance(value, torch.Tensor):
                assert actual[key].dtype == value.dtype and torch.equal(actual[key], value), (i, key)
            else:
                assert actual[key] == value, (i, key)
        padded += int(expected["action_is_pad"].sum())
    assert padded > 0, "no sample reached past an episode end: the indices miss the padding"


def test_decodes_only_the_queried_frames(synthetic_dataset, monkeypatch, decodes):
    """One sample: the current row's images plus 2 frames of each image key, not every column of 16 rows."""
    stock = make(synthetic_dataset, DatasetReader, monkeypatch)
    backport = make(synthetic_dataset, ColumnViewDatasetReader, monkeypatch)
    counts = {}
    for name, dataset in (("stock", stock), ("backport", backport)):
        decodes[0] = 0
        dataset[5]
        counts[name] = decodes[0]
    # Stock: current row (3) + 3 image keys x 2 rows x 3 + state 2 rows x 3 + action 16 rows x 3.
    assert counts == {"stock": IMAGE_KEYS * (1 + 3 * 2 + 2 + 16), "backport": IMAGE_KEYS * (1 + 2)}


def test_views_follow_a_reloaded_hf_dataset(synthetic_dataset, monkeypatch):
    dataset = make(synthetic_dataset, ColumnViewDatasetReader, monkeypatch)
    first = dataset[3]
    views = dataset.reader._column_views[1]
    assert set(views) == set(policy_delta_timestamps(dataset.meta))  # one view per queried key, kept
    dataset.reader.load_and_activate()  # a new hf_dataset object: the old views must not serve it
    again = dataset[3]
    assert dataset.reader._column_views[0] is dataset.reader.hf_dataset
    assert all(torch.equal(again[k], v) for k, v in first.items() if isinstance(v, torch.Tensor))


def test_env_var_turns_it_off(synthetic_dataset, monkeypatch, decodes):
    monkeypatch.setenv(DATASET_BACKPORT_ENV, "0")
    assert DATASET_BACKPORT_ENV in backport_unavailable()
    dataset = make(synthetic_dataset, ColumnViewDatasetReader, monkeypatch)
    decodes[0] = 0
    dataset[5]
    assert decodes[0] == IMAGE_KEYS * (1 + 3 * 2 + 2 + 16)  # LeRobot's own query path
    monkeypatch.setenv(DATASET_BACKPORT_ENV, "1")
    decodes[0] = 0
    dataset[5]
    assert decodes[0] == IMAGE_KEYS * (1 + 2)


@pytest.mark.parametrize("version", ["0.6.2", "0.7.0", "0.6.2.dev0"])
def test_newer_lerobot_is_left_alone(monkeypatch, fresh_version_check, version):
    monkeypatch.setattr(lerobot_backports.metadata, "version", lambda name: version)
    assert "newer than 0.6.1" in backport_unavailable()


def test_reshaped_query_method_is_left_alone(monkeypatch, fresh_version_check):
    monkeypatch.setattr(DatasetReader, "_query_hf_dataset", lambda self, query_indices, columns: {})
    assert "_query_hf_dataset" in backport_unavailable()


def test_a_spawned_worker_uses_the_backport(synthetic_dataset, monkeypatch, tmp_path):
    """lerobot-train's DataLoader workers start with spawn: a fresh interpreter unpickles the dataset
    without importing the plugin first. Unpickling the reader must bring the backport with it."""
    dataset = make(synthetic_dataset, ColumnViewDatasetReader, monkeypatch)
    expected = dataset[11]
    probe = (
        "import pickle, sys, torch\n"
        "dataset = pickle.loads(sys.stdin.buffer.read())\n"
        "from lerobot.datasets import lerobot_dataset\n"
        "print(type(dataset.reader).__name__, lerobot_dataset.DatasetReader.__name__)\n"
        "torch.save(dataset[11], sys.argv[1])\n"
    )
    out_file = tmp_path / "spawned_sample.pt"
    proc = subprocess.run(
        [sys.executable, "-c", probe, str(out_file)],
        input=pickle.dumps(dataset),
        capture_output=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr.decode()[-3000:]
    # The unpickled reader is the backport's; importing it imports the package, which installs nothing.
    assert proc.stdout.decode().split() == ["ColumnViewDatasetReader", "DatasetReader"]
    sample = torch.load(out_file)
    assert all(torch.equal(sample[k], v) for k, v in expected.items() if isinstance(v, torch.Tensor))
