"""Disk space of an RGB-D recording: image storage against video storage, and what video does to depth.

Records ``--episodes`` scripted demonstrations at 640x480 (the README's RealSense setting) with image
storage (PNG colour and mask, TIFF depth, as ``lerobot-record --dataset.video=false`` writes them),
with the depth of ``--perception`` (``realsense_depth``: a D435's noise, quantisation and holes, which
compress far worse than exact rendered depth), then converts that dataset to video with LeRobot's own
``convert_image_to_video_dataset``: once with LeRobot's default depth encoder (12-bit HEVC, logarithmic
quantisation over 0.01-10 m) and once per ``--linear RANGE`` (linear quantisation over ``MIN:MAX``
metres, what ``--dataset.depth_encoder.use_log=false --dataset.depth_encoder.depth_min=MIN
--dataset.depth_encoder.depth_max=MAX`` gives ``lerobot-record``). Prints, for each storage, the bytes
per frame of each camera key, the size of a 30 s episode at 30 Hz, and the depth's read-back error
against the image dataset on every ``--stride``-th frame (millimetres, valid pixels):

    MUJOCO_GL=egl python benchmarks/bench_disk.py [--episodes 2] [--perception realsense_depth] \\
        [--linear 0.1:1.5] [--out disk.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
from lerobot.configs.video import DepthEncoderConfig
from lerobot.datasets.dataset_tools import convert_image_to_video_dataset
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from lerobot_attention_dp3.sim.perception import PERCEPTION_CONDITIONS
from lerobot_attention_dp3.sim.record import RecordConfig, record_dataset
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig

EPISODE_FRAMES = 30 * 30  # a 30 s episode at 30 Hz
REPO_ID = "local/bench_disk"


def _linear_range(text: str) -> tuple[float, float]:
    low, _, high = text.partition(":")
    try:
        depth_min, depth_max = float(low), float(high)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give MIN:MAX in metres, e.g. 0.1:1.5") from None
    if not 0 <= depth_min < depth_max:
        raise argparse.ArgumentTypeError(f"{text!r}: MIN must be >= 0 and below MAX")
    return depth_min, depth_max


def image_bytes(root: Path) -> dict[str, int]:
    """Bytes of each camera key's encoded frames in an image dataset's parquet files (before parquet's
    own compression, which is what the files' sizes add on top of)."""
    sizes: dict[str, int] = {}
    for path in sorted((root / "data").rglob("*.parquet")):
        table = pq.read_table(path)
        for name in table.column_names:
            if name.startswith("observation.images."):
                cells = table.column(name).to_pylist()
                sizes[name] = sizes.get(name, 0) + sum(len(cell["bytes"] or b"") for cell in cells)
    return sizes


def folder_bytes(root: Path) -> int:
    return sum(path.stat().st_size for path in root.rglob("*") if path.is_file())


def depth_frames(dataset: LeRobotDataset, key: str, stride: int) -> np.ndarray:
    """(F, H, W) float32 depth in millimetres of every ``stride``-th frame, as LeRobot reads it back."""
    return np.stack([dataset[i][key][0].numpy() for i in range(0, dataset.meta.total_frames, stride)])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2, help="demonstrations to record")
    parser.add_argument("--perception", default="realsense_depth", choices=sorted(PERCEPTION_CONDITIONS))
    parser.add_argument("--linear", type=_linear_range, nargs="*", default=[(0.1, 1.5)],
                        help="linear depth quantisation ranges MIN:MAX (metres) to try besides the default")
    parser.add_argument("--stride", type=int, default=5, help="compare depth on every this many frames")
    parser.add_argument("--out", type=Path, help="write the figures as JSON here")
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix="bench_disk_"))
    try:
        image_root = work / "image"
        summary = record_dataset(
            RecordConfig(root=image_root, repo_id=REPO_ID, num_episodes=args.episodes,
                         camera=RGBDCameraConfig(width=640, height=480), perception=args.perception),
            progress=False,
        )
        frames = summary.frames
        source = LeRobotDataset(REPO_ID, root=image_root)
        depth_key = next(key for key in source.meta.camera_keys if key.endswith("_depth"))
        reference = depth_frames(source, depth_key, args.stride)
        valid = reference > 0
        results = {
            "image": {
                "bytes_per_frame": {k: v / frames for k, v in image_bytes(image_root).items()},
                "disk_bytes_per_frame": folder_bytes(image_root / "data") / frames,
            }
        }
        encoders = {"video, default depth encoder": DepthEncoderConfig()}
        for low, high in args.linear:
            encoders[f"video, linear depth {low}-{high} m"] = DepthEncoderConfig(
                depth_min=low, depth_max=high, use_log=False
            )
        for name, encoder in encoders.items():
            root = work / f"video{len(results)}"
            convert_image_to_video_dataset(source, output_dir=root, repo_id=REPO_ID, depth_encoder=encoder,
                                           num_workers=1)
            video = LeRobotDataset(REPO_ID, root=root)
            error = np.abs(depth_frames(video, depth_key, args.stride) - reference)[valid]
            per_key = {}
            for path in (root / "videos").rglob("*.mp4"):
                key = path.relative_to(root / "videos").parts[0]
                per_key[key] = per_key.get(key, 0) + path.stat().st_size
            on_disk = folder_bytes(root / "videos") + folder_bytes(root / "data")
            results[name] = {
                "bytes_per_frame": {k: v / frames for k, v in per_key.items()},
                "disk_bytes_per_frame": on_disk / frames,
                "depth_error_mm": {
                    "median": float(np.median(error)),
                    "p99": float(np.percentile(error, 99)),
                    "max": float(error.max()),
                },
            }
    finally:
        shutil.rmtree(work, ignore_errors=True)

    machine = platform.processor() or platform.machine()
    print(f"{frames} frames at 640x480, perception {args.perception}; {machine}")
    for name, figures in results.items():
        per_key = figures["bytes_per_frame"].items()
        keys = ", ".join(f"{k.rsplit('.', 1)[-1]} {v / 1e3:.1f} KB" for k, v in per_key)
        episode = figures["disk_bytes_per_frame"] * EPISODE_FRAMES / 1e9
        line = f"{name}: {figures['disk_bytes_per_frame'] / 1e3:.1f} KB a frame on disk ({keys}), "
        line += f"{episode:.2f} GB a 30 s episode"
        if "depth_error_mm" in figures:
            e = figures["depth_error_mm"]
            line += (f"; depth read back within {e['median']:.2f} mm median, {e['p99']:.2f} p99, "
                     f"{e['max']:.2f} max")
        print(line)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        record = {"date": datetime.now(UTC).strftime("%Y-%m-%d"), "frames": frames,
                  "perception": args.perception, "results": results}
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        print(f"Wrote {args.out}")


if __name__ == "__main__":
    main()
