"""How ``checkpoint_72fac8e_attention_dp3/`` and ``checkpoint_72fac8e_dp3/`` were made.

Run once with the plugin at commit 72fac8e (``python tests/data/make_checkpoints_72fac8e.py tests/data``):
tiny randomly initialised policies with rollout safety steps, their processor configs, two frames of
a synthetic scene and the actions the pipelines commanded from them. Kept as the record of what the
folders hold; later code need not run it.
"""
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from safetensors.torch import save_file

from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.processor_attention_dp3 import make_attention_dp3_pre_post_processors
from lerobot_attention_dp3.tools.synthetic import Scene, make_calibration, render

out = Path(sys.argv[1])
JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")
NAMES = [f"{j}.pos" for j in JOINTS]
calib = make_calibration(160, 120)
stats = {
    "observation.state": {"min": torch.full((6,), -90.0), "max": torch.full((6,), 90.0)},
    "action": {"min": torch.tensor([-90.0] * 5 + [0.0]), "max": torch.tensor([90.0] * 5 + [100.0])},
}
for name, cls, policy_cls in (("attention_dp3", AttentionDP3Config, AttentionDP3Policy),
                              ("dp3", DP3Config, DP3Policy)):
    torch.manual_seed(0)
    cfg = cls(calibration=calib.to_dict(), unet_preset="tiny", num_points=64, device="cpu",
              pointnet_hidden_dims=[16, 16, 16], field_hidden_dims=[8, 8], workspace_min=[0.0, -0.3, 0.005],
              workspace_max=[0.45, 0.3, 0.3], outlier_min_points=3, inference_dtype="float32",
              state_names=NAMES, action_names=NAMES, diffusion_step_embed_dim=32, encoder_output_dim=32,
              state_hidden_dim=16, state_output_dim=16, field_feature_dim=16, n_action_steps=4)
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
        "observation.images.front_depth": PolicyFeature(FeatureType.VISUAL, (1, 96, 128)),
        **({"observation.images.front_mask": PolicyFeature(FeatureType.VISUAL, (3, 120, 160))}
           if name == "attention_dp3" else {}),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (6,))}
    policy = policy_cls(cfg).eval()
    pre, post = make_attention_dp3_pre_post_processors(cfg, stats)
    folder = out / f"checkpoint_72fac8e_{name}"
    policy.save_pretrained(folder)
    pre.save_pretrained(folder)
    post.save_pretrained(folder)
    frames = [render(Scene.sample(np.random.default_rng(s), 2), calib) for s in (1, 2)]
    reference = {}
    for i, frame in enumerate(frames):
        for key in ("depth", "mask"):
            image = torch.from_numpy(frame[key]).permute(2, 0, 1).contiguous()
            reference[f"observation__images__front_{key}__{i}"] = image
        reference[f"observation__state__{i}"] = torch.tensor([10.0, -20.0, 30.0, 5.0, 0.0, 50.0]) + i
    g = torch.Generator().manual_seed(3)
    reference["noise"] = torch.randn(1, cfg.horizon, 6, generator=g)
    actions = []
    for i in range(2):
        obs = {k.replace("__", ".")[:-2]: v for k, v in reference.items() if k.endswith(f"__{i}")}
        if name == "dp3":
            obs.pop("observation.images.front_mask")
        batch = pre(obs)
        actions.append(post(policy.select_action(batch, noise=reference["noise"])))
    reference["actions"] = torch.stack(actions)
    reference["chunk"] = policy.predict_action_chunk(batch, noise=reference["noise"])
    save_file(reference, str(folder / "reference_actions.safetensors"))
    print(name, reference["actions"], reference["chunk"].shape, sorted(p.name for p in folder.iterdir()))
