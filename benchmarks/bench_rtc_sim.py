"""Sync against real-time chunking on a simulated arm that does not wait for the policy.

Runs one checkpoint through the robot's pipeline on the clutter benchmark (the same evaluation seeds as
``attention-dp3-sim-evaluate``) with every chunk taking ``d`` control ticks
(:mod:`lerobot_attention_dp3.sim.delayed`), for each execution and delay, and prints success, the arm's
idle share of the ticks, the largest joint change between consecutive commands at chunk boundaries
and inside chunks, and under RTC how far a new chunk's first ``d`` actions stray from the committed ones:

    MUJOCO_GL=egl python benchmarks/bench_rtc_sim.py --checkpoint OUT/checkpoints/last/pretrained_model \\
        [--delays 0 2 4 8] [--executions sync rtc] [--episodes 20] [--levels 0] [--n-action-steps 4] \\
        [--execution-horizon 10] [--max-guidance-weight 10] [--queue-threshold Q] [--mask-dropout P] \\
        [--device cuda] [--out rtc_sim.json]

``--mask-dropout P`` empties the target mask in a share ``P`` of the segmentation calls (the
evaluation's missed masks), so that some chunks are held: their count is printed under RTC.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import time
from pathlib import Path

from lerobot.policies.rtc.configuration_rtc import RTCConfig

from lerobot_attention_dp3.robot.checkpoint import load_checkpoint_config
from lerobot_attention_dp3.sim.delayed import EXECUTIONS, DelayedArmPolicy
from lerobot_attention_dp3.sim.env import FPS
from lerobot_attention_dp3.sim.evaluate import evaluate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", type=Path, required=True, help="a pretrained_model folder")
    parser.add_argument("--delays", type=int, nargs="+", default=[0, 2, 4, 8], help="control ticks per chunk")
    parser.add_argument("--executions", nargs="+", default=list(EXECUTIONS), choices=EXECUTIONS)
    parser.add_argument("--episodes", type=int, default=20, help="episodes per level")
    parser.add_argument("--levels", type=int, nargs="+", default=[0])
    parser.add_argument("--n-action-steps", type=int, default=4, help="the sync engine's actions per chunk")
    parser.add_argument("--execution-horizon", type=int, default=RTCConfig.execution_horizon)
    parser.add_argument("--max-guidance-weight", type=float, default=RTCConfig.max_guidance_weight,
                        help="the RTC engine's --inference.rtc.max_guidance_weight")
    parser.add_argument(
        "--queue-threshold", type=int,
        help="the RTC engine's --inference.queue_threshold (default: chunk - n_action_steps, so RTC re-plans "
        "as often as sync; LeRobot's 30 re-plans as soon as each chunk lands)",
    )
    parser.add_argument("--mask-dropout", type=float, default=0.0, help="probability of an empty target mask")
    parser.add_argument("--device", default="cpu", help="the policy's device (the delays stay in ticks)")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    # The RTC queue warns at every episode start that the first chunk's delay found nothing executed.
    logging.getLogger("lerobot.policies.rtc.action_queue").setLevel(logging.ERROR)
    config = load_checkpoint_config(args.checkpoint)
    chunk = config.horizon - config.n_obs_steps + 1
    threshold = chunk - args.n_action_steps if args.queue_threshold is None else args.queue_threshold
    rows = []
    for execution in args.executions:
        for delay in args.delays:
            runner = DelayedArmPolicy(
                args.checkpoint, execution=execution, inference_delay=delay, device=args.device,
                n_action_steps=args.n_action_steps, queue_threshold=threshold,
                rtc_config=RTCConfig(execution_horizon=args.execution_horizon,
                                     max_guidance_weight=args.max_guidance_weight),
            )
            start = time.perf_counter()
            result = evaluate(runner, levels=args.levels, episodes_per_level=args.episodes, progress=False,
                              mask_dropout_p=args.mask_dropout)
            row = {
                **runner.counters(),
                "successes": {r.level: r.successes for r in result.levels},
                "episodes": args.episodes,
                "wall_s": time.perf_counter() - start,
            }
            rows.append(row)
            print(
                f"{execution:4s} d={delay} ({delay / FPS:.1f} s at {FPS} Hz): success "
                + ", ".join(f"{k} distractors {v}/{args.episodes}" for k, v in row["successes"].items())
                + f"; idle {row['idle_share']:.1%} of {row['ticks']} ticks; largest joint jump "
                f"{row['boundary_jump']:.1f} at chunk boundaries, {row['within_jump']:.1f} within chunks"
                + (f"; prefix error {row['prefix_error']:.3f}; {row['held_chunks']} chunks held"
                   if execution == "rtc" else "")
                + f" ({row['wall_s']:.0f} s)",
                flush=True,
            )
    meta = {
        "checkpoint": str(args.checkpoint), "max_guidance_weight": args.max_guidance_weight,
        "execution_horizon": args.execution_horizon, "queue_threshold": threshold,
        "mask_dropout": args.mask_dropout, "device": args.device,
        "machine": platform.processor() or platform.machine(), "date": time.strftime("%Y-%m-%d"),
        "rows": rows,
    }
    if args.out:
        args.out.write_text(json.dumps(meta, indent=2))


if __name__ == "__main__":
    main()
