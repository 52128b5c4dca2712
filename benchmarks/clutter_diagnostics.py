"""What the attention branch gets to see in the clutter benchmark, per distractor level.

For the first frame of each evaluation episode (the benchmark's seeds and distractors) it prints:

- the target's share of the image (ground-truth mask pixels);
- the colour segmenter's IoU against the ground-truth mask (mask quality of the ``hsv`` condition);
- how many of the sampled points the mask lifts onto the target (``A_T = 1``), with plain farthest
  point sampling and with ``target_points=0.25`` (our extension).

    MUJOCO_GL=egl python benchmarks/clutter_diagnostics.py [--episodes 20] [--num-points 512]
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
from lerobot.processor import TransitionKey

from lerobot_attention_dp3.configuration_attention_dp3 import OBS_ATTENTION_FIELDS
from lerobot_attention_dp3.perception.segmentation import HsvSegmenter
from lerobot_attention_dp3.processor_attention_dp3 import AttentionDP3ObservationProcessorStep
from lerobot_attention_dp3.sim.benchmark import HSV_TARGET, WORKSPACE_MAX, WORKSPACE_MIN
from lerobot_attention_dp3.sim.env import SO101ClutterPickEnv
from lerobot_attention_dp3.sim.evaluate import evaluation_seeds, policy_observation


def lifted_target_points(step: AttentionDP3ObservationProcessorStep, frame: dict[str, np.ndarray]) -> int:
    """Number of sampled points whose targetness is 1 for one rendered frame, handed over as the
    evaluation hands it to a policy."""
    observation = policy_observation(frame)
    out = step({TransitionKey.OBSERVATION: observation, TransitionKey.ACTION: None})[
        TransitionKey.OBSERVATION
    ]
    return int((out[OBS_ATTENTION_FIELDS][0, :, 0] > 0.5).sum())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20, help="evaluation seeds per level")
    parser.add_argument("--levels", type=int, nargs="+", default=[0, 1, 2, 3, 4, 5])
    parser.add_argument("--num-points", type=int, default=512)
    args = parser.parse_args()

    env = SO101ClutterPickEnv(distractor_set="eval", max_distractors=max(args.levels))
    env.reset(seed=0)
    calibration = env.camera_calibration().to_dict()
    steps = {
        share: AttentionDP3ObservationProcessorStep(
            calibration=calibration, workspace_min=WORKSPACE_MIN, workspace_max=WORKSPACE_MAX,
            num_points=args.num_points, target_points=share, cache_frames=0,
        )
        for share in (0.0, 0.25)
    }
    hsv = HsvSegmenter(**HSV_TARGET)
    print(f"{args.episodes} evaluation seeds per level, first frame, {args.num_points} points")
    print("| distractors | target pixels | HSV IoU mean (min) | target points, FPS "
          "| target points, target_points=0.25 |")
    print("|---|---|---|---|---|")
    try:
        for level in args.levels:
            pixels, ious, plain, reserved = [], [], [], []
            for seed in evaluation_seeds(args.episodes):
                env.reset(seed=seed, options={"num_distractors": level})
                frame = env.render_observation()
                truth = frame[f"observation.images.{env.camera.name}_mask"][..., 0] > 127
                guess = hsv.segment_frame(frame[f"observation.images.{env.camera.name}"])
                pixels.append(truth.mean())
                ious.append((truth & guess).sum() / max(1, (truth | guess).sum()))
                plain.append(lifted_target_points(steps[0.0], frame))
                reserved.append(lifted_target_points(steps[0.25], frame))
            print(
                f"| {level} | {100 * statistics.mean(pixels):.2f} % "
                f"| {statistics.mean(ious):.3f} ({min(ious):.3f}) "
                f"| {statistics.mean(plain):.1f} (min {min(plain)}) "
                f"| {statistics.mean(reserved):.1f} (min {min(reserved)}) |",
                flush=True,
            )
    finally:
        env.close()


if __name__ == "__main__":
    main()
