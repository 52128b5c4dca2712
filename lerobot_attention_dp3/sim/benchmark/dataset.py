"""The clutter benchmark's dataset: the recording it makes, and the check that a dataset folder it
resumes from was recorded with the same settings."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_attention_dp3.configuration_attention_dp3 import camera_keys
from lerobot_attention_dp3.sim.env import ACTION_SPACES
from lerobot_attention_dp3.sim.record import (
    DEFAULT_REPO_ID,
    RecordConfig,
    read_recording_settings,
    recording_settings,
)
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig

# How a recorded setting that differs from the benchmark's is named: its value, and the flag that sets it.
_RECORDED_AS = {
    "num_episodes": ("{} demonstrations", "--episodes"),
    "action_space": ("{} actions", "--action-space"),
    "seed": ("base seed {}", "--seed"),
    "dart_sigma": ("DART noise {}", "--dart-sigma"),
    "steps_after_success": ("{} steps after each success", "--steps-after-success"),
    "perception": ("demonstrations recorded under {} perception", "--record-perception"),
}


def record_config(dataset: Path, args: argparse.Namespace) -> RecordConfig:
    """The recording the benchmark makes of ``dataset`` with ``args``."""
    return RecordConfig(
        root=dataset, repo_id=DEFAULT_REPO_ID, num_episodes=args.episodes, seed=args.seed,
        camera=RGBDCameraConfig(width=args.width, height=args.height), dart_sigma=args.dart_sigma,
        action_space=args.action_space, steps_after_success=args.steps_after_success,
        perception=args.record_perception,
    )


def _recorded_settings(dataset: Path, camera: str) -> dict:
    """The dataset's recording settings; for one without ``meta/recording.json`` (recorded before the
    file existed) what ``meta/info.json`` holds: the action space, the number of episodes and the size of
    the ``camera``'s images."""
    try:
        settings = read_recording_settings(dataset)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    if settings is not None:
        # recorded before the fields: exact observations, the expert grasping at the cube's centre
        return {"perception": "clean", "jaw_clearance_m": 0.0, **settings}
    info = json.loads((dataset / "meta" / "info.json").read_text())
    features = info["features"]
    names = list(features["action"]["names"])
    action_space = next((k for k, v in ACTION_SPACES.items() if list(v) == names), names)
    settings = {"num_episodes": info["total_episodes"], "action_space": action_space}
    image = features.get(camera_keys(camera).rgb)
    if image is not None:
        height, width = image["shape"][:2]
        settings["camera"] = {"width": width, "height": height}
    return settings


def _size(camera: dict) -> str:
    return f"{camera['width']}x{camera['height']}"


def check_dataset_matches(dataset: Path, args: argparse.Namespace) -> None:
    """Refuse to reuse a dataset folder recorded with other settings (demonstrations, action space,
    seed, DART noise, steps after success, camera): the benchmark resumes by folder, so a stale one would
    otherwise be trained on."""
    expected = recording_settings(record_config(dataset, args))
    problems = []
    for key, recorded in _recorded_settings(dataset, expected["camera"]["name"]).items():
        wanted = expected.get(key)
        if key == "camera":  # an older dataset's record holds only the image size
            wanted = {field: wanted.get(field) for field in recorded}
        if recorded == wanted:
            continue
        if key in _RECORDED_AS:
            text, flag = _RECORDED_AS[key]
            problems.append(f"{text.format(recorded)} but {flag} is {wanted}")
        elif key == "camera" and _size(recorded) != _size(wanted):
            problems.append(f"{_size(recorded)} images but --width/--height are {_size(wanted)}")
        else:
            problems.append(f"{key} {recorded} where the benchmark records {wanted}")
    if problems:
        raise SystemExit(
            f"error: {dataset} holds {'; '.join(problems)}: use another --output for these settings, "
            "or delete the folder to record it again."
        )
