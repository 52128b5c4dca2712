"""The point cloud under RealSense-like depth: how many sampled points are table speckle, for each crop
floor and outlier filter.

Renders the simulated benchmark's scene (320x240, its workspace box, 512 points) at reset for
``--seeds`` evaluation seeds at each distractor level, with exact depth and with the depth error of
:class:`lerobot_attention_dp3.sim.perception.RealSenseDepthNoise` at each ``--subpixel`` value, and runs
the policy's own observation step on every noisy frame for each crop floor (``--floors``: the box's
``workspace_min`` z, metres; the benchmark's is 0.005) and outlier filter (``--filters``:
``outlier_min_points`` at ``outlier_voxel_m`` = 1 cm; 0 = none). Prints, per setting, the mean number of
sampled points that are speckle (their pixel sees, with exact depth, the table below the floor or
nothing: noise lifted them into the box) and of sampled points on the cube (within 5 mm of its box): a
setting that holds under noise keeps the first near 0 without losing the second.

    MUJOCO_GL=egl python benchmarks/bench_cloud_noise.py [--seeds 10] [--levels 0 5] \\
        [--subpixel 0.08 0.2] [--floors 0.005 0.01 0.015] [--filters 0 3]
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace

import numpy as np
import torch
from lerobot.processor import TransitionKey

from lerobot_attention_dp3.keys import OBS_POINT_CLOUD, camera_keys
from lerobot_attention_dp3.perception import geometry
from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3ObservationProcessorStep
from lerobot_attention_dp3.sim.benchmark.settings import WORKSPACE_MAX, WORKSPACE_MIN
from lerobot_attention_dp3.sim.env import DEPTH_UNIT_M, SO101ClutterPickEnv
from lerobot_attention_dp3.sim.evaluate import EVAL_SEED_BASE, policy_observation
from lerobot_attention_dp3.sim.perception import PerceptionConfig, RealSenseDepthNoise
from lerobot_attention_dp3.sim.scene import TARGET_HALF_SIZE_M, RGBDCameraConfig

ON_CUBE_M = 0.005


def exact_height(env: SO101ClutterPickEnv, frame: dict, points: torch.Tensor) -> torch.Tensor:
    """(N,) base-frame z (metres) of the exactly rendered ``frame`` at the depth pixel of each of the
    (N, 3) ``points`` (a noisy point lies on its pixel's ray, so it projects back onto that pixel)."""
    calib = env.camera_calibration()
    intrinsics = calib.depth
    rays = torch.as_tensor(geometry.pixel_rays(intrinsics.K, intrinsics.dist, intrinsics.width,
                                               intrinsics.height).T)
    depth_m = torch.as_tensor(frame[camera_keys(env.camera.name).depth][..., 0] * DEPTH_UNIT_M,
                              dtype=torch.float32)
    T_base_depth = torch.as_tensor(calib.T_base_depth, dtype=torch.float32)
    heights = geometry.backproject_to_base(depth_m, rays, T_base_depth)[2]
    K, dist = (torch.as_tensor(a, dtype=torch.float32) for a in (intrinsics.K, intrinsics.dist))
    uv, _ = geometry.project_points(
        geometry.transform_points(points, torch.linalg.inv(T_base_depth)), K, dist, intrinsics.width,
        intrinsics.height,
    )
    pixel = uv[:, 1] * intrinsics.width + uv[:, 0]
    return torch.where(depth_m.reshape(-1)[pixel] > 0, heights[pixel], torch.nan)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="episode seeds (the evaluation's first ones)")
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 5], help="distractor counts")
    parser.add_argument(
        "--subpixel", type=float, nargs="+", default=[RealSenseDepthNoise.subpixel_rms, 0.2],
        help="stereo subpixel RMS values of the depth model (Intel's typical 0.08; 0.2 gives about the "
        "error Intel's 2 %% at 2 m specification allows at this range)",
    )
    parser.add_argument("--floors", type=float, nargs="+", default=[WORKSPACE_MIN[2], 0.01, 0.015],
                        help="crop floors (workspace_min z) to compare, metres")
    parser.add_argument("--filters", type=int, nargs="+", default=[0, 3],
                        help="outlier_min_points settings to compare (0: no filter)")
    parser.add_argument("--num-points", type=int, default=512)
    args = parser.parse_args()
    camera = RGBDCameraConfig(width=320, height=240)
    def make_env(perception=None) -> SO101ClutterPickEnv:
        return SO101ClutterPickEnv(camera=camera, distractor_set="eval", max_distractors=max(args.levels),
                                   perception=perception)

    envs = {None: make_env()}
    for sub in args.subpixel:
        envs[sub] = make_env(PerceptionConfig(depth=replace(RealSenseDepthNoise(), subpixel_rms=sub)))
    calibration = envs[None].camera_calibration().to_dict()
    settings = [(floor, k) for floor in args.floors for k in args.filters]
    steps = {
        (floor, k): AttentionDP3ObservationProcessorStep(
            camera=camera.name, calibration=calibration, workspace_min=[*WORKSPACE_MIN[:2], floor],
            workspace_max=WORKSPACE_MAX, num_points=args.num_points, use_mask=False, cache_frames=0,
            outlier_min_points=k,
        )
        for floor, k in settings
    }
    print(f"{args.seeds} seeds x levels {args.levels}, {args.num_points} points; mean sampled points that "
          "are speckle / on the cube")
    start = time.perf_counter()
    for sub in [None, *args.subpixel]:
        speckle = {s: [] for s in settings}
        on_cube = {s: [] for s in settings}
        for level in args.levels:
            for seed in range(EVAL_SEED_BASE, EVAL_SEED_BASE + args.seeds):
                frames = {}
                for key in (None, sub):
                    envs[key].reset(seed=seed, options={"num_distractors": level})
                    frames[key] = envs[key].render_observation()
                cube = envs[None].target_position
                for (floor, k), step in steps.items():
                    step.reset()
                    observation = {TransitionKey.OBSERVATION: policy_observation(frames[sub]),
                                   TransitionKey.ACTION: None}
                    points = step(observation)[TransitionKey.OBSERVATION][OBS_POINT_CLOUD][0]
                    # Speckle: a point whose pixel sees the table below the floor, or nothing, without noise.
                    below = ~(exact_height(envs[None], frames[None], points) >= floor)
                    speckle[floor, k].append(int(below.sum()))
                    outside = (points.numpy() - cube).__abs__() - TARGET_HALF_SIZE_M
                    on_cube[floor, k].append(int((np.clip(outside, 0, None).max(axis=1) < ON_CUBE_M).sum()))
        label = "exact depth" if sub is None else f"subpixel {sub:g}"
        for floor, k in settings:
            print(f"{label:13s} floor {floor * 1000:4.1f} mm, filter {k}: speckle "
                  f"{np.mean(speckle[floor, k]):6.1f}, on the cube {np.mean(on_cube[floor, k]):5.1f}")
    for env in envs.values():
        env.close()
    print(f"({time.perf_counter() - start:.0f} s; torch {torch.__version__}, run at "
          f"{time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
