"""Small rigid-transform helpers shared by the calibration tools (metres, radians, (4, 4) matrices)."""

from __future__ import annotations

import cv2
import numpy as np

from lerobot_attention_dp3.perception.calibration import CameraIntrinsics
from lerobot_attention_dp3.perception.calibration import rigid_inverse as invert  # noqa: F401 (re-exported)


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(4, 4) homogeneous transform from a (3, 3) rotation and a (3,) translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def rot_x(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about x."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_z(a: float) -> np.ndarray:
    """(3, 3) rotation by ``a`` radians about z."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of the (3, 3) rotation ``R``, degrees in [0, 180]."""
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(np.asarray(R, dtype=np.float64))[0])))


def project(points: np.ndarray, T_cam_points: np.ndarray, intrinsics: CameraIntrinsics) -> np.ndarray:
    """Project (N, 3) points to (N, 2) pixels with the intrinsics' distortion.

    Args:
        points: (N, 3) metres, in the frame that ``T_cam_points`` maps to the camera frame.
        T_cam_points: (4, 4) that frame -> camera frame (OpenCV axes).
        intrinsics: the camera stream's K and distortion.
    """
    rvec, _ = cv2.Rodrigues(np.ascontiguousarray(T_cam_points[:3, :3]))
    px, _ = cv2.projectPoints(
        np.asarray(points, dtype=np.float64).reshape(-1, 1, 3),
        rvec,
        np.ascontiguousarray(T_cam_points[:3, 3]),
        intrinsics.K,
        intrinsics.dist,
    )
    return px.reshape(-1, 2)
