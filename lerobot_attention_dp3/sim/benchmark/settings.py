"""The clutter benchmark's fixed facts: its policy variants, workspace box, colour thresholds and the
settings of the README's main job."""

from __future__ import annotations

# attn_target_points: the share of the sampled points reserved for the target (our extension).
TARGET_POINTS = 0.25
# The paper's exact model, the reference row: its scalar field encoders, trained without augmentations.
NO_AUGMENTATION = "--policy.augmentation.enabled=false"
PAPER = ["--policy.type=attention_dp3", "--policy.field_encoder=scalar", NO_AUGMENTATION]
VARIANTS: dict[str, list[str]] = {
    "dp3": ["--policy.type=dp3"],
    "attention_dp3": ["--policy.type=attention_dp3"],  # the plugin's defaults
    "attn_paper": PAPER,
    "attn_geometric": ["--policy.type=attention_dp3", "--policy.field_encoder=geometric", NO_AUGMENTATION],
    "attn_gated": ["--policy.type=attention_dp3", "--policy.field_encoder=gated", NO_AUGMENTATION],
    "attn_anchored": ["--policy.type=attention_dp3", "--policy.field_encoder=anchored"],
    "attn_target_points": [*PAPER, f"--policy.target_points={TARGET_POINTS}"],
    "attn_shared": [*PAPER, "--policy.fusion=shared"],
    "attn_early": [*PAPER, "--policy.fusion=early"],
    **{
        f"attn_{fields}": [*PAPER, f"--policy.fields=[{','.join(fields)}]"]
        for fields in ("T", "I", "B", "TI", "TB", "IB")
    },
}
WORKSPACE_MIN = [0.0, -0.3, 0.005]
WORKSPACE_MAX = [0.45, 0.3, 0.35]
# Colour thresholds of the magenta cube under the simulator's lighting (IoU 0.99 against ground truth).
HSV_TARGET = {"hue": (285.0, 320.0), "saturation": (0.3, 1.0), "value": (0.2, 1.0)}

# The main job's settings: about 15 minutes on a 2-core CPU, after which the default policy picks the
# cube (BENCHMARKS.md, "The main job's budget"). Everything else is the benchmark's default recipe.
QUICK = {"variants": ["attention_dp3"], "episodes": 30, "steps": 2000, "save_freq": 2000, "batch_size": 16,
         "levels": [0, 3], "eval_episodes": 10, "curve_episodes": 0}
