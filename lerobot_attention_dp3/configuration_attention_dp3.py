"""Configurations of the ``attention_dp3`` and ``dp3`` policies.

Defaults reproduce DP3 (Ze et al., 2024) exactly; ``attention_dp3`` adds the tri-field attention branch of
Attention-DP3 (paper sections 3.3-3.4). Every field can be set from the LeRobot CLI, e.g.
``--policy.type=attention_dp3 --policy.calibration_file=cam.json --policy.workspace_min=[0,-0.3,0]``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import draccus
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import AdamWConfig, DiffuserSchedulerConfig
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.utils.constants import ACTION, OBS_IMAGES, OBS_STATE

from .augmentation import FieldAugmentation
from .perception.calibration import CameraCalibration
from .perception.geometry import FIELD_CHANNELS

logger = logging.getLogger(__name__)

OBS_POINT_CLOUD = "observation.point_cloud"
OBS_ATTENTION_FIELDS = "observation.attention_fields"

MASK_SOURCES = ("observation", "grounded_sam2", "hsv", "none")


@dataclass(frozen=True)
class CameraKeys:
    """The observation (and dataset) keys of RGB-D camera ``<camera>``: ``rgb``
    ``observation.images.<camera>`` as ``lerobot-record`` names a camera's colour stream, ``depth`` its
    depth stream ``..._depth``, ``mask`` the target mask ``..._mask`` (an annotated dataset's, a
    segmenter's or the simulator's)."""

    rgb: str
    depth: str
    mask: str


def camera_keys(camera: str) -> CameraKeys:
    """The :class:`CameraKeys` of camera ``camera`` (every module builds its keys here)."""
    rgb = f"{OBS_IMAGES}.{camera}"
    return CameraKeys(rgb=rgb, depth=f"{rgb}_depth", mask=f"{rgb}_mask")
FUSIONS = ("late", "shared", "early")
FIELD_ENCODERS = ("scalar", "geometric", "gated")
# "auto": float32, or bfloat16 where it times clearly faster on a CPU with native bf16 instructions
# (lerobot_attention_dp3.inference.cpu.candidate_dtypes).
INFERENCE_DTYPES = ("auto", "float32", "bfloat16")
UNET_PRESETS = {
    "dp3": (512, 1024, 2048),
    "simple": (128, 256, 384),
    "small": (64, 128, 256),
    "tiny": (16, 32, 64),
}


@PreTrainedConfig.register_subclass("attention_dp3")
@dataclass
class AttentionDP3Config(PreTrainedConfig):
    """Attention-DP3: DP3 conditioned on ``[z_pc, z_state, z_attn]``.

    Observation / geometry:
        camera: LeRobot camera name; keys ``observation.images.<camera>``, ``..._depth``, ``..._mask``.
        calibration_file: calibration JSON (see ``calibration/README.md``). Read when given; its content
            is stored in ``calibration`` so a checkpoint needs no side file.
        workspace_min, workspace_max: crop box, robot base frame, metres.
        num_points: points per cloud after farthest point sampling (DP3: 512 in sim, 1024 real).
        max_depth_m: depth readings beyond this range are invalid.
        dataset_depth_unit: unit of float depth from a dataset (LeRobot's ``depth_output_unit``).
        max_fps_input_points: the cropped cloud is thinned to at most this many evenly spaced points
            before exact FPS (bounds the cost at 640x480; 0 or less disables thinning).
        outlier_min_points, outlier_voxel_m: after the crop, drop the points of every voxel of edge
            ``outlier_voxel_m`` metres that holds fewer than ``outlier_min_points`` points (stereo
            speckle lifted above the crop's floor, which farthest point sampling would spend points on);
            0 or 1 keeps every point.
        target_points: our extension, off by default: share of ``num_points`` reserved for FPS inside
            the lifted target mask (in clutter only ~1 % of FPS samples land on a small target).
        point_cloud_cache_frames: CPU cache of preprocessed frames (repeated epochs pay once).
        point_cloud_cache: in ``lerobot-train``, compute every dataset frame's cloud and fields once, keep
            them on disk and train from them without decoding camera images (see
            :mod:`lerobot_attention_dp3.point_cloud_cache`). Training only; rollout is unchanged.
        point_cloud_cache_dir: where those caches live (default
            ``$HF_LEROBOT_HOME/attention_dp3_point_clouds``).

    Target mask (ignored by ``dp3``):
        mask_source: ``observation`` (the dataset's ``..._mask`` key, or a simulator's ground truth),
            ``grounded_sam2`` / ``hsv`` (segment the RGB image in the preprocessor; options in
            ``segmenter``, e.g. ``{"detector": DIR, "sam": DIR, "local_files_only": true}``) or ``none``.
        prompt: text prompt for ``grounded_sam2``; defaults to the task string.

    Attention branch (ignored by ``dp3``):
        fields: subset of ``T`` (targetness), ``I`` (intra-target saliency), ``B`` (backgroundness).
        fusion: ``late`` (one encoder per field, fused by an MLP: the paper's design), ``shared`` (one
            encoder on the stacked fields) or ``early`` (fields concatenated to xyz at the point encoder).
        field_encoder: ``scalar`` (the paper: each encoder sees only field values), ``geometric`` (our
            extension: each encoder sees the normalised xyz with the field value) or ``gated`` (our
            extension: each field gates the point encoder's per-point features before max-pooling; no
            per-point layer of its own, late fusion only).

    Training augmentations (``augmentation``, a
    :class:`~lerobot_attention_dp3.augmentation.FieldAugmentation`), applied to every training batch
    after the preprocessor (so also to batches from the point-cloud cache) and drawn from torch's RNG
    (deterministic per ``--seed``): mask dropout, boundary jitter and false-positive blobs on the fields
    (``attention_dp3`` only), stereo depth noise on the points. ``--policy.augmentation.enabled=false``
    trains without any.

    Model (DP3): PointNet encoder (LayerNorm, 64-d), state MLP (64-d), FiLM conditional U-Net 1D,
    DDIM with x0 (``sample``) prediction. ``unet_preset`` picks ``down_dims`` by name.

    Episode ends (training): a sample's action window runs ``horizon - n_obs_steps + 1`` steps past its
    frame; past the episode's end LeRobot pads it with copies of the last action (``action_is_pad``).
        drop_n_last_frames: frames at the end of every episode that ``lerobot-train``'s sampler never
            draws. The default, ``horizon - n_action_steps - n_obs_steps + 1`` (7 with the defaults, as
            DP3 and LeRobot's diffusion policy), pads a window at most ``n_action_steps - 1`` steps past
            the end, so the ``n_action_steps`` actions a chunk executes are all recorded ones; 0 draws
            every frame.
        do_mask_loss_for_padding: leave the padded action steps out of the loss (LeRobot diffusion's
            option of that name). Off by default: DP3 trains on them.

    Rollout safety (``rollout_safety``), added where the dataset's feature names say the policy reads
    and commands joint positions (``state_names`` equal to ``action_names``, each ``<motor>.pos``, as
    ``lerobot-record`` names an SO-101's): actions clamped to the training range widened by
    ``safety_limit_margin``, and to ``safety_max_speed`` (units per second) at the control rate
    ``safety_fps``; the arm holds on non-finite state or actions, lost or frozen depth (see
    ``safety_steps.py``). ``state_names`` and ``action_names`` are filled in from the dataset when
    LeRobot builds the policy. When segmentation fails or a depth frame leaves no point in the workspace
    box, the last good mask or point cloud stands in for up to ``fault_reuse_s`` seconds (``inf``: without
    limit), then the arm holds until the input recovers (``faults.py``).
    """

    # Inputs / outputs
    n_obs_steps: int = 2
    horizon: int = 16
    n_action_steps: int = 8
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.IDENTITY,
            "STATE": NormalizationMode.MIN_MAX,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )

    # Camera and point cloud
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
    point_cloud_cache_frames: int = 20000
    point_cloud_cache: bool = True
    point_cloud_cache_dir: str | None = None

    # Target mask: "observation" (in the dataset / from the simulator), "grounded_sam2", "hsv" or "none"
    mask_source: str = "observation"
    segmenter: dict[str, Any] = field(default_factory=dict)
    prompt: str | None = None

    # Attention branch
    fields: list[str] = field(default_factory=lambda: ["T", "I", "B"])
    fusion: str = "late"
    field_encoder: str = "gated"
    field_hidden_dims: list[int] = field(default_factory=lambda: [128, 256])
    field_feature_dim: int = 64

    # Encoders (DP3)
    pointnet_hidden_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    encoder_output_dim: int = 64
    state_hidden_dim: int = 64
    state_output_dim: int = 64

    # Conditional U-Net (read by LeRobot's DiffusionConditionalUnet1d)
    unet_preset: str | None = None
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    use_film_scale_modulation: bool = True
    gradient_checkpointing: bool = False

    # Noise scheduler (DDIM, as DP3)
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0

    # The dataset's names of the state and action values, and how its training masks were made
    # (attention-dp3-annotate's record: segmenter settings, prompt, camera); set_dataset_feature_metadata
    # fills them in.
    state_names: list[str] | None = None
    action_names: list[str] | None = None
    mask_provenance: dict | None = None

    # Rollout safety (saved into the checkpoint's processor steps; see safety_steps.py). Units are the
    # dataset's (SO-101: degrees, gripper 0-100). Limits default to the training actions' range.
    rollout_safety: bool = True
    safety_joint_min: list[float] | None = None
    safety_joint_max: list[float] | None = None
    safety_limit_margin: float = 0.05
    # Fastest command per joint in units per second (default: its training range in one second), at the
    # rollout's control rate (lerobot-rollout --fps; 30 Hz is what lerobot-record records at).
    safety_max_speed: list[float] | None = None
    safety_fps: float = 30.0
    # What checkpoints saved before safety_max_speed hold: a per-tick limit (safety_max_speed =
    # safety_max_delta * safety_fps). Read for compatibility; new configs set safety_max_speed.
    safety_max_delta: list[float] | None = None
    safety_max_repeated_depth_frames: int = 10
    safety_min_valid_depth_fraction: float = 0.05
    safety_max_repeated_rgb_frames: int = 10
    fault_reuse_s: float = 1.0

    # Sample through lerobot_attention_dp3.inference's kernels, on a copy of the U-Net: convolutions as
    # GEMMs on CPU, each FiLM product once per chunk. False samples with LeRobot's stock layers, as trained.
    fast_inference: bool = True
    # Inference precision: "auto" (on a CPU with native bf16 instructions, AVX-512 BF16, AMX or Arm BF16,
    # the first chunk times float32 and bfloat16 and takes bf16 where it is 1.5x faster: it halves the
    # weight traffic that bounds DP3's U-Net, but gains little for the small presets; float32 elsewhere,
    # CUDA included),
    # "float32" or "bfloat16". Checkpoints saved before "auto" keep the precision they saved.
    inference_dtype: str = "auto"
    # CPU inference may use pre-packed copies of the U-Net's large weights (MKL for float32, oneDNN for
    # bfloat16): the first chunk times a U-Net call with and without them and keeps the faster, logged
    # (faster on an Intel Xeon, slower on an AMD EPYC: BENCHMARKS.md); false never packs (one copy).
    cpu_packed_weights: bool = True
    # torch.compile the U-Net that samples actions (inductor with frozen weights: packed GEMMs, fused
    # element-wise kernels); training stays eager. The first chunk compiles (35-60 s at DP3's U-Net on a
    # 2-core CPU), again after a weight change or for a new batch size: meant for rollout, where
    # `lerobot-rollout --use_torch_compile=true` sets it. Needs a C++ compiler; without one it warns and
    # runs eagerly.
    compile_model: bool = False
    # Real-time chunking (`lerobot-rollout --inference.type=rtc` sets it from --inference.rtc.*): how the
    # sampler keeps the actions already committed to the arm (see AttentionDP3Policy.predict_action_chunk).
    # None: LeRobot's RTCConfig defaults when the engine calls without setting it.
    rtc_config: RTCConfig | None = None

    # Training augmentations of the cloud and its fields, for a real arm's perception (see
    # lerobot_attention_dp3.augmentation): --policy.augmentation.mask_dropout_p=0.2, ...,
    # --policy.augmentation.enabled=false for none.
    augmentation: FieldAugmentation = field(default_factory=FieldAugmentation)

    # Training (DP3)
    optimizer_lr: float = 1e-4
    optimizer_betas: tuple[float, float] = (0.95, 0.999)
    optimizer_eps: float = 1e-8
    optimizer_weight_decay: float = 1e-6
    optimizer_grad_clip_norm: float = 10.0
    scheduler_name: str = "cosine"
    scheduler_warmup_steps: int = 500
    use_ema: bool = True
    ema_power: float = 0.75
    ema_max_decay: float = 0.9999
    # Episode ends: drop_n_last_frames is read by lerobot-train's EpisodeAwareSampler (None: the default
    # horizon - n_action_steps - n_obs_steps + 1, set in __post_init__).
    drop_n_last_frames: int | None = None
    do_mask_loss_for_padding: bool = False

    def __post_init__(self):
        super().__post_init__()
        if self.unet_preset is not None:
            if self.unet_preset not in UNET_PRESETS:
                raise ValueError(f"unet_preset={self.unet_preset!r}: choose one of {sorted(UNET_PRESETS)}.")
            self.down_dims = UNET_PRESETS[self.unet_preset]
        self.down_dims = tuple(self.down_dims)
        if self.drop_n_last_frames is None:
            self.drop_n_last_frames = self.horizon - self.n_action_steps - self.n_obs_steps + 1
        self._load_calibration()
        self._validate()

    @property
    def uses_attention(self) -> bool:
        return True

    def _load_calibration(self) -> None:
        # This runs again on every from_pretrained: a checkpoint carries the calibration content and
        # saves no path (see _save_pretrained), so it loads on machines that never had the file.
        if self.calibration_file:
            if Path(self.calibration_file).is_file() or self.calibration is None:
                self.calibration = CameraCalibration.load(self.calibration_file).to_dict()
            else:
                logger.warning(
                    "calibration_file %s not found; using the calibration stored in the config.",
                    self.calibration_file,
                )
        if self.calibration is not None:
            calib = CameraCalibration.from_dict(self.calibration, source="in the policy config")
            if calib.camera != self.camera:
                raise ValueError(
                    f"The calibration is for camera '{calib.camera}' but --policy.camera is '{self.camera}'. "
                    "Pass the calibration of that camera or set --policy.camera to match."
                )

    def _validate(self) -> None:
        if self.n_action_steps > self.horizon - self.n_obs_steps + 1:
            raise ValueError(
                f"n_action_steps={self.n_action_steps} must be <= horizon - n_obs_steps + 1 "
                f"= {self.horizon - self.n_obs_steps + 1}."
            )
        if not isinstance(self.drop_n_last_frames, int) or self.drop_n_last_frames < 0:
            raise ValueError(
                f"drop_n_last_frames={self.drop_n_last_frames!r} must be an integer >= 0 (frames dropped at "
                f"the end of every episode); the default is horizon - n_action_steps - n_obs_steps + 1 = "
                f"{self.horizon - self.n_action_steps - self.n_obs_steps + 1}."
            )
        if self.horizon % (2 ** (len(self.down_dims) - 1)) != 0:
            raise ValueError(
                f"horizon={self.horizon} must be divisible by 2^(len(down_dims)-1) = "
                f"{2 ** (len(self.down_dims) - 1)} (the U-Net downsamples it)."
            )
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
        if self.dataset_depth_unit not in ("mm", "m"):
            raise ValueError(f"dataset_depth_unit={self.dataset_depth_unit!r}: use 'mm' or 'm'.")
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type={self.prediction_type!r}: use 'sample' (DP3) or 'epsilon'.")
        if self.inference_dtype not in INFERENCE_DTYPES:
            raise ValueError(
                f"inference_dtype={self.inference_dtype!r}: use one of {', '.join(INFERENCE_DTYPES)}."
            )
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
        for name in ("compile_model", "fast_inference", "cpu_packed_weights"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name}={getattr(self, name)!r}: use true or false.")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("num_inference_steps cannot exceed num_train_timesteps.")
        if self.uses_attention:
            unknown = [f for f in self.fields if f not in FIELD_CHANNELS]
            if unknown or not self.fields or len(set(self.fields)) != len(self.fields):
                raise ValueError(
                    f"fields={self.fields}: give a non-empty subset of T, I, B without repeats, e.g. [T,I,B]."
                )
            if self.fusion not in FUSIONS:
                raise ValueError(f"fusion={self.fusion!r}: choose one of {FUSIONS}.")
            if self.field_encoder not in FIELD_ENCODERS:
                raise ValueError(f"field_encoder={self.field_encoder!r}: choose one of {FIELD_ENCODERS}.")
            if self.mask_source not in MASK_SOURCES:
                raise ValueError(f"mask_source={self.mask_source!r}: choose one of {MASK_SOURCES}.")
            if self.fusion == "early" and self.field_encoder != "scalar":
                raise ValueError(
                    f"field_encoder={self.field_encoder!r} needs fusion 'late' (or 'shared' for "
                    "'geometric'): early fusion has no field encoder. Set --policy.field_encoder=scalar for "
                    "early fusion."
                )
            if self.field_encoder == "gated" and self.fusion != "late":
                raise ValueError(
                    f"field_encoder='gated' pools the point encoder's features once per field (late fusion); "
                    f"fusion={self.fusion!r} needs --policy.field_encoder=scalar or geometric."
                )

    @property
    def depth_key(self) -> str:
        return camera_keys(self.camera).depth

    @property
    def mask_key(self) -> str:
        return camera_keys(self.camera).mask

    @property
    def rgb_key(self) -> str:
        return camera_keys(self.camera).rgb

    def set_dataset_feature_metadata(self, features: dict[str, dict]) -> None:
        """Record the dataset's state and action names and its masks' provenance (LeRobot's
        ``make_policy`` calls this with ``dataset.meta.features``). The names decide whether the rollout
        safety steps apply; the provenance is the default segmenter at rollout."""
        for key, attr in ((OBS_STATE, "state_names"), (ACTION, "action_names")):
            names = features.get(key, {}).get("names")
            if isinstance(names, dict):  # older LeRobot datasets: {"motors": [...]}
                names = next(iter(names.values()), None)
            if names is not None:
                setattr(self, attr, [str(n) for n in names])
        provenance = (features.get(self.mask_key, {}).get("info") or {}).get("mask_provenance")
        if provenance is not None:
            self.mask_provenance = dict(provenance)

    @property
    def commands_joint_positions(self) -> bool:
        """Whether the policy reads and commands the same joint positions (``<motor>.pos`` names), the
        case the rollout safety steps are for; False where the names are unknown."""
        names = self.action_names
        return bool(names) and names == self.state_names and all(n.endswith(".pos") for n in names)

    def validate_features(self) -> None:
        """Check the dataset / environment features against what the policy needs."""
        features = self.input_features or {}
        if self.output_features is None or ACTION not in self.output_features:
            raise ValueError(f"The policy needs an '{ACTION}' output feature; the dataset has none.")
        if OBS_STATE not in features:
            raise ValueError(f"The policy needs '{OBS_STATE}' (robot joint state); the dataset has none.")
        needed = [self.depth_key]
        if self.uses_attention:
            needed.append(self.mask_key if self.mask_source == "observation" else self.rgb_key)
        for key in needed:
            if key not in features:
                hint = (
                    "Annotate masks with `attention-dp3-annotate` or train --policy.type=dp3."
                    if key == self.mask_key
                    else "Record the camera with use_depth=true, or set --policy.camera."
                )
                raise ValueError(f"The policy needs '{key}' but the dataset has {sorted(features)}. {hint}")
        if self.calibration is None:
            raise ValueError(
                "No camera calibration: pass --policy.calibration_file=<calibration JSON> "
                "(see calibration/README.md)."
            )
        calib = CameraCalibration.from_dict(self.calibration, source="in the policy config")
        for key, stream in [(self.depth_key, calib.depth)] + (
            [(needed[1], calib.color)] if self.uses_attention else []
        ):
            shape = tuple(features[key].shape)
            if shape[-2:] != (stream.height, stream.width):
                raise ValueError(
                    f"'{key}' is {shape[-1]}x{shape[-2]} but the calibration says "
                    f"{stream.width}x{stream.height}. "
                    "Use the calibration of the camera mode the dataset was recorded with."
                )

    @property
    def observation_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> AdamWConfig:
        return AdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def _save_pretrained(self, save_directory: Path) -> None:
        # Save the calibration's content, not the path of a file on the training machine.
        saved = replace(self, calibration_file=None) if self.calibration_file else self
        with open(save_directory / CONFIG_NAME, "w") as f:
            json.dump(draccus.encode(saved, PreTrainedConfig), f, indent=4)


@PreTrainedConfig.register_subclass("dp3")
@dataclass
class DP3Config(AttentionDP3Config):
    """Plain DP3 (Ze et al., 2024): the Attention-DP3 model without the attention branch or mask input.

    Trained as DP3 is, without augmentations; ``--policy.augmentation.enabled=true`` adds the depth noise
    (the field augmentations have no fields to act on).
    """

    fields: list[str] = field(default_factory=list)
    augmentation: FieldAugmentation = field(default_factory=lambda: FieldAugmentation(enabled=False))

    @property
    def uses_attention(self) -> bool:
        return False

    def _validate(self) -> None:
        if self.fields:
            raise ValueError(
                f"dp3 has no attention branch but fields={self.fields}; use --policy.type=attention_dp3."
            )
        super()._validate()

