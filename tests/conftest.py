"""Shared fixtures: one small synthetic RGB-D dataset per test session, and a count of decoded images."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def synthetic_dataset(tmp_path_factory) -> Path:
    """A 3-episode x 12-frame synthetic LeRobot dataset (160x120 colour, 128x96 depth, masks).

    ``root/calibration.json`` holds its camera calibration. Tests must not modify the dataset or that
    file (copy them first): the fixture is shared by every test of the session.
    """
    from lerobot_attention_dp3.tools.synthetic import make_dataset

    root = tmp_path_factory.mktemp("datasets") / "synthetic_rgbd"
    return make_dataset(root, num_episodes=3, episode_length=12)


@pytest.fixture
def decodes(monkeypatch) -> list[int]:
    """``[n]``: how many images LeRobot's transform has converted to tensors since the fixture started."""
    from lerobot.datasets import io_utils

    count = [0]
    convert = io_utils.pil_to_chw_tensor

    def counted(image):
        count[0] += 1
        return convert(image)

    monkeypatch.setattr(io_utils, "pil_to_chw_tensor", counted)
    return count
