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
import math
import subprocess
import sys
import time
from pathlib import Path

from lerobot_attention_dp3.configuration_attention_dp3 import camera_keys
from lerobot_attention_dp3.sim.outcomes import OUTCOMES
from lerobot_attention_dp3.sim.perception import PERCEPTION_CONDITIONS, perception_condition
from lerobot_attention_dp3.sim.record import DEFAULT_REPO_ID as REPO_ID

# The paper's exact model, the reference row: its scalar field encoders, trained without augmentations.
NO_AUGMENTATION = "--policy.augmentation.enabled=false"
PAPER = ["--policy.type=attention_dp3", "--policy.field_encoder=scalar", NO_AUGMENTATION]
VARIANTS: dict[str, list[str]] = {
    "dp3": ["--policy.type=dp3"],
    "attention_dp3": ["--policy.type=attention_dp3"],  # the plugin's defaults
    "attn_paper": PAPER,
    "attn_geometric": ["--policy.type=attention_dp3", "--policy.field_encoder=geometric", NO_AUGMENTATION],
    "attn_gated": ["--policy.type=attention_dp3", "--policy.field_encoder=gated", NO_AUGMENTATION],
    "attn_target_points": [*PAPER, "--policy.target_points=0.25"],
    "attn_shared": [*PAPER, "--policy.fusion=shared"],
    "attn_early": [*PAPER, "--policy.fusion=early"],
    **{
        f"attn_{fields}": [*PAPER, f"--policy.fields=[{','.join(fields)}]"]
        for fields in ("T", "I", "B", "TI", "TB", "IB")
    },
}
WORKSPACE_MIN = [0.0, -0.3, 0.005]
WORKSPACE_MAX = [0.45, 0.3, 0.35]
# Colour thresholds of the magenta cube under the simulator's lighting (IoU 0.99 against ground truth).
HSV_TARGET = {"hue": (285.0, 320.0), "saturation": (0.3, 1.0), "value": (0.2, 1.0)}


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95 % confidence interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def _last_step(run: Path) -> int:
    state = run / "checkpoints" / "last" / "training_state" / "training_step.json"
    return json.loads(state.read_text())["step"] if state.is_file() else 0


def train(variant: str, dataset: Path, run: Path, args: argparse.Namespace) -> Path:
    """Train one variant with lerobot-train (resuming an interrupted run); returns its pretrained_model."""
    checkpoint = run / "checkpoints" / "last" / "pretrained_model"
    done = _last_step(run)
    if done >= args.steps:
        return checkpoint
    common = [f"--steps={args.steps}", f"--save_freq={args.save_freq}", "--log_freq=100",
              f"--num_workers={args.num_workers}"]
    if done:
        command = [
            f"--config_path={checkpoint / 'train_config.json'}", "--resume=true", f"--output_dir={run}"
        ]
    else:
        command = [
            *VARIANTS[variant],
            f"--policy.calibration_file={dataset / 'calibration.json'}",
            f"--policy.workspace_min=[{','.join(map(str, [*WORKSPACE_MIN[:2], args.crop_floor]))}]",
            f"--policy.workspace_max=[{','.join(map(str, WORKSPACE_MAX))}]",
            f"--policy.outlier_min_points={args.outlier_min_points}",
            f"--policy.unet_preset={args.unet_preset}",
            f"--policy.num_points={args.num_points}",
            f"--policy.n_obs_steps={args.n_obs_steps}",
            f"--policy.scheduler_warmup_steps={min(500, args.steps // 10)}",
            "--policy.rollout_safety=false",
            "--policy.push_to_hub=false",
            f"--policy.device={args.device}",
            f"--dataset.repo_id={REPO_ID}",
            f"--dataset.root={dataset}",
            # Clouds computed once for the dataset, shared by the variants with the same preprocessing.
            f"--policy.point_cloud_cache_dir={dataset.parent / 'point_cloud_cache'}",
            f"--output_dir={run}",
            f"--batch_size={args.batch_size}",
            f"--seed={args.seed}",
        ]
    print(f"[train {variant}] lerobot-train {' '.join(command + common)}", flush=True)
    subprocess.run([sys.executable, "-m", "lerobot.scripts.lerobot_train", *command, *common], check=True)
    return checkpoint


def mask_condition(name: str) -> dict:
    """Keyword arguments of :func:`~lerobot_attention_dp3.sim.evaluate.evaluate` for a mask condition."""
    if name == "gt":
        return {}
    if name == "hsv":
        from lerobot_attention_dp3.perception.segmentation import HsvSegmenter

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
        from lerobot_attention_dp3.sim.evaluate import SimulatedArmPolicy, evaluate, load_lerobot_policy
        from lerobot_attention_dp3.sim.perception import perception_condition
        from lerobot_attention_dp3.sim.scene import RGBDCameraConfig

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


def learning_curve(variant: str, run: Path, out_dir: Path, args: argparse.Namespace) -> list[dict]:
    """Success at 0 distractors of every saved checkpoint of ``run``: ``[{"step", "successes",
    "episodes", "success_rate", "ci95", "outcomes"}]`` in step order (each evaluation cached)."""
    points = []
    for checkpoint in sorted((run / "checkpoints").glob("[0-9]*")):
        step = int(checkpoint.name)
        result = evaluate_variant(
            checkpoint / "pretrained_model", "gt", out_dir / f"{variant}__step{step}.json", args,
            levels=[0], episodes=args.curve_episodes,
        )
        level = result["levels"][0]
        points.append({
            "step": step, "successes": level["successes"], "episodes": level["episodes"],
            "success_rate": level["success_rate"],
            "ci95": list(wilson_interval(level["successes"], level["episodes"])),
            "outcomes": level["outcomes"],
        })
    return points


def plot_learning_curves(curves: dict[str, list[dict]], path: Path) -> None:
    """Success at 0 distractors against the training step, one line per variant (:func:`learning_curve`)."""
    series = {
        name: ([p["step"] for p in points], [p["success_rate"] for p in points], [p["ci95"] for p in points])
        for name, points in curves.items()
    }
    _errorbar_plot(series, "training step", "success rate at 0 distractors (95 % CI)",
                   "SO-101 pick (simulation): learning curves", path)


def _errorbar_plot(series: dict[str, tuple[list, list[float], list[list[float]]]], xlabel: str, ylabel: str,
                   title: str, path: Path, xticks: list[int] | None = None) -> None:
    """One line per ``name: (x, rates, ci95 intervals)`` with Wilson error bars, saved as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, (x, rates, intervals) in series.items():
        lo = [rate - ci[0] for rate, ci in zip(rates, intervals, strict=True)]
        hi = [ci[1] - rate for rate, ci in zip(rates, intervals, strict=True)]
        ax.errorbar(x, rates, yerr=[lo, hi], marker="o", capsize=3, label=name)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    if xticks is not None:
        ax.set_xticks(xticks)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def summarise(results: dict[str, dict], levels: list[int]) -> dict:
    """Per run: success counts, rates and Wilson 95 % intervals at every level."""
    summary = {}
    for name, result in results.items():
        rows = {}
        for level in result["levels"]:
            lo, hi = wilson_interval(level["successes"], level["episodes"])
            rows[str(level["level"])] = {
                "successes": level["successes"], "episodes": level["episodes"],
                "success_rate": level["success_rate"], "ci95": [lo, hi], "outcomes": level["outcomes"],
            }
        mean = sum(r["success_rate"] for r in rows.values()) / len(rows)
        summary[name] = {"levels": rows, "mean_success_rate": mean}
    return summary


# The paper's claim under clutter: attention_dp3 ahead of dp3 by at least this much at 4-5 distractors
# (pooled), and losing at most MAX_DROP from 0 to 5 distractors while dp3 loses more.
CLAIM_MARGIN = 0.15
MAX_DROP = 0.10
HEAVY_LEVELS = (4, 5)


def paper_claims(summary: dict, baseline: str = "dp3", policy: str = "attention_dp3") -> dict | None:
    """The paper's clutter claims tested on a :func:`summarise` result, or None without both runs or
    without levels 0, 4 and 5.

    Returns the pooled successes at 4-5 distractors of both runs, their difference, the two-sided
    Fisher exact test of the 2x2 table (scipy), each run's drop from 0 to 5 distractors, and whether each
    claim holds.
    """
    from scipy.stats import fisher_exact

    if baseline not in summary or policy not in summary:
        return None
    rows = {name: summary[name]["levels"] for name in (baseline, policy)}
    if any(str(level) not in r for r in rows.values() for level in (0, *HEAVY_LEVELS)):
        return None
    pooled = {
        name: tuple(sum(r[str(lv)][key] for lv in HEAVY_LEVELS) for key in ("successes", "episodes"))
        for name, r in rows.items()
    }
    (a, n_a), (b, n_b) = pooled[policy], pooled[baseline]
    p_value = float(fisher_exact([[a, n_a - a], [b, n_b - b]]).pvalue)
    difference = a / n_a - b / n_b
    drop = {name: r["0"]["success_rate"] - r["5"]["success_rate"] for name, r in rows.items()}
    return {
        "baseline": baseline,
        "policy": policy,
        "pooled_levels": list(HEAVY_LEVELS),
        "pooled": {name: {"successes": s_, "episodes": n} for name, (s_, n) in pooled.items()},
        "difference": difference,
        "fisher_p_two_sided": p_value,
        "ahead_by_margin": difference >= CLAIM_MARGIN,
        "drop_0_to_5": drop,
        "robust_to_clutter": drop[policy] <= MAX_DROP and drop[baseline] > drop[policy],
    }


def claims_per_policy(summary: dict, baseline: str = "dp3") -> dict[str, dict]:
    """:func:`paper_claims` for every entry of a :func:`summarise` result but the baseline (attention_dp3,
    the extensions, each mask condition) that has the levels they need, by entry name."""
    tested = {name: paper_claims(summary, baseline, name) for name in summary if name != baseline}
    return {name: claims for name, claims in tested.items() if claims is not None}


def claims_markdown(claims: dict) -> str:
    """A few lines of markdown stating the :func:`paper_claims` result."""
    pooled, base, attn = claims["pooled"], claims["baseline"], claims["policy"]
    lines = ["", f"The paper's claims under clutter, {attn} against {base}:", ""]
    counts = {name: f"{pooled[name]['successes']}/{pooled[name]['episodes']}" for name in (base, attn)}
    lines.append(
        f"- At 4-5 distractors pooled, {attn} {counts[attn]} against {base} {counts[base]}: difference "
        f"{claims['difference']:+.2f} (claim: >= +{CLAIM_MARGIN:.2f}; "
        f"{'holds' if claims['ahead_by_margin'] else 'not shown'}), two-sided Fisher exact p = "
        f"{claims['fisher_p_two_sided']:.3g}."
    )
    lines.append(
        f"- Drop from 0 to 5 distractors: {attn} {claims['drop_0_to_5'][attn]:+.2f}, {base} "
        f"{claims['drop_0_to_5'][base]:+.2f} (claim: {attn} loses <= {MAX_DROP:.2f} and less than {base}; "
        f"{'holds' if claims['robust_to_clutter'] else 'not shown'})."
    )
    return "\n".join(lines) + "\n"


def markdown_table(summary: dict, levels: list[int]) -> str:
    header = "| policy / masks | " + " | ".join(f"{level} distractors" for level in levels) + " | mean |"
    lines = [header, "|" + "---|" * (len(levels) + 2)]
    for name, row in summary.items():
        cells = []
        for level in levels:
            r = row["levels"][str(level)]
            cells.append(
                f"{r['success_rate']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] "
                f"({r['successes']}/{r['episodes']})"
            )
        lines.append(f"| {name} | " + " | ".join(cells) + f" | {row['mean_success_rate']:.2f} |")
    lines += ["",
              "Outcome of every episode (counts per level, classes of `lerobot_attention_dp3.sim.outcomes`):",
              "",
              "| policy / masks | level | " + " | ".join(o.replace("_", " ") for o in OUTCOMES) + " |",
              "|" + "---|" * (len(OUTCOMES) + 2)]
    for name, row in summary.items():
        for level in levels:
            counts = row["levels"][str(level)]["outcomes"]
            lines.append(f"| {name} | {level} | " + " | ".join(str(counts[o]) for o in OUTCOMES) + " |")
    return "\n".join(lines) + "\n"


def plot(summary: dict, levels: list[int], path: Path) -> None:
    """Success rate against the number of distractors, one line per run (the paper's clutter figure)."""
    series = {
        name: (levels, [row["levels"][str(lv)]["success_rate"] for lv in levels],
               [row["levels"][str(lv)]["ci95"] for lv in levels])
        for name, row in summary.items()
    }
    _errorbar_plot(series, "distractors at evaluation (kinds unseen in training)", "success rate (95 % CI)",
                   "SO-101 pick under clutter (simulation)", path, xticks=levels)


# How a recorded setting that differs from the benchmark's is named: its value, and the flag that sets it.
_RECORDED_AS = {
    "num_episodes": ("{} demonstrations", "--episodes"),
    "action_space": ("{} actions", "--action-space"),
    "seed": ("base seed {}", "--seed"),
    "dart_sigma": ("DART noise {}", "--dart-sigma"),
    "steps_after_success": ("{} steps after each success", "--steps-after-success"),
    "perception": ("demonstrations recorded under {} perception", "--record-perception"),
}


def _record_config(dataset: Path, args: argparse.Namespace):
    """The recording the benchmark makes of ``dataset`` with ``args``."""
    from lerobot_attention_dp3.sim.record import RecordConfig
    from lerobot_attention_dp3.sim.scene import RGBDCameraConfig

    return RecordConfig(
        root=dataset, repo_id=REPO_ID, num_episodes=args.episodes, seed=args.seed,
        camera=RGBDCameraConfig(width=args.width, height=args.height), dart_sigma=args.dart_sigma,
        action_space=args.action_space, steps_after_success=args.steps_after_success,
        perception=args.record_perception,
    )


def _recorded_settings(dataset: Path, camera: str) -> dict:
    """The dataset's recording settings; for one without ``meta/recording.json`` (recorded before the
    file existed) what ``meta/info.json`` holds: the action space, the number of episodes and the size of
    the ``camera``'s images."""
    from lerobot_attention_dp3.sim.env import ACTION_SPACES
    from lerobot_attention_dp3.sim.record import read_recording_settings

    try:
        settings = read_recording_settings(dataset)
    except ValueError as err:
        raise SystemExit(f"error: {err}") from None
    if settings is not None:
        return {"perception": "clean", **settings}  # recorded before the field: exact observations
    info = json.loads((dataset / "meta" / "info.json").read_text())
    features = info["features"]
    names = list(features["action"]["names"])
    action_space = next((k for k, v in ACTION_SPACES.items() if list(v) == names), names)
    settings = {"num_episodes": info["total_episodes"], "action_space": action_space}
    image = features.get(camera_keys(camera).rgb)
    if image is not None:
        height, width = image["shape"][:2]
        settings["camera"] = {"width": width, "height": height}
    return settings


def _size(camera: dict) -> str:
    return f"{camera['width']}x{camera['height']}"


def _check_dataset_matches(dataset: Path, args: argparse.Namespace) -> None:
    """Refuse to reuse a dataset folder recorded with other settings (demonstrations, action space,
    seed, DART noise, steps after success, camera): the benchmark resumes by folder, so a stale one would
    otherwise be trained on."""
    from lerobot_attention_dp3.sim.record import recording_settings

    expected = recording_settings(_record_config(dataset, args))
    problems = []
    for key, recorded in _recorded_settings(dataset, expected["camera"]["name"]).items():
        wanted = expected.get(key)
        if key == "camera":  # an older dataset's record holds only the image size
            wanted = {field: wanted.get(field) for field in recorded}
        if recorded == wanted:
            continue
        if key in _RECORDED_AS:
            text, flag = _RECORDED_AS[key]
            problems.append(f"{text.format(recorded)} but {flag} is {wanted}")
        elif key == "camera" and _size(recorded) != _size(wanted):
            problems.append(f"{_size(recorded)} images but --width/--height are {_size(wanted)}")
        else:
            problems.append(f"{key} {recorded} where the benchmark records {wanted}")
    if problems:
        raise SystemExit(
            f"error: {dataset} holds {'; '.join(problems)}: use another --output for these settings, "
            "or delete the folder to record it again."
        )


def run(args: argparse.Namespace) -> dict:
    from lerobot_attention_dp3.sim.record import record_dataset

    output = Path(args.output).resolve()
    output.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    dataset = output / "dataset"
    if not dataset.exists():
        record_dataset(_record_config(dataset, args))
    _check_dataset_matches(dataset, args)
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
        help="the README's main job: Attention-DP3 with the geometric field encoders (attn_geometric) only, "
        "30 demonstrations, 2000 training steps, 10 episodes at 0 and 3 distractors",
    )
    return p


# The main job's settings, as the README's figures for it were measured: about 15 minutes on a 2-core
# CPU, after which the policy picks the cube. At this budget the paper's field encoders pick it in 1 of
# 10 episodes and the geometric ones in 4 (BENCHMARKS.md, "The main job's budget"). Everything else is
# the benchmark's default recipe, but for the 8 actions executed per chunk that those figures had.
QUICK = {"variants": ["attn_geometric"], "episodes": 30, "steps": 2000, "save_freq": 2000, "batch_size": 16,
         "levels": [0, 3], "eval_episodes": 10, "curve_episodes": 0, "n_action_steps": 8}


def main(argv: list[str] | None = None) -> None:
    args = parser().parse_args(argv)
    if args.quick:
        vars(args).update(QUICK)
    for mask in args.masks:
        mask_condition(mask)  # reject a bad condition before hours of training
    perception_record(args.perception)
    run(args)


if __name__ == "__main__":
    main()
