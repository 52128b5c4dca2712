"""A small synthetic RGB-D tabletop dataset in the plugin's LeRobot format, with no simulator needed.

A table (the plane z = 0 of the robot base frame), a magenta target cube and coloured distractor cubes
are ray-cast analytically into an RGB-D camera whose depth and colour streams differ in size and pose
(like LeRobot's unaligned RealSense streams). An expert moves the end effector above the target, lowers
it and closes the gripper; the action is the next end-effector target, so a policy has to find the
target in the point cloud. The state and action are 6-d like an SO-101's (see :data:`STATE_NAMES`).

Used by the quickstart and the tests; ``attention-dp3-synthetic-dataset --root DIR`` writes one.
"""

from __future__ import annotations

import argparse
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from ..keys import camera_keys
from ..perception.calibration import CameraCalibration, CameraIntrinsics

TASK = "pick up the magenta cube"
STATE_NAMES = ["ee_x", "ee_y", "ee_z", "unused_1", "unused_2", "gripper"]
TARGET_RGB = (153, 77, 153)
DISTRACTOR_RGB = [(40, 160, 60), (40, 90, 200), (220, 180, 30), (200, 60, 40), (120, 120, 120)]
TABLE_RGB = (180, 160, 130)
CUBE_SIZE = 0.03
FPS = 10


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(4, 4) camera-to-base transform of an OpenCV camera at ``eye`` looking at ``target`` (base frame)."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


def make_calibration(width: int = 160, height: int = 120, camera: str = "front") -> CameraCalibration:
    """The synthetic camera: colour ``width x height``, depth 4/5 of that, depth 25 mm to the colour's
    left."""
    def intrinsics(w: int, h: int, fov_deg: float) -> CameraIntrinsics:
        f = 0.5 * w / np.tan(np.radians(fov_deg) / 2)
        return CameraIntrinsics(
            w, h, np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]]), np.zeros(5)
        )

    T_base_color = _look_at(np.array([0.55, 0.0, 0.45]), np.array([0.2, 0.0, 0.0]))
    T_color_depth = np.eye(4)
    T_color_depth[0, 3] = -0.025
    depth_w, depth_h = (width * 4) // 5, (height * 4) // 5
    return CameraCalibration(
        camera=camera,
        color=intrinsics(width, height, 60.0),
        depth=intrinsics(depth_w, depth_h, 65.0),
        depth_unit_m=0.001,
        T_color_depth=T_color_depth,
        T_base_color=T_base_color,
    )


@dataclass
class Scene:
    """Cube centres (K, 3) in the base frame, metres; row 0 is the target."""

    centres: np.ndarray
    colours: np.ndarray

    @classmethod
    def sample(cls, rng: np.random.Generator, num_distractors: int) -> Scene:
        centres: list[np.ndarray] = []
        while len(centres) < 1 + num_distractors:
            c = np.array([rng.uniform(0.12, 0.32), rng.uniform(-0.15, 0.15), CUBE_SIZE / 2])
            if all(np.linalg.norm(c[:2] - o[:2]) > 0.06 for o in centres):
                centres.append(c)
        colours = [TARGET_RGB] + [
            DISTRACTOR_RGB[rng.integers(len(DISTRACTOR_RGB))] for _ in range(num_distractors)
        ]
        return cls(np.stack(centres), np.array(colours, dtype=np.uint8))


def _raycast(scene: Scene, intr: CameraIntrinsics, T_base_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ray-cast the scene: (H, W) z-depth in metres (0 = no hit) and (H, W) object id (-1 table/none)."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays_cam = np.stack(
        [(u - intr.K[0, 2]) / intr.K[0, 0], (v - intr.K[1, 2]) / intr.K[1, 1], np.ones_like(u, float)], -1
    )
    R, origin = T_base_cam[:3, :3], T_base_cam[:3, 3]
    rays = rays_cam.reshape(-1, 3) @ R.T  # base-frame directions, scaled so that the camera z-component is 1
    best = np.full(rays.shape[0], np.inf)
    ids = np.full(rays.shape[0], -2)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_table = -origin[2] / rays[:, 2]
        hit = (
            (t_table > 0)
            & (np.abs(origin[0] + t_table * rays[:, 0]) < 1.0)
            & (np.abs(origin[1] + t_table * rays[:, 1]) < 1.0)
        )
        best = np.where(hit, t_table, best)
        ids = np.where(hit, -1, ids)
        half = CUBE_SIZE / 2
        for k, centre in enumerate(scene.centres):
            lo, hi = (centre - half - origin) / rays, (centre + half - origin) / rays
            t_near = np.minimum(lo, hi).max(axis=1)
            t_far = np.maximum(lo, hi).min(axis=1)
            hit = (t_near <= t_far) & (t_near > 0) & (t_near < best)
            best = np.where(hit, t_near, best)
            ids = np.where(hit, k, ids)
    depth = np.where(np.isfinite(best), best, 0.0)  # t is the camera-frame z because rays have z = 1
    return depth.reshape(intr.height, intr.width), ids.reshape(intr.height, intr.width)


def render(scene: Scene, calib: CameraCalibration) -> dict[str, np.ndarray]:
    """RGB (H, W, 3) uint8, depth (h, w, 1) uint16 mm, mask (H, W, 3) uint8 (255 = target)."""
    _, color_ids = _raycast(scene, calib.color, calib.T_base_color)
    depth_m, _ = _raycast(scene, calib.depth, calib.T_base_depth)
    rgb = np.zeros((*color_ids.shape, 3), dtype=np.uint8)
    rgb[color_ids == -1] = TABLE_RGB
    for k in range(len(scene.centres)):
        rgb[color_ids == k] = scene.colours[k]
    mask = np.repeat(((color_ids == 0) * 255).astype(np.uint8)[..., None], 3, axis=-1)
    depth_mm = np.round(depth_m * 1000).clip(0, 65535).astype(np.uint16)[..., None]
    return {"rgb": rgb, "depth": depth_mm, "mask": mask}


def expert_episode(scene: Scene, rng: np.random.Generator, length: int) -> tuple[np.ndarray, np.ndarray]:
    """States (L, 6) and actions (L, 6): move above the target, descend, close the gripper."""
    ee = np.array([0.1, rng.uniform(-0.05, 0.05), 0.2])
    target = scene.centres[0]
    states, actions = [], []
    for step in range(length):
        phase = step / length
        goal = target + np.array([0.0, 0.0, 0.10 if phase < 0.5 else 0.01])
        delta = goal - ee
        ee_next = ee + np.clip(delta, -0.03, 0.03)
        gripper = 1.0 if phase < 0.75 else 0.0
        states.append([*ee, 0.0, 0.0, 1.0 if phase <= 0.75 else 0.0])
        actions.append([*ee_next, 0.0, 0.0, gripper])
        ee = ee_next
    return np.array(states, dtype=np.float32), np.array(actions, dtype=np.float32)


def features(calib: CameraCalibration) -> dict:
    """LeRobot feature spec of the dataset (the plugin's keys for camera ``calib.camera``)."""
    cam = camera_keys(calib.camera)
    names = ["height", "width", "channels"]
    return {
        cam.rgb: {"dtype": "image", "shape": (calib.color.height, calib.color.width, 3), "names": names},
        cam.depth: {
            "dtype": "image",
            "shape": (calib.depth.height, calib.depth.width, 1),
            "names": names,
            "info": {"is_depth_map": True},
        },
        cam.mask: {
            "dtype": "image",
            "shape": (calib.color.height, calib.color.width, 3),
            "names": names,
        },
        "observation.state": {"dtype": "float32", "shape": (6,), "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": (6,), "names": STATE_NAMES},
    }


def make_dataset(
    root: str | Path,
    repo_id: str = "local/synthetic_rgbd",
    num_episodes: int = 10,
    episode_length: int = 24,
    num_distractors: int = 2,
    width: int = 160,
    height: int = 120,
    seed: int = 0,
) -> Path:
    """Write a synthetic dataset to ``root`` (must not exist) and its calibration to
    ``root/calibration.json``.

    The dataset is built in ``root.partial`` and renamed when complete, so an interrupted run leaves no
    half-written dataset under ``root``. Returns ``root``.
    """
    from lerobot.datasets import LeRobotDataset

    root = Path(root)
    if root.exists():
        raise FileExistsError(f"{root} exists; choose a new --root (LeRobot datasets are not overwritten).")
    partial = root.with_name(root.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    calib = make_calibration(width, height)
    dataset = LeRobotDataset.create(
        repo_id, FPS, features=features(calib), root=partial, robot_type="synthetic", use_videos=False
    )
    rng = np.random.default_rng(seed)
    cam = camera_keys(calib.camera)
    for _ in tqdm(range(num_episodes), desc="synthetic episodes", unit="episode"):
        scene = Scene.sample(rng, num_distractors)
        frame = render(scene, calib)
        states, actions = expert_episode(scene, rng, episode_length)
        for state, action in zip(states, actions, strict=True):
            dataset.add_frame(
                {
                    cam.rgb: frame["rgb"],
                    cam.depth: frame["depth"],
                    cam.mask: frame["mask"],
                    "observation.state": state,
                    "action": action,
                    "task": TASK,
                }
            )
        dataset.save_episode()
    dataset.finalize()
    calib.save(partial / "calibration.json")
    partial.rename(root)
    return root


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", required=True, help="new folder for the dataset")
    parser.add_argument("--repo-id", default="local/synthetic_rgbd")
    parser.add_argument("--num-episodes", type=int, default=10)
    parser.add_argument("--episode-length", type=int, default=24)
    parser.add_argument("--num-distractors", type=int, default=2)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--height", type=int, default=120)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    root = make_dataset(
        args.root, args.repo_id, args.num_episodes, args.episode_length, args.num_distractors, args.width,
        args.height, args.seed,
    )
    print(f"dataset: {root}\ncalibration: {root / 'calibration.json'}")


if __name__ == "__main__":
    main()
