"""RGB-D camera calibration: the ``lerobot_attention_dp3.calibration/1`` JSON schema.

A calibration file describes one RGB-D camera (colour and depth streams, which may differ in size and
pose, as LeRobot's unaligned RealSense streams do) and where it sits relative to the robot base::

    {
      "schema": "lerobot_attention_dp3.calibration/1",
      "camera": "front",
      "color": {"width": W, "height": H, "K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],
                "dist": [k1, k2, p1, p2, k3]},
      "depth": {"width": W, "height": H, "K": [[...]], "unit_m": 0.001},
      "T_color_depth": 4x4,
      "T_base_color": 4x4
    }

``T_a_b`` maps homogeneous coordinates in frame ``b`` to frame ``a``, in metres. Camera frames use the
OpenCV convention (x right, y down, z forward). ``dist`` follows OpenCV's 5-coefficient model and is
optional (zero when absent). ``unit_m`` is the size of one raw depth unit in metres (0.001 for most
RealSense models, 0.0001 for the D405).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

SCHEMA = "lerobot_attention_dp3.calibration/1"

# A rotation block is accepted as rigid when R^T R deviates from I by less than this (and det(R) = +1
# within it): loose enough for matrices written with 6 decimals, tight enough to catch a scaled or
# sheared matrix.
_RIGID_TOL = 1e-4


def rigid_inverse(T: np.ndarray) -> np.ndarray:
    """Rigid inverse of a (4, 4) transform: ``T_a_b`` -> ``T_b_a`` (rotation transposed, no general
    inverse)."""
    R, t = T[:3, :3], T[:3, 3]
    inv = np.eye(4)
    inv[:3, :3] = R.T
    inv[:3, 3] = -R.T @ t
    return inv


class CalibrationError(ValueError):
    """A calibration file or dict is missing, malformed or physically impossible."""


def read_json(path: str | Path, what: str, missing_hint: str) -> Any:
    """Parse a JSON file; a missing or malformed file raises :class:`CalibrationError` naming ``what``."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{what} {path}: not found. {missing_hint}")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CalibrationError(f"{what} {path}: not valid JSON ({e}). Fix the file or write it again.") from e


def _fail(source: str, what: str, fix: str) -> CalibrationError:
    return CalibrationError(f"Calibration {source}: {what}. {fix}")


def _matrix(value: Any, shape: tuple[int, ...], name: str, source: str) -> np.ndarray:
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise _fail(
            source, f"'{name}' is not numeric ({e})", f"Write '{name}' as nested lists of numbers."
        ) from e
    if array.shape != shape:
        raise _fail(
            source,
            f"'{name}' has shape {list(array.shape)}, expected {list(shape)}",
            f"Write '{name}' as a {'x'.join(map(str, shape))} list of lists.",
        )
    if not np.all(np.isfinite(array)):
        raise _fail(source, f"'{name}' contains NaN or inf", f"Recalibrate the camera and rewrite '{name}'.")
    return array


def check_rigid_transform(T: np.ndarray, name: str, source: str = "input") -> np.ndarray:
    """Validate a 4x4 homogeneous rigid transform (rotation + translation, metres).

    Raises :class:`CalibrationError` naming ``name`` when the last row is not ``[0, 0, 0, 1]`` or the
    rotation block is not orthonormal with determinant +1 (a scale, shear or reflection).
    """
    T = _matrix(T, (4, 4), name, source)
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise _fail(
            source, f"'{name}' last row is {T[3].tolist()}", "A rigid transform ends with [0, 0, 0, 1]."
        )
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=_RIGID_TOL) or abs(np.linalg.det(R) - 1.0) > _RIGID_TOL:
        raise _fail(
            source,
            f"'{name}' is not a rigid transform "
            f"(its 3x3 block is not a rotation: det={np.linalg.det(R):.6f})",
            "Write a rotation matrix (orthonormal, det = +1) and a translation in metres; "
            "re-orthonormalise it if it was rounded.",
        )
    return T


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one image stream.

    Attributes:
        width, height: image size in pixels.
        K: (3, 3) camera matrix ``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]`` in pixels.
        dist: (5,) OpenCV distortion ``[k1, k2, p1, p2, k3]``; zeros for an undistorted stream.
    """

    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray

    @classmethod
    def from_dict(cls, d: Any, name: str, source: str = "input") -> CameraIntrinsics:
        if not isinstance(d, dict):
            raise _fail(
                source, f"'{name}' must be an object", f"Write '{name}' as {{'width', 'height', 'K'}}."
            )
        for key in ("width", "height", "K"):
            if key not in d:
                raise _fail(source, f"'{name}.{key}' is missing", f"Add '{name}.{key}'.")
        width, height = d["width"], d["height"]
        if not (isinstance(width, int) and isinstance(height, int)) or width <= 0 or height <= 0:
            raise _fail(
                source,
                f"'{name}' size {width}x{height} is invalid",
                "Width and height are positive integers.",
            )
        K = _matrix(d["K"], (3, 3), f"{name}.K", source)
        if K[0, 0] <= 0 or K[1, 1] <= 0:
            raise _fail(
                source,
                f"'{name}.K' has non-positive focal length (fx={K[0, 0]}, fy={K[1, 1]})",
                "fx and fy are positive pixel focal lengths; recalibrate the camera.",
            )
        if not np.allclose(K[2], [0.0, 0.0, 1.0]) or K[1, 0] != 0.0:
            raise _fail(
                source, f"'{name}.K' is not a camera matrix", "Its last row is [0, 0, 1] and K[1][0] = 0."
            )
        dist = np.zeros(5) if d.get("dist") is None else _matrix(d["dist"], (5,), f"{name}.dist", source)
        return cls(width=width, height=height, K=K, dist=dist)

    def to_dict(self) -> dict[str, Any]:
        return {"width": self.width, "height": self.height, "K": self.K.tolist(), "dist": self.dist.tolist()}


@dataclass(frozen=True)
class CameraCalibration:
    """A validated RGB-D camera calibration (see the module docstring for the file format).

    Attributes:
        camera: LeRobot camera name (``front`` gives dataset keys ``observation.images.front...``).
        color, depth: intrinsics of the two streams.
        depth_unit_m: metres per raw depth unit.
        T_color_depth: (4, 4) depth-camera frame -> colour-camera frame, metres.
        T_base_color: (4, 4) colour-camera frame -> robot base frame, metres.
    """

    camera: str
    color: CameraIntrinsics
    depth: CameraIntrinsics
    depth_unit_m: float
    T_color_depth: np.ndarray
    T_base_color: np.ndarray

    @property
    def T_base_depth(self) -> np.ndarray:
        """(4, 4) depth-camera frame -> robot base frame, metres."""
        return self.T_base_color @ self.T_color_depth

    @property
    def T_color_base(self) -> np.ndarray:
        """(4, 4) robot base frame -> colour-camera frame, metres (rigid inverse of ``T_base_color``)."""
        return rigid_inverse(self.T_base_color)

    @classmethod
    def from_dict(cls, d: Any, source: str = "input") -> CameraCalibration:
        """Validate and build a calibration from its JSON dict; errors name the field and the fix."""
        if not isinstance(d, dict):
            raise _fail(
                source, "is not a JSON object", f"Write a calibration file with \"schema\": \"{SCHEMA}\"."
            )
        if d.get("schema") != SCHEMA:
            raise _fail(
                source, f"schema is {d.get('schema')!r}, expected {SCHEMA!r}", "Set the 'schema' field."
            )
        for key in ("camera", "color", "depth", "T_color_depth", "T_base_color"):
            if key not in d:
                raise _fail(
                    source, f"'{key}' is missing", f"Add '{key}' (see the calibration format in the README)."
                )
        if not isinstance(d["camera"], str) or not d["camera"]:
            raise _fail(
                source, "'camera' must be a non-empty string", "Use the LeRobot camera name, e.g. 'front'."
            )
        depth = d["depth"]
        unit = depth.get("unit_m") if isinstance(depth, dict) else None
        if not isinstance(unit, (int, float)) or isinstance(unit, bool) or not np.isfinite(unit) or unit <= 0:
            raise _fail(
                source,
                f"'depth.unit_m' is {unit!r}",
                "Set it to the metres per raw depth unit (0.001 for most RealSense cameras, "
                "0.0001 for a D405).",
            )
        return cls(
            camera=d["camera"],
            color=CameraIntrinsics.from_dict(d["color"], "color", source),
            depth=CameraIntrinsics.from_dict(depth, "depth", source),
            depth_unit_m=float(unit),
            T_color_depth=check_rigid_transform(d["T_color_depth"], "T_color_depth", source),
            T_base_color=check_rigid_transform(d["T_base_color"], "T_base_color", source),
        )

    def to_dict(self) -> dict[str, Any]:
        depth = self.depth.to_dict()
        depth["unit_m"] = self.depth_unit_m
        return {
            "schema": SCHEMA,
            "camera": self.camera,
            "color": self.color.to_dict(),
            "depth": depth,
            "T_color_depth": self.T_color_depth.tolist(),
            "T_base_color": self.T_base_color.tolist(),
        }

    @classmethod
    def load(cls, path: str | Path) -> CameraCalibration:
        data = read_json(
            path,
            "Calibration file",
            "Pass --policy.calibration_file=<path to the camera's calibration JSON> "
            "(see calibration/README.md for how to make one).",
        )
        return cls.from_dict(data, source=str(path))

    def require_camera(self, camera: str, where: str) -> None:
        """Raise ``ValueError`` unless this calibration is of camera ``camera``, the camera the policy reads.

        ``where`` names the calibration in the message, as ``source`` does in :meth:`from_dict` (a file
        path, ``"in the policy config"``).
        """
        if self.camera != camera:
            raise ValueError(
                f"Calibration {where}: it is for camera '{self.camera}' but the policy reads camera "
                f"'{camera}'. Pass the calibration file of camera '{camera}', or set "
                f"--policy.camera={self.camera}."
            )

    def save(self, path: str | Path) -> None:
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")
