"""The clutter benchmark's training: each variant trained by ``lerobot-train`` in a subprocess (resumed
where it stopped), and the learning curve of its saved checkpoints."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from lerobot_attention_dp3.sim.benchmark.evaluation import evaluate_variant
from lerobot_attention_dp3.sim.benchmark.settings import VARIANTS, WORKSPACE_MAX, WORKSPACE_MIN
from lerobot_attention_dp3.sim.benchmark.stats import wilson_interval
from lerobot_attention_dp3.sim.record import DEFAULT_REPO_ID


def _last_step(run: Path) -> int:
    state = run / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"] if state.is_file() else 0


def train(variant: str, dataset: Path, run: Path, args: argparse.Namespace) -> Path:
    """Train one variant with lerobot-train (resuming an interrupted run); returns its pretrained_model."""
    checkpoint = run / "checkpoints" / "last" / "pretrained_model"
    done = _last_step(run)
    if done >= args.steps:
        return checkpoint
    common = [f"--steps={args.steps}", f"--save_freq={args.save_freq}", "--log_freq=100",
              f"--num_workers={args.num_workers}"]
    if done:
        command = [
            f"--config_path={checkpoint / 'train_config.json'}", "--resume=true", f"--output_dir={run}"
        ]
    else:
        command = [
            *VARIANTS[variant],
            f"--policy.calibration_file={dataset / 'calibration.json'}",
            f"--policy.workspace_min=[{','.join(map(str, [*WORKSPACE_MIN[:2], args.crop_floor]))}]",
            f"--policy.workspace_max=[{','.join(map(str, WORKSPACE_MAX))}]",
            f"--policy.outlier_min_points={args.outlier_min_points}",
            f"--policy.unet_preset={args.unet_preset}",
            f"--policy.num_points={args.num_points}",
            f"--policy.n_obs_steps={args.n_obs_steps}",
            f"--policy.scheduler_warmup_steps={min(500, args.steps // 10)}",
            "--policy.rollout_safety=false",
            "--policy.push_to_hub=false",
            f"--policy.device={args.device}",
            f"--dataset.repo_id={DEFAULT_REPO_ID}",
            f"--dataset.root={dataset}",
            # Clouds computed once for the dataset, shared by the variants with the same preprocessing.
            f"--policy.point_cloud_cache_dir={dataset.parent / 'point_cloud_cache'}",
            f"--output_dir={run}",
            f"--batch_size={args.batch_size}",
            f"--seed={args.seed}",
        ]
    print(f"[train {variant}] lerobot-train {' '.join(command + common)}", flush=True)
    subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", *command, *common], check=True)
    return checkpoint


def learning_curve(variant: str, run: Path, out_dir: Path, args: argparse.Namespace) -> list[dict]:
    """Success at 0 distractors of every saved checkpoint of ``run``: ``[{"step", "successes",
    "episodes", "success_rate", "ci95", "outcomes"}]`` in step order (each evaluation cached)."""
    points = []
    for checkpoint in sorted((run / "checkpoints").glob("[0-9]*")):
        step = int(checkpoint.name)
        result = evaluate_variant(
            checkpoint / "pretrained_model", "gt", out_dir / f"{variant}__step{step}.json", args,
            levels=[0], episodes=args.curve_episodes,
        )
        level = result["levels"][0]
        points.append({
            "step": step, "successes": level["successes"], "episodes": level["episodes"],
            "success_rate": level["success_rate"],
            "ci95": list(wilson_interval(level["successes"], level["episodes"])),
            "outcomes": level["outcomes"],
        })
    return points
