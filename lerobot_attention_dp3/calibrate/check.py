"""Visual check of a calibration: the robot base frame and the workspace box drawn over a colour frame.

If the calibration is right, the drawn base origin sits on the robot's base (38.8 mm behind the shoulder
pan axis, at table height), the x axis (red) points where the arm points at shoulder_pan = 0, z (blue) up,
and the box outlines the workspace the policy crops its point cloud to.

Images here are (H, W, 3) uint8 RGB unless stated otherwise.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from lerobot_attention_dp3.calibrate.geometry import project
from lerobot_attention_dp3.keys import camera_keys
from lerobot_attention_dp3.perception.calibration import CalibrationError, CameraCalibration

# Points closer to the camera plane than this (metres) are not drawn (projection is undefined behind it).
_NEAR_M = 0.01
# Each box edge is drawn as this many segments so lens distortion bends it as it bends real edges.
_EDGE_SEGMENTS = 20
AXIS_COLORS = {"x": (255, 0, 0), "y": (0, 255, 0), "z": (0, 0, 255)}
BOX_COLOR = (0, 255, 255)
ORIGIN_COLOR = (255, 0, 255)


def project_base_points(
    calibration: CameraCalibration, points_base: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Project points given in the robot base frame into the colour image.

    Args:
        calibration: the camera calibration (``T_base_color`` and the colour intrinsics are used).
        points_base: (N, 3) points in the base frame, metres.

    Returns:
        (pixels (N, 2) float64 (u, v) with distortion, in_front (N,) bool: the point is at least 1 cm in front
        of the camera; pixels of other points are meaningless).
    """
    points_base = np.asarray(points_base, dtype=np.float64).reshape(-1, 3)
    T = calibration.T_color_base
    z = points_base @ T[2, :3] + T[2, 3]
    return project(points_base, T, calibration.color), z > _NEAR_M


def _draw_polyline(
    image: np.ndarray, calibration: CameraCalibration, points_base: np.ndarray, color, thickness: int
) -> None:
    """Draw the polyline through (N, 3) base-frame points, skipping segments not in front of the camera."""
    px, ok = project_base_points(calibration, points_base)
    for a in range(len(px) - 1):
        if ok[a] and ok[a + 1] and np.all(np.abs(px[a : a + 2]) < 1e5):
            p, q = np.round(px[a]).astype(int), np.round(px[a + 1]).astype(int)
            cv2.line(image, tuple(int(v) for v in p), tuple(int(v) for v in q), color, thickness, cv2.LINE_AA)


def box_edges(
    workspace_min: Sequence[float], workspace_max: Sequence[float]
) -> list[tuple[np.ndarray, np.ndarray]]:
    """The 12 edges of an axis-aligned box as (start, end) pairs of (3,) points, metres."""
    lo, hi = np.asarray(workspace_min, dtype=np.float64), np.asarray(workspace_max, dtype=np.float64)
    corners = [np.where([i & 1, i & 2, i & 4], hi, lo) for i in range(8)]
    return [(corners[i], corners[j]) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]


def draw_calibration_check(
    image: np.ndarray,
    calibration: CameraCalibration,
    workspace_min: Sequence[float],
    workspace_max: Sequence[float],
    axis_length_m: float = 0.1,
) -> np.ndarray:
    """Draw the base frame axes (x red, y green, z blue), its origin (magenta) and the workspace box (cyan).

    Args:
        image: (H, W, 3) uint8 RGB colour frame of the calibrated stream.
        calibration: the calibration to check.
        workspace_min, workspace_max: (3,) opposite corners of the workspace box in the base frame, metres.
        axis_length_m: length of the drawn axes, metres.

    Returns:
        A drawn copy of ``image``.

    Raises:
        CalibrationError: the image size differs from the calibrated colour stream, or the box is empty.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise CalibrationError(
            f"Check: image of shape {image.shape} {image.dtype}, expected (H, W, 3) uint8 RGB."
        )
    h, w = image.shape[:2]
    if (w, h) != (calibration.color.width, calibration.color.height):
        raise CalibrationError(
            f"Check: the image is {w}x{h} but the calibration's colour stream is "
            f"{calibration.color.width}x{calibration.color.height}. Use a frame from the calibrated stream "
            "resolution."
        )
    if not np.all(np.asarray(workspace_max, dtype=np.float64) > np.asarray(workspace_min, dtype=np.float64)):
        raise CalibrationError(
            f"Check: workspace max {list(workspace_max)} must exceed min {list(workspace_min)} on every axis."
        )
    out = image.copy()
    thick = max(1, round(w / 320))
    t = np.linspace(0.0, 1.0, _EDGE_SEGMENTS + 1)[:, None]
    for a, b in box_edges(workspace_min, workspace_max):
        _draw_polyline(out, calibration, a + t * (b - a), BOX_COLOR, thick)
    for i, name in enumerate("xyz"):
        end = np.zeros(3)
        end[i] = axis_length_m
        _draw_polyline(out, calibration, t * end, AXIS_COLORS[name], 2 * thick)
    px, ok = project_base_points(calibration, np.zeros((1, 3)))
    if ok[0] and np.all(np.abs(px[0]) < 1e5):
        cv2.circle(out, tuple(int(v) for v in np.round(px[0])), 3 * thick, ORIGIN_COLOR, -1, cv2.LINE_AA)
    return out


def load_image(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB."""
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise CalibrationError(f"Image {path}: cannot be read. Pass a PNG or JPEG file.")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def load_dataset_frame(repo_id: str, index: int, camera: str, root: str | Path | None = None) -> np.ndarray:
    """One colour frame of a LeRobot dataset as (H, W, 3) uint8 RGB.

    Args:
        repo_id: the dataset's repo id.
        index: global frame index.
        camera: the camera name; the key read is ``observation.images.<camera>``.
        root: the dataset's local folder (default: LeRobot's cache for ``repo_id``).
    """
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset(repo_id, root=root, return_uint8=True)
    key = camera_keys(camera).rgb
    if key not in dataset.meta.features:
        cams = [k for k in dataset.meta.features if k.startswith("observation.images.")]
        raise CalibrationError(f"Dataset {repo_id}: no feature {key!r} (it has {cams}). Pass --camera.")
    if not 0 <= index < len(dataset):
        raise CalibrationError(f"Dataset {repo_id}: frame {index} is out of range 0-{len(dataset) - 1}.")
    frame = np.asarray(dataset[index][key])
    if frame.dtype != np.uint8:
        frame = np.clip(np.round(frame * 255.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(frame.transpose(1, 2, 0))


def save_calibration_check(
    grab: Callable[[], np.ndarray],
    calibration: CameraCalibration,
    workspace_min: Sequence[float],
    workspace_max: Sequence[float],
    output: str | Path,
    axis_length_m: float = 0.1,
) -> Path:
    """Grab a frame (from a file, a dataset or a live camera: any callable returning (H, W, 3) uint8 RGB),
    draw the check (:func:`draw_calibration_check`) and save it as an image file; returns its path."""
    drawn = draw_calibration_check(grab(), calibration, workspace_min, workspace_max, axis_length_m)
    output = Path(output)
    if not cv2.imwrite(str(output), cv2.cvtColor(drawn, cv2.COLOR_RGB2BGR)):
        raise CalibrationError(f"Check: cannot write {output}. Use a .png path in an existing folder.")
    return output
