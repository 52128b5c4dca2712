"""Training from point clouds computed once per dataset, not decoded and rebuilt at every step.

The preprocessor's output for a dataset frame (its ``observation.point_cloud`` and, with masks,
``observation.attention_fields``) depends only on the frame's depth and mask, the camera calibration,
the crop and sampling settings and this plugin's geometry code. ``lerobot-train`` nevertheless decodes
every camera image of every sampled frame at every step and rebuilds the cloud; on a small CPU that is
most of a step. DP3 itself trains from clouds computed in advance.

With ``--policy.point_cloud_cache=true`` (the default), training goes like this:

1. ``lerobot-train`` reads the policy config's delta indices just before it creates the training dataset
   (``lerobot.datasets.factory.resolve_delta_timestamps``; fresh, ``--resume`` and ``--policy.path``
   alike). That read calls :func:`prepare_training_datasets`, the one point where the plugin joins
   LeRobot's training: it installs :class:`PointCloudCacheDatasetReader` as the reader LeRobot's
   datasets are built with (logged once) and hands it the config. Nothing is installed by importing the
   package, nor for another policy's training.
2. The reader of the training dataset created next builds (once) or reloads the dataset's clouds and
   fields under ``point_cloud_cache_dir`` (default ``$HF_LEROBOT_HOME/attention_dp3_point_clouds``), in
   a folder named by a digest of everything that changes them (:func:`cache_key`), through the
   observation step's own
   :meth:`~lerobot_attention_dp3.processor_attention_dp3.AttentionDP3ObservationProcessorStep.training_frames`,
   and attaches the cache to the dataset's metadata.
3. It then answers every sample without decoding a camera key: it reads the row's non-image columns
   through one column view and each delta key (state, action) through a single-column view, and the
   clouds and fields of the observation frames (LeRobot's own clamped delta indices) from the cache's
   memory-mapped arrays; a dataset without a cache is read as LeRobot reads it, with the dataset query
   backport of :mod:`lerobot_attention_dp3.lerobot_backports`;
4. the observation step passes those through unchanged (only in training, only when the batch has no
   depth image).

Rollout, evaluation and any dataset without the handshake take the usual path; the values are the same
(``tests/test_point_cloud_cache.py`` compares whole preprocessed batches). The cache is not used with a
segmenter as the training mask source (the masks would come from the RGB images), for multi-dataset
training, or with a LeRobot whose dataset reader lacks the methods the reader here builds on.
"""

from __future__ import annotations

import hashlib
import inspect
import json
import logging
import os
import shutil
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.processor import ObservationProcessorStep, ProcessorStepRegistry
from tqdm import tqdm

from .keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD, OBSERVATION_STEP
from .lerobot_backports import ColumnViewDatasetReader, backport_unavailable

try:
    from lerobot.datasets import lerobot_dataset
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
except ImportError:  # a LeRobot laid out differently: no cache (see reader_unavailable)
    lerobot_dataset = LeRobotDatasetMetadata = None

logger = logging.getLogger(__name__)

# The attribute of the training dataset's LeRobotDatasetMetadata that carries the cache to its reader.
CACHE_ATTRIBUTE = "attention_dp3_point_cloud_cache"
CACHE_FORMAT = 1
_COMPLETE = "cache.json"  # written last: a folder without it is an interrupted build
# Settings of the observation step that do not change a training frame's output.
_ROLLOUT_ONLY_SETTINGS = ("cache_frames", "fault_reuse_s", "fps")
# Source files whose code computes the cached values: a change to them makes a new cache.
_CODE_FILES = ("perception/geometry.py", "processor_attention_dp3.py", "perception/calibration.py")


def default_cache_dir() -> Path:
    """``$HF_LEROBOT_HOME/attention_dp3_point_clouds`` (LeRobot's data home, ~/.cache/huggingface/lerobot)."""
    from lerobot.utils.constants import HF_LEROBOT_HOME

    return Path(HF_LEROBOT_HOME) / "attention_dp3_point_clouds"


def dataset_fingerprint(root: Path) -> dict[str, Any]:
    """What identifies a local dataset's content: (relative path, size, mtime in ns) of every file
    under ``root`` outside ``.cache`` folders, without reading them."""
    files = []
    for path in sorted(Path(root).rglob("*")):
        if path.is_file() and ".cache" not in path.relative_to(root).parts:
            stat = path.stat()
            files.append([path.relative_to(root).as_posix(), stat.st_size, stat.st_mtime_ns])
    return {"files": files}


def code_fingerprint() -> str:
    """A digest of the plugin's version and of the source files that compute the cached values."""
    package = Path(__file__).parent
    digest = hashlib.blake2b(digest_size=16)
    try:
        digest.update(metadata.version("lerobot_policy_attention_dp3").encode())
    except metadata.PackageNotFoundError:
        pass
    for name in _CODE_FILES:
        digest.update((package / name).read_bytes())
    return digest.hexdigest()


def cache_key(step: ObservationProcessorStep, root: Path) -> tuple[str, dict[str, Any]]:
    """The cache folder's name for ``step``'s outputs on the dataset at ``root``, and what it digests:
    the step's settings that change a training frame (calibration, workspace box, point count, depth
    unit and range, FPS input cap, target-point share, masks on or off), the dataset's files and the
    plugin's code."""
    settings = {k: v for k, v in step.get_config().items() if k not in _ROLLOUT_ONLY_SETTINGS}
    keyed = {"format": CACHE_FORMAT, "step": settings, "code": code_fingerprint()}
    digest = hashlib.blake2b(
        json.dumps({**keyed, "dataset": dataset_fingerprint(root)}, sort_keys=True).encode(), digest_size=12
    )
    return digest.hexdigest(), keyed


@dataclass
class PointCloudCache:
    """One dataset's preprocessed frames on disk, row ``i`` holding frame ``index == i``.

    ``clouds.npy``: (F, N, 3) float32, robot base frame, metres; ``fields.npy`` (with masks): (F, N, 3)
    float32. Opened memory-mapped, lazily, in each process that reads it (DataLoader workers too).
    """

    directory: Path
    depth_key: str
    skip_keys: tuple[str, ...]  # the camera keys the reader leaves undecoded
    num_frames: int
    with_fields: bool
    _arrays: dict[str, np.ndarray] = field(default_factory=dict, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_arrays": {}}  # workers map the files themselves

    def _array(self, name: str) -> np.ndarray:
        if name not in self._arrays:
            self._arrays[name] = np.load(self.directory / f"{name}.npy", mmap_mode="r")
        return self._arrays[name]

    def frames(self, indices: list[int]) -> dict[str, torch.Tensor]:
        """The outputs of frames ``indices`` (absolute frame indices): ``{key: (len(indices), N, 3)}``."""
        out = {OBS_POINT_CLOUD: torch.from_numpy(np.ascontiguousarray(self._array("clouds")[indices]))}
        if self.with_fields:
            out[OBS_ATTENTION_FIELDS] = torch.from_numpy(np.ascontiguousarray(self._array("fields")[indices]))
        return out


def reader_unavailable() -> str | None:
    """Why this LeRobot's dataset reader cannot serve the cache, or None when it can."""
    if lerobot_dataset is None or ColumnViewDatasetReader is None:
        return "LeRobot has no lerobot.datasets.lerobot_dataset.DatasetReader"
    method = getattr(lerobot_dataset.DatasetReader, "_get_query_indices", None)
    if method is None or list(inspect.signature(method).parameters) != ["self", "abs_idx", "ep_idx"]:
        return "DatasetReader._get_query_indices is not LeRobot 0.6.1's method(self, abs_idx, ep_idx)"
    return None


# The config of the plugin policy whose training dataset is created next (prepare_training_datasets).
_next_training_config: list[Any] = [None]


def prepare_training_datasets(config: PreTrainedConfig) -> None:
    """Join LeRobot's training for a policy of this plugin (``config``: a ``dp3`` or ``attention_dp3``
    config): the one point where the plugin changes how LeRobot reads datasets.

    ``lerobot-train`` calls this through the config's ``action_delta_indices``, which it reads right
    before it creates the training dataset. The first call installs :class:`PointCloudCacheDatasetReader`
    as the class LeRobot's datasets are read with, logged once; every call hands ``config`` to the next
    dataset created with delta timestamps, whose reader then attaches the config's point-cloud cache.
    Importing the package installs nothing, and another policy's training never comes here.
    """
    _next_training_config[0] = config
    if lerobot_dataset is not None and lerobot_dataset.DatasetReader is PointCloudCacheDatasetReader:
        return
    reason = reader_unavailable()
    if reason is not None:
        logger.info("Training datasets are read as LeRobot reads them: %s.", reason)
        return
    lerobot_dataset.DatasetReader = PointCloudCacheDatasetReader
    backport = backport_unavailable()
    logger.info(
        "lerobot_attention_dp3 trains: datasets created from now on are read by its %s, which trains from "
        "the point-cloud cache without decoding camera images (--policy.point_cloud_cache=false: off) "
        "and answers delta queries from single-column views, as LeRobot's main branch does (%s).",
        PointCloudCacheDatasetReader.__name__,
        "huggingface/lerobot #2895, #4392" if backport is None else f"off: {backport}",
    )


if ColumnViewDatasetReader is not None:

    class PointCloudCacheDatasetReader(ColumnViewDatasetReader):
        """LeRobot's dataset reader (with the dataset query backport) that answers samples of a dataset
        with a :class:`PointCloudCache` attached to its metadata from the cache, decoding no camera key.
        Without one it is its base class unchanged.

        The reader of a training dataset (one created with delta timestamps after
        :func:`prepare_training_datasets`) builds or reloads the cache when it is created. A
        module-level class, so that DataLoader workers started with ``spawn`` unpickle it by name.
        """

        # (hf_dataset the views were made from, {column(s): view}): one view of the row without the
        # skipped camera columns, and one single-column view per delta key
        _cache_views: tuple[Any, dict[Any, Any]] | None = None

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            config = _next_training_config[0]
            if config is not None and self.delta_indices is not None:
                _next_training_config[0] = None  # the cache's own dataset, built below, is not for training
                attach_point_cloud_cache(config, self._meta)

        def get_item(self, idx) -> dict:
            cache = getattr(self._meta, CACHE_ATTRIBUTE, None)
            if cache is None:
                return super().get_item(idx)
            item = self._view(cache.skip_keys)[idx]
            ep_idx, abs_idx = item["episode_index"].item(), item["index"].item()
            frames = [abs_idx]
            if self.delta_indices is not None:
                query_indices, padding = self._get_query_indices(abs_idx, ep_idx)
                item = {**item, **padding}
                for key, indices in query_indices.items():
                    if key in cache.skip_keys:
                        continue
                    if self._absolute_to_relative_idx is not None:
                        indices = [self._absolute_to_relative_idx[i] for i in indices]
                    item[key] = torch.stack(self._view(key)[indices][key])
                frames = query_indices.get(cache.depth_key, frames)
            outputs = cache.frames(frames)
            if self.delta_indices is None or cache.depth_key not in self.delta_indices:
                outputs = {k: v[0] for k, v in outputs.items()}
            item.update(outputs)
            item["task"] = self._meta.tasks.iloc[item["task_index"].item()].name
            return item

        def _view(self, columns: str | tuple[str, ...]):
            """A ``select_columns`` view of ``hf_dataset``, made once per loaded ``hf_dataset``: column
            ``columns`` alone (a key), or every column but ``columns`` (a tuple of skipped keys). The
            views share the Arrow table and LeRobot's transform, which then converts only their columns."""
            source = self.hf_dataset
            if self._cache_views is None or self._cache_views[0] is not source:
                self._cache_views = (source, {})
            views = self._cache_views[1]
            if columns not in views:
                keep = [columns] if isinstance(columns, str) else [
                    c for c in source.column_names if c not in columns
                ]
                views[columns] = source.select_columns(keep)
            return views[columns]

else:
    PointCloudCacheDatasetReader = None


def why_not_cached(config: PreTrainedConfig, meta: Any) -> str | None:
    """Why a training run with ``config`` (a plugin policy's) on the dataset of ``meta`` cannot use the
    cache, or None."""
    if not config.point_cloud_cache:
        return "--policy.point_cloud_cache=false"
    if meta is None or LeRobotDatasetMetadata is None or not isinstance(meta, LeRobotDatasetMetadata):
        return "the policy was not built with one LeRobotDataset's metadata"
    if config.uses_attention and config.mask_source != "observation":
        return f"mask_source={config.mask_source!r} segments the RGB images at every step"
    if config.depth_key not in meta.features:
        return f"the dataset has no '{config.depth_key}'"
    if config.calibration is None:
        return "the config has no camera calibration"
    return reader_unavailable()


def attach_point_cloud_cache(config: PreTrainedConfig, meta: Any) -> PointCloudCache | None:
    """Build or reload the cache of the config's observation step outputs for the dataset of ``meta``
    and attach it to ``meta``, so that the dataset holding ``meta`` reads clouds instead of camera
    images. Returns the cache, or None (with the reason logged) when this run trains the usual way."""
    reason = why_not_cached(config, meta)
    if reason is not None:
        if config.point_cloud_cache and meta is not None:
            logger.info("Point-cloud cache not used: %s; clouds are computed at every step.", reason)
        return None
    # The step is built by its registered name, as LeRobot builds a saved pipeline's steps: this module
    # sits below the processor module, which imports the config, which calls prepare_training_datasets.
    step = ProcessorStepRegistry.get(OBSERVATION_STEP)(**config.observation_step_settings())
    root = Path(meta.root)
    key, keyed = cache_key(step, root)
    base = Path(config.point_cloud_cache_dir) if config.point_cloud_cache_dir else default_cache_dir()
    directory = base / f"{meta.repo_id.replace('/', '--')}-{key}"
    skip = tuple(meta.camera_keys)
    if not (directory / _COMPLETE).is_file():
        _build(meta, step, directory, keyed)
    info = json.loads((directory / _COMPLETE).read_text())
    cache = PointCloudCache(directory, step.depth_key, skip, info["num_frames"], step.use_mask)
    if cache.num_frames != meta.total_frames:
        raise ValueError(
            f"The point-cloud cache {directory} holds {cache.num_frames} frames, the dataset "
            f"{meta.total_frames}. Delete the folder and train again."
        )
    setattr(meta, CACHE_ATTRIBUTE, cache)
    logger.info(
        "Point-cloud cache: %d frames from %s; camera keys %s are not decoded in training "
        "(--policy.point_cloud_cache=false to decode them).",
        cache.num_frames, directory, ", ".join(skip),
    )
    return cache


def _build(meta: Any, step: ObservationProcessorStep, directory: Path, keyed: dict) -> None:
    """Compute every frame's outputs once and write them to ``directory`` (atomically: a temporary
    folder renamed at the end, so an interrupted build leaves no half cache)."""
    dataset = lerobot_dataset.LeRobotDataset(
        meta.repo_id, root=meta.root, revision=getattr(meta, "revision", None),
        depth_output_unit=step.dataset_depth_unit,
    )
    num_frames = dataset.num_frames
    if dataset.hf_dataset["index"][-1].item() != num_frames - 1 or num_frames != meta.total_frames:
        raise ValueError(
            f"The dataset at {meta.root} does not number its frames 0..{meta.total_frames - 1}; train it "
            "with --policy.point_cloud_cache=false."
        )
    staging = directory.with_name(f"{directory.name}.building-{os.getpid()}")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    shape = (num_frames, step.num_points, 3)
    clouds = np.lib.format.open_memmap(staging / "clouds.npy", mode="w+", dtype=np.float32, shape=shape)
    fields = (
        np.lib.format.open_memmap(staging / "fields.npy", mode="w+", dtype=np.float32, shape=shape)
        if step.use_mask
        else None
    )
    start = time.perf_counter()
    logger.info("Point-cloud cache: computing %d frames once into %s", num_frames, directory)
    # Batches collated by hand, not by a DataLoader: its iterator draws a seed from torch's global
    # generator, and training would then draw other noise after a build than after a reload.
    for first in tqdm(range(0, num_frames, 32), desc="point-cloud cache", unit="batch", leave=False):
        frames = range(first, min(first + 32, num_frames))
        batch = torch.utils.data.default_collate([dataset[i] for i in frames])
        index = batch["index"].numpy()
        cloud, field_values = step.training_frames(
            batch[step.depth_key], batch.get(step.mask_key) if step.use_mask else None
        )
        clouds[index] = cloud.cpu().numpy()
        if fields is not None:
            fields[index] = field_values.cpu().numpy()
    clouds.flush()
    if fields is not None:
        fields.flush()
    seconds = time.perf_counter() - start
    info = {**keyed, "dataset_root": str(meta.root), "num_frames": num_frames, "build_s": round(seconds, 1)}
    (staging / _COMPLETE).write_text(json.dumps(info, indent=1))
    try:
        staging.rename(directory)
    except OSError:  # another process finished the same cache first: keep its copy
        shutil.rmtree(staging, ignore_errors=True)
        if not (directory / _COMPLETE).is_file():
            raise
    logger.info("Point-cloud cache: %d frames in %.0f s", num_frames, seconds)
