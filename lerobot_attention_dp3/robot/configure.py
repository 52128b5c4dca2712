"""Reconfigure a trained checkpoint for the robot: another camera's calibration, or an online segmenter.

A checkpoint carries its calibration and mask source twice: in ``config.json`` (the policy config) and
in the saved preprocessor steps of ``policy_preprocessor.json`` (what ``lerobot-rollout`` runs).
``lerobot-rollout`` rebuilds the preprocessor from the checkpoint and passes command-line overrides only
to LeRobot's own steps, so ``--policy.calibration_file`` or ``--policy.mask_source`` on its command
line would not reach ours; this command rewrites both copies consistently::

    attention-dp3-configure --checkpoint outputs/x/checkpoints/last/pretrained_model \\
        --output outputs/x_robot \\
        --calibration-file calibration/my_camera.json \\
        --mask-source grounded_sam2 --segmenter '{"detector": "IDEA-Research/grounding-dino-tiny",
        "sam": "facebook/sam2.1-hiera-tiny", "local_files_only": true}' --prompt "red cube"

Points are in the robot base frame, so a camera at another pose or resolution sees the same workspace;
only the calibration must be right for the new camera. In Python the same overrides are
``make_pre_post_processors(cfg, pretrained_path=..., preprocessor_overrides={SEGMENTATION_STEP: {...}})``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import logging
import shutil
from pathlib import Path
from typing import Any

from ..configuration_attention_dp3 import MASK_SOURCES
from ..perception.calibration import CameraCalibration
from ..perception.segmentation import HSV_COLORS, SEGMENTERS
from ..processor_attention_dp3 import AttentionDP3SegmentationProcessorStep

OBSERVATION_STEP = "attention_dp3_observation_processor"
SEGMENTATION_STEP = "attention_dp3_segmentation_processor"

logger = logging.getLogger(__name__)


def _effective_options(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    """A segmenter's options with the constructor's defaults (and an HSV colour preset's ranges) filled in,
    as its ``config`` would report them; nothing is built (Grounded SAM 2 would load its models)."""
    cls = SEGMENTERS.get(kind)
    if cls is None:
        return dict(options)
    signature = inspect.signature(cls.__init__)
    effective = {name: p.default for name, p in signature.parameters.items()
                 if p.default is not inspect.Parameter.empty}
    effective.update(options)
    if kind == "hsv" and effective.get("color") in HSV_COLORS:
        for name, value in HSV_COLORS[effective["color"]].items():
            if effective.get(name) is None:
                effective[name] = value
    return effective


def _jsonable(value: Any) -> Any:
    """``value`` as JSON would store it (tuples become lists), for comparisons with a saved record."""
    return json.loads(json.dumps(value))


def rollout_segmenter_defaults(
    provenance: dict | None, mask_source: str, segmenter: dict[str, Any] | None, prompt: str | None
) -> tuple[dict[str, Any] | None, str | None]:
    """The segmenter options and prompt for ``mask_source`` at rollout, defaulting to how the training
    masks were made (``provenance``, the checkpoint's ``mask_provenance``); warns where the rollout's
    choice differs from the training masks'. Returns ``(segmenter, prompt)``."""
    made = (provenance or {}).get("segmenter") or {}
    kind = made.get("kind")
    if kind is None or mask_source in ("observation", "none"):
        return segmenter, prompt
    trained = {k: v for k, v in made.items() if k != "kind"}
    if kind != mask_source:
        logger.warning(
            "The training masks were made by the %s segmenter (%s), the rollout uses %s: the fields the "
            "policy sees may differ from those it learned on.", kind, trained, mask_source,
        )
        return segmenter, prompt
    if segmenter is None:
        segmenter = trained
    else:
        given = _effective_options(kind, segmenter)
        if any(_jsonable(given.get(k)) != _jsonable(v) for k, v in trained.items()):
            logger.warning("Rollout segmenter %s differs from the one that made the training masks (%s).",
                           segmenter, trained)
    trained_prompt = provenance.get("prompt")
    if prompt is None:
        prompt = trained_prompt
    elif trained_prompt is not None and prompt != trained_prompt:
        logger.warning("Rollout prompt %r differs from the training masks' prompt %r.", prompt,
                       trained_prompt)
    return segmenter, prompt


def configure_checkpoint(
    checkpoint: str | Path,
    output: str | Path | None = None,
    calibration_file: str | Path | None = None,
    mask_source: str | None = None,
    segmenter: dict[str, Any] | None = None,
    prompt: str | None = None,
) -> Path:
    """Rewrite a checkpoint's camera calibration and/or mask source (in place, or in a copy at ``output``).

    Returns the folder written. The policy config and the saved preprocessor steps are changed together.
    """
    checkpoint = Path(checkpoint)
    config_path, pipeline_path = checkpoint / "config.json", checkpoint / "policy_preprocessor.json"
    for path in (config_path, pipeline_path):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: pass the checkpoint's pretrained_model folder.")
    config = json.loads(config_path.read_text())
    if config.get("type") not in ("attention_dp3", "dp3"):
        raise ValueError(f"{checkpoint} is a '{config.get('type')}' checkpoint, not attention_dp3 or dp3.")
    pipeline = json.loads(pipeline_path.read_text())
    steps = {s.get("registry_name"): s for s in pipeline["steps"]}
    for name in (OBSERVATION_STEP, SEGMENTATION_STEP):
        if name not in steps:
            raise ValueError(
                f"{pipeline_path} has no '{name}' step: it was not written by this version of the plugin."
            )
    if calibration_file is not None:
        calib = CameraCalibration.load(calibration_file)
        if calib.camera != config["camera"]:
            raise ValueError(
                f"The calibration is for camera '{calib.camera}' but the policy reads "
                f"camera '{config['camera']}'. "
                f"Set \"camera\": \"{config['camera']}\" in the calibration file "
                "or rename the camera in LeRobot."
            )
        config["calibration"] = calib.to_dict()
        config["calibration_file"] = None
        steps[OBSERVATION_STEP]["config"]["calibration"] = calib.to_dict()
        # The policy's recorded input shapes follow the camera (validate_features checks them).
        camera_key = f"observation.images.{config['camera']}"
        for key, stream in (
            (camera_key, calib.color),
            (f"{camera_key}_mask", calib.color),
            (f"{camera_key}_depth", calib.depth),
        ):
            feature = config.get("input_features", {}).get(key)
            if feature is not None:
                feature["shape"] = [feature["shape"][0], stream.height, stream.width]
    if mask_source is not None or segmenter is not None or prompt is not None:
        if config["type"] == "dp3":
            raise ValueError(
                "A dp3 policy uses no mask: --mask-source, --segmenter and --prompt do not apply."
            )
        seg = steps[SEGMENTATION_STEP]["config"]
        if mask_source is not None:
            segmenter, prompt = rollout_segmenter_defaults(config.get("mask_provenance"), mask_source,
                                                           segmenter, prompt)
        for key, value in (("mask_source", mask_source), ("segmenter", segmenter), ("prompt", prompt)):
            if value is not None:
                config[key] = seg[key] = value
        # Fail now, not on the robot, if the segmenter cannot be built.
        AttentionDP3SegmentationProcessorStep(**seg)
    target = checkpoint
    if output is not None:
        target = Path(output)
        if target.exists():
            raise FileExistsError(f"{target} exists; choose a new --output folder.")
        shutil.copytree(checkpoint, target)
    (target / "config.json").write_text(json.dumps(config, indent=4))
    (target / "policy_preprocessor.json").write_text(json.dumps(pipeline, indent=2))
    return target


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a pretrained_model folder")
    parser.add_argument("--output", help="write a configured copy here instead of editing in place")
    parser.add_argument("--calibration-file", help="the new camera's calibration JSON")
    parser.add_argument("--mask-source", choices=MASK_SOURCES, help="where masks come from at rollout")
    parser.add_argument("--segmenter", type=json.loads,
                        help='segmenter options as JSON, e.g. \'{"color": "red"}\'')
    parser.add_argument("--prompt", help="text prompt for grounded_sam2 (default: the task string)")
    args = parser.parse_args(argv)
    target = configure_checkpoint(
        args.checkpoint, args.output, args.calibration_file, args.mask_source, args.segmenter, args.prompt
    )
    print(f"configured checkpoint: {target}")


if __name__ == "__main__":
    main()
