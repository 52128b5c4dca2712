"""Pre/post-processing pipelines of the ``attention_dp3`` and ``dp3`` policies.

The preprocessor is LeRobot's default pipeline with two steps of ours between the device move and the
normalizer (depth must be turned into metres before any normalization touches it)::

    rename -> add batch dim -> device -> attention_dp3_segmentation_processor
           -> attention_dp3_observation_processor -> normalizer

The same pipeline runs in training (float depth in the dataset's unit, ``(B, T, 1, H, W)``), in
evaluation and on the robot (uint16 raw depth, ``(B, 1, H, W)``): there is one preprocessing path.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from lerobot.configs import PipelineFeatureType, PolicyFeature
from lerobot.configs.types import FeatureType
from lerobot.processor import (
    ObservationProcessorStep,
    PolicyAction,
    PolicyProcessorPipeline,
    ProcessorStepRegistry,
    TransitionKey,
)
from lerobot.processor.factory import make_default_policy_processor_steps, make_policy_processor_pipelines
from torch import Tensor

from .chunk_schedule import ChunkSchedule, chunk_schedule
from .configuration_attention_dp3 import DP3Config
from .faults import (
    MASK_REUSED_KEY,
    NO_SAFETY_STEPS,
    SAFETY_CHANNEL_KEY,
    StaleInput,
    reuse_ticks,
    safety_channel,
)
from .keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD, OBSERVATION_STEP, SEGMENTATION_STEP, camera_keys
from .perception import geometry
from .perception.segmentation import SegmentationError, make_segmenter
from .safety_steps import make_safety_steps
from .settings import DEPTH_UNITS_M, MaskSettings, PointCloudSettings

logger = logging.getLogger(__name__)

# A reused mask is lifted only onto points within this distance of the points the last good mask lifted
# (lerobot_attention_dp3.faults): several times a D435's frame-to-frame depth noise at half a metre
# (about 1 mm) and the candidate cloud's spacing on a small object (2-3 mm at 320x240), and small
# against a gripper, so that of a gripper now covering the target in the image only the part touching it
# stays lifted. At most this many of those points are remembered per batch element (evenly spaced).
REUSED_MASK_RADIUS_M = 0.01
REMEMBERED_TARGET_POINTS = 4096


def observation_is_consumed(tick: int, n_obs_steps: int, n_action_steps: int) -> bool:
    """Whether the observation of control tick ``tick`` (0 at the episode start) reaches the policy.

    With LeRobot's action queues a chunk is predicted at ticks ``0, k, 2k, ...`` (``k = n_action_steps``)
    from the last ``n_obs_steps`` observations, so only the ticks ``jk - n_obs_steps + 1 .. jk`` are read;
    the others can skip rendering or segmenting.
    """
    phase = tick % n_action_steps
    return phase == 0 or phase > n_action_steps - n_obs_steps


class EmptyPointCloudError(ValueError):
    """A depth frame left no valid point inside the workspace box."""


@dataclass
@ProcessorStepRegistry.register(name=OBSERVATION_STEP)
class AttentionDP3ObservationProcessorStep(PointCloudSettings, ObservationProcessorStep):
    """Depth (+ target mask) -> ``observation.point_cloud`` (+ ``observation.attention_fields``).

    For every observation frame: depth to metres, back-projection with the depth intrinsics, transform to
    the robot base frame, crop to the workspace box, with ``outlier_min_points`` > 1 drop the points of
    voxels of edge ``outlier_voxel_m`` that hold fewer (depth speckle, see
    :func:`~lerobot_attention_dp3.perception.geometry.dense_points`), exact farthest point sampling to
    ``num_points``;
    with ``use_mask``, each sampled point is projected into the colour camera, the mask is read at the
    nearest pixel and the tri-field ``[m, m * D, 1 - m]`` is built (paper eqs. 1-5).

    Inputs (any leading dims ``...``, e.g. ``(B,)`` at rollout or ``(B, T)`` in training):
        ``observation.images.<camera>_depth``: (..., 1, H, W) uint16 raw units (``depth.unit_m`` of the
        calibration) or float in ``dataset_depth_unit`` ("mm" or "m", LeRobot's ``depth_output_unit``).
        ``observation.images.<camera>_mask`` (with ``use_mask``): (..., C, H, W) bool, uint8 (255 =
        target) or float in [0, 1] (> 0.5 = target), C = 1 or 3, colour-image size.

    Outputs:
        ``observation.point_cloud``: (..., N, 3) float32, robot base frame, metres.
        ``observation.attention_fields``: (..., N, 3) float32, [targetness, saliency, backgroundness].

    A frame with no valid point in the box raises :class:`EmptyPointCloudError` in training (batches
    that carry an action). At rollout the previous frame's output is reused for that batch element
    (counted in ``empty_frames``) for up to ``fault_reuse_s`` seconds at the control rate ``fps``; past
    that the arm holds through the pipeline's safety steps until a frame has points again (without
    safety steps the step raises), see :mod:`lerobot_attention_dp3.faults`. A first frame with no
    point raises, and so does a first rollout frame whose median depth, read in the calibration's
    ``depth.unit_m``, is implausibly near or far for this camera and workspace box (a depth unit of
    another camera model).
    A mask that the segmentation step reused after a miss is lifted only onto the points within
    :data:`REUSED_MASK_RADIUS_M` of those the last good mask lifted, so that what has moved in front of
    the target since is not taken for it (:mod:`lerobot_attention_dp3.faults`).

    On CPU, the outputs of training batches are cached per distinct (depth, mask) frame
    (``cache_frames`` entries, LRU), so repeated epochs over a dataset pay for the geometry once.
    Rollout frames are never cached: a live camera never repeats a frame, and the cache would only grow.
    A training batch that already carries the outputs and no depth image (``lerobot-train`` reading the
    point-cloud cache of :mod:`lerobot_attention_dp3.point_cloud_cache`) passes through unchanged.

    Settings: the :class:`~lerobot_attention_dp3.settings.PointCloudSettings` group (the policy config's,
    :meth:`~lerobot_attention_dp3.configuration_attention_dp3.DP3Config.observation_step_settings`), and
    ``use_mask`` (build the fields), ``cache_frames`` (the training frame cache's size), ``fault_reuse_s``
    (seconds) and ``fps`` (the control rate, Hz).
    """

    use_mask: bool = True
    cache_frames: int = 20000
    fault_reuse_s: float = 1.0
    fps: float = 30.0

    def __post_init__(self):
        self._calib = self.read_calibration("of the preprocessor")
        self.calibration_file = None  # the step saves the calibration's content, not a path
        if self._calib is None:
            raise ValueError(
                "attention_dp3_observation_processor: no camera calibration. Set --policy.calibration_file "
                "to the camera's calibration JSON (see calibration/README.md)."
            )
        self.check_point_cloud()
        self.depth_key = camera_keys(self.camera).depth
        self.mask_key = camera_keys(self.camera).mask
        self._device_cache: dict[torch.device, dict[str, Tensor]] = {}
        self._cache: OrderedDict[bytes, tuple[Tensor, Tensor | None]] = OrderedDict()
        self._last: tuple[Tensor, Tensor | None] | None = None
        self.empty_frames = 0
        self.cloud_fault = StaleInput(
            "point cloud",
            "that the depth camera sees the workspace, its calibration (T_base_color) and "
            "--policy.workspace_min/max",
            reuse_ticks(self.fault_reuse_s, self.fps),
            self.fps,
        )
        self.reset()

    def get_config(self) -> dict[str, Any]:
        """The step's fields: its :class:`~lerobot_attention_dp3.settings.PointCloudSettings` and its
        own four."""
        return asdict(self)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        observation = dict(features.get(PipelineFeatureType.OBSERVATION, {}))
        observation[OBS_POINT_CLOUD] = PolicyFeature(type=FeatureType.STATE, shape=(self.num_points, 3))
        if self.use_mask:
            observation[OBS_ATTENTION_FIELDS] = PolicyFeature(
                type=FeatureType.STATE, shape=(self.num_points, 3)
            )
        return {**features, PipelineFeatureType.OBSERVATION: observation}

    def _constants(self, device: torch.device) -> dict[str, Tensor]:
        if device not in self._device_cache:
            c = self._calib
            rays = geometry.pixel_rays(c.depth.K, c.depth.dist, c.depth.width, c.depth.height)

            def tensor(array):
                return torch.as_tensor(np.asarray(array), dtype=torch.float32, device=device)

            self._device_cache[device] = {
                "rays_t": tensor(rays.T),
                "T_base_depth": tensor(c.T_base_depth),
                "T_color_base": tensor(c.T_color_base),
                "K_color": tensor(c.color.K),
                "dist_color": tensor(c.color.dist),
                "box_min": tensor(self.workspace_min),
                "box_max": tensor(self.workspace_max),
            }
        return self._device_cache[device]

    def _depth_unit_m(self, depth: Tensor) -> float:
        if depth.dtype.is_floating_point:
            return DEPTH_UNITS_M[self.dataset_depth_unit]
        if depth.dtype in (torch.uint8, torch.bool, torch.int8):
            raise TypeError(
                f"'{self.depth_key}' has dtype {depth.dtype}; depth must be uint16 raw sensor units or float "
                f"in '{self.dataset_depth_unit}'. Record depth with use_depth=true (LeRobot writes uint16)."
            )
        return self._calib.depth_unit_m

    def _check_depth(self, depth: Tensor, unit_m: float) -> Tensor:
        c = self._calib.depth
        if depth.ndim < 3 or depth.shape[-3] != 1 or tuple(depth.shape[-2:]) != (c.height, c.width):
            raise ValueError(
                f"'{self.depth_key}' has shape {tuple(depth.shape)}; "
                f"expected (..., 1, {c.height}, {c.width}) to match the calibration's depth stream. "
                "Check the camera resolution or the calibration file."
            )
        if depth.dtype.is_floating_point:
            finite = depth[torch.isfinite(depth) & (depth > 0)]
            if finite.numel() > 100:
                median_m = float(finite.float().median()) * unit_m
                if not 0.02 <= median_m <= 20.0:
                    raise ValueError(
                        f"'{self.depth_key}' median depth is {median_m:.4g} m if read in "
                        f"'{self.dataset_depth_unit}': the depth unit is wrong. Set the policy's "
                        "dataset_depth_unit to the dataset's --dataset.depth_output_unit ('mm' or 'm')."
                    )
        return depth[..., 0, :, :]

    def _check_training_mask_is_binary(self, mask: Tensor) -> None:
        """Refuse float dataset masks that an image transform has changed.

        ``mask``: (..., C, H, W) float in [0, 1]. LeRobot's ``--dataset.image_transforms`` apply to every
        camera key but depth, so the mask gets its own random colour jitter and affine warp, out of step
        with depth. A stored mask is binary (0 / 255); a frame where most target pixels lie strictly
        between 0.1 and 0.9 has been jittered (lossy video masks stay binary away from the edges).
        """
        frames = mask[..., 0, :, :].reshape(-1, mask.shape[-2] * mask.shape[-1])
        target = (frames > 0.1).sum(dim=1)
        soft = ((frames > 0.1) & (frames < 0.9)).sum(dim=1)
        jittered = (target > 0) & (soft * 2 > target)
        if bool(jittered.any()):
            share = float(soft[jittered].sum() / target[jittered].sum())
            raise ValueError(
                f"'{self.mask_key}' is not binary in {int(jittered.sum())} of {frames.shape[0]} frames "
                f"({share:.0%} of their target pixels lie between 0.1 and 0.9): image transforms have "
                "changed it, and they warp it out of alignment with depth. Train with "
                "--dataset.image_transforms.enable=false (the default)."
            )

    def _check_mask(self, mask: Tensor) -> Tensor:
        c = self._calib.color
        if mask.ndim < 3 or mask.shape[-3] not in (1, 3) or tuple(mask.shape[-2:]) != (c.height, c.width):
            raise ValueError(
                f"'{self.mask_key}' has shape {tuple(mask.shape)}; expected (..., 1 or 3, {c.height}, "
                f"{c.width}), the colour image's size. Segment the colour image of camera '{self.camera}'."
            )
        if mask.dtype == torch.bool:
            return mask[..., 0, :, :]
        if mask.dtype == torch.uint8:
            return mask[..., 0, :, :] > 127
        if mask.dtype.is_floating_point:
            return mask[..., 0, :, :] > 0.5
        raise TypeError(
            f"'{self.mask_key}' has dtype {mask.dtype}; use bool, uint8 (255 = target) or float in [0, 1]."
        )

    def _frame(
        self, depth_m: Tensor, mask: Tensor | None, const: dict[str, Tensor], lift: bool
    ) -> tuple[Tensor, Tensor] | None:
        """One frame: (H, W) metres [+ (H, W) bool mask] -> the cropped candidate points (K, 3) and, with
        ``lift``, their (K,) mask values (else an empty tensor)."""
        points_t = geometry.backproject_to_base(depth_m, const["rays_t"], const["T_base_depth"])
        keep = (depth_m.reshape(-1) > 0) & geometry.in_box_columns(
            points_t, const["box_min"], const["box_max"]
        )
        index = keep.nonzero().squeeze(1)
        if self.outlier_min_points > 1 and index.numel():
            dense = geometry.dense_points(points_t[:, index], self.outlier_voxel_m, self.outlier_min_points)
            index = index[dense]
        if index.numel() == 0:
            return None
        index = index[geometry.even_subset(index.numel(), self.max_fps_input_points, index.device)]
        points = points_t[:, index].T.contiguous()
        if mask is None or not lift:
            return points, torch.empty(0, dtype=torch.bool, device=points.device)
        c = self._calib.color
        uv, visible = geometry.project_points(
            geometry.transform_points(points, const["T_color_base"]), const["K_color"], const["dist_color"],
            c.width, c.height,
        )
        return points, geometry.lookup(mask, uv, visible)

    def _sample(self, points: Tensor, on_target: Tensor) -> Tensor:
        """FPS to ``num_points``, reserving ``target_points`` of them for points on the lifted mask."""
        n_target = round(self.target_points * self.num_points) if on_target.numel() else 0
        if n_target == 0 or not bool(on_target.any()):
            return points[geometry.farthest_point_sample(points, self.num_points)]
        target = points[on_target]
        n_target = min(n_target, target.shape[0])
        chosen_target = target[geometry.farthest_point_sample(target, n_target)]
        rest = points[geometry.farthest_point_sample(points, self.num_points - n_target)]
        return torch.cat([chosen_target, rest], dim=0)

    def _fields(
        self, points: Tensor, mask: Tensor, const: dict[str, Tensor], target_before: Tensor | None = None
    ) -> Tensor:
        """(N, 3) sampled points + (H, W) bool mask -> (N, 3) fields; with ``target_before`` (a reused
        mask, see :meth:`_keep_where_target_was`) the mask is lifted only where the target was."""
        c = self._calib.color
        uv, visible = geometry.project_points(
            geometry.transform_points(points, const["T_color_base"]), const["K_color"], const["dist_color"],
            c.width, c.height,
        )
        m = geometry.lookup(mask, uv, visible)
        if target_before is not None:
            m = self._keep_where_target_was(points, m, target_before)
        if not bool(m.any()):
            return geometry.tri_field(m, torch.zeros_like(m, dtype=torch.float32))
        distance = geometry.mask_distance_field(mask.cpu().numpy())
        saliency = geometry.lookup(torch.from_numpy(distance).to(points.device), uv, visible)
        return geometry.tri_field(m, saliency)

    def _cache_key(self, depth: Tensor, mask: Tensor | None) -> bytes | None:
        if self.cache_frames <= 0 or depth.device.type != "cpu":
            return None
        digest = hashlib.blake2b(depth.contiguous().numpy().tobytes(), digest_size=16)
        if mask is not None:
            digest.update(np.packbits(mask.numpy()).tobytes())
        return digest.digest()

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        # Training and offline-evaluation batches carry the action; rollout observations do not.
        training = self._current_transition.get(TransitionKey.ACTION) is not None
        if training and self._passes_cached_frames(observation):
            return observation
        if self.depth_key not in observation:
            raise KeyError(
                f"The observation has no '{self.depth_key}' (keys: {sorted(observation)}). Record camera "
                f"'{self.camera}' with use_depth=true, or set --policy.camera to the RGB-D camera's name."
            )
        channel = self._take(SAFETY_CHANNEL_KEY)
        reused = self._take(MASK_REUSED_KEY)
        raw_depth = torch.as_tensor(observation[self.depth_key])
        unit_m = self._depth_unit_m(raw_depth)
        depth = self._check_depth(raw_depth, unit_m)
        if not training and self._tick == 0 and not depth.dtype.is_floating_point:
            self._check_rollout_depth_unit(depth, unit_m)
        masks = None
        if self.use_mask:
            if self.mask_key not in observation:
                raise KeyError(
                    f"The observation has no '{self.mask_key}'. Annotate the dataset with masks "
                    "(attention-dp3-annotate) or choose a segmenter, or train policy type dp3."
                    if training else
                    f"The robot's observation has no '{self.mask_key}': this checkpoint takes its masks "
                    "with the observation (trained on annotated masks), and no action was computed. "
                    "Configure it for the arm with an online segmenter first: attention-dp3-configure "
                    "--checkpoint <folder or Hub repo id> --output <folder> --mask-source grounded_sam2 "
                    "(or hsv), then run the configured copy."
                )
            raw_mask = torch.as_tensor(observation[self.mask_key], device=depth.device)
            masks = self._check_mask(raw_mask)
            if training and raw_mask.dtype.is_floating_point:
                self._check_training_mask_is_binary(raw_mask)
        lead = depth.shape[:-2]
        self._empty_reason = None
        clouds, fields = self._frames(
            depth.reshape(-1, *depth.shape[-2:]),
            None if masks is None else masks.reshape(-1, *masks.shape[-2:]),
            unit_m,
            training,
            reused=reused,
        )
        observation[OBS_POINT_CLOUD] = clouds.reshape(*lead, self.num_points, 3)
        if self.use_mask:
            observation[OBS_ATTENTION_FIELDS] = fields.reshape(*lead, self.num_points, 3)
        if not training:
            self._last = (observation[OBS_POINT_CLOUD], observation.get(OBS_ATTENTION_FIELDS))
            self._track_fault(channel)
            self.cloud_fault.publish()
            schedule = chunk_schedule(self.camera)
            schedule.holding = channel is not None and channel.hold_reason is not None
            self._tick += schedule.ticks_per_call
        return observation

    def _frames(
        self, depth: Tensor, masks: Tensor | None, unit_m: float, training: bool, use_lru: bool = True,
        reused: Tensor | None = None,
    ) -> tuple[Tensor, Tensor | None]:
        """(F, H, W) depth in ``unit_m`` [+ (F, H, W) bool masks] -> (F, N, 3) clouds, (F, N, 3) fields.

        Training frames go through the in-memory LRU cache (``cache_frames``) unless ``use_lru`` is off.
        ``reused``: (F,) bool, which rollout masks are reused ones (the segmentation step's
        :data:`~lerobot_attention_dp3.faults.MASK_REUSED_KEY`)."""
        const = self._constants(depth.device)
        clouds, fields = [], []
        for i in range(depth.shape[0]):
            mask_i = None if masks is None else masks[i]
            key = self._cache_key(depth[i], mask_i) if training and use_lru else None
            if key is not None and key in self._cache:
                self._cache.move_to_end(key)
                cloud, field_i = self._cache[key]
            else:
                reused_i = reused is not None and bool(reused[i])
                cloud, field_i = self._compute(depth[i], unit_m, mask_i, const, i, training, reused_i)
                if key is not None:
                    self._cache[key] = (cloud, field_i)
                    if len(self._cache) > self.cache_frames:
                        self._cache.popitem(last=False)
            clouds.append(cloud)
            fields.append(field_i)
        return torch.stack(clouds), (torch.stack(fields) if masks is not None else None)

    def training_frames(self, depth: Tensor, mask: Tensor | None) -> tuple[Tensor, Tensor | None]:
        """What this step outputs for dataset frames, computed without the in-memory cache.

        ``depth``: (F, 1, H, W), float in ``dataset_depth_unit`` or uint16 raw units; ``mask`` (with
        ``use_mask``): (F, C, H, W) as :meth:`observation` takes it. Returns the (F, N, 3) clouds (robot
        base frame, metres) and (F, N, 3) fields (None without ``use_mask``), exactly the values a
        training batch holding these frames gets. The training point-cloud cache fills itself with this
        (:mod:`lerobot_attention_dp3.point_cloud_cache`). Raises like a training batch does.
        """
        unit_m = self._depth_unit_m(depth)
        flat = self._check_depth(depth, unit_m)
        masks = None
        if self.use_mask:
            if mask is None:
                raise ValueError(f"use_mask is on but no '{self.mask_key}' frames were given.")
            masks = self._check_mask(torch.as_tensor(mask, device=flat.device))
        return self._frames(flat, masks, unit_m, training=True, use_lru=False)

    def _passes_cached_frames(self, observation: dict[str, Any]) -> bool:
        """Whether a training batch already carries this step's outputs, read from the point-cloud cache
        (:mod:`lerobot_attention_dp3.point_cloud_cache`) in place of the camera images; checks their
        shapes when it does."""
        if self.depth_key in observation or OBS_POINT_CLOUD not in observation:
            return False
        for key in (OBS_POINT_CLOUD, *([OBS_ATTENTION_FIELDS] if self.use_mask else [])):
            value = observation.get(key)
            if value is None or tuple(value.shape[-2:]) != (self.num_points, 3):
                raise ValueError(
                    f"The batch carries '{OBS_POINT_CLOUD}' from the point-cloud cache but '{key}' has shape "
                    f"{None if value is None else tuple(value.shape)}; expected (..., {self.num_points}, 3). "
                    "Delete the cache folder (--policy.point_cloud_cache_dir) or train with "
                    "--policy.point_cloud_cache=false."
                )
        return True

    def _take(self, key: str):
        """This tick's complementary-data entry ``key`` (the guard's safety channel, the segmentation
        step's reused masks) or None, removed from the transition so the batch never carries it (see
        :mod:`lerobot_attention_dp3.faults`)."""
        complementary = self._current_transition.get(TransitionKey.COMPLEMENTARY_DATA)
        if not complementary or key not in complementary:
            return None
        self._current_transition[TransitionKey.COMPLEMENTARY_DATA] = {
            k: v for k, v in complementary.items() if k != key
        }
        return complementary[key]

    def _track_fault(self, channel) -> None:
        fault = self.cloud_fault
        if self._empty_reason is None:
            fault.recover(self._tick)
        elif not fault.fail(self._tick, self._empty_reason):
            reason = fault.hold(self._tick, channel)
            if channel is None:
                raise EmptyPointCloudError(f"'{self.depth_key}': {reason}. {NO_SAFETY_STEPS}")

    def _check_rollout_depth_unit(self, depth: Tensor, unit_m: float) -> None:
        """Refuse a first rollout frame whose median depth is implausible for this camera and box.

        ``depth``: (..., H, W) raw sensor units. The median of the valid pixels, in metres under
        ``unit_m``, must lie between a third of the distance from the depth camera to the nearest point
        of the workspace box and three times the distance to its farthest corner (loose enough for a
        floor seen behind the table); a unit that is 10x off (a D405's 0.1 mm read as a D435's 1 mm, or
        the reverse) lands outside for a tabletop camera.
        """
        depth = depth.to(torch.int32)  # uint16 has no comparison kernels on CPU
        valid = depth[depth > 0]
        if valid.numel() < 100:
            return  # too few pixels to judge: the empty-cloud handling speaks for this frame
        median_m = float(valid.float().median()) * unit_m
        near_m, far_m = geometry.box_distance_range(
            self._calib.T_base_depth[:3, 3], self.workspace_min, self.workspace_max
        )
        if not near_m / 3.0 <= median_m <= 3.0 * far_m:
            raise ValueError(
                f"'{self.depth_key}': the median depth is {median_m:.3g} m when read in the calibration's "
                f"depth.unit_m={unit_m:g} m, but the workspace box lies {near_m:.2f}-{far_m:.2f} m from the "
                "camera. Either the depth unit is another camera model's (D405: 0.0001, D435: 0.001; "
                "recalibrate with this camera or fix depth.unit_m in the calibration file), or the "
                "calibration's T_base_color or --policy.workspace_min/max do not match this set-up."
            )

    def _compute(
        self,
        depth: Tensor,
        unit_m: float,
        mask: Tensor | None,
        const: dict[str, Tensor],
        index: int,
        training: bool,
        reused: bool = False,
    ) -> tuple[Tensor, Tensor | None]:
        """One frame -> (N, 3) cloud and (N, 3) fields (None without ``mask``). At rollout a fresh mask's
        target points are remembered per batch element ``index``, and a ``reused`` mask is lifted only
        where they were."""
        depth_m = geometry.depth_to_metres(depth, unit_m, self.max_depth_m)
        rollout = not training and mask is not None
        remember = rollout and not reused  # a fresh mask: remember where its target points are
        candidates = self._frame(depth_m, mask, const, lift=self.target_points > 0 or remember)
        if candidates is None:
            return self._empty(index, depth_m, training)
        points, on_target = candidates
        target_before = self._target_before.get(index) if rollout and reused else None
        if remember:
            target = points[on_target]
            self._target_before[index] = target[
                geometry.even_subset(target.shape[0], REMEMBERED_TARGET_POINTS, target.device)
            ]
        elif target_before is not None and self.target_points > 0:  # lifted for target_points' sampling
            on_target = self._keep_where_target_was(points, on_target, target_before)
        cloud = self._sample(points, on_target)
        return cloud, (self._fields(cloud, mask, const, target_before) if mask is not None else None)

    @staticmethod
    def _keep_where_target_was(points: Tensor, lifted: Tensor, target_before: Tensor) -> Tensor:
        """A reused mask lifted onto (N, 3) ``points`` -> (N,) bool kept only on the points within
        :data:`REUSED_MASK_RADIUS_M` of ``target_before``, the (M, 3) points the last good mask lifted
        (robot base frame, metres; :mod:`lerobot_attention_dp3.faults` says why)."""
        kept = lifted.clone()
        kept[lifted] = geometry.near_points(points[lifted], target_before, REUSED_MASK_RADIUS_M)
        return kept

    def _empty(self, index: int, depth_m: Tensor, training: bool) -> tuple[Tensor, Tensor | None]:
        valid = int((depth_m > 0).sum())
        where = (
            f"no valid depth pixel (0, NaN, inf or beyond max_depth_m={self.max_depth_m})"
            if valid == 0
            else f"{valid} valid depth pixels but none inside the workspace box "
            f"[{self.workspace_min}, {self.workspace_max}] (robot base frame, metres)"
        )
        fix = "Check the camera, the calibration's T_base_color and --policy.workspace_min/max."
        if training or self._last is None:
            raise EmptyPointCloudError(f"'{self.depth_key}' frame {index}: {where}. {fix}")
        self.empty_frames += 1
        self._empty_reason = f"frame {index}: {where}"

        def previous(last: Tensor | None) -> Tensor | None:
            if last is None:
                return None
            frames = last.reshape(-1, self.num_points, 3)
            return frames[index % frames.shape[0]]

        return previous(self._last[0]), previous(self._last[1])

    def reset(self) -> None:
        self._last = None
        self._target_before: dict[int, Tensor] = {}
        self._tick = 0
        self._empty_reason: str | None = None
        self.cloud_fault.clear()
        chunk_schedule(self.camera).reset()


@dataclass
@ProcessorStepRegistry.register(name=SEGMENTATION_STEP)
class AttentionDP3SegmentationProcessorStep(MaskSettings, ObservationProcessorStep):
    """Writes ``observation.images.<camera>_mask`` from a segmenter, or leaves the observation's mask.

    ``mask_source``: ``observation`` (the mask comes with the observation: an annotated dataset or a
    simulator's; the step only watches it for faults at rollout, see below), ``grounded_sam2`` or
    ``hsv`` (segment the RGB image ``observation.images.<camera>``; ``segmenter`` holds the segmenter's
    options, see :func:`lerobot_attention_dp3.perception.segmentation.make_segmenter`), or ``none``
    (empty masks: all-background fields). The text prompt is ``prompt`` or else the batch's task string.

    At rollout the policy consumes observations only on the tick it samples a chunk and the
    ``n_obs_steps - 1`` ticks before, so segmentation runs on those ticks only (twice per chunk with
    DP3's settings) and other ticks reuse the last mask. The policy says which ticks those are
    (:mod:`lerobot_attention_dp3.chunk_schedule`), so the cadence follows the rollout's
    ``--policy.n_action_steps`` and real-time chunking (every call segments); before the policy's first
    call the saved ``n_obs_steps`` and ``n_action_steps`` stand in.

    Faults at rollout (:mod:`lerobot_attention_dp3.faults`): when the segmenter finds no target in
    an image (counted in ``failures``) or raises (``errors``), the last good mask stands in for up to
    ``fault_reuse_s`` seconds at the control rate ``fps``; past that (at once while no mask was ever
    found) the arm holds through the pipeline's safety steps until a mask is found again (while
    failing, every tick is segmented). With ``mask_source="observation"`` and the safety steps in the
    pipeline, an empty mask that comes with the observation (an external segmenter that missed, the
    simulator's segmenter-like masks) takes the same path, on the same ticks; without safety steps
    (``rollout_safety=false``, the simulated benchmark's clean runs) such masks reach the policy as they
    are. An
    error is never turned into an empty mask: with no good mask to reuse, or no safety steps to hold
    with, it raises :class:`SegmentationError`. Nothing found with no safety steps gives the empty mask
    (all-background fields). In training every segmenter error raises.
    """

    camera: str = "front"
    n_obs_steps: int = 2
    n_action_steps: int = 8
    fault_reuse_s: float = 1.0
    fps: float = 30.0

    def __post_init__(self):
        self.check_mask()
        self.rgb_key = camera_keys(self.camera).rgb
        self.mask_key = camera_keys(self.camera).mask
        self._segmenter = None
        if self.mask_source != "observation":
            self._segmenter = make_segmenter(self.mask_source, **self.segmenter)
        self.mask_fault = StaleInput(
            "target mask",
            f"the prompt, the lighting and that the target is in view of camera '{self.camera}' (and the "
            "segmenter's device memory, if it raised)",
            reuse_ticks(self.fault_reuse_s, self.fps),
            self.fps,
        )
        self.reset()

    @property
    def failures(self) -> int:
        """Images in which the segmenter found no target."""
        return 0 if self._segmenter is None else self._segmenter.failures

    @property
    def errors(self) -> int:
        """Images whose segmentation raised."""
        return 0 if self._segmenter is None else self._segmenter.errors

    def get_config(self) -> dict[str, Any]:
        """The step's fields: its :class:`~lerobot_attention_dp3.settings.MaskSettings` and its own."""
        return asdict(self)

    def transform_features(
        self, features: dict[PipelineFeatureType, dict[str, PolicyFeature]]
    ) -> dict[PipelineFeatureType, dict[str, PolicyFeature]]:
        return features

    def reset(self) -> None:
        self._tick = 0
        self._mask: Tensor | None = None
        self._reused: Tensor | None = None
        self._good: Tensor | None = None
        self.mask_fault.clear()
        if self._segmenter is not None:
            self._segmenter.reset()  # a tracking segmenter detects again in a new episode
        chunk_schedule(self.camera).reset()  # a new episode: the policy speaks again after its first call

    def _prompts(self, count: int) -> list[str]:
        if self.mask_source != "grounded_sam2":
            return [""] * count  # colour and empty segmenters take no prompt
        if self.prompt:
            return [self.prompt] * count
        task = (self._current_transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}).get("task")
        if isinstance(task, str):
            return [task] * count
        if isinstance(task, (list, tuple)) and len(task) == count:
            return [str(t) for t in task]
        raise ValueError(
            f"mask_source={self.mask_source!r} needs a text prompt: set --policy.prompt or pass the task "
            "(lerobot-rollout --task=...)."
        )

    def observation(self, observation: dict[str, Any]) -> dict[str, Any]:
        training = self._current_transition.get(TransitionKey.ACTION) is not None
        if self._segmenter is None and (
            training or self.mask_key not in observation or safety_channel(self._current_transition) is None
        ):
            return observation
        source = self.mask_key if self._segmenter is None else self.rgb_key
        if source not in observation:
            raise KeyError(
                f"mask_source={self.mask_source!r} segments '{self.rgb_key}', which the observation lacks."
            )
        frames = torch.as_tensor(observation[source])
        schedule = chunk_schedule(self.camera)
        if training:
            self._mask = self._segment(frames)
        elif (
            self._mask is None
            or self._policy_reads(schedule)
            or self.mask_fault.failing  # every tick until it recovers
            or self._mask.shape[0] != frames.shape[0]
        ):
            self._mask, self._reused = self._segment_at_rollout(frames)
        if not training:
            self.mask_fault.publish()
            self._tick += schedule.ticks_per_call
            complementary = self._current_transition.get(TransitionKey.COMPLEMENTARY_DATA) or {}
            self._current_transition[TransitionKey.COMPLEMENTARY_DATA] = {
                **complementary, MASK_REUSED_KEY: self._reused
            }
        observation[self.mask_key] = self._mask
        return observation

    def _policy_reads(self, schedule: ChunkSchedule) -> bool:
        """Whether the policy reads this tick's observation: what it said after its last call, else (no
        call yet) the cadence of the saved ``n_obs_steps`` and ``n_action_steps``."""
        if schedule.next_read is not None:
            return schedule.next_read
        return observation_is_consumed(self._tick, self.n_obs_steps, self.n_action_steps)

    def _segment(self, frames: Tensor) -> Tensor:
        """(..., 3, H, W) RGB -> (..., 1, H, W) bool masks (raises :class:`SegmentationError`); with
        ``mask_source="observation"`` the observation's own (..., C, H, W) masks, unchanged."""
        if self._segmenter is None:
            return frames
        rgb = frames
        frames = rgb.reshape(-1, *rgb.shape[-3:])
        prompts = self._prompts(rgb.shape[0])
        per_frame = [p for p in prompts for _ in range(frames.shape[0] // len(prompts))]
        masks = torch.from_numpy(self._segmenter.segment(frames, per_frame)).to(rgb.device)
        return masks.reshape(*rgb.shape[:-3], 1, *rgb.shape[-2:])

    def _segment_at_rollout(self, frames: Tensor) -> tuple[Tensor, Tensor]:
        """(B, 3, H, W) RGB or (B, C, H, W) masks -> the masks for this tick and (B,) bool: which of them
        are the last good mask standing in for a failed one."""
        channel = safety_channel(self._current_transition)
        good = self._good if self._good is not None and self._good.shape[0] == frames.shape[0] else None
        every = torch.ones(frames.shape[0], dtype=torch.bool, device=frames.device)
        try:
            masks = self._segment(frames)
        except SegmentationError as error:
            if self.mask_fault.fail(self._tick, str(error), have_good=good is not None):
                return good, every
            if good is None:
                raise SegmentationError(
                    f"{error}; there is no earlier good mask to reuse, so no action is computed. Check "
                    f"{self.mask_fault.check}."
                ) from error
            self._hold(channel, error)
            return good, every
        found = masks.reshape(masks.shape[0], -1).to(torch.float32).amax(dim=1) > 0.5  # bool, uint8, float
        if bool(found.all()) or not getattr(self._segmenter, "empty_is_failure", True):
            self.mask_fault.recover(self._tick)
            self._good = masks
            return masks, ~every
        reason = f"no target found in {int((~found).sum())} of {found.numel()} images"
        if self.mask_fault.fail(self._tick, reason, have_good=good is not None):
            return torch.where(found.reshape(-1, *[1] * (masks.ndim - 1)), masks, good), ~found
        self._hold(channel, None)
        return masks, ~every

    def _hold(self, channel, error: SegmentationError | None) -> None:
        """Past the reuse bound: hold the arm through ``channel``, or raise when there is none."""
        if channel is not None or error is not None:
            reason = self.mask_fault.hold(self._tick, channel)
            if channel is None:
                raise SegmentationError(f"{reason}. {NO_SAFETY_STEPS}") from error


def make_attention_dp3_pre_post_processors(
    config: DP3Config,
    dataset_stats: dict[str, dict[str, Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The ``attention_dp3`` pipelines: LeRobot's default steps with the observation step before the
    normalizer."""
    steps = make_default_policy_processor_steps(config, dataset_stats)
    segmentation_step = AttentionDP3SegmentationProcessorStep(**config.segmentation_step_settings())
    observation_step = AttentionDP3ObservationProcessorStep(**config.observation_step_settings())
    # Rollout safety needs joint-position actions ("hold" sends the measured joint positions): the
    # dataset's feature names say so, not the shapes (a 6-d end-effector action has a 6-d state too).
    guard, action_safety = None, None
    if config.rollout_safety and config.commands_joint_positions:
        guard, action_safety = make_safety_steps(config, dataset_stats)
    elif config.rollout_safety and dataset_stats is not None and config.action_names is None:
        logger.warning(
            "rollout_safety: the action and state names are unknown (the config was not built from a "
            "dataset), so no safety steps were added; add them to the checkpoint with attention-dp3-safety."
        )
    return make_policy_processor_pipelines(
        input_steps=[
            steps.rename_observations,
            *([guard] if guard is not None else []),
            steps.add_batch_dim,
            steps.to_device,
            segmentation_step,
            observation_step,
            steps.normalize,
        ],
        output_steps=[
            steps.unnormalize, steps.to_cpu, *([action_safety] if action_safety is not None else [])
        ],
    )


def make_dp3_pre_post_processors(
    config: DP3Config,
    dataset_stats: dict[str, dict[str, Tensor]] | None = None,
) -> tuple[
    PolicyProcessorPipeline[dict[str, Any], dict[str, Any]],
    PolicyProcessorPipeline[PolicyAction, PolicyAction],
]:
    """The ``dp3`` pipelines: the same as ``attention_dp3`` without masks and fields."""
    return make_attention_dp3_pre_post_processors(config, dataset_stats)
