"""Quickstart: synthetic RGB-D dataset -> ``lerobot-train --policy.type=attention_dp3`` -> an action.

Runs the same path a user runs on real data: a LeRobot dataset with RGB, depth and mask, LeRobot's own
training CLI, then the checkpoint loaded in this process with its processors and queried like a robot
would query it (uint16 depth, one frame at a time).
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.configs import PreTrainedConfig
from lerobot.policies.factory import get_policy_class, make_pre_post_processors

from ..keys import camera_keys
from .synthetic import Scene, expert_episode, make_calibration, make_dataset, render

WORKSPACE_MIN = [0.0, -0.3, 0.002]
WORKSPACE_MAX = [0.45, 0.3, 0.3]


def train_command(
    policy_type: str, dataset: Path, output: Path, steps: int, batch_size: int, preset: str
) -> list[str]:
    """The ``lerobot-train`` invocation for the synthetic dataset (printed so users can copy it)."""
    return [
        sys.executable, "-m", "lerobot.scripts.lerobot_train",
        f"--policy.type={policy_type}",
        f"--policy.calibration_file={dataset / 'calibration.json'}",
        f"--policy.workspace_min=[{','.join(map(str, WORKSPACE_MIN))}]",
        f"--policy.workspace_max=[{','.join(map(str, WORKSPACE_MAX))}]",
        f"--policy.unet_preset={preset}",
        "--policy.num_points=256",
        "--policy.scheduler_warmup_steps=20",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        "--dataset.repo_id=local/synthetic_rgbd",
        f"--dataset.root={dataset}",
        f"--output_dir={output}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        f"--save_freq={steps}",
        "--log_freq=50",
        "--num_workers=0",
    ]


def query_checkpoint(checkpoint: Path, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Load a checkpoint like ``lerobot-rollout`` does and act on a new scene; returns (action, expert
    action)."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    policy = get_policy_class(config.type).from_pretrained(checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    rng = np.random.default_rng(seed)
    calib = make_calibration()
    scene = Scene.sample(rng, num_distractors=2)
    frame = render(scene, calib)
    states, actions = expert_episode(scene, rng, length=24)
    cam = camera_keys(calib.camera)
    observation = {
        cam.rgb: torch.from_numpy(frame["rgb"]).permute(2, 0, 1)[None].float() / 255,
        cam.depth: (
            torch.from_numpy(frame["depth"].astype(np.int32)).to(torch.uint16).permute(2, 0, 1)[None]
        ),
        cam.mask: torch.from_numpy(frame["mask"]).permute(2, 0, 1)[None].float() / 255,
        "observation.state": torch.from_numpy(states[0])[None],
        "task": ["pick up the magenta cube"],
    }
    policy.reset()
    with torch.inference_mode():
        action = postprocessor(policy.select_action(preprocessor(observation)))
    return action[0].numpy(), actions[0]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--output", default="outputs/quickstart", help="folder for the dataset and the run")
    parser.add_argument("--policy-type", default="attention_dp3", choices=["attention_dp3", "dp3"])
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--unet-preset", default="small")
    args = parser.parse_args(argv)

    output = Path(args.output).resolve()
    dataset = output / "dataset"
    if not dataset.exists():
        make_dataset(dataset, num_episodes=args.episodes)
    run = output / f"train_{args.policy_type}"
    shutil.rmtree(run, ignore_errors=True)
    command = train_command(args.policy_type, dataset, run, args.steps, args.batch_size, args.unet_preset)
    print(
        "Training with:\n  "
        + " ".join(command[2:]).replace("lerobot.scripts.lerobot_train", "lerobot-train")
    )
    subprocess.run(command, check=True)
    checkpoint = run / "checkpoints" / "last" / "pretrained_model"
    action, expert = query_checkpoint(checkpoint, seed=12345)
    np.set_printoptions(precision=3, suppress=True)
    print(f"checkpoint: {checkpoint}")
    print(f"policy action on a new scene: {action}")
    print(f"expert action on that scene:  {expert}")


if __name__ == "__main__":
    main()
