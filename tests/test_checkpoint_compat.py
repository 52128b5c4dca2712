"""Checkpoints saved by earlier versions of the plugin still load and predict what they predicted."""

import json
from pathlib import Path

import draccus
import pytest
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from safetensors.torch import load_file

from lerobot_attention_dp3 import AttentionDP3Policy
from lerobot_attention_dp3.configuration_attention_dp3 import AttentionDP3Config

CHECKPOINT = Path(__file__).parent / "data" / "checkpoint_0_1_0"


def test_checkpoint_saved_before_the_inference_package_predicts_the_same_chunk():
    reference = load_file(str(CHECKPOINT / "reference_actions.safetensors"))
    observation = {k.replace("__", "."): v for k, v in reference.items() if k.startswith("observation__")}
    policy = AttentionDP3Policy.from_pretrained(CHECKPOINT).eval()
    got = policy.predict_action_chunk(observation, noise=reference["noise"])
    assert torch.allclose(got, reference["actions"], atol=1e-5)
    # The stock layers (no inference kernels) predict it too: the weights mean the same in both.
    policy.config.fast_inference = False
    assert torch.allclose(
        policy.predict_action_chunk(observation, noise=reference["noise"]), reference["actions"], atol=1e-5
    )


def test_checkpoint_keeps_the_field_encoder_it_was_trained_with():
    """The default field encoder changed (scalar, the paper's, until 0.1.0; gated now): a checkpoint saved
    before loads with the one it was trained with, the paper's, and its weights fit it key for key."""
    assert AttentionDP3Config().field_encoder == "gated"
    policy = AttentionDP3Policy.from_pretrained(CHECKPOINT)
    assert policy.config.field_encoder == "scalar"
    assert type(policy.model.field_encoder).__name__ == "TriFieldEncoder"
    saved = load_file(str(CHECKPOINT / "model.safetensors"))
    assert sorted(saved) == sorted(f"model.{k}" for k in policy.model.state_dict())


def test_saved_processor_configs_load_by_their_registered_step_names():
    cfg = AttentionDP3Config.from_pretrained(CHECKPOINT)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(CHECKPOINT))
    names = [type(step).__name__ for step in pre.steps]
    assert (
        "AttentionDP3SegmentationProcessorStep" in names and "AttentionDP3ObservationProcessorStep" in names
    )
    assert names.index("AttentionDP3ObservationProcessorStep") < names.index("NormalizerProcessorStep")
    assert len(post.steps) >= 1


@pytest.mark.parametrize("policy_type", ["attention_dp3", "dp3"])
def test_checkpoint_saved_before_the_config_layout_replays_its_actions(policy_type):
    """Checkpoints saved at 72fac8e (before the configs were regrouped and dp3 became the base) load with
    their settings, build the same processor steps and command the same actions from the same frames."""
    folder = Path(__file__).parent / "data" / f"checkpoint_72fac8e_{policy_type}"
    reference = load_file(str(folder / "reference_actions.safetensors"))
    cfg = PreTrainedConfig.from_pretrained(folder)
    assert cfg.type == policy_type
    assert (cfg.num_points, cfg.outlier_min_points, cfg.n_action_steps) == (64, 3, 4)
    assert cfg.state_names[-1] == "gripper.pos" and cfg.inference_dtype == "float32"
    if policy_type == "attention_dp3":
        assert (cfg.field_encoder, cfg.fusion, cfg.fields) == ("gated", "late", ["T", "I", "B"])
    policy = get_policy_class(policy_type).from_pretrained(folder).eval()
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(folder))
    assert "AttentionDP3ActionSafetyStep" in [type(step).__name__ for step in post.steps]
    actions = []
    for i in range(2):
        obs = {k.replace("__", ".")[:-2]: v for k, v in reference.items() if k.endswith(f"__{i}")}
        if policy_type == "dp3":
            obs.pop("observation.images.front_mask")
        batch = pre(obs)
        actions.append(post(policy.select_action(batch, noise=reference["noise"])))
    assert torch.allclose(torch.stack(actions), reference["actions"], atol=1e-4)
    chunk = policy.predict_action_chunk(batch, noise=reference["noise"])
    assert torch.allclose(chunk, reference["chunk"], atol=1e-5)


def test_an_old_dp3_training_config_resumes(tmp_path):
    """``lerobot-train --resume`` decodes the policy inside ``train_config.json`` through the policy-type
    registry, not ``from_pretrained``: the old dp3 config's inert attention settings must pass there too,
    and a dp3 config saves none of them again."""
    folder = Path(__file__).parent / "data" / "checkpoint_72fac8e_dp3"
    saved = json.loads((folder / "config.json").read_text())
    assert saved["fields"] == [] and "mask_source" in saved
    cfg = draccus.decode(PreTrainedConfig, saved)
    assert cfg.type == "dp3" and cfg.num_points == 64 and cfg.fields == []  # read, and read by nothing
    cfg._save_pretrained(tmp_path)
    resaved = json.loads((tmp_path / "config.json").read_text())
    assert not {"fields", "mask_source", "field_encoder"} & set(resaved)
