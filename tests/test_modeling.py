"""The DP3 model and the attention branch: sizes, variants, action queue, EMA, checkpoints, bad input."""

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature

from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.augmentation import FieldAugmentation
from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.modeling_attention_dp3 import (
    CheckpointMismatchError,
    GatedFieldPooling,
    PointNetEncoder,
    TargetAnchor,
)
from lerobot_attention_dp3.tools.synthetic import make_calibration

STATE_DIM = ACTION_DIM = 6
N = 64


def config(cls=AttentionDP3Config, **kwargs):
    calib = make_calibration(160, 120)
    # float32 sampling whatever the CPU ("auto" is bf16 on one with bf16 units): the tests compare values
    # at float32 tolerances; test_inference.py tests "auto" itself.
    params = dict(calibration=calib.to_dict(), unet_preset="tiny", num_points=N, device="cpu",
                  inference_dtype="float32")
    params.update(kwargs)
    cfg = cls(**params)
    cfg.input_features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (STATE_DIM,)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, 120, 160)),
        "observation.images.front_depth": PolicyFeature(FeatureType.VISUAL, (1, 96, 128)),
        "observation.images.front_mask": PolicyFeature(FeatureType.VISUAL, (3, 120, 160)),
    }
    cfg.output_features = {"action": PolicyFeature(FeatureType.ACTION, (ACTION_DIM,))}
    return cfg


def batch(b=2, t=2, seed=0, horizon=16):
    g = torch.Generator().manual_seed(seed)
    fields = (torch.rand(b, t, N, 1, generator=g) > 0.8).float()
    return {
        "observation.state": torch.rand(b, t, STATE_DIM, generator=g) * 2 - 1,
        OBS_POINT_CLOUD: torch.rand(b, t, N, 3, generator=g) * 0.3,
        OBS_ATTENTION_FIELDS: torch.cat(
            [fields, fields * torch.rand(b, t, N, 1, generator=g), 1 - fields], -1
        ),
        "action": torch.rand(b, horizon, ACTION_DIM, generator=g) * 2 - 1,
    }


def params(module):
    return sum(p.numel() for p in module.parameters())


def test_pointnet_is_dp3_size():
    assert params(PointNetEncoder(3, [64, 128, 256], 64)) == 59072


@pytest.mark.parametrize("channels", [1, 3])
def test_pooling_over_unique_rows_equals_the_dense_pass(channels):
    """Scalar fields repeat values; pooling the MLP over each sample's distinct rows changes nothing."""
    g = torch.Generator().manual_seed(1)
    on_target = (torch.rand(4, 200, 1, generator=g) < 0.2).float()
    saliency = on_target * torch.randint(0, 6, (4, 200, 1), generator=g) / 5  # few distinct distances
    fields = torch.cat([on_target, saliency, 1 - on_target], -1)[..., 3 - channels :]
    fields[3] = 0.0  # a sample whose rows are all the same
    torch.manual_seed(0)
    encoder = PointNetEncoder(channels, [16, 32], 8)
    results = []
    for pool_unique_rows in (False, True):
        encoder.pool_unique_rows = pool_unique_rows
        encoder.zero_grad()
        out = encoder(fields)
        (out**2).sum().backward()
        results.append((out.detach(), [p.grad.clone() for p in encoder.parameters()]))
    (dense, dense_grads), (unique, unique_grads) = results
    assert unique.shape == (4, 8)
    torch.testing.assert_close(unique, dense, rtol=0, atol=1e-6)
    for a, b in zip(unique_grads, dense_grads, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_scalar_field_encoders_pool_unique_rows_and_geometric_ones_do_not():
    scalar = AttentionDP3Policy(config(use_ema=False, field_encoder="scalar")).model.field_encoder
    geometric = AttentionDP3Policy(config(use_ema=False, field_encoder="geometric")).model.field_encoder
    assert [e.pool_unique_rows for e in scalar.encoders] == [True, True, True]
    assert [e.pool_unique_rows for e in geometric.encoders] == [False, False, False]


def test_default_sizes_match_dp3_and_the_paper():
    dp3 = DP3Policy(config(DP3Config, unet_preset=None, use_ema=False))
    paper = AttentionDP3Policy(config(unet_preset=None, use_ema=False, field_encoder="scalar"))
    assert params(dp3.model) / 1e6 == pytest.approx(255.2, abs=0.1)  # DP3's 255.2 M
    assert (params(paper.model) - params(dp3.model)) / 1e6 == pytest.approx(3.83, abs=0.01)  # paper: +3.8 M
    assert params(paper.model.field_encoder) / 1e6 == pytest.approx(0.164, abs=0.01)
    # The default (gated) branch: the same wider FiLM inputs, per-field heads instead of encoders.
    default = AttentionDP3Policy(config(unet_preset=None, use_ema=False))
    assert default.config.field_encoder == "gated"
    assert (params(default.model) - params(dp3.model)) / 1e6 == pytest.approx(3.73, abs=0.01)


@pytest.mark.parametrize(
    "kwargs, point_in, cond",
    [
        (dict(fusion="late", field_encoder="scalar"), 3, 2 * 192),
        (dict(fusion="shared", field_encoder="scalar"), 3, 2 * 192),
        (dict(fusion="early", field_encoder="scalar"), 6, 2 * 128),
        (dict(fields=["T", "B"], fusion="early", field_encoder="scalar"), 5, 2 * 128),
        (dict(fields=["I"], field_encoder="geometric"), 3, 2 * 192),
        (dict(field_encoder="gated"), 3, 2 * 192),
        (dict(fields=["T"], field_encoder="gated"), 3, 2 * 192),
        (dict(field_encoder="anchored"), 3, 2 * 256),
        (dict(fields=["T"], field_encoder="anchored"), 3, 2 * 256),
    ],
)
def test_fusion_variants_train_and_sample(kwargs, point_in, cond):
    policy = AttentionDP3Policy(config(**kwargs))
    assert policy.model.point_encoder.mlp[0].in_features == point_in
    assert policy.model._prepare_global_conditioning(batch()).shape == (2, cond)
    loss, info = policy.forward(batch())
    loss.backward()
    assert torch.isfinite(loss) and info["loss"] == pytest.approx(loss.item())
    chunk = policy.predict_action_chunk(batch())
    assert chunk.shape == (2, 8, ACTION_DIM) and chunk.abs().max() <= 1.0  # clip_sample keeps [-1, 1]


def test_late_fusion_has_one_encoder_per_field():
    policy = AttentionDP3Policy(config(fields=["T", "I"], field_encoder="scalar"))
    assert len(policy.model.field_encoder.encoders) == 2
    assert policy.model.field_encoder.encoders[0].mlp[0].in_features == 1
    geometric = AttentionDP3Policy(config(field_encoder="geometric"))
    assert geometric.model.field_encoder.encoders[0].mlp[0].in_features == 4


def test_scalar_field_encoders_cannot_see_where_the_target_is():
    """With scalar fields and max-pooling, z_attn depends on the set of field values, not on which
    points carry them: moving the target's fields to other points leaves it unchanged. The geometric
    encoder (our extension) sees xyz and does change."""
    torch.manual_seed(0)
    fields, xyz = torch.rand(2, N, 3), torch.rand(2, N, 3) * 2 - 1
    moved = fields[:, torch.randperm(N)]
    for encoder_type, changes in (("scalar", False), ("geometric", True)):
        encoder = AttentionDP3Policy(config(field_encoder=encoder_type)).model.field_encoder
        same = torch.allclose(encoder(fields, xyz), encoder(moved, xyz), atol=1e-6)
        assert same != changes, encoder_type


def test_gated_pooling_pools_each_fields_points_of_the_point_features():
    """z_f = head_f(max_n f_n h_n): targetness pools the target's points, backgroundness the others,
    saliency weights the target's points; the heads and the fusion see exactly those pools."""
    encoder = GatedFieldPooling(3, feature_dim=2, out_dim=4)
    features = torch.tensor([[[1.0, 5.0], [2.0, 0.0], [4.0, 1.0], [0.5, 3.0]]])  # (1, 4 points, 2)
    on_target = torch.tensor([1.0, 0.0, 0.0, 1.0])
    saliency = torch.tensor([0.5, 0.0, 0.0, 1.0])
    fields = torch.stack([on_target, saliency, 1 - on_target], dim=-1)[None]
    expected_pools = [torch.tensor([1.0, 5.0]), torch.tensor([0.5, 3.0]), torch.tensor([4.0, 1.0])]
    heads = zip(encoder.heads, expected_pools, strict=True)
    expected = encoder.fuse(torch.cat([head(z[None]) for head, z in heads], -1))
    torch.testing.assert_close(encoder(fields, features), expected)
    # An empty mask pools zeros for targetness and saliency.
    empty = torch.tensor([0.0, 0.0, 1.0]).expand(1, 4, 3)
    zeros = torch.zeros(1, 2)
    expected = encoder.fuse(
        torch.cat([encoder.heads[0](zeros), encoder.heads[1](zeros), encoder.heads[2](features.amax(1))], -1)
    )
    torch.testing.assert_close(encoder(empty, features), expected)


def test_gated_max_matches_amax_of_the_products_and_sends_each_gradient_to_the_winning_point():
    """The gathered max equals amax over every point's product bit for bit, and its gradient reaches only
    the winning point of each field and channel, scaled by that point's field value."""
    features = torch.tensor([[[1.0, 5.0], [2.0, 0.0], [4.0, 1.0], [0.5, 3.0]]], requires_grad=True)
    fields = torch.tensor([[[1.0, 0.25, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 1.0, 0.0]]])
    pooled = GatedFieldPooling.gated_max(fields, features)
    expected = (fields.unsqueeze(-1) * features.unsqueeze(-2)).amax(dim=1)
    assert torch.equal(pooled, expected)
    assert torch.equal(pooled.detach(), torch.tensor([[[1.0, 5.0], [0.5, 3.0], [4.0, 1.0]]]))
    pooled.sum().backward()
    # Targetness: point 0 wins both channels (1 and 5); saliency: point 3 wins both (0.5 against
    # 0.25 * 1, 3 against 0.25 * 5); backgroundness: point 2 wins both (4 and 1).
    expected_grad = torch.tensor([[[1.0, 1.0], [0.0, 0.0], [1.0, 1.0], [1.0, 1.0]]])
    torch.testing.assert_close(features.grad, expected_grad)
    random_features = torch.rand(3, 64, 16, generator=torch.Generator().manual_seed(0)).requires_grad_()
    random_fields = torch.rand(3, 64, 3, generator=torch.Generator().manual_seed(1))
    reference = random_features.detach().clone().requires_grad_()
    (GatedFieldPooling.gated_max(random_fields, random_features) ** 2).sum().backward()
    ((random_fields.unsqueeze(-1) * reference.unsqueeze(-2)).amax(dim=1) ** 2).sum().backward()
    torch.testing.assert_close(random_features.grad, reference.grad)


def test_gated_branch_sees_where_the_target_is_and_reuses_the_point_encoder():
    """Moving the target's fields to other points changes the gated branch's output (the pooled features
    are functions of xyz), and the branch adds no per-point layer: only per-field heads and the fusion."""
    policy = AttentionDP3Policy(config(field_encoder="gated", n_obs_steps=1))
    model = policy.model
    b = batch(t=1)
    moved = dict(b)
    moved[OBS_ATTENTION_FIELDS] = b[OBS_ATTENTION_FIELDS][:, :, torch.randperm(N)]
    assert not torch.allclose(
        model._prepare_global_conditioning(b), model._prepare_global_conditioning(moved), atol=1e-6
    )
    assert isinstance(model.field_encoder, GatedFieldPooling)
    assert all(layer.in_features == 256 for layer in model.field_encoder.heads.modules()
               if isinstance(layer, torch.nn.Linear))
    assert params(model.field_encoder) == 3 * (256 * 64 + 64 + 2 * 64) + (3 * 64 * 64 + 64)


@pytest.mark.parametrize("fusion", ["shared", "early"])
@pytest.mark.parametrize("encoder", ["gated", "anchored"])
def test_gated_field_encoders_need_late_fusion(fusion, encoder):
    with pytest.raises(ValueError, match="field_encoder"):
        config(field_encoder=encoder, fusion=fusion)


def test_anchored_field_encoder_needs_targetness():
    with pytest.raises(ValueError, match=r"add T to --policy\.fields"):
        config(field_encoder="anchored", fields=["I", "B"])


def test_target_anchor_statistics_are_the_weighted_centroid_and_spread():
    xyz = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, -1.0], [0.5, 0.5, 0.5], [-1.0, -1.0, -1.0]]])
    xyz = xyz.repeat(3, 1, 1)
    targetness = torch.tensor([
        [1.0, 1.0, 0.0, 0.0],  # two target points: centroid (0.5, 0, -0.5), spread (0.5, 0, 0.5)
        [0.0, 0.0, 0.0, 0.0],  # a missed mask
        [0.0, 0.0, 0.6, 0.0],  # less than one point's worth of targetness: absent too
    ])
    stats = TargetAnchor.statistics(xyz, targetness)
    assert stats.shape == (3, 7)
    expected = torch.tensor([1.0, 0.5, 0.0, -0.5, 0.5, 0.0, 0.5])
    torch.testing.assert_close(stats[0], expected, atol=1e-5, rtol=0)
    assert torch.equal(stats[1], torch.zeros(7)) and torch.equal(stats[2], torch.zeros(7))
    # Saliency-like weights within the target move the centroid toward the heavier point.
    weighted = TargetAnchor.statistics(xyz[:1], torch.tensor([[3.0, 1.0, 0.0, 0.0]]))
    torch.testing.assert_close(weighted[0, 1:4], torch.tensor([0.25, 0.0, -0.25]))


def test_anchored_branch_adds_the_centroid_to_the_gated_conditioning():
    """The anchored encoder is the gated one plus ``z_anchor``: the same gated parameters, a conditioning
    ``field_feature_dim`` wider per frame, and a ``z_anchor`` that follows the target's points."""
    torch.manual_seed(0)
    anchored = AttentionDP3Policy(config(field_encoder="anchored", n_obs_steps=1)).model
    gated = AttentionDP3Policy(config(field_encoder="gated", n_obs_steps=1)).model
    assert gated.target_anchor is None and isinstance(anchored.target_anchor, TargetAnchor)
    assert params(anchored.field_encoder) == params(gated.field_encoder)
    assert params(anchored.target_anchor) == 7 * 64 + 64 + 64 * 64 + 64 + 2 * 64
    b = batch(t=1)
    z = anchored._prepare_global_conditioning(b)
    assert z.shape == (2, 256)
    moved = dict(b)
    moved[OBS_POINT_CLOUD] = b[OBS_POINT_CLOUD] + torch.tensor([0.05, 0.0, 0.0])  # the scene shifts 5 cm
    anchor = slice(192, 256)
    assert not torch.allclose(z[:, anchor], anchored._prepare_global_conditioning(moved)[:, anchor])


def test_fields_change_the_conditioning_but_dp3_ignores_them():
    attn = AttentionDP3Policy(config())
    b1, b2 = batch(), batch()
    b2[OBS_ATTENTION_FIELDS] = torch.tensor([0.0, 0.0, 1.0]).expand_as(b2[OBS_ATTENTION_FIELDS])  # no target
    assert not torch.allclose(
        attn.model._prepare_global_conditioning(b1), attn.model._prepare_global_conditioning(b2)
    )
    dp3 = DP3Policy(config(DP3Config))
    assert not any("field" in name for name, _ in dp3.model.named_modules())
    assert torch.equal(dp3.model._prepare_global_conditioning(b1), dp3.model._prepare_global_conditioning(b2))


def test_select_action_queue_samples_once_per_chunk():
    policy = AttentionDP3Policy(config()).eval()
    calls = []
    original = policy.model.generate_actions

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    policy.model.generate_actions = counting
    obs = {k: v[:, -1] for k, v in batch(b=1).items() if k != "action"}
    actions = [policy.select_action(obs) for _ in range(9)]
    assert len(calls) == 2 and all(a.shape == (1, ACTION_DIM) for a in actions)
    policy.reset()
    assert len(policy._queues["action"]) == 0 and len(policy._queues[OBS_POINT_CLOUD]) == 0


def test_select_action_uses_the_executed_part_of_the_chunk():
    policy = AttentionDP3Policy(config()).eval()
    noise = torch.randn(1, 16, ACTION_DIM)
    obs = {k: v[:, -1] for k, v in batch(b=1).items() if k != "action"}
    first = policy.select_action(obs, noise=noise)
    policy.reset()
    stacked = {k: v.unsqueeze(1).expand(-1, 2, *v.shape[1:]) for k, v in obs.items()}
    with torch.no_grad():
        trajectory = policy.model.conditional_sample(
            1, policy.model._prepare_global_conditioning(stacked), noise
        )
    # index n_obs_steps - 1; select_action samples through the inference copy of the U-Net (matrix
    # products, pre-packed weights where its timing prefers them), so equal to float32 rounding only
    torch.testing.assert_close(first, trajectory[:, 1], rtol=1e-5, atol=1e-5)


def test_the_policy_plans_again_on_the_first_tick_after_a_hold(monkeypatch):
    """The preprocessor says in the chunk schedule when the arm holds; the rest of a chunk planned before
    or during the hold is dropped on the first tick after it, and a new chunk is planned from that tick."""
    from lerobot_attention_dp3.chunk_schedule import chunk_schedule

    policy = AttentionDP3Policy(config()).eval()
    policy.reset()
    plans = []
    real = policy.predict_action_chunk
    monkeypatch.setattr(policy, "predict_action_chunk", lambda b, noise=None: plans.append(1) or real(b))
    obs = {k: v[:, -1] for k, v in batch(b=1).items() if k != "action"}
    schedule = chunk_schedule(policy.config.camera)
    n = policy.config.n_action_steps
    held = [False, True, True, False] + [False] * n  # a hold on ticks 1-2, in the first chunk
    for tick, holding in enumerate(held):
        schedule.holding = holding
        policy.select_action(obs)
        if tick == 2:
            assert len(plans) == 1  # the hold itself plans nothing new
    # chunks at tick 0, at tick 3 (the hold is over) and n ticks later, on the last tick
    assert len(plans) == 3 and len(policy._queues["action"]) == n - 1
    policy.reset()
    assert not schedule.holding


def test_same_noise_same_actions():
    policy = AttentionDP3Policy(config()).eval()
    noise = torch.randn(2, 16, ACTION_DIM)
    assert torch.equal(
        policy.predict_action_chunk(batch(), noise=noise), policy.predict_action_chunk(batch(), noise=noise)
    )


def train_steps(policy, optimizer, steps, seed=0):
    """``steps`` optimizer steps + EMA updates on fixed batches, as ``lerobot-train`` runs them."""
    policy.train()
    for step in range(steps):
        torch.manual_seed(seed + step)  # the noise and timesteps of compute_loss
        loss, _ = policy.forward(batch(seed=seed + step))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()


def test_ema_follows_dp3_schedule_and_is_what_gets_saved(tmp_path):
    from safetensors.torch import load_file

    policy = AttentionDP3Policy(config())
    assert policy.ema_model is None  # made at the first update, where the decay is 0
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    before = [p.clone() for p in policy.model.parameters()]
    train_steps(policy, optimizer, 3)
    # diffusers' warm-up decay: 1 - (1 + step)^-0.75 with step = updates - 1: 0 for the first update
    assert policy._ema_schedule.get_decay(1) == 0.0
    assert policy._ema_schedule.get_decay(3) == pytest.approx(1 - 3 ** -0.75)
    assert int(policy.ema_model.ema_updates) == 3
    live, ema = list(policy.model.parameters()), list(policy.ema_model.parameters())
    assert not all(torch.equal(a, b) for a, b in zip(live, ema, strict=True))
    assert not all(torch.equal(a, b) for a, b in zip(before, ema, strict=True))
    policy.save_pretrained(tmp_path)
    # model.safetensors (what rollout, evaluation and the Hub load) holds the EMA weights under model.*
    saved = load_file(tmp_path / "model.safetensors")
    assert set(saved) == {"model." + k for k in policy.ema_model.state_dict()}
    assert all(torch.equal(saved["model." + k], v) for k, v in policy.ema_model.state_dict().items())
    assert int(saved["model.ema_updates"]) == 3  # a resumed run continues the EMA schedule
    loaded = AttentionDP3Policy.from_pretrained(tmp_path)
    assert loaded.ema_model is None  # one set of weights for inference; training restores the live set
    noise = torch.randn(2, 16, ACTION_DIM)
    expected = policy.eval().predict_action_chunk(batch(), noise=noise)
    assert torch.allclose(loaded.predict_action_chunk(batch(), noise=noise), expected)
    # Without the live weights (a Hub download, a checkpoint of an earlier version) the EMA weights
    # become policy.model, as before.
    (tmp_path / "live_model.safetensors").unlink()
    hub = AttentionDP3Policy.from_pretrained(tmp_path)
    assert hub.ema_model is None
    assert all(torch.equal(a, b) for a, b in zip(hub.model.parameters(), ema, strict=True))
    assert int(hub.model.ema_updates) == 3
    assert torch.allclose(hub.predict_action_chunk(batch(), noise=noise), expected)


def test_resume_restores_live_weights_ema_and_optimizer(tmp_path):
    """Save mid-training as lerobot-train does, load as `--resume` does, and train on: the resumed run
    must start from the live weights (not the EMA) and continue exactly as the uninterrupted run."""
    from lerobot.common.train_utils import load_training_state, save_training_state

    torch.manual_seed(0)
    cfg = config()
    policy = AttentionDP3Policy(cfg)
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    for group in optimizer.param_groups:
        group["lr"] = 1e-2  # large steps, so that the live and the EMA weights differ clearly
    train_steps(policy, optimizer, 3)
    live = {k: v.clone() for k, v in policy.model.state_dict().items()}
    ema = {k: v.clone() for k, v in policy.ema_model.state_dict().items()}
    gap = max(float((live[k] - ema[k]).abs().max()) for k in live if live[k].is_floating_point())
    assert gap > 1e-3, gap
    checkpoint = tmp_path / "000003"
    policy.save_pretrained(checkpoint / "pretrained_model")
    save_training_state(checkpoint, 3, optimizer)

    resumed = AttentionDP3Policy.from_pretrained(checkpoint / "pretrained_model", config=cfg)
    resumed_optimizer = cfg.get_optimizer_preset().build(resumed.get_optim_params())
    step, resumed_optimizer, _ = load_training_state(checkpoint, resumed_optimizer, None)
    assert step == 3
    resumed_live, resumed_ema = resumed.model.state_dict(), resumed.ema_model.state_dict()
    assert all(torch.equal(resumed_live[k], v) for k, v in live.items()), (
        "resumed from other than the live weights"
    )
    assert all(torch.equal(resumed_ema[k], v) for k, v in ema.items()), "the EMA weights were not restored"
    assert not any(p.requires_grad for p in resumed.ema_model.parameters())
    assert resumed_optimizer.param_groups[0]["lr"] == 1e-2
    saved_state, resumed_state = optimizer.state_dict()["state"], resumed_optimizer.state_dict()["state"]
    assert set(resumed_state) == set(saved_state) and len(saved_state) == len(list(policy.model.parameters()))
    assert all(torch.equal(resumed_state[i][k], v) for i, s in saved_state.items() for k, v in s.items())

    train_steps(policy, optimizer, 2, seed=10)
    train_steps(resumed, resumed_optimizer, 2, seed=10)
    for name, a, b in (("live", policy.model, resumed.model), ("EMA", policy.ema_model, resumed.ema_model)):
        for key, value in a.state_dict().items():
            torch.testing.assert_close(b.state_dict()[key], value, rtol=0, atol=1e-6, msg=f"{name} {key}")


def test_checkpoint_without_ema_has_one_set_of_weights(tmp_path):
    policy = AttentionDP3Policy(config(use_ema=False))
    optimizer = torch.optim.AdamW(policy.get_optim_params(), lr=1e-2)
    train_steps(policy, optimizer, 2)
    assert policy.ema_model is None
    (tmp_path / "live_model.safetensors").write_bytes(b"stale")  # from an earlier save into this folder
    policy.save_pretrained(tmp_path)
    assert not (tmp_path / "live_model.safetensors").exists()
    loaded = AttentionDP3Policy.from_pretrained(tmp_path)
    assert loaded.ema_model is None
    for a, b in zip(loaded.model.parameters(), policy.model.parameters(), strict=True):
        assert torch.equal(a, b)


def test_mismatching_live_weights_fail_loudly(tmp_path):
    from safetensors.torch import load_file, save_file

    policy = AttentionDP3Policy(config())
    train_steps(policy, torch.optim.AdamW(policy.get_optim_params(), lr=1e-2), 1)
    policy.save_pretrained(tmp_path)
    live = load_file(tmp_path / "live_model.safetensors")
    del live["model.point_encoder.mlp.0.weight"]
    save_file(live, tmp_path / "live_model.safetensors")
    loaded = AttentionDP3Policy.from_pretrained(tmp_path)  # inference needs only model.safetensors
    with pytest.raises(CheckpointMismatchError, match=r"live_model\.safetensors does not match.*1 missing"):
        loaded.get_optim_params()


def test_checkpoint_mismatches_fail_loudly(tmp_path):
    DP3Policy(config(DP3Config)).save_pretrained(tmp_path / "dp3")
    with pytest.raises(TypeError, match="dp3"):
        AttentionDP3Policy.from_pretrained(tmp_path / "dp3")
    with pytest.raises(CheckpointMismatchError, match="no attention branch"):
        AttentionDP3Policy._load_as_safetensor(
            AttentionDP3Policy(config()), str(tmp_path / "dp3" / "model.safetensors"), "cpu", False
        )
    AttentionDP3Policy(config(fields=["T"])).save_pretrained(tmp_path / "t_only")
    with pytest.raises(CheckpointMismatchError, match=r"wrong shapes|missing"):
        AttentionDP3Policy._load_as_safetensor(
            AttentionDP3Policy(config()), str(tmp_path / "t_only" / "model.safetensors"), "cpu", False
        )


class FixedPrediction(torch.nn.Module):
    """A U-Net stand-in whose prediction ``(B, horizon, A)`` does not depend on its input."""

    def __init__(self, prediction):
        super().__init__()
        self.prediction = prediction

    def forward(self, sample, timestep, global_cond):
        return self.prediction


def test_masked_loss_ignores_padded_actions():
    prediction = torch.rand(2, 16, ACTION_DIM, generator=torch.Generator().manual_seed(1)) * 2 - 1
    padded = torch.zeros(2, 16, dtype=torch.bool)
    padded[0, 9:] = True  # past the episode's end: 7 copies of the last action
    padded[1, 0] = True  # before the episode's start
    data = batch()
    data["action_is_pad"] = padded
    other = {k: v.clone() for k, v in data.items()}
    other["action"][padded] = 5.0  # anything: padded steps must not count
    losses = {}
    for mask in (True, False):
        policy = AttentionDP3Policy(config(do_mask_loss_for_padding=mask))
        policy.model.unet = FixedPrediction(prediction)
        losses[mask] = (policy.forward(data)[0], policy.forward(other)[0])
    assert torch.equal(*losses[True])
    assert not torch.allclose(*losses[False])
    valid = ~padded
    expected = ((prediction - data["action"]) ** 2)[valid].mean()
    torch.testing.assert_close(losses[True][0], expected)


def test_masked_loss_without_padding_is_the_plain_loss():
    torch.manual_seed(0)
    masked = AttentionDP3Policy(config(do_mask_loss_for_padding=True))
    plain = AttentionDP3Policy(config())
    plain.load_state_dict(masked.state_dict())
    data = batch()
    data["action_is_pad"] = torch.zeros(2, 16, dtype=torch.bool)
    torch.manual_seed(3)
    a = masked.forward(data)[0]
    torch.manual_seed(3)
    b = plain.forward(data)[0]
    torch.testing.assert_close(a, b)
    del data["action_is_pad"]
    with pytest.raises(KeyError, match=r"action_is_pad.*do_mask_loss_for_padding=false"):
        masked.forward(data)


def batches_reaching_the_loss(policy, data, seed=0):
    """The batch ``compute_loss`` receives from ``policy.forward(data)`` with torch seeded by ``seed``."""
    seen = []
    policy.model.compute_loss = lambda b: seen.append(b) or torch.zeros(())
    torch.manual_seed(seed)
    policy.forward(data)
    return seen[0]


def test_training_batches_are_augmented_per_seed_and_evaluation_batches_are_not():
    settings = FieldAugmentation(mask_dropout_p=1.0, spurious_p=0.0, depth_noise_k=0.004)
    policy = AttentionDP3Policy(config(augmentation=settings))
    data = batch()
    original = {k: v.clone() for k, v in data.items()}
    policy.train()
    augmented = batches_reaching_the_loss(policy, data)
    empty = torch.tensor([0.0, 0.0, 1.0]).expand_as(data[OBS_ATTENTION_FIELDS])
    assert torch.equal(augmented[OBS_ATTENTION_FIELDS], empty)  # every mask dropped
    moved = (augmented[OBS_POINT_CLOUD] - data[OBS_POINT_CLOUD]).norm(dim=-1)
    assert 0 < moved.median() < 0.02  # depth noise of a few millimetres at the camera's range
    for key, value in original.items():
        assert torch.equal(data[key], value)  # the dataloader's batch is left as it was
    again = batches_reaching_the_loss(policy, data)
    assert torch.equal(again[OBS_POINT_CLOUD], augmented[OBS_POINT_CLOUD])  # the same per seed
    other = batches_reaching_the_loss(policy, data, seed=1)
    assert not torch.equal(other[OBS_POINT_CLOUD], augmented[OBS_POINT_CLOUD])
    policy.eval()
    assert batches_reaching_the_loss(policy, data) is data


def test_dp3_trains_unaugmented_by_default_and_attention_dp3_augmented():
    dp3 = DP3Policy(config(DP3Config))
    assert not dp3.config.augmentation.enabled
    dp3.train()
    data = batch()
    assert batches_reaching_the_loss(dp3, data) is data
    off = AttentionDP3Policy(config(augmentation=FieldAugmentation(enabled=False)))
    assert batches_reaching_the_loss(off, data) is data
    assert AttentionDP3Config().augmentation == FieldAugmentation()
    assert AttentionDP3Config().augmentation.enabled


def test_drop_n_last_frames_defaults_to_dp3s_padding(tmp_path):
    assert config().drop_n_last_frames == 16 - 8 - 2 + 1 == 7
    assert config(horizon=32).drop_n_last_frames == 32 - 8 - 2 + 1
    assert config(drop_n_last_frames=0).drop_n_last_frames == 0
    AttentionDP3Policy(config(drop_n_last_frames=3)).save_pretrained(tmp_path)
    assert AttentionDP3Policy.from_pretrained(tmp_path).config.drop_n_last_frames == 3


def test_sampler_never_draws_the_last_frames(synthetic_dataset):
    """LeRobot's EpisodeAwareSampler, built as lerobot-train builds it: the last drop_n_last_frames
    frames of each episode are never drawn, and every action a chunk executes is a recorded one."""
    from lerobot.datasets import EpisodeAwareSampler, LeRobotDataset

    cfg = config()
    meta = LeRobotDataset("local/synthetic_rgbd", root=synthetic_dataset).meta
    delta = {"action": [i / meta.fps for i in cfg.action_delta_indices]}
    dataset = LeRobotDataset("local/synthetic_rgbd", root=synthetic_dataset, delta_timestamps=delta)
    starts, ends = meta.episodes["dataset_from_index"], meta.episodes["dataset_to_index"]
    sampler = EpisodeAwareSampler(
        starts, ends, drop_n_last_frames=getattr(cfg, "drop_n_last_frames", 0), shuffle=True, seed=0
    )
    expected = [i for start, end in zip(starts, ends, strict=True) for i in range(start, end - 7)]
    assert sorted(sampler) == expected
    executed = slice(cfg.n_obs_steps - 1, cfg.n_obs_steps - 1 + cfg.n_action_steps)
    for i in expected:
        is_pad = dataset[i]["action_is_pad"]
        assert not is_pad[executed].any(), i
        assert int(is_pad[cfg.n_obs_steps :].sum()) <= cfg.n_action_steps - 1, i
    # Without dropping, the last frame's chunk would execute padded copies of the final action.
    assert dataset[ends[0] - 1]["action_is_pad"][executed].any()


def test_saved_config_keeps_calibration_content_not_path(tmp_path):
    calib_file = tmp_path / "cam.json"
    make_calibration(160, 120).save(calib_file)
    policy = AttentionDP3Policy(config(calibration=None, calibration_file=str(calib_file)))
    policy.save_pretrained(tmp_path / "ckpt")
    calib_file.unlink()
    loaded = AttentionDP3Policy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.calibration_file is None
    assert loaded.config.calibration == make_calibration(160, 120).to_dict()


def test_non_finite_state_is_rejected():
    policy = AttentionDP3Policy(config()).eval()
    obs = {k: v[:, -1] for k, v in batch(b=1).items() if k != "action"}
    obs["observation.state"][0, 2] = float("nan")
    with pytest.raises(ValueError, match=r"observation.state"):
        policy.select_action(obs)
    bad = batch()
    bad["action"][0, 0, 0] = float("inf")
    with pytest.raises(ValueError, match="action"):
        policy.forward(bad)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(fields=["T", "X"]), "fields"),
        (dict(fields=[]), "fields"),
        (dict(fusion="middle"), "fusion"),
        (dict(horizon=18), "divisible"),
        (dict(n_action_steps=20), "n_action_steps"),
        (dict(workspace_min=[0, 0, 0], workspace_max=[1, -1, 1]), "below"),
        (dict(workspace_min=[0, 0]), "3 floats"),
        (dict(target_points=1.5), "target_points"),
        (dict(unet_preset="huge"), "unet_preset"),
        (dict(compile_model="yes"), "compile_model"),
        (dict(camera="wrist"), "camera"),
        (dict(drop_n_last_frames=-1), "drop_n_last_frames"),
    ],
)
def test_config_validates_itself(kwargs, message):
    with pytest.raises(ValueError, match=message):
        config(**kwargs)


def test_dp3_rejects_fields_and_features_are_checked():
    with pytest.raises(TypeError, match="fields"):  # dp3 has no attention settings at all
        DP3Config(fields=["T"], device="cpu")
    cfg = config()
    del cfg.input_features["observation.images.front_mask"]
    with pytest.raises(ValueError, match="annotate"):
        cfg.validate_features()
    cfg = config()
    cfg.input_features["observation.images.front_depth"] = PolicyFeature(FeatureType.VISUAL, (1, 480, 640))
    with pytest.raises(ValueError, match="calibration"):
        cfg.validate_features()
    cfg = config(calibration=None)
    with pytest.raises(ValueError, match="calibration_file"):
        cfg.validate_features()


def test_model_card_says_what_the_policy_needs(monkeypatch):
    from huggingface_hub import ModelCard

    monkeypatch.setattr(ModelCard, "validate", lambda self, *a, **k: None)  # validation calls the Hub
    card = AttentionDP3Policy(config()).generate_model_card("local/x", "attention_dp3", None, None)
    text = str(card)
    assert "observation.images.front_depth" in text and "observation.images.front_mask" in text
    assert "calibration is stored in this checkpoint" in text and "attention-dp3-configure" in text
    # Not on PyPI: the card says how to install it, how to configure an annotated-mask checkpoint for the
    # arm, and how to fetch the segmenter's weights before local_files_only needs them.
    assert "pip install lerobot_policy_attention_dp3" not in text and "pip install -e" in text
    assert "--mask-source grounded_sam2" in text and "--push-to-hub" in text
    assert "hf download IDEA-Research/grounding-dino-tiny" in text
    assert "hf download facebook/sam2.1-hiera-tiny" in text
    assert "gated field encoder" in text and "`scalar` is the paper's" in text  # which model this is
    dp3_text = DP3Policy(config(DP3Config)).requirements_markdown()
    assert "_mask" not in dp3_text and "`dp3` policy" in dp3_text and "hf download" not in dp3_text
