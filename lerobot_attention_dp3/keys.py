"""The batch and dataset keys of the plugin, built in one place.

``observation.images.<camera>`` is how ``lerobot-record`` names a camera's colour stream; the plugin adds
``..._depth`` (its depth stream) and ``..._mask`` (the target mask: an annotated dataset's, a segmenter's
or the simulator's). The preprocessor writes ``observation.point_cloud`` and, with masks,
``observation.attention_fields``.
"""

from __future__ import annotations

from dataclasses import dataclass

from lerobot.utils.constants import OBS_IMAGES

OBS_POINT_CLOUD = "observation.point_cloud"
OBS_ATTENTION_FIELDS = "observation.attention_fields"


@dataclass(frozen=True)
class CameraKeys:
    """The observation (and dataset) keys of RGB-D camera ``<camera>``: ``rgb``
    ``observation.images.<camera>``, ``depth`` ``..._depth``, ``mask`` ``..._mask``."""

    rgb: str
    depth: str
    mask: str


def camera_keys(camera: str) -> CameraKeys:
    """The :class:`CameraKeys` of camera ``camera`` (every module builds its keys here)."""
    rgb = f"{OBS_IMAGES}.{camera}"
    return CameraKeys(rgb=rgb, depth=f"{rgb}_depth", mask=f"{rgb}_mask")


# The names the plugin's processor steps are registered (and saved in a checkpoint's processor JSON) under.
SEGMENTATION_STEP = "attention_dp3_segmentation_processor"
OBSERVATION_STEP = "attention_dp3_observation_processor"
