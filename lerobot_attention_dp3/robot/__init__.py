"""Running a checkpoint on a real arm: editing a saved checkpoint (its camera, mask source and rollout
safety steps) and the rollout command."""
