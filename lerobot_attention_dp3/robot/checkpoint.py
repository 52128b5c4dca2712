"""Reading, editing, writing and pushing a saved checkpoint (a ``pretrained_model`` folder).

The policy config (``config.json``) owns the calibration, the crop, the mask source and the rollout
settings; the saved processor steps of ``policy_preprocessor.json`` (and, with the safety steps,
``policy_postprocessor.json``) are derived from it whenever a checkpoint is written
(:func:`write_checkpoint`, with the processor factory's own functions). ``attention-dp3-configure``
(:mod:`.configure`) and ``attention-dp3-safety`` (:mod:`.safety`) are the command lines over it.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import logging
import shutil
from pathlib import Path
from typing import Any

from huggingface_hub import HfApi, snapshot_download
from huggingface_hub.errors import HfHubHTTPError, LocalEntryNotFoundError
from lerobot.configs import PolicyFeature
from lerobot.configs.policies import PreTrainedConfig
from lerobot.utils.constants import ACTION
from safetensors.torch import load_file

from ..configuration_attention_dp3 import AttentionDP3Config
from ..keys import OBSERVATION_STEP, SEGMENTATION_STEP, camera_keys
from ..perception.calibration import CameraCalibration
from ..perception.segmentation import HSV_COLORS, SEGMENTERS
from ..processor_attention_dp3 import (
    AttentionDP3ObservationProcessorStep,
    AttentionDP3SegmentationProcessorStep,
)
from ..safety_steps import ACTION_STEP, GUARD_STEP, make_safety_steps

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


def resolve_checkpoint(checkpoint: str | Path, revision: str | None = None) -> Path:
    """A local ``pretrained_model`` folder for ``checkpoint``: the folder itself, or a Hub repo id
    (``user/repo``) downloaded into the Hub cache (served offline from it under ``HF_HUB_OFFLINE=1``)."""
    path = Path(checkpoint)
    if path.exists() or str(checkpoint).count("/") != 1 or str(checkpoint).startswith((".", "/", "~")):
        return path
    try:
        return Path(snapshot_download(str(checkpoint), revision=revision, repo_type="model"))
    except (LocalEntryNotFoundError, HfHubHTTPError, OSError) as error:
        raise FileNotFoundError(
            f"--checkpoint {checkpoint} is neither a folder nor a Hub model this machine can download "
            f"({type(error).__name__}: {error}). Pass a pretrained_model folder, or check the repo id and "
            "the network (offline, the Hub cache must already hold it)."
        ) from error


def push_checkpoint(folder: str | Path, repo_id: str, private: bool = False) -> str:
    """Upload a configured ``pretrained_model`` folder to the Hub model repo ``repo_id`` (created if
    needed); returns the commit's URL."""
    api = HfApi()
    api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
    info = api.upload_folder(
        folder_path=str(folder), repo_id=repo_id, repo_type="model",
        commit_message="attention-dp3-configure: configured for the robot",
    )
    return str(getattr(info, "commit_url", info))


def load_checkpoint_config(checkpoint: str | Path) -> AttentionDP3Config:
    """The policy config of a ``pretrained_model`` folder (validated as at load)."""
    checkpoint = Path(checkpoint)
    config_path = checkpoint / "config.json"
    for path in (config_path, checkpoint / "policy_preprocessor.json"):
        if not path.is_file():
            raise FileNotFoundError(f"{path} not found: pass the checkpoint's pretrained_model folder.")
    kind = json.loads(config_path.read_text()).get("type")
    if kind not in ("attention_dp3", "dp3"):
        raise ValueError(f"{checkpoint} is a '{kind}' checkpoint, not attention_dp3 or dp3.")
    return PreTrainedConfig.from_pretrained(checkpoint)


def write_checkpoint(
    checkpoint: str | Path, config: AttentionDP3Config, output: str | Path | None = None, safety: bool = False
) -> Path:
    """Write ``config`` into a checkpoint and derive its processor steps from it again.

    The segmentation and observation steps of ``policy_preprocessor.json`` are rebuilt from ``config``
    with the processor factory's own functions; with ``safety``, so are the two rollout safety steps
    (:func:`~lerobot_attention_dp3.safety_steps.make_safety_steps`, with the action range from the
    checkpoint's unnormalizer statistics). Everything else in the pipelines is kept. Writes in place, or
    into a copy at ``output`` (which must not exist). Returns the folder written.
    """
    checkpoint = Path(checkpoint)
    pre_path, post_path = checkpoint / "policy_preprocessor.json", checkpoint / "policy_postprocessor.json"
    pre = json.loads(pre_path.read_text())
    names = [s.get("registry_name") for s in pre["steps"]]
    for name in (OBSERVATION_STEP, SEGMENTATION_STEP):
        if name not in names:
            raise ValueError(
                f"{pre_path} has no '{name}' step: it was not written by this version of the plugin."
            )
    derived = {
        SEGMENTATION_STEP: AttentionDP3SegmentationProcessorStep(**config.segmentation_step_settings()),
        OBSERVATION_STEP: AttentionDP3ObservationProcessorStep(**config.observation_step_settings()),
    }  # built once: a setting that cannot work fails here, not on the robot
    for step in pre["steps"]:
        if step.get("registry_name") in derived:
            step["config"] = derived[step["registry_name"]].get_config()
    post = None
    if safety:
        if not post_path.is_file():
            raise FileNotFoundError(f"{post_path} not found: pass the checkpoint's pretrained_model folder.")
        post = json.loads(post_path.read_text())
        _derive_safety_steps(checkpoint, config, pre, post)
    target = checkpoint
    if output is not None:
        target = Path(output)
        if target.exists():
            raise FileExistsError(f"{target} exists; choose a new --output folder.")
        shutil.copytree(checkpoint, target)
    config._save_pretrained(target)
    (target / "policy_preprocessor.json").write_text(json.dumps(pre, indent=2))
    if post is not None:
        (target / "policy_postprocessor.json").write_text(json.dumps(post, indent=2))
    return target


def _derive_safety_steps(checkpoint: Path, config: AttentionDP3Config, pre: dict, post: dict) -> None:
    """Replace (or insert) the guard and the action safety step in the pipelines ``pre`` / ``post``."""
    unnormalizer = next(
        (s for s in post["steps"] if s.get("registry_name") == "unnormalizer_processor"), None
    )
    stats = {}
    if unnormalizer is not None and "state_file" in unnormalizer:
        saved = load_file(checkpoint / unnormalizer["state_file"])
        if f"{ACTION}.min" in saved and f"{ACTION}.max" in saved:
            stats = {ACTION: {"min": saved[f"{ACTION}.min"], "max": saved[f"{ACTION}.max"]}}
    guard, action_step = make_safety_steps(config, stats)
    if action_step is None:
        raise ValueError(
            f"{checkpoint / 'policy_postprocessor.json'} has no unnormalizer with saved action statistics; "
            "pass joint_min, joint_max and max_speed."
        )
    pre["steps"] = [s for s in pre["steps"] if s.get("registry_name") != GUARD_STEP]
    rename_at = next(
        i for i, s in enumerate(pre["steps"]) if s.get("registry_name") == "rename_observations_processor"
    )
    pre["steps"].insert(rename_at + 1, {"registry_name": GUARD_STEP, "config": guard.get_config()})
    post["steps"] = [s for s in post["steps"] if s.get("registry_name") != ACTION_STEP]
    post["steps"].append({"registry_name": ACTION_STEP, "config": action_step.get_config()})


def configure_checkpoint(
    checkpoint: str | Path,
    output: str | Path | None = None,
    calibration_file: str | Path | None = None,
    mask_source: str | None = None,
    segmenter: dict[str, Any] | None = None,
    prompt: str | None = None,
) -> Path:
    """Rewrite a checkpoint's camera calibration and/or mask source (in place, or in a copy at ``output``).

    Returns the folder written. The policy config changes, and the saved preprocessor steps are derived
    from it again (:func:`write_checkpoint`).
    """
    config = load_checkpoint_config(checkpoint)
    changes: dict[str, Any] = {}
    if calibration_file is not None:
        calib = CameraCalibration.load(calibration_file)
        calib.require_camera(config.camera, str(calibration_file))
        changes["calibration"] = calib.to_dict()
        # The policy's recorded input shapes follow the camera (validate_features checks them).
        features = dict(config.input_features)
        keys = camera_keys(config.camera)  # every stream a dataset of this camera may have, dp3's too
        for key, stream in ((keys.rgb, calib.color), (keys.mask, calib.color), (keys.depth, calib.depth)):
            if key in features:
                old = features[key]
                shape = (old.shape[0], stream.height, stream.width)
                features[key] = PolicyFeature(type=old.type, shape=shape)
        changes["input_features"] = features
    if mask_source is not None or segmenter is not None or prompt is not None:
        if not config.uses_attention:
            raise ValueError(
                "A dp3 policy uses no mask: --mask-source, --segmenter and --prompt do not apply."
            )
        if mask_source is not None:
            segmenter, prompt = rollout_segmenter_defaults(
                config.mask_provenance, mask_source, segmenter, prompt
            )
        for key, value in (("mask_source", mask_source), ("segmenter", segmenter), ("prompt", prompt)):
            if value is not None:
                changes[key] = value
    return write_checkpoint(checkpoint, dataclasses.replace(config, **changes), output)


def add_safety_to_checkpoint(
    checkpoint: str | Path,
    joint_min: list[float] | None = None,
    joint_max: list[float] | None = None,
    limit_margin: float | None = None,
    max_speed: list[float] | None = None,
    fps: float | None = None,
    max_repeated_depth_frames: int | None = None,
    min_valid_depth_fraction: float | None = None,
    max_repeated_rgb_frames: int | None = None,
    fault_reuse_s: float | None = None,
) -> dict[str, Any]:
    """Insert (or replace) the two safety steps in a saved ``pretrained_model`` folder, in place.

    Each value given becomes the policy config's ``safety_*`` (or ``fault_reuse_s``) setting; the ones not
    given keep the checkpoint's. The safety steps, and the segmentation and observation steps (whose
    reuse bounds count the rollout's ticks at ``fps``), are then derived from the config as training
    derives them (:func:`write_checkpoint`); limits that neither the arguments nor the config give come
    from the checkpoint's action statistics (its unnormalizer's state file). Returns the action step's
    config.
    """
    config = load_checkpoint_config(checkpoint)
    given = {
        "safety_joint_min": joint_min,
        "safety_joint_max": joint_max,
        "safety_limit_margin": limit_margin,
        "safety_max_speed": max_speed,
        "safety_fps": fps,
        "safety_max_repeated_depth_frames": max_repeated_depth_frames,
        "safety_min_valid_depth_fraction": min_valid_depth_fraction,
        "safety_max_repeated_rgb_frames": max_repeated_rgb_frames,
        "fault_reuse_s": fault_reuse_s,
    }
    config = dataclasses.replace(
        config, rollout_safety=True, **{k: v for k, v in given.items() if v is not None}
    )
    if not config.commands_joint_positions:
        logger.warning(
            "%s: the action and state names do not say that the policy commands joint positions; the safety "
            "steps assume it does (a hold sends the measured joint positions).", checkpoint,
        )
    write_checkpoint(checkpoint, config, safety=True)
    post = json.loads((Path(checkpoint) / "policy_postprocessor.json").read_text())
    return next(s["config"] for s in post["steps"] if s.get("registry_name") == ACTION_STEP)
