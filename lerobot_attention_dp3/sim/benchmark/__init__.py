"""The clutter benchmark: DP3 vs Attention-DP3 success against the number of distractors, on the SO-101 sim.

``attention-dp3-sim-benchmark`` (or ``python -m lerobot_attention_dp3.sim.benchmark``) records the
demonstrations, trains every variant with ``lerobot-train``, evaluates each under clutter and writes the
results, tables and plots; ``--help`` describes it all. The modules: :mod:`.settings` (variants,
workspace, colour thresholds), :mod:`.dataset` (the recording and its check), :mod:`.training`,
:mod:`.evaluation`, :mod:`.stats` (Wilson intervals, the paper's claims), :mod:`.report` (tables and
plots) and :mod:`.cli`.
"""

from lerobot_attention_dp3.sim.benchmark.cli import main

__all__ = ["main"]
