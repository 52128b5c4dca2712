"""The training step's speed paths: convolutions as matrix products on CPU and AdamW's fused step."""

from __future__ import annotations

from dataclasses import dataclass

import draccus
import pytest
import torch
from lerobot.optim import OptimizerConfig
from torch import nn

from lerobot_attention_dp3 import AttentionDP3Policy
from lerobot_attention_dp3 import training as training_module
from lerobot_attention_dp3.training import FusedAdamWConfig, MatmulConvolutions, matmul_convolutions
from tests.test_modeling import batch, config


def _convs():
    torch.manual_seed(0)
    return nn.Sequential(
        nn.Conv1d(6, 16, 5, padding=2), nn.Mish(), nn.ConvTranspose1d(16, 8, 4, 2, 1), nn.Mish(),
        nn.Conv1d(8, 8, 3, stride=2, padding=1),
    )


def _output_and_grads(module, x, mode=None):
    module.zero_grad()
    x = x.detach().requires_grad_()
    with mode if mode is not None else torch.enable_grad():
        out = module(x)
    out.square().sum().backward()
    return out, [p.grad.clone() for p in module.parameters()] + [x.grad.clone()]


def _autograd_nodes(tensor) -> set[str]:
    """The class names of every node in ``tensor``'s autograd graph."""
    names, stack, seen = set(), [tensor.grad_fn], set()
    while stack:
        node = stack.pop()
        if node is None or node in seen:
            continue
        seen.add(node)
        names.add(type(node).__name__)
        stack.extend(next_node for next_node, _ in node.next_functions)
    return names


def test_matmul_convolutions_give_pytorchs_outputs_and_gradients():
    module, x = _convs(), torch.randn(3, 6, 16)
    out, grads = _output_and_grads(module, x)
    matmul_out, matmul_grads = _output_and_grads(module, x, MatmulConvolutions(min_weights=0))
    assert out.shape == matmul_out.shape == (3, 8, 16)
    assert torch.allclose(out, matmul_out, atol=1e-5)
    assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-5) for a, b in zip(grads, matmul_grads, strict=True))
    # PyTorch's path has convolution nodes; under the mode none of the three layers left one.
    assert type(out.grad_fn).__name__ == "ConvolutionBackward0"
    assert "ConvolutionBackward0" not in _autograd_nodes(matmul_out)
    with MatmulConvolutions(min_weights=0):
        y = module[0](x.requires_grad_())
    assert type(y.grad_fn).__name__ != "ConvolutionBackward0"


@pytest.mark.parametrize("case", ["no_grad", "small_weight", "padding_same", "groups", "dilation"])
def test_matmul_convolutions_leave_other_calls_to_pytorch(case):
    x = torch.randn(2, 4, 12, requires_grad=True)
    kwargs = {"padding": "same"} if case == "padding_same" else {"padding": 1}
    kwargs |= {"groups": 2} if case == "groups" else {}
    kwargs |= {"dilation": 2, "padding": 2} if case == "dilation" else {}
    conv = nn.Conv1d(4, 4, 3, **kwargs)
    with MatmulConvolutions(min_weights=10**9 if case == "small_weight" else 0), torch.set_grad_enabled(
            case != "no_grad"):
        y = conv(x)
    expected = conv(x)
    assert torch.equal(y, expected)
    if case != "no_grad":
        assert type(y.grad_fn).__name__ == "ConvolutionBackward0"


def test_training_forward_uses_matmul_convolutions_where_the_unet_has_large_ones(monkeypatch):
    torch.manual_seed(0)
    policy = AttentionDP3Policy(config()).train()
    data = batch()
    x = torch.zeros(1, device="cpu")
    # The tiny preset has no convolution near the threshold: PyTorch's run.
    assert not isinstance(matmul_convolutions(policy.model.unet, x), MatmulConvolutions)

    def loss_and_grads():
        policy.zero_grad()
        torch.manual_seed(1)
        loss, _ = policy.forward(data)
        nodes = _autograd_nodes(loss)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in policy.model.unet.parameters()], nodes

    loss, grads, nodes = loss_and_grads()
    assert "ConvolutionBackward0" in nodes
    monkeypatch.setattr(training_module, "MATMUL_CONV_MIN_WEIGHTS", 0)
    assert isinstance(matmul_convolutions(policy.model.unet, x), MatmulConvolutions)
    with torch.no_grad():  # evaluation keeps LeRobot's layers
        assert not isinstance(matmul_convolutions(policy.model.unet, x), MatmulConvolutions)
    matmul_loss, matmul_grads, matmul_nodes = loss_and_grads()
    assert "ConvolutionBackward0" not in matmul_nodes  # every U-Net convolution ran as a matrix product
    assert torch.allclose(loss, matmul_loss, atol=1e-6)
    assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-6) for a, b in zip(grads, matmul_grads, strict=True))


def test_optimizer_preset_is_torchs_fused_adamw_with_the_same_update():
    cfg = config()
    preset = cfg.get_optimizer_preset()
    assert isinstance(preset, FusedAdamWConfig)
    assert (preset.lr, preset.betas, preset.eps, preset.weight_decay) == (
        cfg.optimizer_lr, cfg.optimizer_betas, cfg.optimizer_eps, cfg.optimizer_weight_decay)
    torch.manual_seed(0)
    weights = [torch.randn(7, 5), torch.randn(3)]
    fused_params = [nn.Parameter(w.clone()) for w in weights]
    loop_params = [nn.Parameter(w.clone()) for w in weights]
    fused = preset.build(iter(fused_params))  # a generator, as get_optim_params returns
    loop = torch.optim.AdamW(loop_params, lr=preset.lr, betas=preset.betas, eps=preset.eps,
                             weight_decay=preset.weight_decay, foreach=False)
    assert fused.defaults["fused"] is True
    for step in range(3):
        grads = [torch.randn_like(w, generator=torch.Generator().manual_seed(step)) for w in weights]
        for params, optimizer in ((fused_params, fused), (loop_params, loop)):
            for p, g in zip(params, grads, strict=True):
                p.grad = g.clone()
            optimizer.step()
    assert all(torch.allclose(a, b, atol=1e-7) for a, b in zip(fused_params, loop_params, strict=True))
    assert all(not torch.equal(a, w) for a, w in zip(fused_params, weights, strict=True))


def test_fused_adamw_falls_back_where_a_device_has_no_fused_step():
    params = [nn.Parameter(torch.zeros(4, device="meta"))]
    optimizer = FusedAdamWConfig(lr=1e-3).build([{"params": iter(params)}])  # a group of a generator
    assert optimizer.param_groups[0]["params"] == params
    assert optimizer.defaults["fused"] is None


@dataclass
class _SavedTrainConfig:
    optimizer: OptimizerConfig


def test_fused_adamw_config_round_trips_through_a_saved_train_config(tmp_path):
    """lerobot-train saves its config (an ``optimizer: OptimizerConfig`` field) with draccus, and
    ``--resume`` parses it back: the type's registered name must come back as this class."""
    saved = _SavedTrainConfig(config().get_optimizer_preset())
    path = tmp_path / "train_config.json"
    with open(path, "w") as f, draccus.config_type("json"):
        draccus.dump(saved, f, indent=4)
    assert '"type": "adamw_fused"' in path.read_text()
    with draccus.config_type("json"):
        loaded = draccus.parse(_SavedTrainConfig, str(path), args=[])
    assert loaded == saved and type(loaded.optimizer) is FusedAdamWConfig
