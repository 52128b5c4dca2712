"""Write the simulated RGB-D camera's calibration JSON (the project's calibration format).

    python -m lerobot_attention_dp3.sim.export_calibration --out calibration/so101_sim_front.json

The intrinsics and the camera pose in the robot base frame are computed from the compiled MuJoCo model
(:meth:`lerobot_attention_dp3.sim.env.SO101ClutterPickEnv.camera_calibration`); ``--width/--height``
export the same camera at another resolution.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from lerobot_attention_dp3.perception.calibration import CameraCalibration
from lerobot_attention_dp3.sim.env import SO101ClutterPickEnv
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig


def simulated_camera_calibration(
    camera: RGBDCameraConfig = RGBDCameraConfig(),  # noqa: B008 (frozen dataclass)
) -> CameraCalibration:
    """Calibration of ``camera`` in the simulated scene (no rendering context is opened)."""
    env = SO101ClutterPickEnv(camera=camera)
    try:
        env.reset(seed=0)
        return env.camera_calibration()
    finally:
        env.close()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--out", type=Path, required=True, help="JSON file to write")
    parser.add_argument("--width", type=int, default=RGBDCameraConfig.width, help="image width in pixels")
    parser.add_argument("--height", type=int, default=RGBDCameraConfig.height, help="image height in pixels")
    parser.add_argument("--camera-name", default=RGBDCameraConfig.name, help="LeRobot camera name")
    args = parser.parse_args(argv)
    calibration = simulated_camera_calibration(
        RGBDCameraConfig(name=args.camera_name, width=args.width, height=args.height)
    )
    args.out.parent.mkdir(parents=True, exist_ok=True)
    calibration.save(args.out)
    print(f"Wrote {args.out} ({args.width}x{args.height}, camera '{args.camera_name}').")


if __name__ == "__main__":
    main()
