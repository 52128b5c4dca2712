"""Backports of LeRobot fixes that no LeRobot release on PyPI carries yet.

Delete this module and its call in ``__init__`` once the plugin requires a LeRobot with the fixes.

Delta-timestamp queries through single-column views (huggingface/lerobot issues #2895 and #4392).
LeRobot 0.6.1's ``DatasetReader._query_hf_dataset`` reads the rows of a delta query (16 action rows and
``n_obs_steps`` rows of every observation key for this plugin) as ``hf_dataset[key][indices]``. With
``datasets`` >= 4.4 and LeRobot's custom transform, that formats whole rows: every image column of
every queried row is decoded, converted to a tensor and thrown away. LeRobot's main branch answers the
query from cached ``select_columns`` views instead; :func:`apply_dataset_query_backport` does the same
for the LeRobot versions known to lack that fix. The samples are identical tensors; only the images
nobody reads are no longer decoded.

The backport applies to every ``LeRobotDataset`` created in the process, whichever policy trains on
it. Set ``LEROBOT_ATTENTION_DP3_DATASET_BACKPORT=0`` to keep LeRobot's own code path.
"""

from __future__ import annotations

import inspect
import logging
import os
from importlib import metadata

import datasets
import torch
from packaging.version import InvalidVersion, Version

try:
    from lerobot.datasets import lerobot_dataset
    from lerobot.datasets.dataset_reader import DatasetReader
except ImportError:  # a LeRobot whose dataset code is laid out differently: nothing to backport
    lerobot_dataset = DatasetReader = None

logger = logging.getLogger(__name__)

DATASET_BACKPORT_ENV = "LEROBOT_ATTENTION_DP3_DATASET_BACKPORT"
# The newest LeRobot known to read delta rows through ``hf_dataset[key][indices]``.
LAST_LEROBOT_WITHOUT_COLUMN_VIEWS = Version("0.6.1")
_OFF_VALUES = ("0", "false", "no", "off")

_announced = False


def _announce_once() -> None:
    """Log, once per process, what the backport changes (at the first dataset it serves)."""
    global _announced
    if not _announced:
        _announced = True
        logger.info(
            "lerobot_attention_dp3 backports a LeRobot %s fix (huggingface/lerobot #2895, #4392): datasets "
            "answer delta-timestamp queries through cached single-column views, so the image columns of "
            "queried action and state rows are no longer decoded. Same tensors; applies to every policy "
            "in this process. Set %s=0 to turn it off.",
            metadata.version("lerobot"), DATASET_BACKPORT_ENV,
        )


if DatasetReader is not None:

    class ColumnViewDatasetReader(DatasetReader):
        """LeRobot's ``DatasetReader`` with delta queries answered from cached single-column views.

        A module-level class, not a patched method: DataLoader workers started with ``spawn`` (the
        ``lerobot-train`` default) unpickle the dataset's reader by class name, which imports this
        module, and with it the backport, in every worker.
        """

        # (hf_dataset the views were made from, {key: hf_dataset.select_columns(key)})
        _column_views: tuple[datasets.Dataset, dict[str, datasets.Dataset]] | None = None

        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            _announce_once()

        def _column_view(self, key: str) -> datasets.Dataset:
            """``hf_dataset.select_columns(key)``, made once per loaded ``hf_dataset`` and kept.

            The view shares the Arrow table and transmits the transform, so formatting its rows
            formats (and decodes) column ``key`` only.
            """
            source = self.hf_dataset
            if self._column_views is None or self._column_views[0] is not source:
                self._column_views = (source, {})  # first query, or a reload replaced hf_dataset
            views = self._column_views[1]
            if key not in views:
                views[key] = source.select_columns(key)
            return views[key]

        def _query_hf_dataset(self, query_indices: dict[str, list[int]]) -> dict[str, torch.Tensor]:
            """The rows ``query_indices[key]`` (absolute frame indices) of every non-video key, stacked.

            Returns ``{key: (len(query_indices[key]), *feature_shape)}``, the tensors LeRobot's own
            method returns, without formatting the other columns of those rows.
            """
            result = {}
            for key, indices in query_indices.items():
                if key in self._meta.video_keys:
                    continue
                if self._absolute_to_relative_idx is not None:
                    indices = [self._absolute_to_relative_idx[i] for i in indices]
                result[key] = torch.stack(self._column_view(key)[indices][key])
            return result


def _why_not_applicable() -> str | None:
    """Why this LeRobot must be left alone, or None when it is one the backport was written for."""
    try:
        installed = metadata.version("lerobot")
    except metadata.PackageNotFoundError:
        return "LeRobot's version is unknown (no installed distribution metadata)"
    try:
        if Version(installed) > LAST_LEROBOT_WITHOUT_COLUMN_VIEWS:
            return (
                f"LeRobot {installed} is newer than {LAST_LEROBOT_WITHOUT_COLUMN_VIEWS}, the last release "
                "without the fix"
            )
    except InvalidVersion:
        return f"LeRobot's version {installed!r} cannot be parsed"
    if DatasetReader is None:
        return "LeRobot has no lerobot.datasets.dataset_reader.DatasetReader"
    if getattr(lerobot_dataset, "DatasetReader", None) is not DatasetReader:
        return "LeRobotDataset no longer builds lerobot.datasets.dataset_reader.DatasetReader"
    method = getattr(DatasetReader, "_query_hf_dataset", None)
    if method is None or list(inspect.signature(method).parameters) != ["self", "query_indices"]:
        return "DatasetReader._query_hf_dataset is not LeRobot 0.6.1's method(self, query_indices)"
    return None


def apply_dataset_query_backport() -> bool:
    """Make every ``LeRobotDataset`` created from now on read delta rows through single-column views.

    Swaps the reader class ``lerobot.datasets.lerobot_dataset`` builds for
    :class:`ColumnViewDatasetReader`; LeRobot's ``DatasetReader`` itself is not modified. Does nothing
    when ``LEROBOT_ATTENTION_DP3_DATASET_BACKPORT`` is ``0`` (or ``false``, ``no``, ``off``), or when the
    installed LeRobot is not one known to lack the fix. Safe to call again. Returns whether the backport
    is active.
    """
    if os.environ.get(DATASET_BACKPORT_ENV, "1").strip().lower() in _OFF_VALUES:
        logger.debug("%s is off: LeRobot's dataset query path is unchanged.", DATASET_BACKPORT_ENV)
        return False
    if DatasetReader is not None and issubclass(lerobot_dataset.DatasetReader, ColumnViewDatasetReader):
        return True
    reason = _why_not_applicable()
    if reason is not None:
        logger.debug("Dataset query backport not applied: %s.", reason)
        return False
    lerobot_dataset.DatasetReader = ColumnViewDatasetReader
    return True
