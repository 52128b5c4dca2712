"""DP3 and Attention-DP3 policies.

``DP3Policy`` (a thin LeRobot policy: queues, ``select_action``, ``predict_action_chunk``, ``forward``,
EMA) sits over ``DP3Model`` (an ``nn.Module``: global conditioning, ``conditional_sample``,
``compute_loss``) built from DP3's components:

- ``PointNetEncoder``: per-point ``Linear-LayerNorm-ReLU`` x3, max-pool, ``Linear-LayerNorm`` (DP3).
- ``StateEncoder``: ``Linear-ReLU-Linear`` (DP3).
- LeRobot's ``DiffusionConditionalUnet1d`` (FiLM conditional U-Net 1D) with its own layers, and diffusers'
  DDIM scheduler.

``AttentionDP3Policy`` and ``AttentionDP3Model`` add the attention branch (paper 3.3): the U-Net is
conditioned on ``c = [z_pc, z_state, z_attn]`` for each of the ``n_obs_steps`` frames, ``z_attn`` from

- ``GatedFieldPooling`` (the default): each field gates the point encoder's per-point features; or
- ``TriFieldEncoder``: one PointNet-style encoder per field, fused by a linear layer (the paper's), or
  one shared encoder; or nothing (``early`` fusion: the point encoder reads the fields).

This module is what trains, saves and loads. Sampling goes through an inference copy of the U-Net
(bf16, CPU GEMM kernels, compiled) that :mod:`lerobot_attention_dp3.inference` derives from it.
"""

from __future__ import annotations

import copy
import logging
from collections import deque
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import torch
from diffusers.schedulers.scheduling_ddim import DDIMScheduler
from diffusers.training_utils import EMAModel
from huggingface_hub.constants import SAFETENSORS_SINGLE_FILE
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.policies.rtc.modeling_rtc import RTCProcessor
from lerobot.policies.utils import populate_queues
from lerobot.utils.constants import ACTION, OBS_STATE
from safetensors.torch import load_file, save_file
from torch import Tensor, nn

from .augmentation import augment_batch
from .chunk_schedule import chunk_schedule
from .configuration_attention_dp3 import AttentionDP3Config, DP3Config
from .inference import InferenceUnets
from .keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from .perception.calibration import CameraCalibration
from .perception.geometry import FIELD_CHANNELS
from .perception.segmentation import DEFAULT_DETECTOR, DEFAULT_SAM
from .settings import GATED_FIELD_ENCODERS
from .training import matmul_convolutions

logger = logging.getLogger(__name__)

# The live (trained) weights of a checkpoint kept with an EMA, next to model.safetensors (the EMA weights).
LIVE_WEIGHTS_FILE = "live_model.safetensors"


class CheckpointMismatchError(RuntimeError):
    """A checkpoint's weights do not match the policy built from its config."""


class PointNetEncoder(nn.Module):
    """DP3's point encoder: shared per-point MLP with LayerNorm, max-pool over points, projection.

    ``(B, N, C) -> (B, out_dim)``; with DP3's defaults ``C=3`` (normalised xyz), hidden (64, 128, 256),
    out 64 (about 59 k parameters).

    With ``pool_unique_rows`` the per-point MLP runs once per distinct input row of a sample instead of
    once per point (see :meth:`_pool_unique_rows`); the result is the same. That pays for inputs that
    repeat, such as the attention fields without xyz, and costs a sort for inputs that do not.
    """

    def __init__(
        self, in_channels: int, hidden_dims: list[int], out_dim: int, pool_unique_rows: bool = False
    ):
        super().__init__()
        self.pool_unique_rows = pool_unique_rows
        layers: list[nn.Module] = []
        width = in_channels
        for hidden in hidden_dims:
            layers += [nn.Linear(width, hidden), nn.LayerNorm(hidden), nn.ReLU()]
            width = hidden
        self.mlp = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(width, out_dim), nn.LayerNorm(out_dim))

    def forward(self, points: Tensor) -> Tensor:
        if self.pool_unique_rows:
            return self.head(self._pool_unique_rows(points))
        return self.pool(self.mlp(points))

    def pool(self, per_point: Tensor) -> Tensor:
        """``(B, N, hidden_dims[-1])`` per-point features -> ``(B, out_dim)``: max-pool, projection."""
        return self.head(per_point.max(dim=-2).values)

    def _pool_unique_rows(self, points: Tensor) -> Tensor:
        """``max_n mlp(points[b, n])`` for each sample ``b``, from the MLP of each distinct row only.

        ``(B, N, C) -> (B, hidden_dims[-1])``. The MLP sees each point alone, so a sample's max-pool
        depends only on the set of distinct rows in it. A scalar field takes few values on a cloud
        (targetness and backgroundness are 0 or 1; saliency has one value per mask-pixel distance on the
        target and 0 elsewhere), so the three field encoders' MLPs run on tens of rows per sample instead
        of N. Written by hand: no library pools a point MLP over unique inputs. Gradients equal the dense
        pass's except where two distinct rows tie on a channel, where ``amax`` shares the gradient
        between them; the MLP ends in ReLU, so such ties are zeros with zero gradient in practice.
        """
        b, n, c = points.shape
        # Lexicographic sort of each sample's rows (stable sorts, last column first); a row that differs
        # from the one before it starts a new distinct row. torch.unique(dim=0) does the same 80x slower.
        order = torch.arange(n, device=points.device).expand(b, n)
        for column in reversed(range(c)):
            order = order.gather(1, points[..., column].gather(1, order).argsort(dim=1, stable=True))
        rows = points.gather(1, order[..., None].expand(b, n, c))
        first = torch.ones(b, n, dtype=torch.bool, device=points.device)
        first[:, 1:] = (rows[:, 1:] != rows[:, :-1]).any(dim=-1)
        features = self.mlp(rows[first])
        owner = first.nonzero()[:, :1].expand_as(features)
        # The start values take no part in the result (include_self=False) but do in amax's backward,
        # which shares the gradient with start values equal to the max: -inf never is.
        start = features.new_full((b, features.shape[-1]), float("-inf"))
        return start.scatter_reduce(0, owner, features, reduce="amax", include_self=False)


class StateEncoder(nn.Module):
    """DP3's state MLP ``Linear(S, 64)-ReLU-Linear(64, 64)``: ``(B, S) -> (B, out_dim)``."""

    def __init__(self, state_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(state_dim, hidden_dim), nn.ReLU(), nn.Linear(hidden_dim, out_dim))

    def forward(self, state: Tensor) -> Tensor:
        return self.mlp(state)


class TriFieldEncoder(nn.Module):
    """The attention branch: per-point fields ``(B, N, k)`` (+ xyz ``(B, N, 3)``) -> ``z_attn (B, out_dim)``.

    ``late`` fusion (the paper's best): one :class:`PointNetEncoder` per field, their outputs
    concatenated and fused by ``Linear(k * d, out_dim)``. ``shared``: one encoder over the k stacked
    fields. With ``geometric=True`` (our extension) every encoder also sees the normalised xyz, so a
    pooled feature can say *where* the target is, not only whether it is visible.
    """

    def __init__(self, num_fields: int, fusion: str, geometric: bool, hidden_dims: list[int], out_dim: int):
        super().__init__()
        self.fusion = fusion
        self.geometric = geometric
        xyz = 3 if geometric else 0
        if fusion == "late":
            self.encoders = nn.ModuleList(
                PointNetEncoder(1 + xyz, hidden_dims, out_dim, pool_unique_rows=not geometric)
                for _ in range(num_fields)
            )
            self.fuse = nn.Linear(num_fields * out_dim, out_dim)
        else:
            self.encoders = nn.ModuleList(
                [PointNetEncoder(num_fields + xyz, hidden_dims, out_dim, pool_unique_rows=not geometric)]
            )
            self.fuse = nn.Identity()

    def forward(self, fields: Tensor, xyz: Tensor) -> Tensor:
        if self.fusion == "late":
            inputs = [fields[..., i : i + 1] for i in range(fields.shape[-1])]
        else:
            inputs = [fields]
        if self.geometric:
            inputs = [torch.cat([xyz, x], dim=-1) for x in inputs]
        return self.fuse(torch.cat([enc(x) for enc, x in zip(self.encoders, inputs, strict=True)], dim=-1))


class GatedFieldPooling(nn.Module):
    """The attention branch as field-gated pooling of the point encoder's per-point features (our
    ``gated`` field encoder): ``z_f = head_f(max_n f_n h_n)`` for each field ``f``, fused by
    ``Linear(k * d, out_dim)``.

    ``fields (B, N, k)`` in [0, 1] and the point encoder's per-point features ``h (B, N, C)`` (after its
    last ReLU, so ``h >= 0``) -> ``z_attn (B, out_dim)``. Targetness pools the features of the target's
    points only, backgroundness those of the rest, saliency weights the target's points by their depth
    inside the mask: each field says *which points* a feature describes, and the features, functions
    of the points' xyz, say *where* they are. The paper's field encoders pool functions of the field
    values alone and cannot say where the target is (see :class:`TriFieldEncoder`). An empty mask pools
    zeros for targetness and saliency: a state of its own that training with mask dropout teaches.
    It adds no per-point layer, so it costs a few element-wise passes over ``h``.
    """

    def __init__(self, num_fields: int, feature_dim: int, out_dim: int):
        super().__init__()
        self.heads = nn.ModuleList(
            nn.Sequential(nn.Linear(feature_dim, out_dim), nn.LayerNorm(out_dim)) for _ in range(num_fields)
        )
        self.fuse = nn.Linear(num_fields * out_dim, out_dim)

    def forward(self, fields: Tensor, features: Tensor) -> Tensor:
        pooled = self.gated_max(fields, features)
        return self.fuse(torch.cat([head(pooled[:, i]) for i, head in enumerate(self.heads)], dim=-1))

    @staticmethod
    def gated_max(fields: Tensor, features: Tensor) -> Tensor:
        """``max_n fields[b, n, i] * features[b, n, c]`` for each field ``i``: ``(B, N, k)``, ``(B, N, C)``
        -> ``(B, k, C)``.

        Finds the winning point of each field and channel without autograd, then recomputes only those
        ``k * C`` products with it. The value is bit-identical to ``amax`` of the ``(B, N, k, C)``
        products, and the backward pass is one scatter into ``features``' gradient instead of the
        products' and the max's backward over every point (BENCHMARKS.md, "Training speed"). The
        gradient is ``max``'s: where points tie on a channel one of them gets it; the features end in
        ReLU, so ties are zeros with zero gradient in practice.
        """
        b, n, c = features.shape
        with torch.no_grad():
            # (B, k, C) point index; max's indices cost half of argmax's on a CPU (torch 2.x)
            winner = (fields.unsqueeze(-1) * features.unsqueeze(-2)).max(dim=1).indices
        flat = winner * c + torch.arange(c, device=features.device)
        chosen = features.reshape(b, n * c).take_along_dim(flat.flatten(1), dim=1).view(b, -1, c)
        return chosen * fields.transpose(1, 2).take_along_dim(winner, dim=2)


class TargetAnchor(nn.Module):
    """Where the target is, as numbers: the targetness-weighted centroid and spread of the points'
    normalised xyz, encoded to ``(B, out_dim)`` (our ``anchored`` field encoder adds it to gated pooling).

    ``xyz (B, N, 3)`` normalised to [-1, 1] by the workspace box and ``targetness (B, N)`` in [0, 1] ->
    ``z_anchor (B, out_dim)``. Max-pooled point features say where the target is only as precisely as
    the pooled extremes of a few dozen sampled points allow; the centroid averages them, so the grasp
    point it gives moves less from frame to frame and with the distractors around the target. With less
    than one point's worth of targetness (a missed mask, or the target out of view) the inputs are
    ``present = 0`` and zeros, a state of its own that training with mask dropout teaches.
    """

    def __init__(self, out_dim: int):
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(7, out_dim), nn.ReLU(), nn.Linear(out_dim, out_dim), nn.LayerNorm(out_dim)
        )

    def forward(self, xyz: Tensor, targetness: Tensor) -> Tensor:
        return self.mlp(self.statistics(xyz, targetness))

    @staticmethod
    def statistics(xyz: Tensor, targetness: Tensor) -> Tensor:
        """``[present, centroid (3), spread (3)]`` ``(B, 7)``: ``present`` is 1 where the targetness sums
        to at least 1, the centroid and per-axis standard deviation are targetness-weighted (normalised
        units), and all seven are 0 where ``present`` is 0."""
        weight = targetness.unsqueeze(-1)  # (B, N, 1)
        total = weight.sum(dim=1)  # (B, 1)
        present = (total >= 1.0).to(xyz.dtype)
        total = total.clamp_min(1.0)
        centroid = (weight * xyz).sum(dim=1) / total
        spread = ((weight * (xyz - centroid.unsqueeze(1)) ** 2).sum(dim=1) / total).clamp_min(1e-12).sqrt()
        return torch.cat([present, centroid, spread], dim=-1) * present


def rtc_guidance_strength(alpha_bar: float, max_guidance_weight: float) -> float:
    """The share of the way, in [0, 1], that one DDIM step moves its x0 prediction toward the actions
    already committed to the arm (real-time chunking, Black et al. 2025, in x0 form).

    RTC guides a flow policy's velocity with ``v' = v - w (dx1/dx)^T [W (Y - x1)]``, where ``x1`` is the
    clean-action estimate, ``Y`` the committed prefix, ``W`` the prefix weights, and
    ``w = min(max_guidance_weight, ((1 - tau)^2 + tau^2) / (tau (1 - tau)))`` at flow time ``tau``
    (1 = clean). A flow step of the remaining time ``1 - tau`` thereby moves ``x1`` by
    ``(1 - tau) w (dx1/dx)^T W (Y - x1)``. A DDIM step from ``x_t = sqrt(a) x0 + sqrt(1 - a) eps`` is
    that flow step after the change of scale ``tau = sqrt(a) / (sqrt(a) + sqrt(1 - a))`` (equal
    signal-to-noise ratio), with ``x0`` in the place of ``x1``. We take the denoiser's Jacobian as the
    identity, which holds at low noise and saves a backward pass through the U-Net on every step (it
    would double the chunk time on a CPU), and cap the move at 1 so that at high noise, where the
    identity overstates how much ``x0`` follows ``x_t``, the prediction reaches the prefix and never
    overshoots it: ``x0' = x0 + min(1, (1 - tau) w) W (Y - x0)``. This returns ``min(1, (1 - tau) w)``.
    With DP3's schedule (10 DDIM steps of 100, squared cosine) the first five steps move all the way,
    the next four 0.83-0.90, and the last 0.25 with LeRobot's default ``max_guidance_weight=10`` (0.98
    with 100), where the model smooths the junction between the prefix and the new actions.

    ``alpha_bar``: the scheduler's cumulative product of ``1 - beta`` at the step, in (0, 1].
    """
    signal, noise = alpha_bar**0.5, max(1.0 - alpha_bar, 0.0) ** 0.5
    tau = signal / (signal + noise)
    if 0.0 < tau < 1.0:
        weight = min(max_guidance_weight, ((1 - tau) ** 2 + tau**2) / (tau * (1 - tau)))
    else:
        weight = max_guidance_weight
    return min(1.0, (1 - tau) * weight)


class DP3Model(nn.Module):
    """Observation encoders + conditional U-Net + DDIM: DP3's whole denoising model.

    Batch keys (after the preprocessor and the normalizer): ``observation.state`` ``(B, T, S)``
    normalised to [-1, 1]; ``observation.point_cloud`` ``(B, T, N, 3)`` metres in the robot base frame
    (normalised here by the workspace box to [-1, 1], as DP3 min-max normalises xyz); in training
    ``action`` ``(B, horizon, A)``. The U-Net is conditioned on ``[z_pc, z_state]`` per frame.
    """

    def __init__(self, config: DP3Config):
        super().__init__()
        self.config = config
        state_dim = config.robot_state_feature.shape[0]
        self.point_encoder = PointNetEncoder(
            3 + self._point_field_channels(config), config.pointnet_hidden_dims, config.encoder_output_dim
        )
        self.state_encoder = StateEncoder(state_dim, config.state_hidden_dim, config.state_output_dim)
        cond_per_step = config.encoder_output_dim + config.state_output_dim + self._build_attention(config)
        self.global_cond_dim = cond_per_step * config.n_obs_steps
        self.unet = DiffusionConditionalUnet1d(config, global_cond_dim=self.global_cond_dim)
        self.noise_scheduler = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_start=config.beta_start,
            beta_end=config.beta_end,
            beta_schedule=config.beta_schedule,
            clip_sample=config.clip_sample,
            clip_sample_range=config.clip_sample_range,
            set_alpha_to_one=True,
            steps_offset=0,
            prediction_type=config.prediction_type,
        )
        # The crop box doubles as the point-cloud normaliser. Persistent buffers: a checkpoint keeps
        # the box it was trained with even when a user crops differently at rollout.
        self.register_buffer("workspace_min", torch.tensor(config.workspace_min, dtype=torch.float32))
        self.register_buffer("workspace_max", torch.tensor(config.workspace_max, dtype=torch.float32))
        # Number of EMA updates behind these weights: saved with them, so a resumed run continues the
        # EMA warm-up schedule instead of restarting it.
        self.register_buffer("ema_updates", torch.zeros((), dtype=torch.long))

    def _point_field_channels(self, config: DP3Config) -> int:
        """Field channels the point encoder reads beside xyz (none in DP3)."""
        return 0

    def _build_attention(self, config: DP3Config) -> int:
        """Build the modules that encode more than the cloud and the state, built between the state
        encoder and the U-Net (none in DP3); returns the width they add to each frame's conditioning."""
        return 0

    def _encode_cloud(self, xyz: Tensor, batch: dict[str, Tensor]) -> tuple[Tensor, list[Tensor]]:
        """``z_pc`` ``(B*T, encoder_output_dim)`` of the normalised cloud ``xyz`` ``(B*T, N, 3)``, and the
        features that follow ``z_state`` in the conditioning (none in DP3)."""
        return self.point_encoder(xyz), []

    def _prepare_global_conditioning(self, batch: dict[str, Tensor]) -> Tensor:
        """``(B, n_obs_steps * cond_per_step)`` from the last ``n_obs_steps`` observation frames."""
        state = batch[OBS_STATE][:, : self.config.n_obs_steps]
        points = batch[OBS_POINT_CLOUD][:, : self.config.n_obs_steps]
        b, t = state.shape[:2]
        xyz = 2 * (points - self.workspace_min) / (self.workspace_max - self.workspace_min) - 1
        z_pc, after_state = self._encode_cloud(xyz.flatten(0, 1), batch)
        features = [z_pc, self.state_encoder(state.flatten(0, 1)), *after_state]
        return torch.cat(features, dim=-1).reshape(b, t, -1).flatten(1)

    def _sampling_scheduler(self) -> DDIMScheduler:
        """A copy of the noise scheduler set to ``num_inference_steps`` (the shared one stays as it is)."""
        scheduler = copy.copy(self.noise_scheduler)
        scheduler.set_timesteps(self.config.num_inference_steps)
        return scheduler

    def sampling_timesteps(self) -> list[int]:
        """The DDIM timesteps of one sampling run, in calling order (``num_inference_steps`` of them)."""
        return [int(t) for t in self._sampling_scheduler().timesteps]

    def conditional_sample(
        self,
        batch_size: int,
        global_cond: Tensor,
        noise: Tensor | None = None,
        unet: nn.Module | None = None,
        prefix: Tensor | None = None,
        prefix_weights: Tensor | None = None,
        max_guidance_weight: float = 10.0,
    ) -> Tensor:
        """DDIM sampling of a normalised action trajectory ``(B, horizon, A)``, in ``unet``'s dtype.

        ``unet`` defaults to ``self.unet``; the policy passes its inference copy (see
        :mod:`lerobot_attention_dp3.inference`), called as the U-Net is.

        With ``prefix`` ``(B, horizon, A)`` (normalised actions) and ``prefix_weights`` ``(horizon,)`` in
        [0, 1], every step pulls its x0 prediction toward ``prefix`` where the weight is positive:
        real-time chunking's guidance in x0 form (:func:`rtc_guidance_strength`). Without them the
        sampling is exactly the unguided one.
        """
        unet = self.unet if unet is None else unet
        global_cond = global_cond.to(next(unet.parameters()).dtype)
        shape = (batch_size, self.config.horizon, self.config.action_feature.shape[0])
        sample = (
            torch.randn(shape, device=global_cond.device, dtype=global_cond.dtype)
            if noise is None
            else noise.to(device=global_cond.device, dtype=global_cond.dtype)
        )
        scheduler = self._sampling_scheduler()
        for t in scheduler.timesteps:
            timestep = torch.full((batch_size,), int(t), dtype=torch.long, device=sample.device)
            model_output = unet(sample, timestep, global_cond=global_cond)
            if prefix is not None:
                alpha_bar = float(scheduler.alphas_cumprod[int(t)])
                pull = rtc_guidance_strength(alpha_bar, max_guidance_weight) * prefix_weights
                model_output = self._pull_x0(model_output, sample, alpha_bar, prefix, pull)
            sample = scheduler.step(model_output, t, sample).prev_sample
        return sample

    def _pull_x0(self, model_output: Tensor, sample: Tensor, alpha_bar: float, prefix: Tensor,
                 pull: Tensor) -> Tensor:
        """The model output whose x0 prediction moved by ``pull`` ``(horizon,)`` of the way to ``prefix``.

        ``x0' = x0 + pull * (prefix - x0)``; for an epsilon model the same x0 change as an epsilon
        (``x_t = sqrt(a) x0 + sqrt(1 - a) eps`` held fixed)."""
        pull = pull.to(device=model_output.device, dtype=model_output.dtype)[None, :, None]
        prefix = prefix.to(device=model_output.device, dtype=model_output.dtype)
        if self.config.prediction_type == "sample":
            return model_output + pull * (prefix - model_output)
        x0 = (sample - (1 - alpha_bar) ** 0.5 * model_output) / alpha_bar**0.5
        return model_output - (alpha_bar / (1 - alpha_bar)) ** 0.5 * pull * (prefix - x0)

    def generate_actions(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        unet: nn.Module | None = None,
        n_actions: int | None = None,
        **guidance,
    ) -> Tensor:
        """The executed part of a sampled chunk: ``(B, n_actions, A)`` float32 (``n_action_steps`` by
        default), from index ``n_obs_steps - 1``; sampled with ``unet`` and ``guidance`` (``prefix``,
        ``prefix_weights``, ``max_guidance_weight``; see :meth:`conditional_sample`)."""
        global_cond = self._prepare_global_conditioning(batch)
        trajectory = self.conditional_sample(
            global_cond.shape[0], global_cond, noise=noise, unet=unet, **guidance
        )
        start = self.config.n_obs_steps - 1
        n_actions = self.config.n_action_steps if n_actions is None else n_actions
        return trajectory[:, start : start + n_actions].float()

    def compute_loss(self, batch: dict[str, Tensor]) -> Tensor:
        """DP3's objective: MSE of the x0 (or epsilon) prediction over the whole horizon.

        With ``do_mask_loss_for_padding`` the mean runs over the steps where ``batch["action_is_pad"]``
        ``(B, horizon)`` is false only: the copies LeRobot pads past an episode's ends add nothing.
        """
        global_cond = self._prepare_global_conditioning(batch)
        trajectory = batch[ACTION]
        noise = torch.randn_like(trajectory)
        timesteps = torch.randint(
            0,
            self.noise_scheduler.config.num_train_timesteps,
            (trajectory.shape[0],),
            device=trajectory.device,
        )
        noisy = self.noise_scheduler.add_noise(trajectory, noise, timesteps)
        with matmul_convolutions(self.unet, noisy):
            prediction = self.unet(noisy, timesteps, global_cond=global_cond)
        target = trajectory if self.config.prediction_type == "sample" else noise
        if not self.config.do_mask_loss_for_padding:
            return nn.functional.mse_loss(prediction, target)
        if "action_is_pad" not in batch:
            raise KeyError(
                "do_mask_loss_for_padding=true needs 'action_is_pad' (B, horizon) in the batch, which "
                "LeRobotDataset adds for delta timestamps. Pass it, or set "
                "--policy.do_mask_loss_for_padding=false."
            )
        valid = (~batch["action_is_pad"]).unsqueeze(-1).to(prediction.dtype)  # (B, horizon, 1)
        squared = nn.functional.mse_loss(prediction, target, reduction="none") * valid
        return squared.sum() / (valid.sum() * prediction.shape[-1]).clamp_min(1)


class AttentionDP3Model(DP3Model):
    """DP3's model with the attention branch: the U-Net is conditioned on ``[z_pc, z_state, z_attn]`` per
    frame, ``z_attn`` encoded from ``observation.attention_fields`` ``(B, T, N, 3)`` (paper 3.3-3.4):
    gated pooling of the point encoder's features (``gated``; ``anchored`` adds the target's centroid,
    :class:`TargetAnchor`, ``[z_pc, z_state, z_attn, z_anchor]``), one encoder per field or one shared
    (``scalar``, ``geometric``), or the fields read by the point encoder itself (``early`` fusion)."""

    def _point_field_channels(self, config: AttentionDP3Config) -> int:
        return len(config.fields) if config.fusion == "early" else 0

    def _build_attention(self, config: AttentionDP3Config) -> int:
        self.field_channels = [FIELD_CHANNELS[f] for f in config.fields]
        self.target_anchor = None
        if config.field_encoder in GATED_FIELD_ENCODERS:
            self.field_encoder = GatedFieldPooling(
                len(self.field_channels), config.pointnet_hidden_dims[-1], config.field_feature_dim
            )
            if config.field_encoder == "anchored":
                self.target_anchor = TargetAnchor(config.field_feature_dim)
                return 2 * config.field_feature_dim
        elif config.fusion != "early":
            self.field_encoder = TriFieldEncoder(
                len(self.field_channels),
                config.fusion,
                config.field_encoder == "geometric",
                config.field_hidden_dims,
                config.field_feature_dim,
            )
        else:
            self.field_encoder = None
            return 0
        return config.field_feature_dim

    def _encode_cloud(self, xyz: Tensor, batch: dict[str, Tensor]) -> tuple[Tensor, list[Tensor]]:
        all_fields = batch[OBS_ATTENTION_FIELDS][:, : self.config.n_obs_steps].flatten(0, 1)
        fields = all_fields[..., self.field_channels]
        if isinstance(self.field_encoder, GatedFieldPooling):
            per_point = self.point_encoder.mlp(xyz)
            attention = [self.field_encoder(fields, per_point)]
            if self.target_anchor is not None:
                attention.append(self.target_anchor(xyz, all_fields[..., FIELD_CHANNELS["T"]]))
            return self.point_encoder.pool(per_point), attention
        if self.field_encoder is None:  # early fusion
            return self.point_encoder(torch.cat([xyz, fields], dim=-1)), []
        return self.point_encoder(xyz), [self.field_encoder(fields, xyz)]


def _check_finite(batch: dict[str, Tensor], keys: list[str]) -> None:
    for key in keys:
        if key in batch and not torch.isfinite(batch[key]).all():
            raise ValueError(
                f"'{key}' contains NaN or inf. Check the robot's readings (a disconnected motor or camera) "
                "or the dataset; the policy will not act on non-finite input."
            )


class DP3Policy(PreTrainedPolicy):
    """DP3 (Ze et al., 2024) as a LeRobot policy: point cloud + state, no attention branch."""

    config_class = DP3Config
    name = "dp3"
    model_class = DP3Model

    def __init__(self, config: DP3Config, dataset_stats=None, **kwargs):
        super().__init__(config)
        if config.type != self.name:
            raise TypeError(
                f"{type(self).__name__} got a '{config.type}' config. Load a '{config.type}' checkpoint with "
                f"its own class (DP3Policy for dp3, AttentionDP3Policy for attention_dp3)."
            )
        config.validate_features()
        self.model = self.model_class(config)
        # EMA of the weights (DP3: power 0.75, max 0.9999). The EMA copy is what inference uses and what
        # model.safetensors holds; diffusers' EMAModel (given no parameters of its own) supplies the decay.
        # The first update has decay 0 (EMA = weights), so the copy is made then: a policy loaded for
        # inference holds one copy of the weights. A training checkpoint also holds the live weights
        # (live_model.safetensors), which get_optim_params restores when training resumes.
        self.ema_model: DP3Model | None = None
        self._ema_schedule = EMAModel(
            [], decay=config.ema_max_decay, use_ema_warmup=True, power=config.ema_power
        )
        # The U-Net copy that samples (CPU kernels, bf16, compiled), derived from the weights and cached
        # out of the module tree and the state dict.
        self._inference_unets = InferenceUnets(config)
        # A training checkpoint's live weights, restored by get_optim_params (see _load_as_safetensor).
        self._pending_live_weights: Path | None = None
        # The depth camera's origin in the robot base frame (metres): the rays along which the depth-noise
        # augmentation moves points.
        calibration = CameraCalibration.from_dict(config.calibration, source="in the policy config")
        self._depth_camera_origin = torch.as_tensor(calibration.T_base_depth[:3, 3], dtype=torch.float32)
        self.reset()

    @property
    def _observation_keys(self) -> list[str]:
        """The preprocessed observation keys the model reads."""
        return [OBS_STATE, OBS_POINT_CLOUD]

    def get_optim_params(self) -> dict:
        """The live weights the optimizer trains (``lerobot-train`` calls this once, before the first step).

        A policy loaded from a training checkpoint holds only the EMA weights until here; this is where
        the checkpoint's live weights (``live_model.safetensors``) replace them in ``policy.model`` and the
        EMA weights move to ``policy.ema_model``, so a policy loaded for inference keeps one set.
        """
        pending, self._pending_live_weights = self._pending_live_weights, None
        if pending is not None:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
            self.model.load_state_dict(self._read_weights(self, str(pending)), strict=True)
        return self.model.parameters()

    def reset(self):
        """Clear the observation and action queues (call at every episode start)."""
        self._queues = {key: deque(maxlen=self.config.n_obs_steps) for key in self._observation_keys}
        self._queues[ACTION] = deque(maxlen=self.config.n_action_steps)
        self._warned_rtc_frames = False
        self._held = False
        chunk_schedule(self.config.camera).reset()

    def _inference_model(self) -> DP3Model:
        return self.ema_model if self.ema_model is not None else self.model

    def _unet_for_inference(self, model: DP3Model, batch_size: int) -> nn.Module:
        """The U-Net that samples a batch of ``batch_size`` (see
        :class:`~lerobot_attention_dp3.inference.InferenceUnets`)."""
        return self._inference_unets.get(
            model.unet, model.sampling_timesteps(), batch_size, model.global_cond_dim
        )

    @classmethod
    def supports_rtc(cls) -> bool:
        """LeRobot's real-time chunking engine (``lerobot-rollout --inference.type=rtc``) may drive this
        policy through :meth:`predict_action_chunk`."""
        return True

    # `lerobot-rollout --use_torch_compile=true` sets `compile_model` and also wraps this method in
    # torch.compile. The compile that pays is the frozen U-Net's (`inference.copies.compile_for_inference`);
    # tracing this method would only add graph breaks (the finiteness checks, the weight-keyed copy) and a
    # second, longer compile, so the wrapper runs it as it is.
    @torch.compiler.disable
    @torch.no_grad()
    def predict_action_chunk(
        self,
        batch: dict[str, Tensor],
        noise: Tensor | None = None,
        inference_delay: int | None = None,
        prev_chunk_left_over: Tensor | None = None,
    ) -> Tensor:
        """``(B, n_action_steps, A)`` normalised actions from stacked observations ``(B, n_obs_steps, ...)``.

        Online (queues filled by ``select_action``) the queues are stacked; offline (a direct call with a
        preprocessed batch) a key without the time axis is repeated over ``n_obs_steps`` frames.

        Real-time chunking (LeRobot's RTC engine passes ``inference_delay``): the engine preprocesses
        only the latest observation and replaces its action queue with each new chunk, so the batch is
        used as it is (offline), and the chunk is the whole rest of the trajectory,
        ``(B, horizon - n_obs_steps + 1, A)``, its first action at the observation's tick.
        ``prev_chunk_left_over`` ``(T, A)`` or ``(B, T, A)`` (normalised) are the previous chunk's actions
        not yet executed at that tick, which the arm goes on executing while this chunk is sampled: the
        sampler keeps the new chunk's first ``inference_delay`` actions on them and blends toward them
        up to ``rtc_config.execution_horizon`` with its ``prefix_attention_schedule``
        (:func:`rtc_guidance_strength`). Trailing all-zero rows are the engine's padding and are not
        followed. Without a leftover the sampling is the unguided one. The engine's leftover is this
        policy's own actions, before the postprocessor: when the safety steps held the arm through the
        previous chunk (its observation failed, :class:`~.chunk_schedule.ChunkSchedule` ``holding``), the
        arm never executed them, so the chunk after a held one is sampled unguided, from the current
        observation.
        """
        rtc = inference_delay is not None or prev_chunk_left_over is not None
        if not rtc and any(len(self._queues[k]) for k in self._observation_keys):
            batch = {k: torch.stack(list(self._queues[k]), dim=1) for k in self._observation_keys}
        else:
            batch = {k: self._with_time_axis(k, batch[k]) for k in self._observation_keys}
        _check_finite(batch, self._observation_keys)
        model = self._inference_model()
        batch_size = batch[OBS_STATE].shape[0]
        unet = self._unet_for_inference(model, batch_size)
        if rtc:
            if self.config.n_obs_steps > 1 and not self._warned_rtc_frames:
                logger.warning(
                    "Real-time chunking gives the policy one observation per chunk, so its %d observation "
                    "frames are copies of the latest one (they were consecutive control ticks in "
                    "training). A checkpoint trained with --policy.n_obs_steps=1 has no such gap.",
                    self.config.n_obs_steps,
                )
                self._warned_rtc_frames = True
            chunk = self.config.horizon - self.config.n_obs_steps + 1
            schedule = chunk_schedule(self.config.camera)
            if self._held and prev_chunk_left_over is not None:
                logger.info("Real-time chunking: the arm held through the last chunk, so this one does not "
                            "follow that chunk's leftover actions.")
                prev_chunk_left_over = None
            self._held = schedule.holding  # this chunk's observation: the safety steps hold it if True
            guidance = self._rtc_guidance(prev_chunk_left_over, inference_delay or 0, batch_size, chunk)
            actions = model.generate_actions(batch, noise=noise, unet=unet, n_actions=chunk, **guidance)
            schedule.next_read, schedule.ticks_per_call = True, max(1, inference_delay or 0)
        else:
            actions = model.generate_actions(batch, noise=noise, unet=unet)
        if not torch.isfinite(actions).all():
            raise FloatingPointError("The policy produced a non-finite action; refusing to return it.")
        return actions

    def _rtc_guidance(self, left_over: Tensor | None, delay: int, batch_size: int, chunk: int) -> dict:
        """``conditional_sample``'s guidance arguments from the RTC engine's leftover actions, or none.

        ``left_over`` ``(T, A)`` or ``(B, T, A)`` -> ``prefix`` ``(B, horizon, A)`` and ``prefix_weights``
        ``(horizon,)``, zero outside the chunk's first ``min(T', execution_horizon)`` steps, where ``T'``
        leaves out the trailing all-zero rows the engine pads with.
        """
        if left_over is None:
            return {}
        action_dim = self.config.action_feature.shape[0]
        left_over = torch.as_tensor(left_over)
        if left_over.ndim == 2:
            left_over = left_over.unsqueeze(0).expand(batch_size, -1, -1)
        if left_over.ndim != 3 or left_over.shape[0] != batch_size or left_over.shape[-1] != action_dim:
            raise ValueError(
                f"prev_chunk_left_over has shape {tuple(left_over.shape)}; real-time chunking needs the "
                f"previous chunk's unexecuted normalised actions as (T, {action_dim}) or "
                f"({batch_size}, T, {action_dim})."
            )
        if not torch.isfinite(left_over).all():
            raise ValueError("prev_chunk_left_over holds non-finite actions; restart the rollout's queue.")
        if delay < 0:
            raise ValueError(f"inference_delay={delay}: give the control ticks the inference takes (>= 0).")
        real = left_over.abs().amax(dim=(0, 2)) > 0  # (T,) rows that are not padding
        steps = min(int(real.nonzero().max()) + 1 if bool(real.any()) else 0, chunk)
        if steps == 0:
            return {}
        rtc_config = self.config.rtc_config or RTCConfig()
        horizon = min(rtc_config.execution_horizon, steps)
        weights = RTCProcessor(rtc_config).get_prefix_weights(min(delay, steps), horizon, chunk)
        start = self.config.n_obs_steps - 1
        prefix_weights = torch.zeros(self.config.horizon)
        prefix_weights[start : start + chunk] = weights
        prefix = torch.zeros(batch_size, self.config.horizon, action_dim, device=left_over.device)
        prefix[:, start : start + steps] = left_over[:, :steps].float()
        return {
            "prefix": prefix,
            "prefix_weights": prefix_weights,
            "max_guidance_weight": rtc_config.max_guidance_weight,
        }

    def _with_time_axis(self, key: str, value: Tensor) -> Tensor:
        frame_ndim = 1 if key == OBS_STATE else 2
        if value.ndim == frame_ndim + 1:
            return value.unsqueeze(1).expand(-1, self.config.n_obs_steps, *value.shape[1:])
        return value

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], noise: Tensor | None = None) -> Tensor:
        """One action ``(B, A)``; a new chunk is sampled every ``n_action_steps`` calls."""
        batch = {k: v for k, v in batch.items() if k != ACTION}
        for key in self._observation_keys:
            if key not in batch:
                raise KeyError(
                    f"select_action needs '{key}'; run the policy's preprocessor on the observation first "
                    "(make_pre_post_processors(config, pretrained_path=...))."
                )
        _check_finite(batch, self._observation_keys)
        self._queues = populate_queues(self._queues, batch)
        schedule = chunk_schedule(self.config.camera)
        if self._held and not schedule.holding:
            self._queues[ACTION].clear()  # the hold is over: plan again from this tick (ChunkSchedule)
        self._held = schedule.holding
        if len(self._queues[ACTION]) == 0:
            self._queues[ACTION].extend(self.predict_action_chunk(batch, noise=noise).transpose(0, 1))
        action = self._queues[ACTION].popleft()
        # The next tick's observation is read if the chunk after this one starts within n_obs_steps ticks.
        schedule.next_read, schedule.ticks_per_call = len(self._queues[ACTION]) < self.config.n_obs_steps, 1
        return action

    def forward(self, batch: dict[str, Tensor]) -> tuple[Tensor, dict | None]:
        _check_finite(batch, [*self._observation_keys, ACTION])
        if self.training:
            batch = self._augment(batch)
        loss = self.model.compute_loss(batch)
        return loss, {"loss": loss.item()}

    def _augment(self, batch: dict[str, Tensor]) -> dict[str, Tensor]:
        """The training batch with the config's augmentations (:func:`~lerobot_attention_dp3.augmentation.
        augment_batch`) applied to its cloud and fields; the batch itself when none is on."""
        points, fields = augment_batch(
            batch[OBS_POINT_CLOUD], batch.get(OBS_ATTENTION_FIELDS), self.config.augmentation,
            self._depth_camera_origin,
        )
        if points is batch[OBS_POINT_CLOUD] and fields is batch.get(OBS_ATTENTION_FIELDS):
            return batch
        augmented = {**batch, OBS_POINT_CLOUD: points}
        if fields is not None:
            augmented[OBS_ATTENTION_FIELDS] = fields
        return augmented

    def update(self) -> None:
        """Called by ``lerobot-train`` after each optimizer step: advance the EMA weights."""
        if not self.config.use_ema:
            return
        self.model.ema_updates += 1
        decay = self._ema_schedule.get_decay(int(self.model.ema_updates))
        if self.ema_model is None:
            self.ema_model = copy.deepcopy(self.model).requires_grad_(False)
        with torch.no_grad():
            ema, live = list(self.ema_model.parameters()), list(self.model.parameters())
            torch._foreach_lerp_(ema, live, 1.0 - decay)
            self.ema_model.ema_updates.copy_(self.model.ema_updates)
        self._inference_unets.clear()  # stale now: free it rather than wait for the next inference call

    def _apply(self, fn, *args, **kwargs):
        # A device or dtype move makes the derived inference weights stale: free them.
        if hasattr(self, "_inference_unets"):
            self._inference_unets.clear()
        return super()._apply(fn, *args, **kwargs)

    def _save_pretrained(self, save_directory: Path, state_dict: dict[str, Tensor] | None = None) -> None:
        """Write the config and the weights, both sets under the ``model.`` prefix.

        ``model.safetensors`` holds the EMA weights (the live ones while no EMA exists): what rollout,
        evaluation and the Hub load, in the format of every earlier checkpoint. While an EMA is kept,
        ``live_model.safetensors`` holds the live weights the optimizer trains, so that
        ``lerobot-train --resume`` continues from them rather than from the EMA.
        """
        self.config._save_pretrained(save_directory)
        source = state_dict if state_dict is not None else self.state_dict()

        def save(prefix: str, file_name: str) -> None:
            weights = {
                "model." + k[len(prefix) :]: v.detach().contiguous().cpu()
                for k, v in source.items()
                if k.startswith(prefix)
            }
            save_file(weights, str(save_directory / file_name), metadata={"format": "pt"})

        if self.ema_model is None:
            save("model.", SAFETENSORS_SINGLE_FILE)
            # A stale live set from an earlier save into this folder would replace these weights on loading.
            (save_directory / LIVE_WEIGHTS_FILE).unlink(missing_ok=True)
        else:
            save("ema_model.", SAFETENSORS_SINGLE_FILE)
            save("model.", LIVE_WEIGHTS_FILE)

    @classmethod
    def _load_as_safetensor(cls, model: DP3Policy, model_file: str, map_location: str, strict: bool):
        """Load a checkpoint's weights; any missing, extra or reshaped key is an error.

        ``policy.model`` gets the weights of ``model_file`` (the EMA weights of a training checkpoint), which
        inference uses. With ``live_model.safetensors`` next to it (a checkpoint written while training with
        EMA) and ``use_ema``, the live weights are restored when training starts (:meth:`get_optim_params`):
        a resumed run trains on from where it stopped, and rollout or evaluation hold one set of weights.
        """
        model.model.load_state_dict(cls._read_weights(model, model_file), strict=True)
        live_file = Path(model_file).with_name(LIVE_WEIGHTS_FILE)
        model._pending_live_weights = live_file if model.config.use_ema and live_file.is_file() else None
        model.to(map_location)
        return model

    @staticmethod
    def _read_weights(model: DP3Policy, weights_file: str) -> dict[str, Tensor]:
        """The ``model.*`` tensors of ``weights_file``, without the prefix, checked against
        ``model.model``."""
        try:
            weights = load_file(weights_file, device="cpu")
        except Exception as e:  # safetensors raises its own error types for truncated or corrupt files
            raise CheckpointMismatchError(
                f"{weights_file} cannot be read ({e}). The file is truncated or corrupt: download or copy "
                "the checkpoint again."
            ) from e
        expected = {"model." + k: v for k, v in model.model.state_dict().items()}
        missing = sorted(set(expected) - set(weights))
        unexpected = sorted(set(weights) - set(expected))
        wrong = sorted(
            k
            for k in set(expected) & set(weights)
            if expected[k].shape != weights[k].shape
            or expected[k].dtype.is_floating_point != weights[k].dtype.is_floating_point
        )
        if missing or unexpected or wrong:
            hint = "The checkpoint was trained with a different configuration."
            if any(k.startswith("model.field_encoder.") for k in missing) and not any(
                k.startswith("model.field_encoder.") for k in weights
            ):
                hint = "The checkpoint has no attention branch: it is a dp3 checkpoint; load it as dp3."
            elif any(k.startswith("model.field_encoder.") for k in unexpected):
                hint = "The checkpoint has an attention branch: load it as attention_dp3."
            raise CheckpointMismatchError(
                f"{weights_file} does not match a {model.name} policy built from its config: "
                f"{len(missing)} missing (e.g. {missing[:3]}), "
                f"{len(unexpected)} unexpected (e.g. {unexpected[:3]}), "
                f"{len(wrong)} with wrong shapes or dtypes (e.g. {wrong[:3]}). {hint}"
            )
        # The config owns the workspace box; the weights keep the box they were trained in (the model
        # normalises xyz by it), so a changed config would crop one box and normalise by another.
        for name in ("workspace_min", "workspace_max"):
            if not torch.allclose(weights[f"model.{name}"].float(), expected[f"model.{name}"].float()):
                raise CheckpointMismatchError(
                    f"config.json's {name} {expected[f'model.{name}'].tolist()} is not the box the weights "
                    f"of {weights_file} were trained in ({weights[f'model.{name}'].tolist()}): the crop must "
                    f"match training. Restore {name} in config.json, or retrain for the new box."
                )
        return {k[len("model.") :]: v for k, v in weights.items()}

    def generate_model_card(self, dataset_repo_id, model_type, license, tags, cfg=None, dataset_meta=None):
        """LeRobot's model card plus what a user must provide to run this checkpoint."""
        card = super().generate_model_card(
            dataset_repo_id, model_type, license, tags, cfg=cfg, dataset_meta=dataset_meta
        )
        card.text += "\n" + self.requirements_markdown(dataset_meta)
        return card

    def requirements_markdown(self, dataset_meta=None) -> str:
        """Markdown: camera keys, calibration, crop box and prompt this checkpoint expects."""
        c = self.config
        tasks = [str(t) for t in dataset_meta.tasks.index] if dataset_meta is not None else []
        lines = [
            "## Running this policy",
            "",
            f"This is a `{c.type}` policy of the LeRobot plugin `lerobot_policy_attention_dp3` "
            f"{_plugin_version()}, which is not on PyPI: install it from a clone of its repository "
            "(`pip install -e '.[seg,robot]'`), then `lerobot-rollout --policy.path=<this repo>` finds it.",
            "",
            f"- RGB-D camera `{c.camera}`: " + ", ".join(self._camera_streams_markdown()),
            "- `observation.state`: "
            f"{c.robot_state_feature.shape[0] if c.robot_state_feature else '?'} values; "
            f"`action`: {c.action_feature.shape[0] if c.action_feature else '?'} values",
            "- The camera calibration is stored in this checkpoint (config.json and "
            "policy_preprocessor.json); for another camera or an online segmenter run "
            "`attention-dp3-configure --checkpoint <this folder> --calibration-file <new.json> "
            "--mask-source grounded_sam2`.",
            f"- Workspace crop (robot base frame, metres): min {list(c.workspace_min)}, "
            f"max {list(c.workspace_max)}; {c.num_points} points",
            *self._mask_requirements_markdown(tasks),
        ]
        return "\n".join(lines) + "\n"

    def _camera_streams_markdown(self) -> list[str]:
        """The camera streams this checkpoint reads, for the model card."""
        depth = (self.config.calibration or {}).get("depth", {})
        return [
            f"`{self.config.depth_key}` (uint16 raw depth, {depth.get('width')}x{depth.get('height')} at "
            f"calibration time, unit {depth.get('unit_m')} m)"
        ]

    def _mask_requirements_markdown(self, tasks: list[str]) -> list[str]:
        """What the target mask needs at rollout, for the model card (nothing for DP3)."""
        return []


def _plugin_version() -> str:
    """The installed distribution's version (for the model card)."""
    try:
        return version("lerobot_policy_attention_dp3")
    except PackageNotFoundError:
        return "(not installed)"


class AttentionDP3Policy(DP3Policy):
    """Attention-DP3 (paper: DP3 + geometry-aligned tri-field attention), as a LeRobot policy."""

    config_class = AttentionDP3Config
    name = "attention_dp3"
    model_class = AttentionDP3Model

    @property
    def _observation_keys(self) -> list[str]:
        return [*super()._observation_keys, OBS_ATTENTION_FIELDS]

    def _camera_streams_markdown(self) -> list[str]:
        color = (self.config.calibration or {}).get("color", {})
        return [
            *super()._camera_streams_markdown(),
            f"`{self.config.rgb_key}` ({color.get('width')}x{color.get('height')})",
        ]

    def _mask_requirements_markdown(self, tasks: list[str]) -> list[str]:
        c = self.config
        lines = [
            f"- Target mask `{c.mask_key}` from a segmenter, prompted with the task"
            + (f" (trained on: {', '.join(repr(t) for t in tasks)})" if tasks else "")
            + f"; fields {c.fields}, {c.fusion} fusion, {c.field_encoder} field encoder",
            "- Field encoders: `scalar` is the paper's (max-pooled scalar fields, which cannot say where "
            "the target is, so under clutter it does no better than dp3); `gated`, the plugin's default, "
            "weighs the point features by the fields and wins under clutter (the plugin's BENCHMARKS.md)",
        ]
        if c.mask_source == "observation":
            lines.append(
                "- The masks come with the observation (the training masks were annotated): on an arm, "
                "configure a copy with an online segmenter first, `attention-dp3-configure --checkpoint "
                "<this repo> --output <folder> --mask-source grounded_sam2` (`--push-to-hub <repo>` "
                "uploads it); without one the rollout stops on its first tick, before the arm moves"
            )
        if c.mask_source in ("grounded_sam2", "observation"):
            lines.append(
                f"- Grounded SAM 2 loads its weights from the Hub cache: download them once with "
                f"`hf download {DEFAULT_DETECTOR}` and `hf download {DEFAULT_SAM}` (or the models named "
                "in `segmenter`)"
            )
        provenance = c.mask_provenance or {}
        if provenance.get("segmenter"):
            options = ", ".join(f"{k}={v}" for k, v in provenance["segmenter"].items() if k != "kind")
            prompt = provenance.get("prompt")
            lines.append(
                f"- Training masks made by `{provenance['segmenter'].get('kind')}` ({options}), prompt "
                + (f"{prompt!r}" if prompt is not None else "the task string")
                + "; `attention-dp3-configure --mask-source ...` defaults to the same at rollout"
            )
        return lines
