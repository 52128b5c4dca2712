"""A rerun view of what an Attention-DP3 / DP3 policy sees, for dataset frames and live at rollout.

Needs the ``viz`` extra (``rerun-sdk``). What is logged (entity paths; the 3D space is the robot base
frame, metres, z up):

- ``world/base``: the robot base frame axes (static).
- ``world/workspace``: the crop box of the observation step (static, axis-aligned in the base frame).
- ``world/camera``: the colour camera pose ``T_base_color`` (static); ``world/camera/color`` its pinhole
  (intrinsics ``K``, the frustum) with ``rgb`` (the image) and ``mask`` (the target mask, class 1) below
  it; ``world/camera/depth`` the depth camera (``T_color_depth`` and the depth intrinsics) with the depth
  image at ``world/camera/depth/image``. Rerun's pinhole has no distortion model: with distortion the
  images sit a few pixels off the 3D points near the image border.
- ``world/points/<field>``: the policy's point cloud (``observation.point_cloud``) once per attention
  field (``targetness``, ``saliency``, ``backgroundness``), coloured by that field's value in [0, 1]
  (viridis), the raw value attached as a per-point ``AnyValues`` column named after the field; a policy
  without fields (``dp3``) gives one cloud at ``world/points/cloud``.
- ``action/<name>/predicted``: the predicted action chunk as time series, action ``k`` of a chunk
  predicted at step ``t`` plotted at step ``t + k`` (the step it is executed at);
  ``action/<name>/dataset``: the recorded action, for comparison.
- ``world/action_chunk``: when the action holds an end-effector position (base frame, metres), the chunk
  as a 3D line strip, its waypoints at ``world/action_chunk/waypoints``.

Everything is logged at ``timeline`` (a sequence: the dataset frame index or the rollout control step).
A default blueprint opens one 3D view per field, the camera images and the action plots.

Library use at rollout::

    recording = open_recording("rollout.rrd")             # headless; spawn=True opens a viewer
    view = PolicyView.from_preprocessor(preprocessor, recording, action_names=names)
    batch = preprocessor(observation)
    chunk = postprocessor(policy.predict_action_chunk(batch))
    view.log_step(step, batch, rgb=raw_rgb, depth=raw_depth, action_chunk=chunk)
    view.close()

CLI: ``python -m lerobot_attention_dp3.tools.viz --dataset-repo-id R --dataset-root DIR --episode 0
--checkpoint PRETRAINED_DIR --output view.rrd`` (see ``--help``).
"""

from __future__ import annotations

import argparse
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

try:
    import rerun as rr
    import rerun.blueprint as rrb
except ImportError as e:  # pragma: no cover - depends on the installed extras
    raise ImportError("The rerun view needs rerun-sdk: install the viz extra ([viz]).") from e
from lerobot.configs import PreTrainedConfig
from lerobot.configs.types import FeatureType
from lerobot.datasets import LeRobotDataset
from lerobot.policies.factory import get_policy_class, make_pre_post_processors
from lerobot.utils.constants import OBS_STATE
from lerobot.utils.feature_utils import dataset_to_policy_features
from matplotlib import colormaps

from ..configuration_attention_dp3 import AttentionDP3Config, DP3Config
from ..keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD, camera_keys
from ..perception.calibration import CameraCalibration, CameraIntrinsics
from ..perception.geometry import FIELD_NAMES
from ..processor_attention_dp3 import (
    AttentionDP3ObservationProcessorStep,
    make_attention_dp3_pre_post_processors,
)
from ..settings import DEPTH_UNITS_M

APPLICATION_ID = "lerobot_attention_dp3"
WORLD = "world"
BASE = "world/base"
WORKSPACE = "world/workspace"
CAMERA = "world/camera"
COLOR = "world/camera/color"
DEPTH = "world/camera/depth"
POINTS = "world/points"
ACTION_PATH = "world/action_chunk"
ACTIONS = "action"
TARGET_COLOR = (255, 0, 255)
FIELD_COLORMAP = "viridis"


def open_recording(
    output: str | Path | None = None, spawn: bool = False, application_id: str = APPLICATION_ID
) -> rr.RecordingStream:
    """A rerun recording that writes ``output`` (an ``.rrd`` file) and/or streams to a spawned viewer.

    Headless by default: no viewer is started unless ``spawn`` is true. Raises ``ValueError`` when
    neither is asked for.
    """
    if output is None and not spawn:
        raise ValueError("open_recording: pass an output .rrd path, spawn=True, or both.")
    recording = rr.RecordingStream(application_id)
    sinks: list[Any] = []
    if output is not None:
        sinks.append(rr.FileSink(str(output)))
    if spawn:
        recording.spawn(connect=False)
        sinks.append(rr.GrpcSink())
    recording.set_sinks(*sinks)
    return recording


def ee_position_dims(names: Sequence[str]) -> tuple[int, int, int] | None:
    """Indices of an end-effector x, y, z in action names, or None when the action has none.

    Recognised names: ``<prefix><sep><axis>[.pos]`` with prefix ``ee``, ``eef``, ``end_effector`` or
    ``tcp`` and separator ``_`` or ``.`` (``ee_x``, ``ee.x.pos``, ...), case-insensitive. The position
    is taken to be in the robot base frame, metres.
    """
    lowered = [name.lower() for name in names]
    for prefix in ("ee", "eef", "end_effector", "tcp"):
        for sep in ("_", "."):
            for suffix in ("", ".pos"):
                keys = [f"{prefix}{sep}{axis}{suffix}" for axis in "xyz"]
                if all(key in lowered for key in keys):
                    x, y, z = (lowered.index(key) for key in keys)
                    return x, y, z
    return None


def field_colors(values: np.ndarray) -> np.ndarray:
    """(N,) field values in [0, 1] (clipped) -> (N, 3) uint8 RGB on the viridis colormap."""
    rgba = colormaps[FIELD_COLORMAP](np.clip(values, 0.0, 1.0))
    return np.round(rgba[:, :3] * 255).astype(np.uint8)


def _numpy(x: Any) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu()
        return (x.float() if x.dtype == torch.bfloat16 else x).numpy()
    return np.asarray(x)


def _image(x: Any, batch_index: int) -> np.ndarray:
    """One image frame, (H, W) or (H, W, C), from (H, W), (H, W, C), (C, H, W), (B, C, H, W) or
    (B, T, C, H, W) (batch element ``batch_index``, latest time step); a single channel is dropped."""
    a = _numpy(x)
    if a.ndim == 5:
        a = a[batch_index, -1]
    elif a.ndim == 4:
        a = a[batch_index]
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = a.transpose(1, 2, 0)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = a[..., 0]
    if a.ndim not in (2, 3):
        raise ValueError(f"Expected an image of shape (H, W[, C]) or (..., C, H, W), got {a.shape}.")
    return a


def _rows(x: Any, batch_index: int) -> np.ndarray:
    """(N, D) rows of one frame from (N, D), (B, N, D) or (B, T, N, D) (latest time step)."""
    a = _numpy(x)
    if a.ndim == 4:
        a = a[batch_index, -1]
    elif a.ndim == 3:
        a = a[batch_index]
    if a.ndim != 2:
        raise ValueError(f"Expected (N, D), (B, N, D) or (B, T, N, D), got shape {a.shape}.")
    return a.astype(np.float32)


def _rgb_uint8(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 from uint8 or float in [0, 1]."""
    if image.dtype == np.uint8:
        return image
    return np.clip(np.round(image.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)


def _mask_ids(mask: np.ndarray) -> np.ndarray:
    """(H, W) uint8 class ids (1 = target) from a bool, uint8 (255 = target) or float (> 0.5) mask,
    reading channel 0 of a multi-channel mask as the observation step does."""
    if mask.ndim == 3:
        mask = mask[..., 0]
    if mask.dtype == np.bool_:
        on = mask
    elif mask.dtype == np.uint8:
        on = mask > 127
    else:
        on = mask > 0.5
    return on.astype(np.uint8)


def _transform(T: np.ndarray) -> rr.Transform3D:
    return rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3])


def _pinhole(intrinsics: CameraIntrinsics, plane_distance: float) -> rr.Pinhole:
    return rr.Pinhole(
        image_from_camera=intrinsics.K,
        width=intrinsics.width,
        height=intrinsics.height,
        camera_xyz=rr.ViewCoordinates.RDF,
        image_plane_distance=plane_distance,
    )


class PolicyView:
    """Logs the observation an Attention-DP3 / DP3 policy sees, and its predicted actions, to rerun.

    Args:
        calibration: the camera calibration the observation step uses.
        workspace_min, workspace_max: (3,) crop box, robot base frame, metres.
        recording: where to log (see :func:`open_recording`).
        action_names: names of the A action dimensions (default ``action_0`` ...); they name the time
            series and decide whether the action holds an end-effector position (:func:`ee_position_dims`).
        dataset_depth_unit: unit of float depth images ("mm" or "m"); integer depth is in the
            calibration's raw ``depth.unit_m``.
        with_fields: whether the policy has attention fields (the blueprint's per-field views).
        timeline: name of the sequence timeline everything is logged at.
        point_radius: point radius in metres; axis_length: base frame axes length in metres.

    The static scene (base axes, workspace box, camera frustums) is logged on construction.
    """

    def __init__(
        self,
        calibration: CameraCalibration,
        workspace_min: Sequence[float],
        workspace_max: Sequence[float],
        recording: rr.RecordingStream,
        action_names: Sequence[str] | None = None,
        dataset_depth_unit: str = "mm",
        with_fields: bool = True,
        timeline: str = "frame",
        point_radius: float = 0.004,
        axis_length: float = 0.1,
    ):
        if dataset_depth_unit not in DEPTH_UNITS_M:
            raise ValueError(f"dataset_depth_unit={dataset_depth_unit!r}: use {sorted(DEPTH_UNITS_M)}.")
        self.calibration = calibration
        self.workspace_min = np.asarray(workspace_min, dtype=np.float64)
        self.workspace_max = np.asarray(workspace_max, dtype=np.float64)
        self.recording = recording
        self.action_names = list(action_names) if action_names is not None else None
        self.dataset_depth_unit = dataset_depth_unit
        self.with_fields = with_fields
        self.timeline = timeline
        self.point_radius = point_radius
        self.axis_length = axis_length
        camera = calibration.camera
        self.rgb_key = camera_keys(camera).rgb
        self.depth_key = camera_keys(camera).depth
        self.mask_key = camera_keys(camera).mask
        self.recording.send_blueprint(self._blueprint())
        self._log_static()

    @classmethod
    def from_preprocessor(
        cls, preprocessor: Any, recording: rr.RecordingStream, **kwargs: Any
    ) -> PolicyView:
        """A view with the calibration, workspace box and depth unit of a policy's preprocessor (its
        ``attention_dp3_observation_processor`` step), so the view matches what the policy computes.
        ``kwargs`` go to the constructor."""
        steps = [s for s in preprocessor.steps if isinstance(s, AttentionDP3ObservationProcessorStep)]
        if not steps:
            raise ValueError(
                "The preprocessor has no attention_dp3_observation_processor step: load it with "
                "make_pre_post_processors(policy.config, pretrained_path=<attention_dp3 or dp3 checkpoint>)."
            )
        step = steps[0]
        return cls(
            CameraCalibration.from_dict(step.calibration, source="of the preprocessor"),
            step.workspace_min,
            step.workspace_max,
            recording,
            dataset_depth_unit=step.dataset_depth_unit,
            with_fields=step.use_mask,
            **kwargs,
        )

    def _blueprint(self) -> rrb.Blueprint:
        clouds = list(FIELD_NAMES) if self.with_fields else ["cloud"]
        spatial = [
            rrb.Spatial3DView(
                name=f"points: {name}",
                origin=WORLD,
                contents=[f"+ {WORLD}/**", f"- {POINTS}/**", f"+ {POINTS}/{name}"],
            )
            for name in clouds
        ]
        return rrb.Blueprint(
            rrb.Vertical(
                rrb.Horizontal(*spatial),
                rrb.Horizontal(
                    rrb.Spatial2DView(name="rgb + mask", origin=COLOR),
                    rrb.Spatial2DView(name="depth", origin=DEPTH),
                    rrb.TimeSeriesView(name="actions", origin=ACTIONS),
                ),
                row_shares=[2, 1],
            ),
            collapse_panels=True,
        )

    def _log_static(self) -> None:
        rec, c = self.recording, self.calibration
        rec.log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        rec.log(BASE, rr.TransformAxes3D(self.axis_length), static=True)
        rec.log(
            WORKSPACE,
            rr.Boxes3D(
                mins=[self.workspace_min], sizes=[self.workspace_max - self.workspace_min],
                labels=["workspace"], colors=[(255, 200, 0)],
            ),
            static=True,
        )
        rec.log(CAMERA, _transform(c.T_base_color), rr.TransformAxes3D(self.axis_length / 2), static=True)
        rec.log(COLOR, _pinhole(c.color, self.axis_length), static=True)
        rec.log(
            COLOR,
            rr.AnnotationContext([(0, "background", (0, 0, 0, 0)), (1, "target", TARGET_COLOR)]),
            static=True,
        )
        rec.log(DEPTH, _transform(c.T_color_depth), _pinhole(c.depth, self.axis_length), static=True)

    def _names(self, count: int) -> list[str]:
        names = self.action_names or [f"action_{i}" for i in range(count)]
        if len(names) != count:
            raise ValueError(f"The action has {count} dimensions but {len(names)} action names were given.")
        return names

    def log_step(
        self,
        step: int,
        observation: dict[str, Any],
        rgb: Any | None = None,
        depth: Any | None = None,
        mask: Any | None = None,
        action_chunk: Any | None = None,
        dataset_action: Any | None = None,
        batch_index: int = 0,
    ) -> None:
        """Log one policy call (or one dataset frame) at ``step`` of the timeline.

        Args:
            step: the sequence value (dataset frame index or rollout control step).
            observation: the preprocessed observation (the preprocessor's output): ``observation.point_cloud``
                (..., N, 3) base frame metres and, with fields, ``observation.attention_fields`` (..., N, 3)
                ``[targetness, saliency, backgroundness]``; its camera images are used when ``rgb``,
                ``depth`` or ``mask`` are not given (e.g. a mask made by a segmenter step).
            rgb: colour image, (H, W, 3) uint8 or (3, H, W) float in [0, 1] (batched forms accepted).
            depth: depth image of the depth stream, (h, w) / (1, h, w); integer raw units
                (``depth.unit_m``) or float in ``dataset_depth_unit``.
            mask: target mask at colour size, bool / uint8 (255 = target) / float (> 0.5), any channels.
            action_chunk: (n, A) or (B, n, A) predicted actions in robot units (after the postprocessor).
            dataset_action: (A,) recorded action at this step, for comparison.
            batch_index: batch element to show when the inputs are batched; with a time axis
                (B, T, ...) the latest step is shown.
        """
        rec = self.recording
        rec.set_time(self.timeline, sequence=step)
        rgb = observation.get(self.rgb_key) if rgb is None else rgb
        depth = observation.get(self.depth_key) if depth is None else depth
        mask = observation.get(self.mask_key) if mask is None else mask
        if rgb is not None:
            rec.log(f"{COLOR}/rgb", rr.Image(_rgb_uint8(_image(rgb, batch_index))))
        if mask is not None:
            rec.log(f"{COLOR}/mask", rr.SegmentationImage(_mask_ids(_image(mask, batch_index)), opacity=0.5))
        if depth is not None:
            self._log_depth(_image(depth, batch_index))
        if OBS_POINT_CLOUD in observation:
            fields = observation.get(OBS_ATTENTION_FIELDS)
            self._log_points(
                _rows(observation[OBS_POINT_CLOUD], batch_index),
                None if fields is None else _rows(fields, batch_index),
            )
        if action_chunk is not None:
            self.log_action_chunk(step, action_chunk, batch_index)
        if dataset_action is not None:
            action = _numpy(dataset_action).astype(np.float64).reshape(-1)
            for name, value in zip(self._names(action.shape[0]), action, strict=True):
                rec.log(f"{ACTIONS}/{rr.escape_entity_path_part(name)}/dataset", rr.Scalars([value]))

    def _log_depth(self, depth: np.ndarray) -> None:
        if np.issubdtype(depth.dtype, np.floating):
            image, meter = depth.astype(np.float32), 1.0 / DEPTH_UNITS_M[self.dataset_depth_unit]
        else:
            image, meter = depth.astype(np.uint16), 1.0 / self.calibration.depth_unit_m
        self.recording.log(f"{DEPTH}/image", rr.DepthImage(image, meter=meter))

    def _log_points(self, points: np.ndarray, fields: np.ndarray | None) -> None:
        """points: (N, 3) base frame metres; fields: (N, 3) in [0, 1] or None (dp3)."""
        if fields is None:
            self.recording.log(f"{POINTS}/cloud", rr.Points3D(points, radii=self.point_radius))
            return
        for i, name in enumerate(FIELD_NAMES):
            values = fields[:, i]
            self.recording.log(
                f"{POINTS}/{name}",
                rr.Points3D(points, colors=field_colors(values), radii=self.point_radius),
                rr.AnyValues(**{name: values}),
            )

    def log_action_chunk(self, step: int, action_chunk: Any, batch_index: int = 0) -> None:
        """Log a predicted chunk (n, A) / (B, n, A) in robot units, predicted at ``step``.

        Each dimension becomes a time series at ``action/<name>/predicted``, action ``k`` at step
        ``step + k``; chunks predicted every ``n_action_steps`` steps tile the timeline. When the action
        holds an end-effector position, the chunk's positions are also drawn as a 3D line strip (base
        frame, metres) at ``world/action_chunk``, shown from ``step`` on.
        """
        chunk = _rows(action_chunk, batch_index).astype(np.float64)
        names = self._names(chunk.shape[1])
        times = rr.TimeColumn(self.timeline, sequence=step + np.arange(chunk.shape[0]))
        for i, name in enumerate(names):
            self.recording.send_columns(
                f"{ACTIONS}/{rr.escape_entity_path_part(name)}/predicted",
                indexes=[times],
                columns=rr.Scalars.columns(scalars=chunk[:, i]),
            )
        dims = ee_position_dims(names)
        if dims is not None:
            self.recording.set_time(self.timeline, sequence=step)
            xyz = chunk[:, list(dims)]
            self.recording.log(ACTION_PATH, rr.LineStrips3D([xyz], colors=[TARGET_COLOR], radii=0.002))
            waypoints = rr.Points3D(xyz, colors=[TARGET_COLOR], radii=0.006)
            self.recording.log(f"{ACTION_PATH}/waypoints", waypoints)

    def close(self) -> None:
        """Flush everything and close the sinks: the .rrd file is complete (with its footer) afterwards.
        Nothing logged after this reaches the file."""
        self.recording.flush()
        self.recording.disconnect()


def _parse_frames(text: str | None, length: int) -> range:
    """``"a:b"`` (b exclusive, either may be empty) or ``"a"`` -> frame indices within an episode."""
    if text is None:
        return range(length)
    try:
        if ":" in text:
            start, stop = (int(p) if p else None for p in text.split(":", 1))
            selected = range(length)[slice(start, stop)]
        else:
            selected = range(int(text), int(text) + 1)
    except ValueError:
        raise SystemExit(f"--frames {text!r}: use START:STOP (e.g. 0:20) or one index.") from None
    if not selected or selected[-1] >= length or selected[0] < 0:
        raise SystemExit(f"--frames {text!r} selects no frame of this episode (it has {length} frames).")
    return selected


def _load_policy(checkpoint: str, device: str | None):
    """The checkpoint's policy, preprocessor and postprocessor, as ``lerobot-rollout`` loads them."""
    config = PreTrainedConfig.from_pretrained(checkpoint)
    overrides: dict[str, Any] = {}
    if device is not None:
        config.device = device
        overrides = {"device_processor": {"device": device}}
    policy = get_policy_class(config.type).from_pretrained(checkpoint, config=config)
    policy.eval()
    preprocessor, postprocessor = make_pre_post_processors(
        policy.config, pretrained_path=checkpoint,
        preprocessor_overrides=overrides, postprocessor_overrides=overrides,
    )
    return policy, preprocessor, postprocessor


def _dataset_preprocessor(args: argparse.Namespace, dataset: Any):
    """Without a checkpoint: the pipeline a new policy trained on this dataset would use."""
    if args.calibration_file is None or args.workspace_min is None or args.workspace_max is None:
        raise SystemExit(
            "Without --checkpoint, pass --calibration-file and the workspace box (--workspace-min X Y Z "
            "--workspace-max X Y Z, robot base frame, metres)."
        )
    calibration = CameraCalibration.load(args.calibration_file)
    has_mask = camera_keys(calibration.camera).mask in dataset.meta.features
    config_class = AttentionDP3Config if has_mask else DP3Config
    config = config_class(
        calibration=calibration.to_dict(), camera=calibration.camera, workspace_min=args.workspace_min,
        workspace_max=args.workspace_max, num_points=args.num_points,
        dataset_depth_unit=args.dataset_depth_unit, device=args.device or "cpu",
    )
    features = dataset_to_policy_features(dataset.meta.features)
    config.output_features = {k: f for k, f in features.items() if f.type is FeatureType.ACTION}
    config.input_features = {k: f for k, f in features.items() if k not in config.output_features}
    preprocessor, _ = make_attention_dp3_pre_post_processors(config, dataset.meta.stats)
    return preprocessor


def _run_episode(dataset, frames: range, preprocessor, view: PolicyView, policy=None, postprocessor=None,
                 every: int = 1) -> None:
    """Preprocess and log each frame; with a policy, keep its observation history as ``select_action``
    does (the first frame fills it) and predict a chunk every ``every`` frames."""
    keys = [OBS_STATE, OBS_POINT_CLOUD]
    if policy is not None and policy.config.uses_attention:
        keys.append(OBS_ATTENTION_FIELDS)
    history: deque[dict[str, torch.Tensor]] = deque(maxlen=policy.config.n_obs_steps if policy else 1)
    for count, i in enumerate(frames):
        frame = dataset[i]
        observation = {k: v for k, v in frame.items() if k.startswith("observation.")}
        observation["task"] = frame["task"]
        batch = preprocessor(observation)
        chunk = None
        if policy is not None:
            current = {k: batch[k] for k in keys}
            history.extend([current] * (1 if history else history.maxlen))
            if count % every == 0:
                stacked = {k: torch.stack([h[k] for h in history], dim=1) for k in keys}
                chunk = postprocessor(policy.predict_action_chunk(stacked))
        step = int(frame["frame_index"])
        view.log_step(step, batch, action_chunk=chunk, dataset_action=frame.get("action"))


def main(argv: list[str] | None = None) -> None:
    """``python -m lerobot_attention_dp3.tools.viz``: a rerun view of dataset frames as the policy sees
    them."""
    parser = argparse.ArgumentParser(
        description="Rerun view of what an Attention-DP3 / DP3 policy sees on a LeRobot dataset episode: "
        "the checkpoint's own preprocessor runs on each frame, and the policy predicts action chunks."
    )
    add = parser.add_argument
    add("--dataset-repo-id", required=True)
    add("--dataset-root", default=None, help="the dataset's local folder (default: LeRobot's cache)")
    add("--episode", type=int, default=0)
    add("--frames", default=None, help="START:STOP within the episode (default: all frames)")
    add("--checkpoint", default=None, help="a pretrained_model folder (config.json, model, processors)")
    add("--output", default=None, help="the .rrd file to write")
    add("--spawn", action="store_true", help="also open a rerun viewer")
    add("--policy-every", type=int, default=None,
        help="predict a chunk every K frames (default: the policy's n_action_steps, as at rollout)")
    add("--seed", type=int, default=0, help="seed of the diffusion noise")
    add("--device", default=None, help="override the checkpoint's device (e.g. cpu)")
    add("--calibration-file", default=None, help="without --checkpoint: the camera calibration JSON")
    add("--workspace-min", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
        help="without --checkpoint: crop box minimum, robot base frame, metres")
    add("--workspace-max", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
        help="without --checkpoint: crop box maximum, robot base frame, metres")
    add("--num-points", type=int, default=1024, help="without --checkpoint: points per cloud")
    add("--dataset-depth-unit", default="mm", choices=sorted(DEPTH_UNITS_M),
        help="without --checkpoint: the dataset's depth unit")
    args = parser.parse_args(argv)
    if args.output is None and not args.spawn:
        parser.error("pass --output view.rrd, --spawn, or both")

    dataset = LeRobotDataset(args.dataset_repo_id, root=args.dataset_root, episodes=[args.episode])
    frames = _parse_frames(args.frames, len(dataset))
    policy = postprocessor = None
    if args.checkpoint is not None:
        policy, preprocessor, postprocessor = _load_policy(args.checkpoint, args.device)
        policy.reset()
    else:
        preprocessor = _dataset_preprocessor(args, dataset)
    names = dataset.meta.features.get("action", {}).get("names")
    recording = open_recording(args.output, args.spawn)
    view = PolicyView.from_preprocessor(preprocessor, recording, action_names=names)
    every = args.policy_every or (policy.config.n_action_steps if policy is not None else 1)
    torch.manual_seed(args.seed)
    _run_episode(dataset, frames, preprocessor, view, policy, postprocessor, every)
    view.close()
    if args.output is not None:
        print(f"wrote {args.output} ({len(frames)} frames of episode {args.episode}); "
              f"open it with: rerun {args.output}")


if __name__ == "__main__":
    main()
