"""Reconfiguring a checkpoint: the policy config owns the settings, the saved steps follow it, and the
policy still loads."""

import json
import logging

import numpy as np
import pytest

from lerobot_attention_dp3 import AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.modeling_attention_dp3 import CheckpointMismatchError
from lerobot_attention_dp3.processor_attention_dp3 import (
    make_attention_dp3_pre_post_processors,
    make_dp3_pre_post_processors,
)
from lerobot_attention_dp3.robot.checkpoint import (
    OBSERVATION_STEP,
    SEGMENTATION_STEP,
    configure_checkpoint,
    load_checkpoint_config,
)
from lerobot_attention_dp3.tools.synthetic import make_calibration
from tests.test_modeling import config


def test_new_calibration_rewrites_config_and_preprocessor(tmp_path):
    cfg = config()
    policy = AttentionDP3Policy(cfg)
    policy.save_pretrained(tmp_path / "ckpt")
    pre, _ = make_attention_dp3_pre_post_processors(cfg)
    pre.save_pretrained(tmp_path / "ckpt")
    new = make_calibration(320, 240)
    new.T_base_color[0, 3] += 0.1
    new.save(tmp_path / "new.json")
    out = configure_checkpoint(tmp_path / "ckpt", tmp_path / "out", calibration_file=tmp_path / "new.json")
    saved = json.loads((out / "config.json").read_text())["calibration"]
    steps = json.loads((out / "policy_preprocessor.json").read_text())["steps"]
    (step,) = [
        s["config"]["calibration"]
        for s in steps
        if s["registry_name"] == "attention_dp3_observation_processor"
    ]
    assert saved == step == new.to_dict()
    assert np.allclose(
        json.loads((tmp_path / "ckpt" / "config.json").read_text())["calibration"]["T_base_color"],
        make_calibration(160, 120).T_base_color,
    )  # the source is untouched
    assert AttentionDP3Policy.from_pretrained(out).config.calibration["color"]["width"] == 320
    wrong = make_calibration(160, 120, camera="wrist")
    wrong.save(tmp_path / "wrist.json")
    with pytest.raises(ValueError, match="camera"):
        configure_checkpoint(tmp_path / "ckpt", tmp_path / "out2", calibration_file=tmp_path / "wrist.json")


def test_new_calibration_for_a_dp3_checkpoint(tmp_path):
    """dp3 has no mask or RGB key of its own: its depth input follows the new camera mode."""
    cfg = config(DP3Config)
    del cfg.input_features["observation.images.front"], cfg.input_features["observation.images.front_mask"]
    DP3Policy(cfg).save_pretrained(tmp_path / "ckpt")
    make_dp3_pre_post_processors(cfg)[0].save_pretrained(tmp_path / "ckpt")
    make_calibration(320, 240).save(tmp_path / "new.json")
    out = configure_checkpoint(tmp_path / "ckpt", tmp_path / "out", calibration_file=tmp_path / "new.json")
    loaded = DP3Policy.from_pretrained(out).config
    assert loaded.calibration["depth"]["width"] == 256
    assert tuple(loaded.input_features["observation.images.front_depth"].shape) == (1, 192, 256)


def test_mask_source_switch_builds_the_segmenter(tmp_path):
    cfg = config()
    AttentionDP3Policy(cfg).save_pretrained(tmp_path / "ckpt")
    make_attention_dp3_pre_post_processors(cfg)[0].save_pretrained(tmp_path / "ckpt")
    out = configure_checkpoint(
        tmp_path / "ckpt", tmp_path / "hsv", mask_source="hsv", segmenter={"color": "purple"}
    )
    steps = json.loads((out / "policy_preprocessor.json").read_text())["steps"]
    (seg,) = [s["config"] for s in steps if s["registry_name"] == "attention_dp3_segmentation_processor"]
    assert seg["mask_source"] == "hsv" and seg["segmenter"] == {"color": "purple"}
    assert AttentionDP3Policy.from_pretrained(out).config.mask_source == "hsv"
    with pytest.raises(ValueError, match=r"colour|color"):
        configure_checkpoint(
            tmp_path / "ckpt", tmp_path / "bad", mask_source="hsv", segmenter={"color": "chartreuse"}
        )
    assert not (tmp_path / "bad").exists()


def test_rollout_segmenter_defaults_to_how_the_training_masks_were_made(tmp_path, caplog):
    caplog.set_level(logging.WARNING)  # the warnings are the subject, not other libraries' debug lines
    made = {"kind": "hsv", "hue": [280.0, 320.0], "saturation": [0.3, 1.0], "value": [0.2, 1.0],
            "morph_kernel": 3, "largest_component": True, "min_area": 0}
    cfg = config(mask_provenance={"segmenter": made, "prompt": "purple cube", "camera": "front"})
    policy = AttentionDP3Policy(cfg)
    policy.save_pretrained(tmp_path / "ckpt")
    make_attention_dp3_pre_post_processors(cfg)[0].save_pretrained(tmp_path / "ckpt")
    assert "Training masks made by `hsv`" in policy.requirements_markdown()  # the Hub model card
    out = configure_checkpoint(tmp_path / "ckpt", tmp_path / "same", mask_source="hsv")
    steps = json.loads((out / "policy_preprocessor.json").read_text())["steps"]
    (seg,) = [s["config"] for s in steps if s["registry_name"] == "attention_dp3_segmentation_processor"]
    assert seg["segmenter"] == {k: v for k, v in made.items() if k != "kind"}
    assert seg["prompt"] == "purple cube" and not caplog.records
    # The same settings given explicitly (missing ones at the constructor's defaults) do not warn.
    explicit = {k: v for k, v in made.items() if k not in ("kind", "morph_kernel", "min_area")}
    configure_checkpoint(tmp_path / "ckpt", tmp_path / "explicit", mask_source="hsv", segmenter=explicit)
    assert not caplog.records
    configure_checkpoint(tmp_path / "ckpt", tmp_path / "other", mask_source="hsv", segmenter={"color": "red"},
                         prompt="red cube")
    assert "differs from the one that made the training masks" in caplog.text
    assert "differs from the training masks' prompt 'purple cube'" in caplog.text


def test_saved_steps_are_derived_from_the_config(tmp_path):
    """After a reconfiguration the perception steps' saved settings are exactly what the processor
    factory derives from the rewritten config.json: one owner, no second copy to keep in step."""
    cfg = config()
    AttentionDP3Policy(cfg).save_pretrained(tmp_path / "ckpt")
    make_attention_dp3_pre_post_processors(cfg)[0].save_pretrained(tmp_path / "ckpt")
    new = make_calibration(320, 240)
    new.save(tmp_path / "new.json")
    out = configure_checkpoint(tmp_path / "ckpt", tmp_path / "out", calibration_file=tmp_path / "new.json",
                               mask_source="hsv", segmenter={"color": "purple"}, prompt="purple cube")
    owner = load_checkpoint_config(out)
    assert owner.calibration == new.to_dict() and owner.prompt == "purple cube"
    assert owner.input_features[owner.depth_key].shape == (1, new.depth.height, new.depth.width)
    pipeline = json.loads((out / "policy_preprocessor.json").read_text())
    steps = {s["registry_name"]: s["config"] for s in pipeline["steps"]}
    assert steps[OBSERVATION_STEP] == json.loads(json.dumps(owner.observation_step_settings()))
    assert steps[SEGMENTATION_STEP] == json.loads(json.dumps(owner.segmentation_step_settings()))


def test_a_workspace_changed_after_training_is_refused_at_load(tmp_path):
    """The weights keep the box they were trained in; a config.json edited to another box would crop one
    box and normalise by the other, so loading names both."""
    AttentionDP3Policy(config()).save_pretrained(tmp_path / "ckpt")
    path = tmp_path / "ckpt" / "config.json"
    saved = json.loads(path.read_text())
    saved["workspace_min"] = [v - 0.1 for v in saved["workspace_min"]]
    path.write_text(json.dumps(saved))
    with pytest.raises(CheckpointMismatchError, match=r"workspace_min .* trained in"):
        AttentionDP3Policy.from_pretrained(tmp_path / "ckpt")


def test_hub_checkpoint_is_configured_from_the_cache_and_pushed(tmp_path, monkeypatch, capsys):
    """attention-dp3-configure --checkpoint <repo id>: read from the Hub cache (offline here), configured into
    --output (the cache is left alone), uploaded with --push-to-hub; a repo id without --output, or one
    the cache lacks, is a one-line error."""
    import shutil

    from huggingface_hub import HfApi, constants

    from lerobot_attention_dp3.robot.configure import main

    cfg = config()
    AttentionDP3Policy(cfg).save_pretrained(tmp_path / "trained")
    pre, _ = make_attention_dp3_pre_post_processors(cfg)
    pre.save_pretrained(tmp_path / "trained")
    commit = "a" * 40
    repo = tmp_path / "hub" / "models--user--arm_policy"
    shutil.copytree(tmp_path / "trained", repo / "snapshots" / commit)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(commit)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    pushed = {}
    monkeypatch.setattr(HfApi, "create_repo", lambda self, repo_id, **kw: pushed.update(created=repo_id))
    monkeypatch.setattr(
        HfApi, "upload_folder",
        lambda self, folder_path, repo_id, **kw: pushed.update(folder=folder_path, repo=repo_id) or "commit",
    )
    main(["--checkpoint", "user/arm_policy", "--output", str(tmp_path / "arm"), "--mask-source", "hsv",
          "--segmenter", '{"color": "red"}', "--push-to-hub", "user/arm_policy_hsv"])
    assert pushed == {"created": "user/arm_policy_hsv", "folder": str(tmp_path / "arm"),
                      "repo": "user/arm_policy_hsv"}
    assert load_checkpoint_config(tmp_path / "arm").mask_source == "hsv"
    assert load_checkpoint_config(repo / "snapshots" / commit).mask_source == "observation"
    with pytest.raises(SystemExit):
        main(["--checkpoint", "user/arm_policy", "--mask-source", "hsv"])
    assert "give --output" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--checkpoint", "user/missing", "--output", str(tmp_path / "x"), "--mask-source", "hsv"])
    error = capsys.readouterr().err
    assert error.startswith("error: --checkpoint user/missing is neither a folder nor a Hub model")
