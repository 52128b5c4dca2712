"""Configurations of the ``dp3`` and ``attention_dp3`` policies.

``DP3Config`` holds what DP3 (Ze et al., 2024) has, with DP3's defaults; ``AttentionDP3Config`` adds the
target mask and the tri-field attention branch of Attention-DP3 (paper sections 3.3-3.4). The settings
the processor steps share (point cloud, mask, rollout safety) and the inference and cache settings are
groups of their own in :mod:`lerobot_attention_dp3.settings`, which the configs inherit: every field is
a flat LeRobot CLI flag, e.g. ``--policy.type=attention_dp3 --policy.calibration_file=cam.json
--policy.workspace_min=[0,-0.3,0]``.
"""

from __future__ import annotations

import json
import logging
from dataclasses import dataclass, field, fields, make_dataclass, replace
from pathlib import Path
from typing import Any

import draccus
from huggingface_hub.constants import CONFIG_NAME
from lerobot.configs import NormalizationMode, PreTrainedConfig
from lerobot.optim import DiffuserSchedulerConfig
from lerobot.utils.constants import ACTION, OBS_STATE

from .augmentation import FieldAugmentation
from .keys import camera_keys
from .perception.calibration import CameraCalibration, CameraIntrinsics
from .point_cloud_cache import prepare_training_datasets
from .settings import (
    FieldSettings,
    InferenceSettings,
    MaskSettings,
    PointCloudCacheSettings,
    PointCloudSettings,
    RolloutSafetySettings,
    group_values,
)
from .training import FusedAdamWConfig

logger = logging.getLogger(__name__)

UNET_PRESETS = {
    "dp3": (512, 1024, 2048),
    "simple": (128, 256, 384),
    "small": (64, 128, 256),
    "tiny": (16, 32, 64),
}


def _read_only_fields(name: str, *groups: type) -> type:
    """A dataclass holding the fields of ``groups`` as non-init fields, each None: draccus accepts them in a
    saved config, while the constructor and the CLI do not take them and nothing reads them."""
    return make_dataclass(
        name,
        [
            (f.name, f"{f.type} | None", field(default=None, init=False))
            for group in groups
            for f in fields(group)
        ],
        module=__name__,
    )


@dataclass
class _AttentionProvenance:
    """The dataset metadata only ``attention_dp3`` keeps (documented in :class:`AttentionDP3Config`)."""

    mask_provenance: dict | None = None


# Configs saved before dp3 became the base class carry the attention settings, switched off
# (``fields: []``): a dp3 config still reads them from such a file, then ignores them and saves none.
_SavedAttentionSettings = _read_only_fields(
    "_SavedAttentionSettings", MaskSettings, FieldSettings, _AttentionProvenance
)


@PreTrainedConfig.register_subclass("dp3")
@dataclass
class DP3Config(
    PointCloudSettings,
    RolloutSafetySettings,
    InferenceSettings,
    PointCloudCacheSettings,
    _SavedAttentionSettings,
    PreTrainedConfig,
):
    """DP3: a point-cloud encoder and a state encoder condition a FiLM U-Net that denoises actions.

    The groups it inherits document their own fields: :class:`~lerobot_attention_dp3.settings.
    PointCloudSettings` (camera, calibration, crop, sampling), :class:`~lerobot_attention_dp3.settings.
    RolloutSafetySettings`, :class:`~lerobot_attention_dp3.settings.InferenceSettings` and
    :class:`~lerobot_attention_dp3.settings.PointCloudCacheSettings`.

    Inputs / outputs:
        n_obs_steps: observation frames per prediction (default 2, DP3's).
        horizon: actions denoised per chunk (default 16).
        n_action_steps: actions executed per chunk (default 8).
        normalization_mapping: LeRobot's normaliser modes (default: state and action min-max to
            [-1, 1]; images untouched, the model normalises xyz by the workspace box).

    Encoders (DP3):
        pointnet_hidden_dims: widths of the point encoder's per-point ``Linear-LayerNorm-ReLU`` layers
            (default ``[64, 128, 256]``).
        encoder_output_dim: width of the point-cloud feature ``z_pc`` (default 64).
        state_hidden_dim, state_output_dim: the state MLP's hidden and output widths (default 64, 64).

    Conditional U-Net (LeRobot's ``DiffusionConditionalUnet1d`` reads these):
        unet_preset: ``dp3`` (512, 1024, 2048), ``simple``, ``small`` or ``tiny``; sets ``down_dims``
            by name (default none: ``down_dims`` as given).
        down_dims: channel widths of the U-Net's levels (default DP3's ``(512, 1024, 2048)``).
        kernel_size: temporal convolution kernel (default 5); n_groups: GroupNorm groups (default 8).
        diffusion_step_embed_dim: width of the timestep embedding (default 128).
        use_film_scale_modulation: FiLM with scale and bias, not bias only (default true).
        gradient_checkpointing: recompute the U-Net's activations in the backward pass (default false).

    Noise scheduler (DDIM, as DP3):
        num_train_timesteps: diffusion steps in training (default 100).
        num_inference_steps: DDIM steps per chunk at rollout (default 10).
        beta_schedule, beta_start, beta_end: the noise schedule (default ``squaredcos_cap_v2``,
            0.0001, 0.02).
        prediction_type: ``sample`` (default: the network predicts the clean actions x0, DP3's) or
            ``epsilon``.
        clip_sample, clip_sample_range: clip x0 to [-range, range] while sampling (default true, 1).

    Dataset metadata (``set_dataset_feature_metadata`` fills them in when LeRobot builds the policy):
        state_names, action_names: the dataset's names of the state and action values; they decide
            whether the rollout safety steps apply.

    Training augmentations (``augmentation``, a :class:`~lerobot_attention_dp3.augmentation.
    FieldAugmentation`): applied to every training batch after the preprocessor (so also to batches
    from the point-cloud cache), drawn from torch's RNG (deterministic per ``--seed``). ``dp3`` trains
    without any, as DP3 does; ``--policy.augmentation.enabled=true`` adds the depth noise.

    Training (DP3):
        optimizer_lr, optimizer_betas, optimizer_eps, optimizer_weight_decay: AdamW (default 1e-4,
            (0.95, 0.999), 1e-8, 1e-6), with torch's fused step (:class:`.training.FusedAdamWConfig`);
            optimizer_grad_clip_norm: gradient norm clip (default 10).
        scheduler_name, scheduler_warmup_steps: diffusers' learning-rate schedule (default cosine,
            500 warm-up steps).
        use_ema: sample with an exponential moving average of the weights (default true).
        ema_power, ema_max_decay: the EMA warm-up ``decay = 1 - (1 + step) ** -ema_power``, capped at
            ``ema_max_decay`` (default 0.75, 0.9999, DP3's).
        drop_n_last_frames: frames at the end of every episode that ``lerobot-train``'s sampler never
            draws. A sample's action window runs ``horizon - n_obs_steps + 1`` steps past its frame, and
            past the episode's end LeRobot pads it with copies of the last action (``action_is_pad``).
            The default, ``horizon - n_action_steps - n_obs_steps + 1`` (7 with the defaults, as DP3 and
            LeRobot's diffusion policy), pads a window at most ``n_action_steps - 1`` steps past the
            end, so the actions a chunk executes are all recorded ones; 0 draws every frame.
        do_mask_loss_for_padding: leave the padded action steps out of the loss (default false: DP3
            trains on them).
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

    # Encoders (DP3)
    pointnet_hidden_dims: list[int] = field(default_factory=lambda: [64, 128, 256])
    encoder_output_dim: int = 64
    state_hidden_dim: int = 64
    state_output_dim: int = 64

    # Conditional U-Net
    unet_preset: str | None = None
    down_dims: tuple[int, ...] = (512, 1024, 2048)
    kernel_size: int = 5
    n_groups: int = 8
    diffusion_step_embed_dim: int = 128
    use_film_scale_modulation: bool = True
    gradient_checkpointing: bool = False

    # Noise scheduler (DDIM)
    num_train_timesteps: int = 100
    num_inference_steps: int = 10
    beta_schedule: str = "squaredcos_cap_v2"
    beta_start: float = 0.0001
    beta_end: float = 0.02
    prediction_type: str = "sample"
    clip_sample: bool = True
    clip_sample_range: float = 1.0

    # Dataset metadata
    state_names: list[str] | None = None
    action_names: list[str] | None = None

    augmentation: FieldAugmentation = field(default_factory=lambda: FieldAugmentation(enabled=False))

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
        # This runs again on every from_pretrained: a checkpoint carries the calibration content and
        # saves no path (see _save_pretrained), so it loads on machines that never had the file.
        self.read_calibration("in the policy config")
        self._validate()

    @property
    def uses_attention(self) -> bool:
        """Whether the policy reads target masks and attention fields (``attention_dp3``)."""
        return False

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
        if self.prediction_type not in ("sample", "epsilon"):
            raise ValueError(f"prediction_type={self.prediction_type!r}: use 'sample' (DP3) or 'epsilon'.")
        if self.num_inference_steps > self.num_train_timesteps:
            raise ValueError("num_inference_steps cannot exceed num_train_timesteps.")
        self.check_point_cloud()
        self.check_safety()
        self.check_inference()

    @property
    def depth_key(self) -> str:
        return camera_keys(self.camera).depth

    def set_dataset_feature_metadata(self, features: dict[str, dict]) -> None:
        """Record the dataset's state and action names (LeRobot's ``make_policy`` calls this with
        ``dataset.meta.features``); they decide whether the rollout safety steps apply."""
        for key, attr in ((OBS_STATE, "state_names"), (ACTION, "action_names")):
            names = features.get(key, {}).get("names")
            if isinstance(names, dict):  # older LeRobot datasets: {"motors": [...]}
                names = next(iter(names.values()), None)
            if names is not None:
                setattr(self, attr, [str(n) for n in names])

    @property
    def commands_joint_positions(self) -> bool:
        """Whether the policy reads and commands the same joint positions (``<motor>.pos`` names), the
        case the rollout safety steps are for; False where the names are unknown."""
        names = self.action_names
        return bool(names) and names == self.state_names and all(n.endswith(".pos") for n in names)

    def observation_step_settings(self) -> dict[str, Any]:
        """The observation step's settings (this config is their one owner): the point-cloud group,
        masks on for ``attention_dp3``, the training frame cache and the fault bound at the control rate."""
        return {
            **group_values(self, PointCloudSettings),
            "use_mask": self.uses_attention,
            "cache_frames": self.point_cloud_cache_frames,
            "fault_reuse_s": self.fault_reuse_s,
            "fps": self.safety_fps,
        }

    def segmentation_step_settings(self) -> dict[str, Any]:
        """The segmentation step's settings: dp3's step has no segmenter and only watches the observation
        (it reads no mask); ``attention_dp3`` adds its mask group."""
        return {
            "camera": self.camera,
            "n_obs_steps": self.n_obs_steps,
            "n_action_steps": self.n_action_steps,
            "fault_reuse_s": self.fault_reuse_s,
            "fps": self.safety_fps,
        }

    def camera_streams(self, calibration: CameraCalibration) -> dict[str, CameraIntrinsics]:
        """The camera keys the policy reads, each with the calibrated stream it must match in size."""
        return {self.depth_key: calibration.depth}

    def _missing_key_hint(self, key: str) -> str:
        return "Record the camera with use_depth=true, or set --policy.camera."

    def validate_features(self) -> None:
        """Check the dataset / environment features against what the policy needs."""
        features = self.input_features or {}
        if self.output_features is None or ACTION not in self.output_features:
            raise ValueError(f"The policy needs an '{ACTION}' output feature; the dataset has none.")
        if OBS_STATE not in features:
            raise ValueError(f"The policy needs '{OBS_STATE}' (robot joint state); the dataset has none.")
        if self.calibration is None:
            raise ValueError(
                "No camera calibration: pass --policy.calibration_file=<calibration JSON> "
                "(see calibration/README.md)."
            )
        calibration = CameraCalibration.from_dict(self.calibration, source="in the policy config")
        streams = self.camera_streams(calibration)
        for key in streams:
            if key not in features:
                raise ValueError(
                    f"The policy needs '{key}' but the dataset has {sorted(features)}. "
                    f"{self._missing_key_hint(key)}"
                )
        for key, stream in streams.items():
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
        # lerobot-train reads this right before it creates the training dataset: the plugin's one point
        # of integration with LeRobot's training (see point_cloud_cache.prepare_training_datasets).
        prepare_training_datasets(self)
        return list(range(1 - self.n_obs_steps, 1 - self.n_obs_steps + self.horizon))

    @property
    def reward_delta_indices(self) -> None:
        return None

    def get_optimizer_preset(self) -> FusedAdamWConfig:
        return FusedAdamWConfig(
            lr=self.optimizer_lr,
            betas=self.optimizer_betas,
            eps=self.optimizer_eps,
            weight_decay=self.optimizer_weight_decay,
            grad_clip_norm=self.optimizer_grad_clip_norm,
        )

    def get_scheduler_preset(self) -> DiffuserSchedulerConfig:
        return DiffuserSchedulerConfig(name=self.scheduler_name, num_warmup_steps=self.scheduler_warmup_steps)

    def _save_pretrained(self, save_directory: Path) -> None:
        # Save the calibration's content, not the path of a file on the training machine, and none of the
        # settings read only from older files.
        saved = replace(self, calibration_file=None) if self.calibration_file else self
        encoded = draccus.encode(saved, PreTrainedConfig)
        for f in fields(self):
            if not f.init:
                encoded.pop(f.name, None)
        with open(save_directory / CONFIG_NAME, "w") as file:
            json.dump(encoded, file, indent=4)


@PreTrainedConfig.register_subclass("attention_dp3")
@dataclass
class AttentionDP3Config(MaskSettings, FieldSettings, _AttentionProvenance, DP3Config):
    """Attention-DP3: DP3 conditioned on ``[z_pc, z_state, z_attn]``, ``z_attn`` encoded from the
    tri-field (targetness, saliency, backgroundness) that the target mask lifts onto the points.

    Adds to :class:`DP3Config` the target mask (:class:`~lerobot_attention_dp3.settings.MaskSettings`)
    and the attention branch (:class:`~lerobot_attention_dp3.settings.FieldSettings`); its default field
    encoder (``gated``) is the one that measures best under clutter, and ``--policy.field_encoder=scalar``
    is the paper's exact model.

    Args:
        mask_provenance: how the dataset's training masks were made (``attention-dp3-annotate``'s record:
            segmenter settings, prompt, camera), filled in from the dataset; the default segmenter of
            ``attention-dp3-configure`` at rollout (default none).
        augmentation: on by default: mask dropout, boundary jitter and false-positive blobs on the
            fields, stereo depth noise on the points; ``--policy.augmentation.enabled=false`` trains
            without any.
    """

    augmentation: FieldAugmentation = field(default_factory=FieldAugmentation)

    @property
    def uses_attention(self) -> bool:
        return True

    def _validate(self) -> None:
        super()._validate()
        self.check_mask()
        self.check_fields()

    @property
    def mask_key(self) -> str:
        return camera_keys(self.camera).mask

    @property
    def rgb_key(self) -> str:
        return camera_keys(self.camera).rgb

    def set_dataset_feature_metadata(self, features: dict[str, dict]) -> None:
        """DP3's names, and the provenance of the dataset's masks (the default segmenter at rollout)."""
        super().set_dataset_feature_metadata(features)
        provenance = (features.get(self.mask_key, {}).get("info") or {}).get("mask_provenance")
        if provenance is not None:
            self.mask_provenance = dict(provenance)

    def segmentation_step_settings(self) -> dict[str, Any]:
        return {**super().segmentation_step_settings(), **group_values(self, MaskSettings)}

    def camera_streams(self, calibration: CameraCalibration) -> dict[str, CameraIntrinsics]:
        """Depth, and the mask (or, with a segmenter, the RGB image it segments) at the colour size."""
        image = self.mask_key if self.mask_source == "observation" else self.rgb_key
        return {**super().camera_streams(calibration), image: calibration.color}

    def _missing_key_hint(self, key: str) -> str:
        if key == self.mask_key:
            return "Annotate masks with `attention-dp3-annotate` or train --policy.type=dp3."
        return super()._missing_key_hint(key)
