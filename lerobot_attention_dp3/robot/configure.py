"""Reconfigure a trained checkpoint for the robot: another camera's calibration, or an online segmenter.

The policy config (``config.json``) owns the calibration, the crop, the mask source and the rollout
settings. ``lerobot-rollout`` rebuilds the preprocessor from ``policy_preprocessor.json``, whose steps
are derived from the config when the checkpoint is written (:mod:`lerobot_attention_dp3.robot.checkpoint`,
with the same functions as the processor factory), and passes command-line overrides only to LeRobot's
own steps, so ``--policy.calibration_file`` or ``--policy.mask_source`` on its command line would not
reach ours. This command changes the config and derives the steps from it again::

    attention-dp3-configure --checkpoint outputs/x/checkpoints/last/pretrained_model \\
        --output outputs/x_robot \\
        --calibration-file calibration/my_camera.json \\
        --mask-source grounded_sam2 --segmenter '{"detector": "IDEA-Research/grounding-dino-tiny",
        "sam": "facebook/sam2.1-hiera-tiny", "local_files_only": true}' --prompt "red cube"

Points are in the robot base frame, so a camera at another pose or resolution sees the same workspace;
only the calibration must be right for the new camera. In Python the same overrides are
``make_pre_post_processors(cfg, pretrained_path=..., preprocessor_overrides={SEGMENTATION_STEP: {...}})``
(``SEGMENTATION_STEP`` from :mod:`lerobot_attention_dp3.keys`).

A checkpoint on the Hugging Face Hub works the same way: ``--checkpoint <user>/<repo>`` (``--revision``)
downloads it into the Hub cache and configures a copy at ``--output``; ``--push-to-hub <user>/<repo>``
uploads the configured copy, so that ``lerobot-rollout --policy.path=<user>/<repo>`` runs it as it is.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..settings import MASK_SOURCES
from .checkpoint import configure_checkpoint, push_checkpoint, resolve_checkpoint


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a pretrained_model folder or a Hub repo id")
    parser.add_argument("--revision", help="the Hub revision of --checkpoint (a branch, tag or commit)")
    parser.add_argument("--output", help="write a configured copy here instead of editing in place "
                        "(needed for a Hub checkpoint: the Hub cache is not edited)")
    parser.add_argument("--push-to-hub", metavar="REPO_ID",
                        help="upload the configured copy to this Hub model repo")
    parser.add_argument("--private", action="store_true", help="create the --push-to-hub repo as private")
    parser.add_argument("--calibration-file", help="the new camera's calibration JSON")
    parser.add_argument("--mask-source", choices=MASK_SOURCES, help="where masks come from at rollout")
    parser.add_argument("--segmenter", type=json.loads,
                        help='segmenter options as JSON, e.g. \'{"color": "red"}\'')
    parser.add_argument("--prompt", help="text prompt for grounded_sam2 (default: the task string)")
    args = parser.parse_args(argv)
    try:
        checkpoint = resolve_checkpoint(args.checkpoint, args.revision)
        if checkpoint != Path(args.checkpoint) and args.output is None:
            parser.error(f"--checkpoint {args.checkpoint} is a Hub checkpoint: give --output for the "
                         "configured copy (the Hub cache is not edited).")
        target = configure_checkpoint(
            checkpoint, args.output, args.calibration_file, args.mask_source, args.segmenter, args.prompt
        )
    except (FileNotFoundError, FileExistsError, ValueError) as error:
        parser.exit(2, f"error: {error}\n")
    print(f"configured checkpoint: {target}")
    if args.push_to_hub:
        print(f"pushed to {args.push_to_hub}: {push_checkpoint(target, args.push_to_hub, args.private)}")


if __name__ == "__main__":
    main()
