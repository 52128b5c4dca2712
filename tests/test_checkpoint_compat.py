"""Checkpoints saved by earlier versions of the plugin still load and predict what they predicted."""

from pathlib import Path

import torch
from lerobot.policies.factory import make_pre_post_processors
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


def test_saved_processor_configs_load_by_their_registered_step_names():
    cfg = AttentionDP3Config.from_pretrained(CHECKPOINT)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(CHECKPOINT))
    names = [type(step).__name__ for step in pre.steps]
    assert (
        "AttentionDP3SegmentationProcessorStep" in names and "AttentionDP3ObservationProcessorStep" in names
    )
    assert names.index("AttentionDP3ObservationProcessorStep") < names.index("NormalizerProcessorStep")
    assert len(post.steps) >= 1
