"""Put a new camera calibration into a checkpoint, for running a trained policy with another camera.

A checkpoint carries its camera calibration in two places: ``config.json`` (the policy config) and the
``attention_dp3_observation_processor`` entry of ``policy_preprocessor.json`` (what rollout uses).
``lerobot-rollout`` rebuilds the preprocessor from the checkpoint, so overriding the policy config on
the command line would not reach it; this command rewrites both consistently::

    attention-dp3-recalibrate --checkpoint outputs/train/x/checkpoints/last/pretrained_model \\
        --calibration-file calibration/my_camera.json --output outputs/x_my_camera

Points are in the robot base frame, so a camera at another pose or resolution sees the same workspace;
only the calibration must be right for the new camera.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from .calibration import CameraCalibration

STEP_NAME = "attention_dp3_observation_processor"


def recalibrate(checkpoint: str | Path, calibration_file: str | Path, output: str | Path | None = None) -> Path:
    """Write ``calibration_file`` into a checkpoint (in place, or into a copy at ``output``); returns its folder."""
    checkpoint = Path(checkpoint)
    calib = CameraCalibration.load(calibration_file)
    config_path, pipeline_path = checkpoint / "config.json", checkpoint / "policy_preprocessor.json"
    for path in (config_path, pipeline_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: pass the checkpoint's pretrained_model folder.")
    config = json.loads(config_path.read_text())
    if config.get("type") not in ("attention_dp3", "dp3"):
        raise ValueError(f"{checkpoint} is a '{config.get('type')}' checkpoint, not attention_dp3 or dp3.")
    if calib.camera != config["camera"]:
        raise ValueError(
            f"The calibration is for camera '{calib.camera}' but the policy reads camera '{config['camera']}'. "
            f"Set \"camera\": \"{config['camera']}\" in the calibration file or rename the camera in LeRobot."
        )
    pipeline = json.loads(pipeline_path.read_text())
    steps = [s for s in pipeline["steps"] if s.get("registry_name") == STEP_NAME]
    if len(steps) != 1:
        raise ValueError(f"{pipeline_path} has no '{STEP_NAME}' step: it was not written by this plugin.")
    target = checkpoint
    if output is not None:
        target = Path(output)
        if target.exists():
            raise FileExistsError(f"{target} exists; choose a new --output folder.")
        shutil.copytree(checkpoint, target)
    config["calibration"] = calib.to_dict()
    config["calibration_file"] = None
    # The policy's recorded input shapes follow the camera (validate_features checks them).
    camera_key = f"observation.images.{config['camera']}"
    for key, stream in ((camera_key, calib.color), (f"{camera_key}_mask", calib.color), (f"{camera_key}_depth", calib.depth)):
        feature = config.get("input_features", {}).get(key)
        if feature is not None:
            feature["shape"] = [feature["shape"][0], stream.height, stream.width]
    steps[0]["config"]["calibration"] = calib.to_dict()
    (target / "config.json").write_text(json.dumps(config, indent=4))
    (target / "policy_preprocessor.json").write_text(json.dumps(pipeline, indent=2))
    return target


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a pretrained_model folder")
    parser.add_argument("--calibration-file", required=True, help="the new camera's calibration JSON")
    parser.add_argument("--output", help="write a recalibrated copy here instead of editing in place")
    args = parser.parse_args(argv)
    print(f"recalibrated checkpoint: {recalibrate(args.checkpoint, args.calibration_file, args.output)}")


if __name__ == "__main__":
    main()
