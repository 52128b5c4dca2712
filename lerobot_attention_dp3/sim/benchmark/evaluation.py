"""The clutter benchmark's evaluations: mask and perception conditions, and each checkpoint's evaluation,
cached per file and grown level by level."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from lerobot_attention_dp3.perception.segmentation import HsvSegmenter
from lerobot_attention_dp3.sim.benchmark.settings import HSV_TARGET
from lerobot_attention_dp3.sim.evaluate import SimulatedArmPolicy, evaluate, load_lerobot_policy
from lerobot_attention_dp3.sim.perception import perception_condition
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig


def mask_condition(name: str) -> dict:
    """Keyword arguments of :func:`~lerobot_attention_dp3.sim.evaluate.evaluate` for a mask condition."""
    if name == "gt":
        return {}
    if name == "hsv":
        segmenter = HsvSegmenter(**HSV_TARGET)
        return {"mask_fn": lambda rgb: segmenter.segment(rgb[None], [""])[0]}
    if name.startswith("dropout:"):
        return {"mask_dropout_p": float(name.split(":", 1)[1])}
    raise ValueError(f"mask condition {name!r}: use gt, hsv or dropout:P (0 <= P <= 1).")


def through_robot_pipeline(mask: str, perception: str) -> bool:
    """Whether a condition runs the policy as on the arm (:class:`~lerobot_attention_dp3.sim.evaluate.
    SimulatedArmPolicy`: the simulated camera's calibration, the rollout safety steps, the fault path of
    missed masks): every perception condition but ``clean``, and masks emptied at random."""
    return perception != "clean" or mask.startswith("dropout:")


def perception_record(conditions: list[str]) -> dict | None:
    """What ``results.json`` records of a run's perception conditions under ``config["perception"]``:
    each condition's parameters by name (:mod:`lerobot_attention_dp3.sim.perception`), ``None`` for a
    run in clean perception only."""
    shown = [name for name in conditions if name != "clean"]
    return {name: perception_condition(name).to_dict() for name in conditions} if shown else None


def evaluate_variant(
    checkpoint: Path, mask: str, out: Path, args: argparse.Namespace, levels: list[int] | None = None,
    episodes: int | None = None, perception: str = "clean",
) -> dict:
    """Evaluate one checkpoint under one mask and perception condition (cached in ``out``); ``levels`` and
    ``episodes`` default to ``--levels`` and ``--eval-episodes``.

    Levels already in ``out`` with as many episodes and the same ``--n-action-steps`` are kept (each
    level's episodes are fixed by its seeds), so asking for more levels later evaluates only the new ones;
    the counters (renders, steps, seconds) add up over the evaluations that made the file."""
    levels = args.levels if levels is None else levels
    episodes = args.eval_episodes if episodes is None else episodes
    cached = json.loads(out.read_text()) if out.is_file() else {}
    if cached.get("n_action_steps") != args.n_action_steps:
        cached = {"levels": []}  # executed with other chunks (or before the file recorded them)
    have = {row["level"]: row for row in cached["levels"] if row["episodes"] == episodes}
    missing = [level for level in levels if level not in have]
    if missing:
        new = evaluate(
            SimulatedArmPolicy(checkpoint, args.device, n_action_steps=args.n_action_steps)
            if through_robot_pipeline(mask, perception)
            else load_lerobot_policy(checkpoint, args.device, n_action_steps=args.n_action_steps),
            perception=perception_condition(perception),
            levels=missing,
            episodes_per_level=episodes,
            camera=RGBDCameraConfig(width=args.width, height=args.height),
            max_episode_steps=args.max_episode_steps,
            device=args.device,
            action_space=args.action_space,
            **mask_condition(mask),
        ).to_dict()
        have.update({row["level"]: row for row in new["levels"]})
        kept = [row for row in cached["levels"] if row["level"] not in have]  # other episode counts
        cached = {
            "n_action_steps": args.n_action_steps,
            **{k: cached.get(k, 0) + v for k, v in new.items() if k != "levels"},
            "levels": sorted([*have.values(), *kept], key=lambda row: (row["level"], row["episodes"])),
        }
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(cached, indent=2) + "\n")
    return {**cached, "levels": [have[level] for level in levels]}
