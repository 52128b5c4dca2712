"""The groups of settings that the policy configs share with the processor steps.

Each group is a small dataclass and the one owner of its fields: the configs of
:mod:`~lerobot_attention_dp3.configuration_attention_dp3` inherit them (so the LeRobot CLI keeps its
flat flags, ``--policy.num_points=512``, and saved ``config.json`` files keep their keys), and the
processor steps inherit the groups they run on, whose fields are then exactly what they save
(``get_config``). A group validates its own fields (``check_*``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from lerobot.policies.rtc.configuration_rtc import RTCConfig

from .perception.calibration import CameraCalibration
from .perception.geometry import FIELD_CHANNELS

logger = logging.getLogger(__name__)

DEPTH_UNITS_M = {"mm": 0.001, "m": 1.0}
MASK_SOURCES = ("observation", "grounded_sam2", "hsv", "none")
FUSIONS = ("late", "shared", "early")
FIELD_ENCODERS = ("scalar", "geometric", "gated", "anchored")
# The field encoders that pool the point encoder's own features (GatedFieldPooling): late fusion only.
GATED_FIELD_ENCODERS = ("gated", "anchored")
# "auto": bfloat16 for a large U-Net on a CPU with native bf16 instructions, float32 otherwise
# (lerobot_attention_dp3.inference.cpu.inference_dtype).
INFERENCE_DTYPES = ("auto", "float32", "bfloat16")


def group_values(obj: Any, group: type) -> dict[str, Any]:
    """``{field: value}`` of ``obj`` for the fields of dataclass ``group`` (a config's or a step's view of
    one of its groups)."""
    return {f.name: getattr(obj, f.name) for f in fields(group)}


@dataclass
class PointCloudSettings:
    """How a depth frame becomes the policy's point cloud: the observation step's settings.

    Args:
        camera: LeRobot camera name (default ``front``); its keys are ``observation.images.<camera>``,
            ``..._depth`` and ``..._mask`` (:func:`~lerobot_attention_dp3.keys.camera_keys`).
        calibration_file: calibration JSON (see ``calibration/README.md``; default none). Read when
            given; its content is kept in ``calibration``, so a checkpoint needs no side file.
        calibration: the camera calibration's content (intrinsics of both streams, extrinsics, depth
            unit), as :meth:`CameraCalibration.to_dict` writes it.
        workspace_min, workspace_max: the crop box in the robot base frame, metres (default
            ``[0, -0.35, 0.005]`` to ``[0.45, 0.35, 0.4]``); the model also normalises xyz by it.
        num_points: points per cloud after farthest point sampling (default 1024, DP3's real-robot
            count; DP3 used 512 in simulation).
        max_depth_m: depth readings beyond this range, metres, are invalid (default 3).
        dataset_depth_unit: unit of float depth from a dataset, ``mm`` (default) or ``m`` (LeRobot's
            ``--dataset.depth_output_unit``); uint16 depth is read in the calibration's unit.
        max_fps_input_points: the cropped cloud is thinned to at most this many evenly spaced points
            before exact farthest point sampling (default 16384: bounds the cost at 640x480; 0 or less
            disables thinning).
        target_points: share of ``num_points`` reserved for farthest point sampling inside the lifted
            target mask, in [0, 1) (default 0: off; our extension, since in clutter only ~1 % of the
            samples land on a small target).
        outlier_min_points: after the crop, drop the points of every voxel that holds fewer than this
            many points (default 0: keep every point; 3 is what a RealSense needs, see the README): stereo
            speckle lifted above the crop's floor, which farthest point sampling would spend points on.
        outlier_voxel_m: that voxel's edge, metres (default 0.01).
    """

    camera: str = "front"
    calibration_file: str | None = None
    calibration: dict[str, Any] | None = None
    workspace_min: list[float] = field(default_factory=lambda: [0.0, -0.35, 0.005])
    workspace_max: list[float] = field(default_factory=lambda: [0.45, 0.35, 0.4])
    num_points: int = 1024
    max_depth_m: float = 3.0
    dataset_depth_unit: str = "mm"
    max_fps_input_points: int = 16384
    target_points: float = 0.0
    outlier_min_points: int = 0
    outlier_voxel_m: float = 0.01

    def read_calibration(self, where: str) -> CameraCalibration | None:
        """Load ``calibration_file`` into ``calibration`` and return the calibration (None without one),
        checked to be camera ``camera``'s; ``where`` names the reader in errors.

        A file that no longer exists while ``calibration`` holds content (a checkpoint loaded on another
        machine) leaves the stored content, with a warning.
        """
        if self.calibration_file:
            if Path(self.calibration_file).is_file() or self.calibration is None:
                self.calibration = CameraCalibration.load(self.calibration_file).to_dict()
            else:
                logger.warning(
                    "calibration_file %s not found; using the calibration stored %s.",
                    self.calibration_file, where,
                )
        if self.calibration is None:
            return None
        calibration = CameraCalibration.from_dict(self.calibration, source=where)
        calibration.require_camera(self.camera, where)
        return calibration

    def check_point_cloud(self) -> None:
        """Raise ``ValueError`` naming the setting and its fix when a point-cloud setting is invalid."""
        if len(self.workspace_min) != 3 or len(self.workspace_max) != 3:
            raise ValueError(
                "workspace_min and workspace_max take 3 floats each (x, y, z in metres), e.g. [0,-0.3,0]."
            )
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max, strict=True)):
            raise ValueError(
                f"workspace_min {self.workspace_min} must be below workspace_max {self.workspace_max} "
                "on every axis."
            )
        if self.num_points < 1:
            raise ValueError(f"num_points={self.num_points} must be positive.")
        if not isinstance(self.outlier_min_points, int) or self.outlier_min_points < 0:
            raise ValueError(
                f"outlier_min_points={self.outlier_min_points!r}: give the fewest points a voxel keeps "
                "(an integer >= 0; 0 keeps every point)."
            )
        if not self.outlier_voxel_m > 0:
            raise ValueError(f"outlier_voxel_m={self.outlier_voxel_m}: give the voxel edge in metres (> 0).")
        if not 0.0 <= self.target_points < 1.0:
            raise ValueError(f"target_points={self.target_points} is a share of num_points in [0, 1).")
        if self.dataset_depth_unit not in DEPTH_UNITS_M:
            raise ValueError(
                f"dataset_depth_unit={self.dataset_depth_unit!r}: use 'mm' or 'm' "
                "(the dataset's --dataset.depth_output_unit)."
            )


@dataclass
class MaskSettings:
    """Where the target mask comes from: the segmentation step's settings (``attention_dp3`` only).

    Args:
        mask_source: ``observation`` (default: the dataset's ``..._mask`` key, or a simulator's ground
            truth), ``grounded_sam2`` or ``hsv`` (segment the RGB image in the preprocessor) or ``none``
            (empty masks: all-background fields).
        segmenter: the segmenter's options (default none), e.g. ``{"detector": DIR, "sam": DIR,
            "local_files_only": true}``; see
            :func:`~lerobot_attention_dp3.perception.segmentation.make_segmenter`.
        prompt: text prompt for ``grounded_sam2`` (default none: the task string).
    """

    mask_source: str = "observation"
    segmenter: dict[str, Any] = field(default_factory=dict)
    prompt: str | None = None

    def check_mask(self) -> None:
        if self.mask_source not in MASK_SOURCES:
            raise ValueError(f"mask_source={self.mask_source!r}: choose one of {MASK_SOURCES}.")


@dataclass
class FieldSettings:
    """The attention branch: which fields the model reads and how it encodes them (``attention_dp3``).

    Args:
        fields: a subset of ``T`` (targetness), ``I`` (intra-target saliency), ``B`` (backgroundness)
            (default all three, the paper's).
        fusion: ``late`` (default: one encoder per field, fused by a linear layer, the paper's design),
            ``shared`` (one encoder on the stacked fields) or ``early`` (fields concatenated to xyz at
            the point encoder).
        field_encoder: ``gated`` (default, our extension: each field gates the point encoder's per-point
            features before max-pooling; late fusion only), ``scalar`` (the paper's: each encoder sees
            only field values) or ``geometric`` (our extension: each encoder sees the normalised xyz with
            the field value), ``anchored`` (our extension: ``gated`` plus the targetness-weighted
            centroid and spread of the points, encoded beside ``z_attn``; needs ``T`` in ``fields``).
        field_hidden_dims: widths of a ``scalar`` or ``geometric`` field encoder's per-point layers
            (default ``[128, 256]``).
        field_feature_dim: width of the fused attention feature ``z_attn`` (default 64).
    """

    fields: list[str] = field(default_factory=lambda: ["T", "I", "B"])
    fusion: str = "late"
    field_encoder: str = "gated"
    field_hidden_dims: list[int] = field(default_factory=lambda: [128, 256])
    field_feature_dim: int = 64

    def check_fields(self) -> None:
        unknown = [f for f in self.fields if f not in FIELD_CHANNELS]
        if unknown or not self.fields or len(set(self.fields)) != len(self.fields):
            raise ValueError(
                f"fields={self.fields}: give a non-empty subset of T, I, B without repeats, e.g. [T,I,B]."
            )
        if self.fusion not in FUSIONS:
            raise ValueError(f"fusion={self.fusion!r}: choose one of {FUSIONS}.")
        if self.field_encoder not in FIELD_ENCODERS:
            raise ValueError(f"field_encoder={self.field_encoder!r}: choose one of {FIELD_ENCODERS}.")
        if self.fusion == "early" and self.field_encoder != "scalar":
            raise ValueError(
                f"field_encoder={self.field_encoder!r} needs fusion 'late' (or 'shared' for "
                "'geometric'): early fusion has no field encoder. Set --policy.field_encoder=scalar for "
                "early fusion."
            )
        if self.field_encoder in GATED_FIELD_ENCODERS and self.fusion != "late":
            raise ValueError(
                f"field_encoder={self.field_encoder!r} pools the point encoder's features once per field "
                "(late fusion); "
                f"fusion={self.fusion!r} needs --policy.field_encoder=scalar or geometric."
            )
        if self.field_encoder == "anchored" and "T" not in self.fields:
            raise ValueError(
                f"field_encoder='anchored' takes the target's centroid from targetness, which fields="
                f"{self.fields} leaves out: add T to --policy.fields or choose --policy.field_encoder=gated."
            )


@dataclass
class RolloutSafetySettings:
    """The arm's safety at rollout, saved into the checkpoint's processor steps (``safety_steps.py``).

    The steps are added where the dataset's feature names say the policy reads and commands joint
    positions (``state_names`` equal to ``action_names``, each ``<motor>.pos``, as ``lerobot-record``
    names an SO-101's). Units are the dataset's (SO-101: degrees, gripper 0-100).

    Args:
        rollout_safety: add the safety steps (default true).
        safety_joint_min, safety_joint_max: the command range per joint (default: the training actions'
            range).
        safety_limit_margin: that range widened by this share of its width on each side (default 0.05).
        safety_max_speed: fastest command per joint in units per second (default: its training range in
            one second).
        safety_fps: the rollout's control rate in Hz, at which ``safety_max_speed`` is applied per tick
            (default 30, what ``lerobot-record`` records at; ``lerobot-rollout --fps``).
        safety_max_delta: what checkpoints saved before ``safety_max_speed`` hold, a per-tick limit
            (``safety_max_speed = safety_max_delta * safety_fps``). Read for compatibility; give
            ``safety_max_speed``.
        safety_max_repeated_depth_frames, safety_max_repeated_rgb_frames: the arm holds after this many
            identical consecutive depth or colour frames (default 10: a frozen camera).
        safety_min_valid_depth_fraction: the arm holds while fewer depth pixels than this share are
            valid (default 0.05: a lost depth stream).
        fault_reuse_s: seconds a last good mask or point cloud stands in for a failed one (default 1;
            ``inf``: without limit); past that the arm holds until the input recovers (``faults.py``).
    """

    rollout_safety: bool = True
    safety_joint_min: list[float] | None = None
    safety_joint_max: list[float] | None = None
    safety_limit_margin: float = 0.05
    safety_max_speed: list[float] | None = None
    safety_fps: float = 30.0
    safety_max_delta: list[float] | None = None
    safety_max_repeated_depth_frames: int = 10
    safety_min_valid_depth_fraction: float = 0.05
    safety_max_repeated_rgb_frames: int = 10
    fault_reuse_s: float = 1.0

    def check_safety(self) -> None:
        """Validate, and turn an old per-tick ``safety_max_delta`` into ``safety_max_speed``."""
        if not self.safety_fps > 0:
            raise ValueError(f"safety_fps={self.safety_fps}: give the rollout's control rate in Hz (> 0).")
        if not self.fault_reuse_s >= 0:
            raise ValueError(
                f"fault_reuse_s={self.fault_reuse_s}: give the seconds a last good mask or point cloud may "
                "stand in for a failed one (>= 0; inf: without limit)."
            )
        if self.safety_max_delta is not None:
            if self.safety_max_speed is not None:
                raise ValueError(
                    "Give safety_max_speed (per second) or the older safety_max_delta (per tick), not both."
                )
            self.safety_max_speed = [float(d) * self.safety_fps for d in self.safety_max_delta]
            self.safety_max_delta = None


@dataclass
class InferenceSettings:
    """How the policy samples actions at rollout; training is unaffected.

    Args:
        fast_inference: sample through :mod:`lerobot_attention_dp3.inference`'s kernels on a copy of the
            U-Net (default true: convolutions as GEMMs on CPU, each FiLM product once per chunk); false
            samples with LeRobot's stock layers, as trained.
        inference_dtype: ``auto`` (default: bfloat16 on a CPU with native bf16 instructions, AVX-512 BF16,
            AMX or Arm BF16, for a U-Net of more than 256 MB of float32 weights such as DP3's, where it is
            1.6-2x faster; float32 elsewhere, CUDA and the small presets included), ``float32`` or
            ``bfloat16``. Checkpoints saved before ``auto`` keep the precision they saved.
        cpu_packed_weights: CPU inference may use pre-packed copies of the U-Net's large weights (MKL's or
            oneDNN's for float32, oneDNN's for bfloat16; default true): the first chunk times a U-Net
            call without them and with each, and keeps the fastest, logged (MKL's on an Intel Xeon,
            oneDNN's on an AMD EPYC: BENCHMARKS.md); false never packs (one copy).
        compile_model: torch.compile the U-Net that samples actions (default false; inductor with frozen
            weights). The first chunk compiles (35-60 s at DP3's U-Net on a 2-core CPU), again after a
            weight change or for a new batch size: meant for rollout, where ``lerobot-rollout
            --use_torch_compile=true`` sets it. The compiled graph runs its matrix products on the GEMM
            ``cpu_packed_weights`` timed fastest. Needs a C++ compiler; without one it warns and runs
            eagerly.
        rtc_config: real-time chunking (``lerobot-rollout --inference.type=rtc`` sets it from
            ``--inference.rtc.*``): how the sampler keeps the actions already committed to the arm (see
            ``DP3Policy.predict_action_chunk``). None (default): LeRobot's ``RTCConfig`` defaults.
    """

    fast_inference: bool = True
    inference_dtype: str = "auto"
    cpu_packed_weights: bool = True
    compile_model: bool = False
    rtc_config: RTCConfig | None = None

    def check_inference(self) -> None:
        if self.inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(
                f"inference_dtype={self.inference_dtype!r}: use one of {', '.join(INFERENCE_DTYPES)}."
            )
        for name in ("compile_model", "fast_inference", "cpu_packed_weights"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r}: use true or false.")


@dataclass
class PointCloudCacheSettings:
    """Where training reads its clouds from (``lerobot-train`` only; rollout is unchanged).

    Args:
        point_cloud_cache: compute every dataset frame's cloud and fields once, keep them on disk and
            train from them without decoding camera images (default true; see
            :mod:`lerobot_attention_dp3.point_cloud_cache`).
        point_cloud_cache_dir: where those caches live (default none:
            ``$HF_LEROBOT_HOME/attention_dp3_point_clouds``).
        point_cloud_cache_frames: frames the observation step keeps in memory when it computes training
            clouds itself (default 20000, LRU; repeated epochs pay once; 0 keeps none).
    """

    point_cloud_cache: bool = True
    point_cloud_cache_dir: str | None = None
    point_cloud_cache_frames: int = 20000
