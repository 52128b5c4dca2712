"""What the attention branch gets to see in the clutter benchmark, per distractor level.

For the first frame of each evaluation episode (the benchmark's seeds and distractors) it prints:

- the target's share of the image (ground-truth mask pixels);
- the colour segmenter's IoU against the ground-truth mask (mask quality of the ``hsv`` condition);
- how many of the sampled points the mask lifts onto the target (``A_T = 1``), with plain farthest
  point sampling and with the ``target_points`` share of the benchmark's ``attn_target_points``
  (our extension).

With ``--policy-path`` (one or more trained checkpoints) it also measures what the distractors do to
each checkpoint's observation encoders on the same frames. Every level shows the same cube at the same
pose with distractors added, and the arm starts at the same pose, so a good encoder's output should stay
where it is at level 0. Per encoder (the point cloud's ``z_pc``; the attention branch's ``z_attn``):

- *spread*: the mean distance of a level-0 feature from the level-0 mean (how far the cube's pose moves
  it: the signal the policy must read);
- *shift at level k*: the mean distance between the same seed's features at level k and level 0, in
  units of that spread. Above 1, the distractors move the feature further than the cube's pose does.

    MUJOCO_GL=egl python benchmarks/clutter_diagnostics.py [--episodes 20] [--num-points 512] \
        [--policy-path OUT/train/dp3/checkpoints/last/pretrained_model ...]
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch
from lerobot.processor import TransitionKey

from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, camera_keys
from lerobot_attention_dp3.perception.segmentation import HsvSegmenter
from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3ObservationProcessorStep
from lerobot_attention_dp3.sim.benchmark.settings import (
    HSV_TARGET,
    TARGET_POINTS,
    WORKSPACE_MAX,
    WORKSPACE_MIN,
)
from lerobot_attention_dp3.sim.env import SO101ClutterPickEnv
from lerobot_attention_dp3.sim.evaluate import evaluation_seeds, load_lerobot_policy, policy_observation


def lifted_target_points(step: AttentionDP3ObservationProcessorStep, frame: dict[str, np.ndarray]) -> int:
    """Number of sampled points whose targetness is 1 for one rendered frame, handed over as the
    evaluation hands it to a policy."""
    observation = policy_observation(frame)
    out = step({TransitionKey.OBSERVATION: observation, TransitionKey.ACTION: None})[
        TransitionKey.OBSERVATION
    ]
    return int((out[OBS_ATTENTION_FIELDS][0, :, 0] > 0.5).sum())


@torch.no_grad()
def encoder_features(policy, preprocessor, frame: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The observation encoders' outputs for one rendered frame, as the policy's inference model computes
    them for its global conditioning: ``{"z_pc": (encoder_output_dim,), "z_attn": (field_feature_dim,)}``
    (``z_attn`` only for a policy with a separate attention branch; the state's part is left out)."""
    batch = preprocessor(policy_observation(frame))
    batch = {k: policy._with_time_axis(k, batch[k]) for k in policy._observation_keys}
    model = policy._inference_model()
    cfg = policy.config
    cond = model._prepare_global_conditioning(batch)[0].reshape(cfg.n_obs_steps, -1)[-1].numpy()
    features = {"z_pc": cond[: cfg.encoder_output_dim]}
    if model.field_encoder is not None:
        features["z_attn"] = cond[cfg.encoder_output_dim + cfg.state_output_dim :]
    return features


def distractor_shift(features: dict[int, list[np.ndarray]]) -> tuple[float, dict[int, float]]:
    """``features[level][i]``: one encoder's output ``(D,)`` for seed ``i`` at that level (level 0 present).

    Returns the level-0 spread (mean distance from the level-0 mean) and, per level, the mean distance
    between the same seed's features at that level and at level 0 in units of that spread.
    """
    clean = np.stack(features[0])
    spread = float(np.linalg.norm(clean - clean.mean(axis=0), axis=1).mean())
    shifts = {
        level: float(np.linalg.norm(np.stack(rows) - clean, axis=1).mean()) / max(spread, 1e-12)
        for level, rows in features.items()
    }
    return spread, shifts


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="evaluation seeds per level")
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--num-points", type=int, default=512)
    parser.add_argument(
        "--policy-path", nargs="*", default=[],
        help="trained checkpoints (pretrained_model folders) whose encoders to measure on the same frames",
    )
    args = parser.parse_args()
    if args.policy_path and 0 not in args.levels:
        parser.error("--policy-path measures shifts against level 0: include 0 in --levels.")
    policies = {path: load_lerobot_policy(path)[:2] for path in args.policy_path}
    # features[path][encoder][level]: one (D,) array per seed
    features = {path: {} for path in policies}

    env = SO101ClutterPickEnv(distractor_set="eval", max_distractors=max(args.levels))
    env.reset(seed=0)
    calibration = env.camera_calibration().to_dict()
    steps = {
        share: AttentionDP3ObservationProcessorStep(
            calibration=calibration, workspace_min=WORKSPACE_MIN, workspace_max=WORKSPACE_MAX,
            num_points=args.num_points, target_points=share, cache_frames=0,
        )
        for share in (0.0, TARGET_POINTS)
    }
    hsv = HsvSegmenter(**HSV_TARGET)
    print(f"{args.episodes} evaluation seeds per level, first frame, {args.num_points} points")
    print("| distractors | target pixels | HSV IoU mean (min) | target points, FPS "
          f"| target points, target_points={TARGET_POINTS} |")
    print("|---|---|---|---|---|")
    try:
        for level in args.levels:
            pixels, ious, plain, reserved = [], [], [], []
            for seed in evaluation_seeds(args.episodes):
                env.reset(seed=seed, options={"num_distractors": level})
                frame = env.render_observation()
                truth = frame[camera_keys(env.camera.name).mask][..., 0] > 127
                guess = hsv.segment_frame(frame[camera_keys(env.camera.name).rgb])
                pixels.append(truth.mean())
                ious.append((truth & guess).sum() / max(1, (truth | guess).sum()))
                plain.append(lifted_target_points(steps[0.0], frame))
                reserved.append(lifted_target_points(steps[TARGET_POINTS], frame))
                for path, (policy, preprocessor) in policies.items():
                    for name, z in encoder_features(policy, preprocessor, frame).items():
                        features[path].setdefault(name, {}).setdefault(level, []).append(z)
            print(
                f"| {level} | {100 * statistics.mean(pixels):.2f} % "
                f"| {statistics.mean(ious):.3f} ({min(ious):.3f}) "
                f"| {statistics.mean(plain):.1f} (min {min(plain)}) "
                f"| {statistics.mean(reserved):.1f} (min {min(reserved)}) |",
                flush=True,
            )
    finally:
        env.close()
    if policies:
        print("\nEncoder outputs moved by the distractors (in units of the level-0 spread over cube poses)")
        levels = " | ".join(f"shift at {k}" for k in args.levels)
        print(f"| checkpoint | encoder | level-0 spread | {levels} |")
        print(f"|---|---|---|{'---|' * len(args.levels)}")
        for path, encoders in features.items():
            for name, by_level in encoders.items():
                spread, shifts = distractor_shift(by_level)
                cells = " | ".join(f"{shifts[k]:.2f}" for k in args.levels)
                print(f"| {path} | {name} | {spread:.3f} | {cells} |")


if __name__ == "__main__":
    main()
