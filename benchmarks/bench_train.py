"""Training speed: steps per second for dp3 and attention_dp3, and the preprocessing share.

Runs LeRobot's training step by hand (dataloader -> preprocessor -> forward/backward -> AdamW ->
policy.update) on a synthetic RGB-D dataset, timing the data loading, the preprocessor and the update
separately, after one warm-up epoch, with the preprocessor's frame cache on (default) and off.

    python benchmarks/bench_train.py [--preset small] [--steps 30] [--batch-size 16] [--device cuda]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_attention_dp3 import AttentionDP3Config, DP3Config
from lerobot_attention_dp3.synthetic import make_dataset

BOX = {"workspace_min": [0.0, -0.3, 0.002], "workspace_max": [0.45, 0.3, 0.3]}


def run(cfg_cls, repo_id: str, root: Path, preset: str, steps: int, batch_size: int, cache_frames: int,
        device: str) -> dict:
    cfg = cfg_cls(
        calibration_file=str(root / "calibration.json"), **BOX, unet_preset=preset, num_points=1024, device=device,
        point_cloud_cache_frames=cache_frames,
    )
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    meta = LeRobotDatasetMetadata(repo_id, root=root)
    delta = {k: [i / meta.fps for i in cfg.observation_delta_indices] for k in meta.features if k.startswith("observation.")}
    delta["action"] = [i / meta.fps for i in cfg.action_delta_indices]
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta)
    policy = make_policy(cfg, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=0, drop_last=True)
    phases = {"data": [], "preprocess": [], "update": []}
    it = iter(loader)
    warmup = len(loader)  # one epoch: allocations, and a full cache as in any later epoch
    for step in range(warmup + steps):
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        t1 = time.perf_counter()
        batch = preprocessor(batch)
        sync()
        t2 = time.perf_counter()
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        sync()
        t3 = time.perf_counter()
        if step >= warmup:
            for name, dt in zip(phases, (t1 - t0, t2 - t1, t3 - t2), strict=True):
                phases[name].append(dt)
    total = sum(sum(v) for v in phases.values())
    return {
        "steps_per_s": steps / total,
        **{f"{k}_ms": statistics.mean(v) * 1e3 for k, v in phases.items()},
        "preprocess_share": sum(phases["preprocess"]) / total,
        "frames": len(dataset),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=10)
    parser.add_argument("--device", default="cpu")
    args = parser.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        root = make_dataset(Path(tmp) / "ds", num_episodes=args.episodes, width=320, height=240)
        print(f"synthetic dataset: {args.episodes} episodes, colour 320x240, depth 256x192; batch {args.batch_size}, "
              f"preset {args.preset}, 1024 points, device {args.device}, {torch.get_num_threads()} threads")
        for cfg_cls in (DP3Config, AttentionDP3Config):
            for label, cache in (("cache on ", 20000), ("cache off", 0)):
                r = run(cfg_cls, "local/synthetic_rgbd", root, args.preset, args.steps, args.batch_size, cache, args.device)
                print(f"{cfg_cls.__name__[:-6]:12s} {label}: {r['steps_per_s']:.2f} steps/s "
                      f"(data {r['data_ms']:.0f} ms, preprocess {r['preprocess_ms']:.0f} ms, update {r['update_ms']:.0f} ms; "
                      f"preprocessing {r['preprocess_share'] * 100:.0f} % of a step)")
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
