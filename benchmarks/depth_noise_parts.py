"""Which part of a RealSense's depth error costs a checkpoint its success, and what the crop filter restores.

Evaluates one checkpoint through the robot's pipeline (``SimulatedArmPolicy``, as the benchmark's
perception conditions do) with the depth error of
:class:`lerobot_attention_dp3.sim.perception.RealSenseDepthNoise` taken apart: ``quantisation`` (1 mm
steps, random holes and occlusion shadows, no noise), ``independent`` (the noise, all of it independent
per pixel, no random holes), ``correlated`` (the model's half-correlated noise, no random holes) and
``full`` (the whole model). Every part keeps the 1 mm quantisation and the shadows. With
``--outlier-min-points K`` it evaluates a temporary copy of the checkpoint whose observation step drops
the points of 1 cm voxels holding fewer than K points (``outlier_min_points``), as if trained with it.

    MUJOCO_GL=egl python benchmarks/depth_noise_parts.py --checkpoint OUT/checkpoints/last/pretrained_model \\
        [--parts quantisation independent correlated full] [--episodes 20] [--level 0] \\
        [--outlier-min-points 3] [--out parts.json]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

from lerobot_attention_dp3.robot.checkpoint import load_checkpoint_config, write_checkpoint
from lerobot_attention_dp3.sim.evaluate import SimulatedArmPolicy, evaluate
from lerobot_attention_dp3.sim.perception import PerceptionConfig, RealSenseDepthNoise

PARTS = {
    "quantisation": RealSenseDepthNoise(subpixel_rms=0.0),
    "independent": RealSenseDepthNoise(correlated_fraction=0.0, hole_fraction=0.0),
    "correlated": RealSenseDepthNoise(hole_fraction=0.0),
    "full": RealSenseDepthNoise(),
}


def with_outlier_filter(checkpoint: Path, min_points: int, folder: Path) -> Path:
    """A copy of ``checkpoint`` in ``folder`` whose config, and the observation step derived from it,
    have ``outlier_min_points = min_points``."""
    config = replace(load_checkpoint_config(checkpoint), outlier_min_points=min_points)
    return write_checkpoint(checkpoint, config, output=folder / "checkpoint")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=list(PARTS))
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--level", type=int, default=0, help="distractors")
    parser.add_argument("--n-action-steps", type=int, default=4)
    parser.add_argument("--outlier-min-points", type=int, default=0, help="0: the checkpoint as it is")
    parser.add_argument("--out", type=Path, help="write every episode's outcome here (JSON)")
    args = parser.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as folder:
        checkpoint = args.checkpoint
        if args.outlier_min_points:
            checkpoint = with_outlier_filter(args.checkpoint, args.outlier_min_points, Path(folder))
        for part in args.parts:
            policy = SimulatedArmPolicy(checkpoint, n_action_steps=args.n_action_steps)
            result = evaluate(policy, levels=[args.level], episodes_per_level=args.episodes,
                              perception=PerceptionConfig(depth=PARTS[part]), progress=False)
            level = result.levels[0]
            failures = ", ".join(f"{k} {v}" for k, v in level.outcomes.items() if v and k != "success")
            print(f"{part}: {level.successes}/{level.episodes} at {args.level} distractors"
                  f" (outlier_min_points {args.outlier_min_points}); failures: {failures or 'none'}",
                  flush=True)
            results[part] = result.to_dict()
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"config": {k: str(v) for k, v in vars(args).items() if k != "out"},
                                        "results": results}, indent=2) + "\n")
        print(f"Wrote {args.out}")


if __name__ == "__main__":
    main()
