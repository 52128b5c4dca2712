"""Backports of LeRobot fixes that no LeRobot release on PyPI carries yet.

Delete this module once the plugin requires a LeRobot with the fixes (and base the point-cloud cache's
reader on LeRobot's own).

Delta-timestamp queries through single-column views (huggingface/lerobot issues #2895 and #4392).
LeRobot 0.6.1's ``DatasetReader._query_hf_dataset`` reads the rows of a delta query (16 action rows and
``n_obs_steps`` rows of every observation key for this plugin) as ``hf_dataset[key][indices]``. With
``datasets`` >= 4.4 and LeRobot's custom transform, that formats whole rows: every image column of
every queried row is decoded, converted to a tensor and thrown away. LeRobot's main branch answers the
query from cached ``select_columns`` views instead; :class:`ColumnViewDatasetReader` does the same
for the LeRobot versions known to lack that fix. The samples are identical tensors; only the images
nobody reads are no longer decoded.

The backport is part of the reader the plugin installs when one of its policies trains
(:func:`lerobot_attention_dp3.point_cloud_cache.prepare_training_datasets`), so it serves every
``LeRobotDataset`` created in that process from then on; importing the package installs nothing. Set
``LEROBOT_ATTENTION_DP3_DATASET_BACKPORT=0`` to keep LeRobot's own query path.
"""

from __future__ import annotations

import functools
import inspect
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

DATASET_BACKPORT_ENV = "LEROBOT_ATTENTION_DP3_DATASET_BACKPORT"
# The newest LeRobot known to read delta rows through ``hf_dataset[key][indices]``.
LAST_LEROBOT_WITHOUT_COLUMN_VIEWS = Version("0.6.1")
_OFF_VALUES = ("0", "false", "no", "off")

if DatasetReader is not None:

    class ColumnViewDatasetReader(DatasetReader):
        """LeRobot's ``DatasetReader`` with delta queries answered from cached single-column views.

        A module-level class, not a patched method: DataLoader workers started with ``spawn`` (the
        ``lerobot-train`` default) unpickle the dataset's reader by class name, which imports this
        module, and with it the backport, in every worker.
        """

        # (hf_dataset the views were made from, {key: hf_dataset.select_columns(key)})
        _column_views: tuple[datasets.Dataset, dict[str, datasets.Dataset]] | None = None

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
            method returns, without formatting the other columns of those rows; LeRobot's own method
            where the backport is off (:func:`backport_unavailable`).
            """
            if backport_unavailable() is not None:
                return super()._query_hf_dataset(query_indices)
            result = {}
            for key, indices in query_indices.items():
                if key in self._meta.video_keys:
                    continue
                if self._absolute_to_relative_idx is not None:
                    indices = [self._absolute_to_relative_idx[i] for i in indices]
                result[key] = torch.stack(self._column_view(key)[indices][key])
            return result

else:
    ColumnViewDatasetReader = None


@functools.cache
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
    if getattr(lerobot_dataset, "DatasetReader", None) is None:
        return "LeRobotDataset no longer builds its readers from lerobot_dataset.DatasetReader"
    method = getattr(DatasetReader, "_query_hf_dataset", None)
    if method is None or list(inspect.signature(method).parameters) != ["self", "query_indices"]:
        return "DatasetReader._query_hf_dataset is not LeRobot 0.6.1's method(self, query_indices)"
    return None


def backport_unavailable() -> str | None:
    """Why the backport is off in this process (``LEROBOT_ATTENTION_DP3_DATASET_BACKPORT`` set to ``0``,
    ``false``, ``no`` or ``off``, or a LeRobot it was not written for), or None when it applies."""
    if os.environ.get(DATASET_BACKPORT_ENV, "1").strip().lower() in _OFF_VALUES:
        return f"{DATASET_BACKPORT_ENV} is off"
    return _why_not_applicable()
