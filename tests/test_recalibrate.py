"""A checkpoint recalibrated for another camera: both stored copies change, the policy still loads."""

import json

import numpy as np
import pytest

from lerobot_attention_dp3 import AttentionDP3Policy
from lerobot_attention_dp3.processor_attention_dp3 import make_attention_dp3_pre_post_processors
from lerobot_attention_dp3.recalibrate import recalibrate
from lerobot_attention_dp3.synthetic import make_calibration
from tests.test_modeling import config


def test_recalibrate_rewrites_config_and_preprocessor(tmp_path):
    cfg = config()
    policy = AttentionDP3Policy(cfg)
    policy.save_pretrained(tmp_path / "ckpt")
    pre, _ = make_attention_dp3_pre_post_processors(cfg)
    pre.save_pretrained(tmp_path / "ckpt")
    new = make_calibration(320, 240)
    new.T_base_color[0, 3] += 0.1
    new.save(tmp_path / "new.json")
    out = recalibrate(tmp_path / "ckpt", tmp_path / "new.json", tmp_path / "out")
    saved = json.loads((out / "config.json").read_text())["calibration"]
    step = json.loads((out / "policy_preprocessor.json").read_text())["steps"][3]["config"]["calibration"]
    assert saved == step == new.to_dict()
    assert np.allclose(json.loads((tmp_path / "ckpt" / "config.json").read_text())["calibration"]["T_base_color"],
                       make_calibration(160, 120).T_base_color)  # the source is untouched
    assert AttentionDP3Policy.from_pretrained(out).config.calibration["color"]["width"] == 320
    wrong = make_calibration(160, 120, camera="wrist")
    wrong.save(tmp_path / "wrist.json")
    with pytest.raises(ValueError, match="camera"):
        recalibrate(tmp_path / "ckpt", tmp_path / "wrist.json", tmp_path / "out2")
