"""The clutter benchmark: DP3 vs Attention-DP3 success against the number of distractors, on the SO-101 sim.

One command records scripted demonstrations, trains every policy variant on them with ``lerobot-train``
(same data, seed and steps), evaluates each at distractor levels 0..5 on fixed evaluation seeds (the
same initial states for every policy) under each mask condition, and writes:

- ``results.json``: success counts and rates with Wilson 95 % confidence intervals per level;
- ``results.md``: the same as a markdown table;
- ``clutter.png``: success rate against distractor count (the paper's clutter figure);
- ``learning_curve.json`` / ``learning_curve.png``: success at 0 distractors of every saved checkpoint
  (``--save-freq``) against the training step, per variant (``--curve-episodes`` episodes each).

Every evaluated episode is classified (:mod:`lerobot_attention_dp3.sim.outcomes`: never reached the
cube, stalled above it, pushed it, closed on nothing, grasped and dropped, lifted too little, timed out,
collided with a distractor); the counts per level are in ``results.json`` and ``results.md``.

Actions are the real SO-101's absolute joint targets by default (``--action-space joint``);
``--action-space ee_delta`` records and evaluates the simulator's native end-effector moves instead. The
rollout safety steps are switched off for the simulated arm (``--policy.rollout_safety=false``): the
scripted expert moves a joint up to 155 degrees per second, faster than their default speed limit.

Every stage is resumable: the dataset, each training run (``lerobot-train --resume``) and each
evaluation are kept in ``--output`` and skipped when complete.

    python -m lerobot_attention_dp3.sim.benchmark --output outputs/clutter            # DP3 vs Attention-DP3
    python -m lerobot_attention_dp3.sim.benchmark --output outputs/clutter \\
        --variants dp3 attention_dp3 attn_geometric attn_target_points --masks gt hsv dropout:0.5

Variants: ``dp3``, ``attention_dp3`` (the plugin's defaults), ``attn_paper`` (the paper's exact model:
its scalar field encoders, no training augmentations; the reference row), the ablations of the paper's
model ``attn_T``, ``attn_I``, ``attn_B``, ``attn_TI``, ``attn_TB``, ``attn_IB`` (field subsets),
``attn_shared``, ``attn_early`` (fusion), ``attn_target_points`` (25 % of the points on the target),
and each field encoder of ours without augmentations, ``attn_geometric`` (field encoders see xyz) and
``attn_gated`` (the fields gate the point encoder's features). Masks at evaluation: ``gt``
(segmentation rendering), ``hsv`` (colour segmenter), ``dropout:P`` (ground truth emptied with
probability P, as in the paper's robustness study, through the robot's fault path). Perception at
evaluation: ``clean`` and the conditions of :mod:`lerobot_attention_dp3.sim.perception` (RealSense-like
depth, segmenter-like masks, two sensors, all of them). Policies train on ground-truth masks and exact
depth.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from lerobot_attention_dp3.sim.benchmark.dataset import check_dataset_matches, record_config
from lerobot_attention_dp3.sim.benchmark.evaluation import evaluate_variant, mask_condition, perception_record
from lerobot_attention_dp3.sim.benchmark.report import (
    claims_markdown,
    markdown_table,
    plot,
    plot_learning_curves,
)
from lerobot_attention_dp3.sim.benchmark.settings import QUICK, VARIANTS, WORKSPACE_MIN
from lerobot_attention_dp3.sim.benchmark.stats import claims_per_policy, summarise
from lerobot_attention_dp3.sim.benchmark.training import learning_curve, train
from lerobot_attention_dp3.sim.perception import PERCEPTION_CONDITIONS
from lerobot_attention_dp3.sim.record import record_dataset


def run(args: argparse.Namespace) -> dict:
    output = Path(args.output).resolve()
    output.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    dataset = output / "dataset"
    if not dataset.exists():
        record_dataset(record_config(dataset, args))
    check_dataset_matches(dataset, args)
    results, curves = {}, {}
    for variant in args.variants:
        run_dir = output / "train" / variant
        checkpoint = train(variant, dataset, run_dir, args)
        if args.curve_episodes > 0:
            curves[variant] = learning_curve(variant, run_dir, output / "eval" / "curve", args)
        # dp3 reads no mask: one evaluation per perception condition is enough for every mask condition.
        for mask in args.masks if variant != "dp3" else args.masks[:1]:
            for perception in args.perception:
                parts = [variant]
                if len(args.masks) > 1 and variant != "dp3":
                    parts.append(mask)
                if perception != "clean":
                    parts.append(perception)
                suffix = "" if perception == "clean" else f"__{perception}"
                file = f"{variant}__{mask.replace(':', '')}{suffix}"
                results[" / ".join(parts)] = evaluate_variant(
                    checkpoint, mask, output / "eval" / f"{file}.json", args, perception=perception
                )
    summary = summarise(results, args.levels)
    meta = {k: v for k, v in vars(args).items() if k not in ("func", "output")}  # no machine paths
    meta["perception"] = perception_record(args.perception)
    claims = claims_per_policy(summary)
    results_json = {
        "config": meta,
        "results": summary,
        "paper_claims": claims.pop("attention_dp3", None),
        "other_claims": claims,  # the extensions and mask conditions, each against dp3
    }
    (output / "results.json").write_text(json.dumps(results_json, indent=2) + "\n")
    tested = [c for c in (results_json["paper_claims"], *claims.values()) if c is not None]
    table = markdown_table(summary, args.levels) + "".join(claims_markdown(c) for c in tested)
    (output / "results.md").write_text(table)
    plot(summary, args.levels, output / "clutter.png")
    if curves:
        (output / "learning_curve.json").write_text(json.dumps(curves, indent=2) + "\n")
        plot_learning_curves(curves, output / "learning_curve.png")
        for name, points in curves.items():
            steps = ", ".join(f"{p['step']}: {p['successes']}/{p['episodes']}" for p in points)
            print(f"learning curve {name}: {steps}")
    print(table)
    print(f"results: {output / 'results.json'}\nplot: {output / 'clutter.png'}\n"
          f"(total {time.perf_counter() - start:.0f} s)")
    return summary


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--output", default="outputs/clutter_benchmark")
    p.add_argument("--variants", nargs="+", default=["dp3", "attention_dp3"], choices=sorted(VARIANTS))
    p.add_argument("--masks", nargs="+", default=["gt"], help="gt, hsv, dropout:P")
    p.add_argument(
        "--perception", nargs="+", default=["clean"],
        help="perception conditions at evaluation (lerobot_attention_dp3.sim.perception: clean, "
        "realsense_depth, segmenter_masks, two_sensors, realistic); all but clean, and dropout:P masks, run "
        "the policy through the robot's pipeline, with its fault path for missed masks",
    )
    p.add_argument(
        "--record-perception", default="clean", choices=sorted(PERCEPTION_CONDITIONS),
        help="perception condition the demonstrations are recorded under (realistic: the depth and masks "
        "of a dataset recorded with a RealSense on a real arm and annotated by a segmenter); clean records "
        "exact observations",
    )
    p.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    p.add_argument(
        "--episodes", type=int, default=100,
        help="scripted demonstrations (the paper: 10; with 10, DP3 does not generalise to new cube positions "
             "here, and with 50 it misses one edge of the spawn area: BENCHMARKS.md)",
    )
    p.add_argument("--eval-episodes", type=int, default=50, help="evaluation episodes per level")
    p.add_argument(
        "--steps", type=int, default=12000,
        help="training steps per policy (with the other defaults, dp3 41/50 and attention_dp3 36/50 at 0 "
             "distractors through this benchmark; at 9000 steps 35/50 and 29/50: BENCHMARKS.md)",
    )
    p.add_argument("--save-freq", type=int, default=3000, help="checkpoint every this many steps")
    p.add_argument(
        "--curve-episodes", type=int, default=20,
        help="episodes at 0 distractors for every saved checkpoint (the learning curve); 0 skips it",
    )
    p.add_argument(
        "--action-space", default="joint", choices=["joint", "ee_delta"],
        help="joint: absolute joint targets as lerobot-record stores on a real SO-101; ee_delta: the "
             "simulator's native end-effector moves",
    )
    p.add_argument("--dart-sigma", type=float, default=0.1, help="demonstrations' executed-action noise")
    p.add_argument(
        "--steps-after-success", type=int, default=10,
        help="control steps each demonstration goes on recording after the step that succeeds (the end "
             "of the lift and the hold; with 0 the policies stop lifting just short of the success height)",
    )
    p.add_argument(
        "--crop-floor", type=float, default=WORKSPACE_MIN[2],
        help="metres above the table where the point cloud's crop starts (workspace_min z); the README "
        "recommends 0.01 with a RealSense, with --outlier-min-points 3 (BENCHMARKS.md, \"The crop under "
        "RealSense depth\")",
    )
    p.add_argument(
        "--outlier-min-points", type=int, default=0,
        help="--policy.outlier_min_points of every trained policy: drop the points of 1 cm voxels with fewer "
        "points (0: no filter)",
    )
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--unet-preset", default="small", help="small on CPU; dp3 for the paper's U-Net on a GPU")
    p.add_argument("--num-points", type=int, default=512, help="DP3 uses 512 in simulation")
    p.add_argument(
        "--n-obs-steps", type=int, default=1,
        help="observation frames per policy call (DP3: 2; two frames learned worse here: dp3 20/50 and "
             "attention_dp3 25/50 at 6000 steps, BENCHMARKS.md)",
    )
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--max-episode-steps", type=int, default=100, help="evaluation episode length (10 Hz)")
    p.add_argument(
        "--n-action-steps", type=int, default=4,
        help="actions executed per chunk at evaluation, for every policy (lerobot-rollout's "
        "--policy.n_action_steps; training keeps DP3's 8): with 8, attention_dp3's jaw landed on the "
        "cube's top and closed on nothing in 13 of 50 episodes, with 4 in 4 (BENCHMARKS.md, \"The grasp\")",
    )
    p.add_argument(
        "--num-workers", type=int, default=0,
        help="data-loading processes per training run (training reads the point-cloud cache and decodes "
             "no image, so on 2 cores none: 300 steps in 78 s, against 91 s with 2; BENCHMARKS.md)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--quick", action="store_true",
        help="the README's main job: Attention-DP3 with its defaults (attention_dp3) only, 30 "
        "demonstrations, 2000 training steps, 10 episodes at 0 and 3 distractors",
    )
    return p


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
    for mask in args.masks:
        mask_condition(mask)  # reject a bad condition before hours of training
    perception_record(args.perception)
    run(args)


