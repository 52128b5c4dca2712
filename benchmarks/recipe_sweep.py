"""Recipe diagnosis: train on a simulated dataset in-process from preprocessed batches, evaluate as it learns.

Each sample of the dataset goes once through the policy's own preprocessor (the same path as
``lerobot-train``: point cloud, fields, normalised state and action), and the preprocessed tensors stay
in memory. The loop then runs LeRobot's update (AdamW and the cosine schedule of the policy's presets,
gradient clipping, ``policy.update()`` for the EMA) on random batches of them, skipping the last
``drop_n_last_frames`` frames of each episode as LeRobot's sampler does, and evaluates the EMA policy at 0
distractors every ``--eval-every`` steps (outcome classes included). No image is decoded after the
first pass, so a recipe setting can be measured in minutes on a CPU; the benchmark itself
(``attention-dp3-sim-benchmark``) trains with ``lerobot-train``.

    python benchmarks/recipe_sweep.py --dataset outputs/clutter/dataset --policy dp3 --steps 1200 \\
        --eval-every 300 --eval-episodes 20 [--set unet_preset=simple n_obs_steps=1 ...]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot.utils.constants import ACTION, OBS_STATE

from lerobot_attention_dp3 import AttentionDP3Config, DP3Config
from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.sim.benchmark.report import plot_learning_curves
from lerobot_attention_dp3.sim.benchmark.settings import WORKSPACE_MAX, WORKSPACE_MIN
from lerobot_attention_dp3.sim.benchmark.stats import wilson_interval
from lerobot_attention_dp3.sim.evaluate import evaluate
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig

KEEP = (OBS_STATE, OBS_POINT_CLOUD, OBS_ATTENTION_FIELDS, ACTION, "action_is_pad")


def parse_overrides(items: list[str]) -> dict:
    """``key=value`` strings as config keyword arguments (values parsed as JSON where they parse)."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {item!r}: write key=value, e.g. unet_preset=simple")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def save_policy(directory: Path, *parts) -> None:
    """Save the policy and its processors into ``directory``, as ``lerobot-train`` lays a checkpoint out."""
    for part in parts:
        part.save_pretrained(directory)


def preprocess_all(dataset: LeRobotDataset, preprocessor, batch_size: int = 32, workers: int = 2) -> dict:
    """Every sample of ``dataset`` through ``preprocessor``, concatenated: ``{key: (len(dataset), ...)}``."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=False, num_workers=workers)
    parts: dict[str, list[torch.Tensor]] = {}
    for batch in loader:
        batch = preprocessor(batch)
        for key in KEEP:
            if key in batch:
                parts.setdefault(key, []).append(batch[key].cpu())
    return {k: torch.cat(v) for k, v in parts.items()}


def trainable_indices(dataset: LeRobotDataset, drop_last: int) -> torch.Tensor:
    """Frame indices whose episode has at least ``drop_last`` frames after them (LeRobot's sampler)."""
    keep = []
    for ep in range(dataset.meta.total_episodes):
        start = int(dataset.meta.episodes[ep]["dataset_from_index"])
        end = int(dataset.meta.episodes[ep]["dataset_to_index"])
        keep.extend(range(start, end - drop_last))
    return torch.tensor(keep)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dataset", type=Path, required=True, help="a dataset of attention-dp3-sim-record")
    parser.add_argument("--policy", choices=["dp3", "attention_dp3"], default="dp3")
    parser.add_argument("--steps", type=int, default=1200)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--eval-every", type=int, default=300)
    parser.add_argument("--eval-episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--set", nargs="*", default=[], help="config overrides key=value")
    parser.add_argument(
        "--train-seeds", type=int, nargs="*", default=[],
        help="also evaluate on these demonstration seeds (cube where a demonstration had it), e.g. 0 1 2",
    )
    parser.add_argument("--out", type=Path, help="write the curve as JSON here (and a PNG plot beside it)")
    parser.add_argument("--save", type=Path, help="save the trained policy and its processors here")
    parser.add_argument(
        "--save-each-eval", action="store_true",
        help="with --save: also save the policy evaluated at each step N, under SAVE/step_N",
    )
    args = parser.parse_args()
    if args.save_each_eval and not args.save:
        parser.error("--save-each-eval saves under --save: give --save DIR as well")
    torch.manual_seed(args.seed)
    overrides = {"unet_preset": "small", "num_points": 512, "rollout_safety": False,
                 "scheduler_warmup_steps": min(500, args.steps // 10), **parse_overrides(args.set)}
    cfg_cls = DP3Config if args.policy == "dp3" else AttentionDP3Config
    cfg = cfg_cls(calibration_file=str(args.dataset / "calibration.json"), workspace_min=WORKSPACE_MIN,
                  workspace_max=WORKSPACE_MAX, device="cpu", **overrides)
    meta = LeRobotDatasetMetadata("local/so101_clutter_pick", root=args.dataset)
    delta = {
        k: [i / meta.fps for i in cfg.observation_delta_indices]
        for k in meta.features
        if k.startswith("observation.")
    }
    delta[ACTION] = [i / meta.fps for i in cfg.action_delta_indices]
    dataset = LeRobotDataset("local/so101_clutter_pick", root=args.dataset, delta_timestamps=delta)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    preprocessor, postprocessor = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    t0 = time.perf_counter()
    data = preprocess_all(dataset, preprocessor)
    print(f"preprocessed {len(dataset)} samples in {time.perf_counter() - t0:.0f} s; config {overrides}",
          flush=True)
    indices = trainable_indices(dataset, getattr(cfg, "drop_n_last_frames", 0))
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    scheduler = cfg.get_scheduler_preset().build(optimizer, args.steps)
    depth_shape = meta.features[cfg.depth_key]["shape"]
    camera = RGBDCameraConfig(width=depth_shape[1], height=depth_shape[0])
    curve = []
    policy.train()
    t0 = time.perf_counter()
    losses = []
    for step in range(1, args.steps + 1):
        pick = indices[torch.randint(len(indices), (args.batch_size,))]
        batch = {k: v[pick] for k, v in data.items()}
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.optimizer_grad_clip_norm)
        optimizer.step()
        scheduler.step()
        policy.update()
        losses.append(loss.item())
        if step % args.eval_every == 0 or step == args.steps:
            train_s = time.perf_counter() - t0
            policy.eval()
            result = evaluate((policy, preprocessor, postprocessor), levels=[0],
                              episodes_per_level=args.eval_episodes, camera=camera, progress=False)
            level = result.levels[0]
            point = {"step": step, "successes": level.successes, "episodes": level.episodes,
                     "success_rate": level.success_rate,
                     "ci95": list(wilson_interval(level.successes, level.episodes)),
                     "loss": sum(losses[-50:]) / len(losses[-50:]), "outcomes": level.outcomes,
                     "train_s": train_s, "eval_s": result.wall_s,
                     "min_reach_m": [t["min_reach_m"] for t in level.episode_trace]}
            fails = {k: v for k, v in level.outcomes.items() if v and k != "success"}
            seen = ""
            if args.train_seeds:
                replay = evaluate((policy, preprocessor, postprocessor), levels=[0], seeds=args.train_seeds,
                                  camera=camera, progress=False).levels[0]
                point["train_seed_successes"] = replay.successes
                seen = f", demonstration seeds {replay.successes}/{replay.episodes}"
            curve.append(point)
            if args.save and args.save_each_eval:
                save_policy(args.save / f"step_{step}", policy, preprocessor, postprocessor)
            policy.train()
            median_reach = sorted(point["min_reach_m"])[len(level.episode_trace) // 2]
            print(f"step {step}: {level.successes}/{level.episodes}{seen} loss {point['loss']:.4f} "
                  f"(train {train_s:.0f} s, eval {result.wall_s:.0f} s) {fails} "
                  f"median reach {median_reach:.3f} m", flush=True)
            t0 = time.perf_counter()
    if args.save:
        save_policy(args.save, policy, preprocessor, postprocessor)
    if args.out:
        record = {"policy": args.policy, "config": overrides, "curve": curve}
        args.out.write_text(json.dumps(record, indent=2) + "\n")
        plot_learning_curves({args.policy: curve}, args.out.with_suffix(".png"))


if __name__ == "__main__":
    main()
