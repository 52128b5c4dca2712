"""Read a RealSense camera's factory calibration through pyrealsense2 (the ``realsense`` extra).

Gives the colour and depth intrinsics and distortion, the depth unit and ``T_color_depth`` (depth-camera
frame -> colour-camera frame, metres). RealSense camera frames have the OpenCV axes (x right, y down,
z forward), so no axis change is needed. ``T_base_color`` is left as the identity: fill it with the
hand-eye or table step.

The intrinsics depend on the stream resolution: read them at the width and height LeRobot records with
(``RealSenseCameraConfig(width=..., height=...)``, which uses the same size for colour and depth).
pyrealsense2 is imported only when a camera is actually opened.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from lerobot_attention_dp3.calibrate.geometry import rigid
from lerobot_attention_dp3.perception.calibration import (
    CalibrationError,
    CameraCalibration,
    CameraIntrinsics,
    check_rigid_transform,
)

# librealsense distortion model names (str(rs.distortion.X) is "distortion.X") whose 5 coefficients are
# OpenCV's [k1, k2, p1, p2, k3].
_OPENCV_COMPATIBLE = {"none", "brown_conrady"}


def _model_name(intr: Any) -> str:
    return str(getattr(intr, "model", "none")).rsplit(".", 1)[-1]


def intrinsics_from_rs(intr: Any, stream: str, zero_unsupported_distortion: bool = False) -> CameraIntrinsics:
    """Convert a ``pyrealsense2.intrinsics`` (width, height, fx, fy, ppx, ppy, model, coeffs).

    Args:
        intr: the intrinsics object of one video stream profile.
        stream: ``"color"`` or ``"depth"``, for messages.
        zero_unsupported_distortion: write zero distortion instead of failing when the stream uses a model
            OpenCV cannot represent (inverse/modified Brown-Conrady, fisheye) with non-zero coefficients.

    Raises:
        CalibrationError: non-zero coefficients of a model OpenCV cannot represent, unless allowed.
    """
    coeffs = np.asarray(list(intr.coeffs), dtype=np.float64)
    model = _model_name(intr)
    if coeffs.shape != (5,):
        raise CalibrationError(
            f"RealSense {stream} stream: {coeffs.size} distortion coefficients, expected 5."
        )
    if model not in _OPENCV_COMPATIBLE and np.any(coeffs != 0):
        if not zero_unsupported_distortion:
            raise CalibrationError(
                f"RealSense {stream} stream: distortion model {model!r} with coefficients {coeffs.tolist()} "
                "has no OpenCV equivalent. Rerun with --zero-unsupported-distortion (fine when the "
                "coefficients are small), then calibrate the colour stream with the board: "
                "`attention-dp3-calibrate intrinsics --into <file>`."
            )
        coeffs = np.zeros(5)
    K = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]], dtype=np.float64)
    return CameraIntrinsics(width=int(intr.width), height=int(intr.height), K=K, dist=coeffs)


def extrinsics_from_rs(extr: Any) -> np.ndarray:
    """(4, 4) transform from a ``pyrealsense2.extrinsics`` (rotation: 9 floats column-major, translation: m).

    ``a.get_extrinsics_to(b)`` maps points of stream ``a``'s frame to stream ``b``'s, so
    ``depth.get_extrinsics_to(color)`` gives ``T_color_depth``.
    """
    R = np.asarray(list(extr.rotation), dtype=np.float64).reshape(3, 3, order="F")
    return rigid(R, np.asarray(list(extr.translation), dtype=np.float64))


def calibration_from_streams(
    color_profile: Any,
    depth_profile: Any,
    depth_scale_m: float,
    camera: str = "front",
    zero_unsupported_distortion: bool = False,
) -> CameraCalibration:
    """Build the calibration from the two video stream profiles and the depth scale.

    Args:
        color_profile, depth_profile: ``pyrealsense2.video_stream_profile`` objects (``get_intrinsics()``,
            ``get_extrinsics_to(other)``).
        depth_scale_m: metres per raw depth unit (``depth_sensor.get_depth_scale()``).
        camera: the LeRobot camera name.
        zero_unsupported_distortion: see :func:`intrinsics_from_rs`.
    """
    if not (np.isfinite(depth_scale_m) and depth_scale_m > 0):
        raise CalibrationError(
            f"RealSense: depth scale {depth_scale_m!r} is not a positive number of metres."
        )
    T_color_depth = extrinsics_from_rs(depth_profile.get_extrinsics_to(color_profile))
    return CameraCalibration(
        camera=camera,
        color=intrinsics_from_rs(color_profile.get_intrinsics(), "color", zero_unsupported_distortion),
        depth=intrinsics_from_rs(depth_profile.get_intrinsics(), "depth", zero_unsupported_distortion),
        depth_unit_m=float(depth_scale_m),
        T_color_depth=check_rigid_transform(T_color_depth, "T_color_depth", "RealSense"),
        T_base_color=np.eye(4),
    )


def calibration_from_profile(
    source: Any, camera: str = "front", zero_unsupported_distortion: bool = False
) -> CameraCalibration:
    """Read the calibration of a started RealSense pipeline.

    Args:
        source: a ``pyrealsense2.pipeline_profile`` (what ``pipeline.start()`` returns) or a connected
            LeRobot ``RealSenseCamera`` (its ``rs_profile``) with ``use_depth=True`` and no rotation.
        camera: the LeRobot camera name.
        zero_unsupported_distortion: see :func:`intrinsics_from_rs`.
    """
    import pyrealsense2 as rs

    if hasattr(source, "rs_profile"):
        if getattr(source, "rotation", None) is not None:
            raise CalibrationError(
                f"RealSense {source}: the LeRobot camera rotates its images; the calibration describes "
                "unrotated streams. Use rotation NO_ROTATION for a calibrated camera."
            )
        if source.rs_profile is None:
            raise CalibrationError(f"RealSense {source}: not connected. Call connect() first.")
        source = source.rs_profile
    streams = {s.stream_type(): s for s in source.get_streams()}
    for kind, flag in ((rs.stream.color, "use_rgb"), (rs.stream.depth, "use_depth")):
        if kind not in streams:
            raise CalibrationError(
                f"RealSense: the pipeline has no {kind} stream. Enable both colour and depth ({flag}=True)."
            )
    return calibration_from_streams(
        streams[rs.stream.color].as_video_stream_profile(),
        streams[rs.stream.depth].as_video_stream_profile(),
        source.get_device().first_depth_sensor().get_depth_scale(),
        camera=camera,
        zero_unsupported_distortion=zero_unsupported_distortion,
    )


def read_connected_realsense(
    serial: str | None = None,
    width: int = 640,
    height: int = 480,
    fps: int = 30,
    camera: str = "front",
    zero_unsupported_distortion: bool = False,
) -> CameraCalibration:
    """Start colour (rgb8) and depth (z16) streams at ``width`` x ``height``, read the calibration, stop.

    Args:
        serial: the camera's serial number; default the first RealSense found.
        width, height, fps: the stream mode LeRobot will record with.
        camera: the LeRobot camera name.
        zero_unsupported_distortion: see :func:`intrinsics_from_rs`.
    """
    try:
        import pyrealsense2 as rs
    except ImportError as e:
        raise CalibrationError(
            "RealSense: pyrealsense2 is not installed. pip install "
            "'lerobot_policy_attention_dp3[realsense]' (Linux also needs libusb-1.0-0)."
        ) from e
    config = rs.config()
    if serial:
        config.enable_device(serial)
    config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
    config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    pipeline = rs.pipeline()
    try:
        profile = pipeline.start(config)
    except RuntimeError as e:
        raise CalibrationError(
            f"RealSense {serial or '(first found)'}: cannot start {width}x{height}@{fps} colour+depth ({e}). "
            "Check the USB 3 connection, the serial number, and that the mode exists for this model."
        ) from e
    try:
        return calibration_from_profile(profile, camera, zero_unsupported_distortion)
    finally:
        pipeline.stop()
