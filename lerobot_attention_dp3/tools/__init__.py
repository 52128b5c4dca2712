"""Command-line tools around the policy: mask annotation, synthetic data, the quickstart, the rerun viewer."""
