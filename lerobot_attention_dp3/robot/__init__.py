"""Running a checkpoint on a real arm: rollout safety steps, the rollout command, configuring a checkpoint."""
