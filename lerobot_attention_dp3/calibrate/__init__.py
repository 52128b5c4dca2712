"""Camera calibration tools for an RGB-D camera watching an SO-101 arm.

Every tool writes the ``lerobot_attention_dp3.calibration/1`` JSON of
:mod:`lerobot_attention_dp3.perception.calibration` through :meth:`CameraCalibration.save`:

- :mod:`.charuco`: printable ChArUco board, detection, intrinsics and distortion, board pose.
- :mod:`.realsense`: intrinsics, depth unit and depth-to-colour transform read from a RealSense.
- :mod:`.handeye`: SO-101 forward kinematics, camera-to-base by eye-to-hand hand-eye calibration or
  from a board lying at a measured pose on the table.
- :mod:`.check`: the base frame and the workspace box drawn over a colour frame.
- :mod:`.cli`: the ``attention-dp3-calibrate`` command.
"""
