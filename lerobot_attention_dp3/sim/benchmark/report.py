"""The clutter benchmark's report: markdown tables of the results and the claims, and the plots."""

from __future__ import annotations

from pathlib import Path

from lerobot_attention_dp3.sim.benchmark.stats import CLAIM_MARGIN, MAX_DROP
from lerobot_attention_dp3.sim.outcomes import OUTCOMES


def claims_markdown(claims: dict) -> str:
    """A few lines of markdown stating the :func:`~lerobot_attention_dp3.sim.benchmark.stats.paper_claims`
    result."""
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


def plot_learning_curves(curves: dict[str, list[dict]], path: Path) -> None:
    """Success at 0 distractors against the training step, one line per variant
    (:func:`~lerobot_attention_dp3.sim.benchmark.training.learning_curve`)."""
    series = {
        name: ([p["step"] for p in points], [p["success_rate"] for p in points], [p["ci95"] for p in points])
        for name, points in curves.items()
    }
    _errorbar_plot(series, "training step", "success rate at 0 distractors (95 % CI)",
                   "SO-101 pick (simulation): learning curves", path)


def _errorbar_plot(series: dict[str, tuple[list, list[float], list[list[float]]]], xlabel: str, ylabel: str,
                   title: str, path: Path, xticks: list[int] | None = None) -> None:
    """One line per ``name: (x, rates, ci95 intervals)`` with Wilson error bars, saved as a PNG."""
    # Here rather than at the top: pyplot takes about 0.6 s to import, which the CLI's start would pay.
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
