"""The calibration JSON: round trip, derived transforms and every malformed input's error."""

import json

import numpy as np
import pytest

from lerobot_attention_dp3.perception.calibration import SCHEMA, CalibrationError, CameraCalibration
from lerobot_attention_dp3.tools.synthetic import make_calibration


def valid_dict() -> dict:
    return make_calibration(160, 120).to_dict()


def test_round_trip_and_inverse(tmp_path):
    calib = make_calibration(160, 120)
    path = tmp_path / "cam.json"
    calib.save(path)
    loaded = CameraCalibration.load(path)
    assert loaded.to_dict() == calib.to_dict()
    assert json.loads(path.read_text())["schema"] == SCHEMA
    assert np.allclose(loaded.T_color_base @ loaded.T_base_color, np.eye(4))
    assert np.allclose(loaded.T_base_depth, loaded.T_base_color @ loaded.T_color_depth)


def test_dist_is_optional():
    d = valid_dict()
    del d["color"]["dist"]
    assert CameraCalibration.from_dict(d).color.dist.tolist() == [0.0] * 5


def test_missing_file_names_the_flag(tmp_path):
    with pytest.raises(CalibrationError, match=r"--policy.calibration_file"):
        CameraCalibration.load(tmp_path / "nope.json")


def test_malformed_json(tmp_path):
    path = tmp_path / "bad.json"
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        CameraCalibration.load(path)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda d: d.update(schema="other/1"), "schema"),
        (lambda d: d.pop("T_base_color"), "'T_base_color' is missing"),
        (lambda d: d["color"].pop("K"), "'color.K' is missing"),
        (lambda d: d["color"].update(K=[[0, 0, 80], [0, 100, 60], [0, 0, 1]]), "non-positive focal length"),
        (lambda d: d["depth"].update(K=[[100, 0, 80], [0, -5, 60], [0, 0, 1]]), "non-positive focal length"),
        (lambda d: d["depth"].update(K=[[100, 0], [0, 100]]), "shape"),
        (lambda d: d["depth"].update(unit_m=0), "unit_m"),
        (lambda d: d["depth"].update(width=0), "size"),
        (lambda d: d["color"].update(dist=[0.1, 0.2]), "color.dist"),
        (lambda d: d.update(T_color_depth=np.diag([2.0, 2.0, 2.0, 1.0]).tolist()), "not a rigid transform"),
        (lambda d: d.update(T_color_depth=np.diag([1.0, 1.0, -1.0, 1.0]).tolist()), "not a rigid transform"),
        (
            lambda d: d.update(T_base_color=[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]]),
            "last row",
        ),
        (lambda d: d.update(T_base_color=[[float("nan")] * 4] * 4), "NaN"),
        (lambda d: d.update(camera=""), "camera"),
    ],
)
def test_bad_calibrations_name_the_field(edit, message):
    d = valid_dict()
    edit(d)
    with pytest.raises(CalibrationError, match=message):
        CameraCalibration.from_dict(d)


def test_require_camera_names_both_cameras_and_the_fix():
    calib = make_calibration(160, 120, camera="wrist")
    calib.require_camera("wrist", "in the policy config")
    with pytest.raises(ValueError, match="Calibration in the policy config: ") as raised:
        calib.require_camera("front", "in the policy config")
    message = str(raised.value)
    assert "camera 'wrist'" in message and "camera 'front'" in message
    assert "calibration file of camera 'front'" in message and "--policy.camera=wrist" in message
