"""Convert an RGB-D dataset into a point-cloud dataset, so training reads no images.

Training on image datasets is dominated by image decoding, not by our geometry: for every sample LeRobot
0.6.1 decodes all image columns of every row it reads, and a DP3 sample reads ``horizon`` action rows
(16 x 3 images for RGB, depth and mask). This command runs the policy's own observation step once per
frame and writes a new dataset whose frames hold ``observation.point_cloud`` (N, 3) and
``observation.attention_fields`` (N, 3) next to the state, the action and the task. Training on it uses
the same step code (the preprocessor passes precomputed points through), and the checkpoint still
computes points from raw depth on the robot, so there is no train/deploy skew::

    attention-dp3-convert --repo-id local/pick --root data/pick --output-root data/pick_points \\
        --calibration-file calibration/front.json --workspace-min 0 -0.3 0.005 --workspace-max 0.45 0.3 0.35

then ``lerobot-train --policy.type=attention_dp3 --dataset.root=data/pick_points`` with the same
``--policy.calibration_file``, ``workspace_*``, ``num_points`` and ``target_points`` (checked against
``meta/attention_dp3_points.json``).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import torch
from lerobot.processor import TransitionKey
from tqdm import tqdm

from .calibration import CameraCalibration
from .configuration_attention_dp3 import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from .processor_attention_dp3 import AttentionDP3ObservationProcessorStep

POINTS_META = "meta/attention_dp3_points.json"
_SKIP = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def point_settings(step: AttentionDP3ObservationProcessorStep) -> dict[str, Any]:
    """The observation-step settings a converted dataset was made with (compared at training time)."""
    config = step.get_config()
    return {k: config[k] for k in ("camera", "calibration", "workspace_min", "workspace_max", "num_points",
                                   "max_depth_m", "max_fps_input_points", "target_points", "use_mask")}


def convert_to_points(
    repo_id: str,
    root: str | Path,
    output_root: str | Path,
    step: AttentionDP3ObservationProcessorStep,
    output_repo_id: str | None = None,
) -> Path:
    """Write the point-cloud copy of a dataset at ``output_root`` (built aside, renamed when complete)."""
    from lerobot.datasets import LeRobotDataset

    output_root = Path(output_root)
    if output_root.exists():
        raise FileExistsError(f"{output_root} exists; choose a new --output-root.")
    source = LeRobotDataset(repo_id, root=root)
    if source.meta.video_keys and step.depth_key in source.meta.video_keys:
        raise ValueError(f"{step.depth_key} is stored as video; convert from a dataset with lossless (image) depth.")
    features = {
        k: v for k, v in source.meta.features.items()
        if k not in _SKIP and v["dtype"] not in ("image", "video")
    }
    features[OBS_POINT_CLOUD] = {"dtype": "float32", "shape": (step.num_points, 3), "names": ["point", "xyz"]}
    if step.use_mask:
        features[OBS_ATTENTION_FIELDS] = {
            "dtype": "float32", "shape": (step.num_points, 3), "names": ["point", "targetness_saliency_backgroundness"],
        }
    partial = output_root.with_name(output_root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    target = LeRobotDataset.create(
        output_repo_id or repo_id + "_points", source.meta.fps, features=features, root=partial,
        robot_type=source.meta.robot_type, use_videos=False,
    )
    episode = None
    for index in tqdm(range(source.num_frames), desc="points", unit="frame"):
        item = source[index]
        if episode is not None and int(item["episode_index"]) != episode:
            target.save_episode()
        episode = int(item["episode_index"])
        observation = {step.depth_key: item[step.depth_key][None]}
        if step.use_mask:
            observation[step.mask_key] = item[step.mask_key][None]
        # An action marks the batch as training: an empty frame is an error, not a held frame.
        out = step({TransitionKey.OBSERVATION: observation, TransitionKey.ACTION: item["action"][None]})
        processed = out[TransitionKey.OBSERVATION]
        frame = {k: item[k] for k in features if k in item}
        frame[OBS_POINT_CLOUD] = processed[OBS_POINT_CLOUD][0]
        if step.use_mask:
            frame[OBS_ATTENTION_FIELDS] = processed[OBS_ATTENTION_FIELDS][0]
        frame = {k: v.numpy() if isinstance(v, torch.Tensor) else v for k, v in frame.items()}
        target.add_frame({**frame, "task": item["task"]})
    if episode is not None:
        target.save_episode()
    target.finalize()
    (partial / POINTS_META).write_text(json.dumps(point_settings(step), indent=2) + "\n")
    CameraCalibration.from_dict(step.calibration).save(partial / "calibration.json")
    partial.rename(output_root)
    return output_root


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--output-root", required=True)
    parser.add_argument("--output-repo-id")
    parser.add_argument("--calibration-file", required=True)
    parser.add_argument("--camera", default="front")
    parser.add_argument("--workspace-min", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
    parser.add_argument("--workspace-max", type=float, nargs=3, required=True, metavar=("X", "Y", "Z"))
    parser.add_argument("--num-points", type=int, default=1024)
    parser.add_argument("--target-points", type=float, default=0.0)
    parser.add_argument("--no-mask", action="store_true", help="points only (for dp3)")
    args = parser.parse_args(argv)
    step = AttentionDP3ObservationProcessorStep(
        camera=args.camera, calibration_file=args.calibration_file, workspace_min=args.workspace_min,
        workspace_max=args.workspace_max, num_points=args.num_points, target_points=args.target_points,
        use_mask=not args.no_mask, cache_frames=0,
    )
    print(f"point-cloud dataset: {convert_to_points(args.repo_id, args.root, args.output_root, step, args.output_repo_id)}")


if __name__ == "__main__":
    main()
