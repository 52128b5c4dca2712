"""The same computations on a CUDA GPU as on the CPU: preprocessing, sampling, training, bf16.

Skipped where torch sees no GPU (this project's CI); run ``python -m pytest tests/test_cuda.py`` on a
machine with one. The CPU results are the reference: the GPU must agree with them, not just run.
"""

import numpy as np
import pytest
import torch

from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.inference import FiLMEncoder
from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.perception import geometry
from tests.test_inference import inference_unet
from tests.test_modeling import ACTION_DIM, batch, config
from tests.test_processor import make_step, rollout_obs, run

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
CUDA = torch.device("cuda")


@pytest.fixture(scope="module")
def frame():
    from lerobot_attention_dp3.tools.synthetic import Scene, make_calibration, render

    calib = make_calibration(160, 120)
    return calib, render(Scene.sample(np.random.default_rng(3), num_distractors=3), calib)


def test_farthest_point_sampling_on_cuda_equals_the_cpu_loop():
    # Coordinates on a 1/64 grid: every squared distance is exact in float32 on both devices, so even
    # the ties (broken towards the lowest index) must come out the same.
    points = torch.randint(0, 64, (1, 5000, 3), generator=torch.Generator().manual_seed(0)).float() / 64
    lengths = torch.tensor([5000])
    cpu = geometry.farthest_point_sample_batched(points, lengths, 256)
    gpu = geometry.farthest_point_sample(points[0].to(CUDA), 256)
    assert gpu.device.type == "cuda"
    assert torch.equal(cpu[0], gpu.cpu())


def test_projection_on_cuda_matches_cpu():
    g = torch.Generator().manual_seed(0)
    points = (
        torch.rand(20000, 3, generator=g) * torch.tensor([0.6, 0.5, 0.8]) - torch.tensor([0.3, 0.25, 0.1])
    )
    K = torch.tensor([[600.0, 0, 320], [0, 600, 240], [0, 0, 1]])
    dist = torch.tensor([0.05, -0.1, 0.001, -0.002, 0.02])
    uv_cpu, vis_cpu = geometry.project_points(points, K, dist, 640, 480)
    uv_gpu, vis_gpu = geometry.project_points(points.to(CUDA), K.to(CUDA), dist.to(CUDA), 640, 480)
    assert vis_cpu.any() and (~vis_cpu).any()
    # Rounding to the nearest pixel may flip where a point projects within float error of a half pixel.
    assert (vis_cpu == vis_gpu.cpu()).float().mean() > 0.999
    assert (uv_cpu == uv_gpu.cpu()).all(-1)[vis_cpu].float().mean() > 0.999


def test_observation_step_on_cuda_matches_cpu(frame):
    calib, image = frame
    step = make_step(calib, num_points=512)
    cpu = run(step, rollout_obs(image, batch=2))
    gpu = run(step, {k: v.to(CUDA) for k, v in rollout_obs(image, batch=2).items()})
    for key in (OBS_POINT_CLOUD, OBS_ATTENTION_FIELDS):
        assert gpu[key].device.type == "cuda" and gpu[key].shape == cpu[key].shape, key
    # The CPU samples with fpsample's QuickFPS and the GPU with a torch loop: both exact FPS from the
    # same start, so the clouds agree up to float-level near-ties between candidate points.
    nearest = torch.cdist(gpu[OBS_POINT_CLOUD].cpu(), cpu[OBS_POINT_CLOUD]).min(-1)
    assert (nearest.values < 1e-3).float().mean() > 0.95
    cpu_t, gpu_t = cpu[OBS_ATTENTION_FIELDS][..., 0], gpu[OBS_ATTENTION_FIELDS][..., 0].cpu()
    assert cpu_t.mean() > 0 and abs(cpu_t.mean() - gpu_t.mean()) < 0.02
    matched = nearest.values < 1e-6
    cpu_at_match = torch.gather(cpu_t, 1, nearest.indices)
    assert (gpu_t[matched] == cpu_at_match[matched]).float().mean() > 0.99


@pytest.mark.parametrize("cls, cfg_cls", [(AttentionDP3Policy, AttentionDP3Config), (DP3Policy, DP3Config)])
def test_chunk_on_cuda_matches_cpu(cls, cfg_cls):
    torch.manual_seed(0)
    cpu = cls(config(cfg_cls)).eval()
    gpu = cls(config(cfg_cls, device="cuda")).eval()
    gpu.load_state_dict(cpu.state_dict())
    gpu.to(CUDA)
    noise = torch.randn(2, 16, ACTION_DIM)
    expected = cpu.predict_action_chunk(batch(), noise=noise)
    got = gpu.predict_action_chunk({k: v.to(CUDA) for k, v in batch().items()}, noise=noise.to(CUDA))
    assert torch.allclose(expected, got.cpu(), atol=1e-3)


def test_compiled_chunk_on_cuda_matches_cpu():
    torch.manual_seed(0)
    cpu = DP3Policy(config(DP3Config)).eval()
    gpu = DP3Policy(config(DP3Config, device="cuda", compile_model=True)).eval()
    gpu.load_state_dict(cpu.state_dict())
    gpu.to(CUDA)
    noise = torch.randn(2, 16, ACTION_DIM)
    expected = cpu.predict_action_chunk(batch(), noise=noise)
    got = gpu.predict_action_chunk({k: v.to(CUDA) for k, v in batch().items()}, noise=noise.to(CUDA))
    assert not gpu._compile_failed
    assert torch.allclose(expected, got.cpu(), atol=1e-3)


def test_bf16_chunk_on_cuda_is_close_to_fp32_and_uses_the_film_schedule():
    torch.manual_seed(0)
    fp32 = DP3Policy(config(DP3Config, device="cuda")).to(CUDA).eval()
    bf16 = DP3Policy(config(DP3Config, device="cuda", inference_dtype="bfloat16")).to(CUDA).eval()
    bf16.load_state_dict(fp32.state_dict())
    rows = []
    for encoder in (m for m in inference_unet(bf16).modules() if isinstance(m, FiLMEncoder)):
        encoder[1].register_forward_hook(lambda module, args, out: rows.append(args[0].shape[0]))
    obs = {k: v.to(CUDA) for k, v in batch().items()}
    noise = torch.randn(2, 16, ACTION_DIM, device=CUDA)
    a, b = fp32.predict_action_chunk(obs, noise=noise), bf16.predict_action_chunk(obs, noise=noise)
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    assert (a - b).abs().max() < 0.05
    assert rows and set(rows) == {10 * 2}  # each FiLM encoder ran once, on all 10 steps x batch 2


def test_training_on_cuda_matches_cpu_and_updates():
    torch.manual_seed(0)
    cpu = AttentionDP3Policy(config()).train()
    gpu = AttentionDP3Policy(config(device="cuda")).train()
    gpu.load_state_dict(cpu.state_dict())
    gpu.to(CUDA)
    # The U-Net in training mode (autograd on: cuDNN convolutions on the GPU, unfold + GEMM on the CPU).
    x, steps = torch.randn(2, 16, ACTION_DIM), torch.tensor([3, 77])
    cond = cpu.model._prepare_global_conditioning(batch()).detach()
    expected = cpu.model.unet(x, steps, global_cond=cond)
    got = gpu.model.unet(x.to(CUDA), steps.to(CUDA), global_cond=cond.to(CUDA))
    assert torch.allclose(expected, got.cpu(), atol=1e-4)
    optimizer = gpu.config.get_optimizer_preset().build(gpu.get_optim_params())
    before = [p.detach().clone() for p in gpu.parameters()]
    loss, _ = gpu.forward({k: v.to(CUDA) for k, v in batch().items()})
    loss.backward()
    assert torch.isfinite(loss)
    assert all(
        p.grad is not None and torch.isfinite(p.grad).all() for p in gpu.parameters() if p.requires_grad
    )
    optimizer.step()
    gpu.update()
    assert any(not torch.equal(b, p) for b, p in zip(before, gpu.parameters(), strict=True))
    chunk = gpu.eval().predict_action_chunk({k: v.to(CUDA) for k, v in batch().items()})
    assert chunk.device.type == "cuda" and torch.isfinite(chunk).all()
