"""What one simulated observation costs to render, and what the ground-truth mask adds.

Times, per frame of a scripted episode (the expert moving the arm, 3 distractors):

- the full observation (`SO101ClutterPickEnv.render_observation`: colour, depth, ground-truth mask);
- the colour + depth pass alone;
- a segmentation pass of the whole scene (MuJoCo's own `mujoco.Renderer`), the way the mask used to
  be rendered: the arm's meshes (about 320,000 faces) make most of a pass's cost on llvmpipe, so the
  mask pass now draws only the cube's geom group (`lerobot_attention_dp3/sim/render.py`).

    MUJOCO_GL=egl python benchmarks/bench_sim_render.py [--frames 40] [--width 320 --height 240]
"""

from __future__ import annotations

import argparse
import statistics
import time

import mujoco

from lerobot_attention_dp3.sim.env import SO101ClutterPickEnv
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=240)
    args = parser.parse_args()

    camera = RGBDCameraConfig(width=args.width, height=args.height)
    env = SO101ClutterPickEnv(camera=camera, distractor_set="eval", max_distractors=3)
    whole_scene = None
    times: dict[str, list[float]] = {"observation": [], "colour + depth": [], "whole-scene segmentation": []}
    try:
        env.reset(seed=5, options={"num_distractors": 3})
        env.render_observation()  # builds the renderer and uploads the meshes
        renderer = env._renderer
        whole_scene = mujoco.Renderer(env._model, camera.height, camera.width)
        whole_scene.enable_segmentation_rendering()
        expert = env.expert()
        for _ in range(args.frames):
            start = time.perf_counter()
            env.render_observation()
            times["observation"].append(time.perf_counter() - start)
            start = time.perf_counter()
            renderer.render(env._model, env._data, env._rgbd_camera_id)
            times["colour + depth"].append(time.perf_counter() - start)
            start = time.perf_counter()
            whole_scene.update_scene(env._data, camera=env._rgbd_camera_id)
            whole_scene.render()
            times["whole-scene segmentation"].append(time.perf_counter() - start)
            env.step(env.expert_action(expert.act(*env.expert_inputs())))
    finally:
        if whole_scene is not None:
            whole_scene.close()
        env.close()
    print(f"{args.frames} frames at {args.width}x{args.height}, median ms per frame")
    for name, values in times.items():
        print(f"{name:>26}: {1000 * statistics.median(values):6.1f}")
    mask = statistics.median(times["observation"]) - statistics.median(times["colour + depth"])
    print(f"{'the mask now adds':>26}: {1000 * mask:6.1f}")


if __name__ == "__main__":
    main()
