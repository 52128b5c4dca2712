"""Training speed: steps per second for dp3 and attention_dp3, the data-loading and preprocessing shares.

Runs LeRobot's training step by hand (dataloader -> preprocessor -> forward/backward -> AdamW ->
policy.update) on simulated RGB-D demonstrations (``attention-dp3-sim-record``, 320x240), timing the data
loading, the preprocessor and the update separately, after one warm-up epoch, for each data path:

- ``stock``: LeRobot 0.6.1's own delta queries (every image column of the 16 action rows decoded);
- ``backport``: the plugin's single-column queries (``lerobot_attention_dp3.lerobot_backports``);
- ``video``: the same recording stored as videos, as ``lerobot-record`` writes it, with the backport;
- ``cache`` / ``cache-video``: the plugin's training default, the point-cloud cache
  (``lerobot_attention_dp3.point_cloud_cache``: clouds and fields computed once per dataset, no camera
  image decoded per step), on the image and the video recording; the one-time build is timed too.

    python benchmarks/bench_train.py [--preset small] [--steps 30] [--batch-size 16] [--device cuda]
        [--paths stock backport video cache cache-video] [--workers 0] [--n-obs-steps 2]
        [--field-encoders scalar geometric gated]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import torch
from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata, lerobot_dataset
from lerobot.datasets.dataset_reader import DatasetReader
from lerobot.datasets.factory import resolve_delta_timestamps
from lerobot.policies.factory import make_policy, make_pre_post_processors

from lerobot_attention_dp3 import AttentionDP3Config, DP3Config
from lerobot_attention_dp3.lerobot_backports import ColumnViewDatasetReader
from lerobot_attention_dp3.point_cloud_cache import PointCloudCacheDatasetReader
from lerobot_attention_dp3.settings import FIELD_ENCODERS
from lerobot_attention_dp3.sim.benchmark.settings import WORKSPACE_MAX, WORKSPACE_MIN
from lerobot_attention_dp3.sim.record import RecordConfig, record_dataset
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig

BOX = {"workspace_min": WORKSPACE_MIN, "workspace_max": WORKSPACE_MAX}
REPO_ID = "local/bench_train"


# The dataset reader class of each data path: LeRobot's own, the backport's, and the one the plugin
# installs when it trains (the point-cloud cache's, over the backport's).
READERS = {
    "stock": DatasetReader,
    "backport": ColumnViewDatasetReader,
    "video": ColumnViewDatasetReader,
    "cache": PointCloudCacheDatasetReader,
    "cache-video": PointCloudCacheDatasetReader,
}
PATHS = tuple(READERS)


def run(cfg_cls, repo_id: str, root: Path, preset: str, steps: int, batch_size: int, workers: int,
        device: str, reader: type, n_obs_steps: int = 2, cache_dir: Path | None = None, **settings) -> dict:
    cfg = cfg_cls(
        calibration_file=str(root / "calibration.json"), **BOX, unet_preset=preset, num_points=512,
        device=device, rollout_safety=False, n_obs_steps=n_obs_steps,
        point_cloud_cache=cache_dir is not None, point_cloud_cache_dir=str(cache_dir) if cache_dir else None,
        **settings,
    )
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    delta = resolve_delta_timestamps(cfg, LeRobotDatasetMetadata(repo_id, root=root))  # as lerobot-train
    lerobot_dataset.DatasetReader = reader  # after the read above, which installs the plugin's reader
    t_build = time.perf_counter()
    dataset = LeRobotDataset(repo_id, root=root, delta_timestamps=delta)
    build_s = time.perf_counter() - t_build  # with the cache: its one-time build
    policy = make_policy(cfg, ds_meta=dataset.meta)
    preprocessor, _ = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    loader = torch.utils.data.DataLoader(
        dataset, batch_size=batch_size, shuffle=True, num_workers=workers, drop_last=True,
        persistent_workers=workers > 0,
    )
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
        "data_share": sum(phases["data"]) / total,
        "frames": len(dataset),
        "cache_build_s": build_s,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=4, help="simulated demonstrations to record")
    parser.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    parser.add_argument("--paths", nargs="+", default=list(PATHS), choices=PATHS)
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "--field-encoders", nargs="+", choices=FIELD_ENCODERS,
        help="time attention_dp3 with each of these field encoders (default: the config's default only)",
    )
    parser.add_argument("--n-obs-steps", type=int, default=2,
                        help="observation frames per sample (DP3: 2; the simulated benchmark trains with 1)")
    args = parser.parse_args()
    torch.manual_seed(0)
    with tempfile.TemporaryDirectory() as tmp:
        roots = {}
        for video in sorted({p.endswith("video") for p in args.paths}):
            roots[video] = Path(tmp) / ("video" if video else "image")
            record_dataset(RecordConfig(root=roots[video], repo_id=REPO_ID, num_episodes=args.episodes,
                                        camera=RGBDCameraConfig(width=320, height=240), video=video),
                           progress=False)
        print(f"simulated dataset: {args.episodes} episodes, RGB-D 320x240; batch {args.batch_size}, preset "
              f"{args.preset}, 512 points, {args.n_obs_steps} observation steps, {args.workers} workers, "
              f"device {args.device}, "
              f"{torch.get_num_threads()} threads")
        policies = [("DP3", DP3Config, {})] + [
            ("AttentionDP3" + ("" if encoder is None else f" {encoder}"), AttentionDP3Config,
             {} if encoder is None else {"field_encoder": encoder})
            for encoder in args.field_encoders or [None]
        ]
        for label, cfg_cls, settings in policies:
            for path in args.paths:
                cached = path.startswith("cache")
                cache_dir = Path(tmp) / f"cache-{cfg_cls.__name__}-{path}" if cached else None
                r = run(cfg_cls, REPO_ID, roots[path.endswith("video")], args.preset, args.steps,
                        args.batch_size, args.workers, args.device, READERS[path], args.n_obs_steps,
                        cache_dir, **settings)
                built = f", cache built once in {r['cache_build_s']:.1f} s" if cache_dir else ""
                print(f"{label:21s} {path:11s}: {r['steps_per_s']:.2f} steps/s "
                      f"(data {r['data_ms']:.0f} ms, preprocess {r['preprocess_ms']:.0f} ms, "
                      f"update {r['update_ms']:.0f} ms; "
                      f"data loading {r['data_share'] * 100:.0f} %, "
                      f"preprocessing {r['preprocess_share'] * 100:.0f} % "
                      f"of a step{built})", flush=True)
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
