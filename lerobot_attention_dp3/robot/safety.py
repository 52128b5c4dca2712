"""``attention-dp3-safety``: add or retune the rollout safety steps of a saved checkpoint, in place.

The steps themselves (the observation guard and the action safety step, what they do on each fault) are
:mod:`lerobot_attention_dp3.safety_steps`; the checkpoint is edited by
:func:`lerobot_attention_dp3.robot.checkpoint.add_safety_to_checkpoint`, which derives them from the config
as training does.
"""

from __future__ import annotations

import argparse

from ..safety_steps import (
    DEFAULT_FPS,
    DEFAULT_LIMIT_MARGIN,
    DEFAULT_MAX_REPEATED_DEPTH_FRAMES,
    DEFAULT_MAX_REPEATED_RGB_FRAMES,
    DEFAULT_MIN_VALID_DEPTH_FRACTION,
)
from .checkpoint import add_safety_to_checkpoint


def _floats(text: str) -> list[float]:
    return [float(v) for v in text.strip("[]").split(",")]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        description="Add or retune the rollout safety steps of a checkpoint (in place)."
    )
    parser.add_argument("--checkpoint", required=True, help="a pretrained_model folder")
    parser.add_argument("--joint-min", type=_floats,
                        help="per-joint lower limits, e.g. [-90,-100,-90,-95,-160,0]")
    parser.add_argument("--joint-max", type=_floats, help="per-joint upper limits (degrees; gripper 0-100)")
    parser.add_argument("--limit-margin", type=float,
                        help="share of each joint's training range added on both sides when limits come "
                             f"from the data (default: the checkpoint's, {DEFAULT_LIMIT_MARGIN} when "
                             "trained)")
    parser.add_argument("--max-speed", type=_floats,
                        help="fastest each joint may be commanded to move, per second (degrees; gripper "
                             "0-100); default: its whole training range in one second")
    parser.add_argument("--fps", type=float,
                        help="the rollout's control rate in Hz, lerobot-rollout --fps (default: the "
                             f"checkpoint's safety_fps, {DEFAULT_FPS:g} when trained)")
    parser.add_argument("--max-repeated-depth-frames", type=int,
                        help="identical depth frames in a row before the arm holds, 0 disables (default: the "
                             f"checkpoint's, {DEFAULT_MAX_REPEATED_DEPTH_FRAMES} when trained)")
    parser.add_argument("--min-valid-depth-fraction", type=float,
                        help="share of valid depth pixels below which a frame counts as lost (default: the "
                             f"checkpoint's, {DEFAULT_MIN_VALID_DEPTH_FRACTION} when trained)")
    parser.add_argument("--max-repeated-rgb-frames", type=int,
                        help="identical colour frames in a row, while depth changes, before the arm holds, "
                             f"0 disables (default: the checkpoint's, {DEFAULT_MAX_REPEATED_RGB_FRAMES} when "
                             "trained)")
    parser.add_argument("--fault-reuse-s", type=float,
                        help="seconds a last good mask or point cloud stands in for a failed one before "
                             "the arm holds (default: keep the checkpoint's)")
    args = parser.parse_args(argv)
    limits = add_safety_to_checkpoint(
        args.checkpoint, args.joint_min, args.joint_max, args.limit_margin, args.max_speed, args.fps,
        args.max_repeated_depth_frames, args.min_valid_depth_fraction, args.max_repeated_rgb_frames,
        args.fault_reuse_s,
    )
    print(f"fps: {limits['fps']:g}")
    for name in ("joint_min", "joint_max", "max_speed"):
        print(f"{name}: [{', '.join(f'{v:.4g}' for v in limits[name])}]")


if __name__ == "__main__":
    main()
