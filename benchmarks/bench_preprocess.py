"""Preprocessing speed: one 640x480 depth frame + mask -> 1024 points with fields.

Times the plugin's observation step (median of --repeats runs, cache off) against the straightforward
pipeline measured in the same run: numpy back-projection, crop, and exact farthest point sampling over
every cropped point (a numpy loop, and fpsample's compiled vanilla FPS). Also prints how well each
sample covers the cropped cloud (the largest distance from a cropped point to its nearest sample), so
the cost of thinning before FPS is visible.

    python benchmarks/bench_preprocess.py [--device cuda]
"""

from __future__ import annotations

import argparse
import statistics
import time

import fpsample
import numpy as np
import torch
from lerobot.processor import TransitionKey

from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3ObservationProcessorStep
from lerobot_attention_dp3.tools.synthetic import Scene, make_calibration, render

BOX_MIN, BOX_MAX = [0.0, -0.3, -0.01], [0.45, 0.3, 0.3]


def straightforward(depth_mm: np.ndarray, calib, n: int, fps) -> np.ndarray:
    """numpy back-projection + crop + exact FPS over every cropped point -> (n, 3) base-frame points."""
    K = calib.depth.K
    h, w = depth_mm.shape
    u, v = np.meshgrid(np.arange(w), np.arange(h))
    z = depth_mm.astype(np.float64) / 1000.0
    pts = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1).reshape(-1, 3)
    pts = pts[z.reshape(-1) > 0]
    T = calib.T_base_depth
    pts = pts @ T[:3, :3].T + T[:3, 3]
    pts = pts[np.all((pts >= BOX_MIN) & (pts <= BOX_MAX), axis=1)]
    return pts[fps(pts, n)]


def numpy_fps(points: np.ndarray, n: int) -> np.ndarray:
    chosen = np.zeros(n, dtype=np.int64)
    nearest = np.full(points.shape[0], np.inf)
    for k in range(1, n):
        nearest = np.minimum(nearest, ((points - points[chosen[k - 1]]) ** 2).sum(1))
        chosen[k] = nearest.argmax()
    return chosen


def coverage_mm(cloud: np.ndarray, sample: np.ndarray) -> float:
    """Largest distance (mm) from a cloud point to its nearest sample point."""
    worst = 0.0
    for chunk in np.array_split(cloud, max(1, len(cloud) // 4096)):
        d = ((chunk[:, None, :] - sample[None, :, :]) ** 2).sum(-1).min(1)
        worst = max(worst, float(np.sqrt(d.max())))
    return worst * 1000


def timed(fn, repeats: int) -> tuple[float, object]:
    times, out = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--num-points", type=int, default=1024)
    args = parser.parse_args()
    calib = make_calibration(640, 480)
    # Depth at 640x480 too, as a RealSense streams it.
    calib = type(calib)(calib.camera, calib.color,
                        type(calib.color)(640, 480, calib.color.K, calib.color.dist),
                        calib.depth_unit_m, calib.T_color_depth, calib.T_base_color)
    scene = Scene.sample(np.random.default_rng(0), num_distractors=5)
    frame = render(scene, calib)
    step = AttentionDP3ObservationProcessorStep(
        camera="front", calibration=calib.to_dict(), workspace_min=BOX_MIN, workspace_max=BOX_MAX,
        num_points=args.num_points, cache_frames=0,
    )
    device = torch.device(args.device)
    depth = (
        torch.from_numpy(frame["depth"].astype(np.int32)).to(torch.uint16).permute(2, 0, 1)[None].to(device)
    )
    mask = torch.from_numpy(frame["mask"]).permute(2, 0, 1)[None].to(device)

    def ours():
        out = step({
            TransitionKey.OBSERVATION: {step.depth_key: depth, step.mask_key: mask},
            TransitionKey.ACTION: None,
        })
        if device.type == "cuda":
            torch.cuda.synchronize()
        return out[TransitionKey.OBSERVATION]

    ours()
    t_ours, out = timed(ours, args.repeats)
    depth_np = frame["depth"][..., 0]
    t_numpy, ref_numpy = timed(lambda: straightforward(depth_np, calib, args.num_points, numpy_fps), 3)
    t_vanilla, _ = timed(
        lambda: straightforward(
            depth_np, calib, args.num_points, lambda p, n: fpsample.fps_sampling(p, n, start_idx=0)
        ),
        3,
    )
    all_cropped = _all_cropped(depth_np, calib)
    ours_points = out["observation.point_cloud"][0].cpu().numpy().astype(np.float64)
    print(f"device: {args.device}; 640x480 depth, {len(all_cropped)} points in the crop box "
          f"-> {args.num_points}")
    print(f"ours (backproject+crop+thin to {step.max_fps_input_points}+exact FPS+projection+fields): "
          f"{t_ours * 1e3:.1f} ms median of {args.repeats}")
    print(f"straightforward, numpy FPS over every cropped point:   {t_numpy * 1e3:.1f} ms "
          f"({t_numpy / t_ours:.1f}x ours)")
    print(f"straightforward, fpsample vanilla FPS (compiled):      {t_vanilla * 1e3:.1f} ms "
          f"({t_vanilla / t_ours:.1f}x ours)")
    print(f"coverage (max distance from a cropped point to the sample): "
          f"ours {coverage_mm(all_cropped, ours_points):.1f} mm, "
          f"exact FPS over every point {coverage_mm(all_cropped, ref_numpy):.1f} mm")


def _all_cropped(depth_mm: np.ndarray, calib) -> np.ndarray:
    return straightforward(depth_mm, calib, 0, lambda p, n: np.arange(len(p)))


if __name__ == "__main__":
    main()
