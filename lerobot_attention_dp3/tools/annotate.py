"""Add a target-mask feature to a recorded LeRobot dataset, writing a new dataset.

::

    attention-dp3-annotate --repo-id local/src --root SRC \\
        --output-root DST --output-repo-id local/dst \\
        --segmenter grounded_sam2 --detector PATH_OR_NAME --sam PATH_OR_NAME \\
        [--prompt "red cube"] [--camera front] [--batch-size 8]

Every RGB frame of ``observation.images.<camera>`` is segmented (prompt: ``--prompt``, else the frame's
task string) and the new dataset at DST gets ``observation.images.<camera>_mask``: an ``image`` feature
of the RGB frame's size with three equal uint8 channels, 255 = target. Everything else is copied as
stored (parquet columns, image bytes, video files, depth untouched and lossless; tasks, episodes and
statistics kept; the mask's statistics added). The source is only read.

Safe to interrupt and resumable: work happens in ``DST.partial/`` (one mask file per finished episode,
plus the settings they were made with); rerunning the same command skips finished episodes, and DST
appears, complete, only at the end (by renaming). A segmentation error stops the run (finished
episodes are kept for the rerun); frames where the target is not found get an empty mask and are
counted in the summary and in ``DST/meta/mask_annotation.json``.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from tqdm import tqdm

from lerobot_attention_dp3.keys import camera_keys
from lerobot_attention_dp3.perception.segmentation import (
    DEFAULT_DETECTOR,
    DEFAULT_SAM,
    HSV_COLORS,
    SegmentationError,
    Segmenter,
    SegmenterConfigError,
    make_segmenter,
    masks_to_dataset_images,
)

logger = logging.getLogger(__name__)

SETTINGS_FILE = "annotate.json"
PROVENANCE_FILE = "meta/mask_annotation.json"


class AnnotationError(RuntimeError):
    """The annotation cannot start or continue (bad source, existing output, mismatched resume)."""


@dataclass
class AnnotationSummary:
    """What an annotation run produced."""

    output_root: str
    mask_key: str
    frames: int
    empty_frames: int
    episodes: int
    resumed_episodes: int


def _episode_file(work: Path, episode: int) -> Path:
    return work / "masks" / f"episode_{episode:06d}.npz"


def _mask_episode_stats(masks: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot image statistics of ``(T, H, W)`` bool masks stored as 3-channel 0/255 images.

    Same sampling, downsampling and [0, 1] scaling as LeRobot's ``compute_episode_stats`` for an RGB
    image feature: each statistic is ``(3, 1, 1)``, ``count`` is ``(1,)``.
    """
    from lerobot.datasets.compute_stats import (
        DEFAULT_QUANTILES,
        auto_downsample_height_width,
        get_feature_stats,
        sample_indices,
    )

    sampled = np.stack(
        [
            auto_downsample_height_width(np.repeat(masks[i][None].astype(np.uint8) * 255, 3, axis=0))
            for i in sample_indices(len(masks))
        ]
    )
    stats = get_feature_stats(sampled, axis=(0, 2, 3), keepdims=True, quantile_list=DEFAULT_QUANTILES)
    return {k: v if k == "count" else np.squeeze(v / 255.0, axis=0) for k, v in stats.items()}


def _write_episode(path: Path, frame_index: np.ndarray, masks: np.ndarray) -> None:
    """Store one episode's masks as PNG bytes (dataset storage format) plus their statistics, atomically."""
    encoded = []
    for image in masks_to_dataset_images(masks):
        ok, png = cv2.imencode(".png", image)
        if not ok:
            raise AnnotationError("OpenCV could not encode a mask as PNG")
        encoded.append(png.ravel())
    offsets = np.cumsum([0, *(len(b) for b in encoded)]).astype(np.int64)
    stats = {f"stats_{k}": v for k, v in _mask_episode_stats(masks).items()}
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        np.savez_compressed(
            f,
            frame_index=frame_index.astype(np.int64),
            empty=~masks.reshape(len(masks), -1).any(axis=1),
            png=np.concatenate(encoded),
            offsets=offsets,
            **stats,
        )
    os.replace(tmp, path)


class _EpisodeMasks:
    """Reads the cached PNG masks back, one episode file in memory at a time."""

    def __init__(self, work: Path):
        self.work = work
        self._episode: int | None = None
        self._data: dict[str, np.ndarray] = {}
        self._position: dict[int, int] = {}

    def load(self, episode: int) -> dict[str, np.ndarray]:
        if episode != self._episode:
            with np.load(_episode_file(self.work, episode)) as f:
                self._data = {k: f[k] for k in f.files}
            self._position = {int(fi): i for i, fi in enumerate(self._data["frame_index"])}
            self._episode = episode
        return self._data

    def png(self, episode: int, frame_index: int) -> dict[str, bytes | None]:
        data = self.load(episode)
        i = self._position[frame_index]
        start, end = data["offsets"][i], data["offsets"][i + 1]
        return {"bytes": data["png"][start:end].tobytes(), "path": None}

    def stats(self, episode: int) -> dict[str, np.ndarray]:
        return {k.removeprefix("stats_"): v for k, v in self.load(episode).items() if k.startswith("stats_")}


def _add_mask_stats(root: Path, mask_key: str, masks: _EpisodeMasks, episodes: list[int]) -> None:
    """Add the mask's per-episode statistics (episodes parquet) and aggregate ones (stats.json)."""
    from lerobot.datasets.compute_stats import aggregate_stats
    from lerobot.datasets.io_utils import load_stats, write_stats

    per_episode = {ep: masks.stats(ep) for ep in episodes}
    for path in sorted((root / "meta" / "episodes").glob("*/*.parquet")):
        table = pq.read_table(path)
        rows = table.column("episode_index").to_pylist()
        for stat in per_episode[rows[0]]:
            values = [per_episode[ep][stat].tolist() for ep in rows]
            table = table.append_column(f"stats/{mask_key}/{stat}", pa.array(values))
        pq.write_table(table, path)
    stats = load_stats(root) or {}
    stats[mask_key] = aggregate_stats([{mask_key: s} for s in per_episode.values()])[mask_key]
    write_stats(stats, root)


class _CameraReader:
    """Decodes only one RGB camera (and the frame index and task) of a source dataset."""

    def __init__(self, source, rgb_key: str):
        self.source, self.rgb_key = source, rgb_key
        self.video = rgb_key in source.meta.video_keys
        columns = ["frame_index", "timestamp", "task_index"]
        self.table = source.hf_dataset.select_columns(columns if self.video else [*columns, rgb_key])
        self.task_of = {int(i): task for task, i in source.meta.tasks["task_index"].items()}

    def read(self, episode: int, rows: range) -> tuple[np.ndarray | torch.Tensor, np.ndarray, list[str]]:
        """Dataset rows ``rows`` (all in ``episode``) -> frames, their ``frame_index`` ``(N,)``, their tasks.

        Frames are ``(N, 3, H, W)`` float torch in [0, 1] for an image feature and ``(N, H, W, 3)`` uint8
        numpy for a video feature, both accepted by :meth:`Segmenter.segment`.
        """
        from lerobot.datasets.video_utils import decode_video_frames

        rows_data = self.table[rows.start : rows.stop]
        tasks = [self.task_of[int(i)] for i in rows_data["task_index"]]
        frame_index = torch.stack(rows_data["frame_index"]).numpy().reshape(-1)
        if not self.video:
            return torch.stack(rows_data[self.rgb_key]), frame_index, tasks
        meta = self.source.meta
        offset = meta.episodes[episode][f"videos/{self.rgb_key}/from_timestamp"]
        frames = decode_video_frames(
            self.source.root / meta.get_video_file_path(episode, self.rgb_key),
            [offset + float(t) for t in rows_data["timestamp"]],
            self.source.tolerance_s,
            return_uint8=True,
        )
        return frames.permute(0, 2, 3, 1).numpy(), frame_index, tasks


def annotate_dataset(
    repo_id: str,
    root: str | Path,
    output_root: str | Path,
    segmenter: Segmenter,
    *,
    output_repo_id: str | None = None,
    camera: str = "front",
    prompt: str | None = None,
    batch_size: int = 8,
) -> AnnotationSummary:
    """Segment every frame of ``camera`` of the dataset at ``root``; write it with masks to ``output_root``.

    Args:
        repo_id, root: the source dataset (read only; must be complete on disk).
        output_root: the new dataset's folder; must not exist. Work happens in ``<output_root>.partial``.
        segmenter: any :class:`Segmenter` (its ``config`` is recorded and checked on resume).
        output_repo_id: the new dataset's repo id (default ``<repo_id>_masks``).
        camera: camera name; RGB frames come from ``observation.images.<camera>``.
        prompt: text prompt for every frame; None uses each frame's task string.
        batch_size: frames per segmenter call.

    Raises:
        AnnotationError: missing camera, existing output or mask key, a resume with other settings, or a
            segmentation error (finished episodes stay cached for a rerun).
    """
    from lerobot.datasets.dataset_tools import add_features
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root, output_root = Path(root).expanduser().resolve(), Path(output_root).expanduser().resolve()
    output_repo_id = output_repo_id or f"{repo_id}_masks"
    if output_root.exists():
        raise AnnotationError(f"output root {output_root} already exists: choose a new folder or delete it")
    if output_root.is_relative_to(root):
        raise AnnotationError(
            f"output root {output_root} is inside the source {root}: choose a folder outside it"
        )
    if batch_size < 1:
        raise AnnotationError(f"batch size must be >= 1, got {batch_size}")

    source = LeRobotDataset(repo_id, root=root)
    rgb_key, mask_key = camera_keys(camera).rgb, camera_keys(camera).mask
    cameras = [
        k.removeprefix("observation.images.")
        for k in source.meta.camera_keys
        if k not in source.meta.depth_keys
    ]
    if rgb_key not in source.meta.features or rgb_key in source.meta.depth_keys:
        raise AnnotationError(f"no RGB camera {camera!r} in {root}; RGB cameras there: {cameras}")
    if mask_key in source.meta.features:
        raise AnnotationError(f"{root} already has {mask_key}")
    height, width, _ = source.meta.features[rgb_key]["shape"]

    work = output_root.with_name(output_root.name + ".partial")
    settings = json.loads(
        json.dumps(
            {
                "source_repo_id": repo_id,
                "source_root": str(root),
                "source_frames": source.meta.total_frames,
                "source_episodes": source.meta.total_episodes,
                "camera": camera,
                "prompt": prompt,
                "segmenter": segmenter.config,
            }
        )
    )
    settings_path = work / SETTINGS_FILE
    if settings_path.exists():
        previous = json.loads(settings_path.read_text())
        if previous != settings:
            raise AnnotationError(
                f"{work} holds an interrupted annotation made with other settings ({previous}); rerun with "
                f"those settings to resume, or delete {work} to start over"
            )
    (work / "masks").mkdir(parents=True, exist_ok=True)
    settings_path.write_text(json.dumps(settings, indent=2))

    bounds = {
        int(row["episode_index"]): (int(row["dataset_from_index"]), int(row["dataset_to_index"]))
        for row in source.meta.episodes
    }
    done = [ep for ep in bounds if _episode_file(work, ep).exists()]
    reader = _CameraReader(source, rgb_key)
    progress = tqdm(
        total=source.meta.total_frames,
        initial=sum(bounds[ep][1] - bounds[ep][0] for ep in done),
        unit="frame",
        desc=f"Segmenting {camera}",
    )
    for episode, (start, end) in bounds.items():
        if episode in done:
            continue
        frame_index, masks = [], []
        for first in range(start, end, batch_size):
            frames, indices, tasks = reader.read(episode, range(first, min(first + batch_size, end)))
            prompts = [prompt] * len(tasks) if prompt is not None else tasks
            try:
                masks.append(segmenter.segment(frames, prompts))
            except SegmentationError as error:
                raise AnnotationError(
                    f"segmentation failed in episode {episode} ({segmenter.last_error}); finished episodes "
                    f"are kept in {work}: fix the cause and rerun the same command to resume"
                ) from error
            frame_index.append(indices)
            progress.update(len(tasks))
        _write_episode(_episode_file(work, episode), np.concatenate(frame_index), np.concatenate(masks))
    progress.close()

    cache = _EpisodeMasks(work)
    empty = {ep: int(cache.load(ep)["empty"].sum()) for ep in bounds}
    staged = work / "dataset"
    if staged.exists():
        shutil.rmtree(staged)
    # How the masks were made travels with the mask feature (info.json), so training copies it into the
    # checkpoint (AttentionDP3Config.mask_provenance) and rollout can default to the same segmenter.
    feature = {
        "dtype": "image",
        "shape": (height, width, 3),
        "names": ["height", "width", "channels"],
        "info": {"mask_provenance": {"segmenter": settings["segmenter"], "prompt": prompt, "camera": camera}},
    }
    add_features(
        source,
        {mask_key: (lambda row, ep, frame: cache.png(int(ep), int(frame)), feature)},
        output_dir=staged,
        repo_id=output_repo_id,
    )
    _add_mask_stats(staged, mask_key, cache, list(bounds))
    summary = AnnotationSummary(
        output_root=str(output_root),
        mask_key=mask_key,
        frames=source.meta.total_frames,
        empty_frames=sum(empty.values()),
        episodes=len(bounds),
        resumed_episodes=len(done),
    )
    provenance = {
        "mask_key": mask_key,
        "rgb_key": rgb_key,
        "prompt": prompt if prompt is not None else "<task of each frame>",
        "segmenter": segmenter.config,
        "source_repo_id": repo_id,
        "frames": summary.frames,
        "empty_frames": summary.empty_frames,
        "empty_frames_per_episode": {str(ep): n for ep, n in empty.items()},
    }
    (staged / PROVENANCE_FILE).write_text(json.dumps(provenance, indent=2))
    output_root.parent.mkdir(parents=True, exist_ok=True)
    os.replace(staged, output_root)
    shutil.rmtree(work)
    return summary


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="attention-dp3-annotate",
        description="Copy a LeRobot dataset, adding the target mask observation.images.<camera>_mask.",
    )
    parser.add_argument("--repo-id", required=True, help="source dataset repo id")
    parser.add_argument("--root", required=True, help="source dataset folder (only read)")
    parser.add_argument("--output-root", required=True, help="new dataset folder (must not exist)")
    parser.add_argument(
        "--output-repo-id", default=None, help="new dataset repo id (default <repo-id>_masks)"
    )
    parser.add_argument("--camera", default="front", help="camera name (default front)")
    parser.add_argument(
        "--prompt", default=None, help="text prompt for all frames (default: each frame's task)"
    )
    parser.add_argument("--segmenter", choices=["grounded_sam2", "hsv"], default="grounded_sam2")
    parser.add_argument("--batch-size", type=int, default=8, help="frames per segmenter call (default 8)")

    gsam = parser.add_argument_group("grounded_sam2")
    gsam.add_argument(
        "--detector", default=DEFAULT_DETECTOR, help=f"Grounding DINO folder or Hub id ({DEFAULT_DETECTOR})"
    )
    gsam.add_argument("--detector-revision", default=None, help="Hub revision of --detector")
    gsam.add_argument("--sam", default=DEFAULT_SAM, help=f"SAM 2 folder or Hub id ({DEFAULT_SAM})")
    gsam.add_argument("--sam-revision", default=None, help="Hub revision of --sam")
    gsam.add_argument(
        "--local-files-only", action="store_true", help="never contact the Hub (cache/folders only)"
    )
    gsam.add_argument("--device", default=None, help="cuda, cpu, ... (default: cuda when available)")
    gsam.add_argument("--dtype", default="float32", choices=["float32", "float16", "bfloat16"])
    gsam.add_argument("--box-threshold", type=float, default=0.35, help="minimum box score (default 0.35)")
    gsam.add_argument(
        "--mask-threshold", type=float, default=0.0, help="SAM 2 mask logit threshold (default 0)"
    )

    hsv = parser.add_argument_group("hsv")
    hsv.add_argument(
        "--hsv-color", default="red", choices=sorted(HSV_COLORS), help="preset ranges (default red)"
    )
    hsv.add_argument(
        "--hsv-hue", type=float, nargs=2, metavar=("LO", "HI"), help="degrees; LO > HI wraps through 0"
    )
    hsv.add_argument(
        "--hsv-saturation", type=float, nargs=2, metavar=("LO", "HI"), help="fractions in [0, 1]"
    )
    hsv.add_argument("--hsv-value", type=float, nargs=2, metavar=("LO", "HI"), help="fractions in [0, 1]")
    hsv.add_argument("--morph-kernel", type=int, default=3, help="opening/closing kernel in pixels (0: off)")
    hsv.add_argument(
        "--no-largest-component", action="store_true", help="keep every component, not the largest"
    )
    hsv.add_argument("--min-area", type=int, default=0, help="masks with fewer pixels count as not found")
    return parser


def segmenter_from_args(args: argparse.Namespace) -> Segmenter:
    """Build the segmenter the command-line flags describe."""
    if args.segmenter == "grounded_sam2":
        return make_segmenter(
            "grounded_sam2",
            detector=args.detector,
            sam=args.sam,
            detector_revision=args.detector_revision,
            sam_revision=args.sam_revision,
            local_files_only=args.local_files_only,
            device=args.device,
            dtype=args.dtype,
            box_threshold=args.box_threshold,
            mask_threshold=args.mask_threshold,
        )
    return make_segmenter(
        "hsv",
        color=args.hsv_color,
        hue=args.hsv_hue,
        saturation=args.hsv_saturation,
        value=args.hsv_value,
        morph_kernel=args.morph_kernel,
        largest_component=not args.no_largest_component,
        min_area=args.min_area,
    )


def main(argv: list[str] | None = None) -> None:
    """Command-line entry point; configuration and annotation errors exit with status 2 and a message."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        summary = annotate_dataset(
            args.repo_id,
            args.root,
            args.output_root,
            segmenter_from_args(args),
            output_repo_id=args.output_repo_id,
            camera=args.camera,
            prompt=args.prompt,
            batch_size=args.batch_size,
        )
    except (SegmenterConfigError, AnnotationError) as error:
        parser.exit(2, f"{parser.prog}: error: {error}\n")
    print(json.dumps(asdict(summary), indent=2))
    if summary.empty_frames:
        logger.warning(
            "%d of %d frames have an empty mask (target not found): check %s",
            summary.empty_frames,
            summary.frames,
            Path(summary.output_root) / PROVENANCE_FILE,
        )


if __name__ == "__main__":
    main()
