"""The clutter benchmark's statistics: Wilson intervals, the per-level summary of every run and the
paper's clutter claims tested with Fisher's exact test."""

from __future__ import annotations

import math

from scipy.stats import fisher_exact

# The paper's claim under clutter: attention_dp3 ahead of dp3 by at least this much at 4-5 distractors
# (pooled), and losing at most MAX_DROP from 0 to 5 distractors while dp3 loses more.
CLAIM_MARGIN = 0.15
MAX_DROP = 0.10
HEAVY_LEVELS = (4, 5)


def wilson_interval(successes: int, trials: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score 95 % confidence interval of a success rate."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    centre = (p + z * z / (2 * trials)) / (1 + z * z / trials)
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / (1 + z * z / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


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


def paper_claims(summary: dict, baseline: str = "dp3", policy: str = "attention_dp3") -> dict | None:
    """The paper's clutter claims tested on a :func:`summarise` result, or None without both runs or
    without levels 0, 4 and 5.

    Returns the pooled successes at 4-5 distractors of both runs, their difference, the two-sided
    Fisher exact test of the 2x2 table (scipy), each run's drop from 0 to 5 distractors, and whether each
    claim holds.
    """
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
