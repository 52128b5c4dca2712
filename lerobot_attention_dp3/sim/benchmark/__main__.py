"""``python -m lerobot_attention_dp3.sim.benchmark``: the clutter benchmark's command line."""

from lerobot_attention_dp3.sim.benchmark.cli import main

main()
