"""Real-time chunking: the policies under LeRobot's RTC engine contract, the x0 guidance toward the
actions already committed to the arm, and sampling without RTC left as it was."""

import pytest
import torch
from lerobot.policies.rtc.configuration_rtc import RTCConfig
from lerobot.rollout.inference.rtc import supports_rtc_inference
from torch import nn

from lerobot_attention_dp3 import AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.chunk_schedule import chunk_schedule
from lerobot_attention_dp3.modeling_attention_dp3 import rtc_guidance_strength
from tests.test_modeling import ACTION_DIM, batch, config

HORIZON = 16


class IdentityDenoiser(nn.Module):
    """An x0 model that predicts its noisy input: with no guidance the sample stays the noise's shape,
    so whatever follows the prefix is the guidance's doing."""

    def __init__(self):
        super().__init__()
        self.anchor = nn.Parameter(torch.zeros(()))

    def forward(self, sample, timestep, global_cond=None):
        return sample.clone()


def policy(cls=AttentionDP3Policy, **kwargs):
    cfg = config(DP3Config if cls is DP3Policy else config.__defaults__[0], **kwargs)
    p = cls(cfg)
    p.eval()
    return p


def observation(b=1):
    frame = batch(b=b, t=1)
    return {k: v[:, 0] for k, v in frame.items() if k != "action"}


@pytest.mark.parametrize("cls", [AttentionDP3Policy, DP3Policy])
def test_both_policies_pass_lerobots_rtc_check(cls):
    assert supports_rtc_inference(policy(cls))


def test_guidance_strength_hand_values():
    """min(1, (1 - tau) min(w_max, ((1 - tau)^2 + tau^2) / (tau (1 - tau)))) at tau = sqrt(a) / (sqrt(a) +
    sqrt(1 - a))."""
    assert rtc_guidance_strength(0.5, 10.0) == pytest.approx(1.0)  # tau 0.5: 0.5 * 2
    assert rtc_guidance_strength(81 / 82, 10.0) == pytest.approx(0.1 * 0.82 / 0.09)  # tau 0.9: 0.911
    assert rtc_guidance_strength(81 / 82, 5.0) == pytest.approx(0.5)  # the cap: 0.1 * 5
    assert rtc_guidance_strength(1.0, 10.0) == 0.0  # clean: nothing left to move
    assert rtc_guidance_strength(1e-8, 10.0) == pytest.approx(1.0)  # pure noise: capped at the prefix


def test_without_rtc_arguments_sampling_is_unchanged():
    """The RTC call with nothing left over samples the same trajectory as the ordinary call, only longer:
    from index n_obs_steps - 1 to the horizon's end."""
    p = policy(n_obs_steps=2)
    obs = observation()
    noise = torch.randn(1, HORIZON, ACTION_DIM, generator=torch.Generator().manual_seed(3))
    plain = p.predict_action_chunk(obs, noise=noise)
    rtc = p.predict_action_chunk(obs, noise=noise, inference_delay=0, prev_chunk_left_over=None)
    assert plain.shape == (1, 8, ACTION_DIM)
    assert rtc.shape == (1, HORIZON - 1, ACTION_DIM)
    assert torch.equal(rtc[:, :8], plain)
    # A leftover of engine padding only (all zeros) is no leftover.
    padded = p.predict_action_chunk(obs, noise=noise, inference_delay=2,
                                    prev_chunk_left_over=torch.zeros(10, ACTION_DIM))
    assert torch.equal(padded, rtc)


def test_prefix_weights_follow_the_schedule_and_ignore_padding():
    p = policy(n_obs_steps=2)
    p.config.rtc_config = RTCConfig(execution_horizon=8)
    left = torch.full((10, ACTION_DIM), 0.5)
    left[5:] = 0  # the engine pads the 5 real leftover actions to its execution horizon with zeros
    guidance = p._rtc_guidance(left, delay=2, batch_size=1, chunk=HORIZON - 1)
    weights = guidance["prefix_weights"]
    # Index 0 is the observation frame before the chunk; the chunk starts at n_obs_steps - 1 = 1.
    # LINEAR: ones for the 2 delayed steps, then linspace(1, 0, 5)[1:-1] = 0.75, 0.5, 0.25 up to the
    # 5 real steps, zeros after.
    expected = torch.zeros(HORIZON)
    expected[1:6] = torch.tensor([1.0, 1.0, 0.75, 0.5, 0.25])
    torch.testing.assert_close(weights, expected)
    assert torch.equal(guidance["prefix"][0, 1:6], left[:5])
    assert guidance["prefix"][0, 6:].abs().sum() == 0
    assert guidance["max_guidance_weight"] == 10.0


def identity_chunks():
    """A policy sampling with :class:`IdentityDenoiser`, an observation, a noise and a leftover of 10
    actions, and the chunk that noise gives unguided and guided (``inference_delay=3``)."""
    p = policy(n_obs_steps=1)
    p._unet_for_inference = lambda model, batch_size: IdentityDenoiser()
    obs = observation()
    noise = torch.randn(1, HORIZON, ACTION_DIM, generator=torch.Generator().manual_seed(0))
    left = torch.linspace(-0.5, 0.5, 10)[:, None].expand(10, ACTION_DIM).contiguous()
    free = p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=None)
    guided = p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left)
    return p, obs, noise, left, free, guided


def test_guided_chunk_keeps_the_committed_actions():
    """With an identity denoiser the unguided chunk is the noise; guided, its first inference_delay
    actions land near the leftover, and the hold weakens along the blend after them."""
    p, obs, noise, left, free, guided = identity_chunks()
    error = (guided[0, :10] - left).abs().amax(dim=-1)  # (10,) per step
    free_error = (free[0, :10] - left).abs().amax(dim=-1)
    # This denoiser never removes noise, so the last steps' weak pull leaves a few hundredths; a model
    # that denoises lands closer.
    assert float(error[:3].max()) < 0.1
    assert float(free_error[:3].min()) > 0.4
    assert float(error[:3].max()) < float(error[7:].min())  # the committed steps are held hardest
    # A higher cap on RTC's weight lets the last, least noisy step pull harder (0.98 of the way at DP3's
    # last step with 100, against 0.25 with LeRobot's default 10): the committed steps land within 0.01.
    p.config.rtc_config = RTCConfig(max_guidance_weight=100.0)
    held = p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left)
    assert float((held[0, :3] - left[:3]).abs().max()) < 0.01


def test_the_chunk_after_a_held_one_does_not_follow_its_leftover():
    """The engine's leftover is the policy's own actions; the arm held instead of executing a chunk whose
    observation failed, so the next chunk samples as if nothing were left over, and guidance returns
    with the chunk after that."""
    p, obs, noise, left, free, guided = identity_chunks()
    schedule = chunk_schedule(p.config.camera)
    schedule.holding = True  # the observation step flagged this chunk's observation: the arm holds
    held = p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left)
    assert torch.equal(held, guided)  # its own leftover was executed: it still follows it
    schedule.holding = False
    after_hold = p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left)
    assert torch.equal(after_hold, free)
    again = p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left)
    assert torch.equal(again, guided)
    assert float((guided[0, :3] - left[:3]).abs().max()) < 0.1  # the committed steps follow the leftover
    assert float((free[0, :3] - left[:3]).abs().amax(dim=-1).min()) > 0.4  # unguided, they do not
    schedule.holding = True
    p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left)
    p.reset()  # a new episode forgets the hold
    assert torch.equal(p.predict_action_chunk(obs, noise=noise, inference_delay=3, prev_chunk_left_over=left),
                       guided)


def test_epsilon_models_are_pulled_in_x0():
    """For an epsilon model the guided output is the epsilon whose x0 moved by the pull."""
    p = policy(prediction_type="epsilon")
    model = p.model
    g = torch.Generator().manual_seed(0)
    sample, eps, prefix = (torch.randn(1, HORIZON, ACTION_DIM, generator=g) for _ in range(3))
    a = 0.7
    pull = torch.linspace(1, 0, HORIZON)
    guided = model._pull_x0(eps, sample, a, prefix, pull)
    x0 = (sample - (1 - a) ** 0.5 * eps) / a**0.5
    guided_x0 = (sample - (1 - a) ** 0.5 * guided) / a**0.5
    torch.testing.assert_close(guided_x0, x0 + pull[None, :, None] * (prefix - x0))


def test_bad_leftovers_are_named():
    p = policy()
    obs = observation()
    with pytest.raises(ValueError, match="prev_chunk_left_over has shape"):
        p.predict_action_chunk(obs, inference_delay=1, prev_chunk_left_over=torch.zeros(4, ACTION_DIM + 1))
    bad = torch.zeros(4, ACTION_DIM)
    bad[0, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        p.predict_action_chunk(obs, inference_delay=1, prev_chunk_left_over=bad)
