"""The inference copy of the U-Net (lerobot_attention_dp3.inference): GEMM convolutions, packed weights,
the FiLM schedule, bf16 and compiled copies, and the stock layers that train."""

import logging
import os
import shutil

import pytest
import torch
from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalResidualBlock1d

from lerobot_attention_dp3 import AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.inference import (
    PACKED_GEMMS,
    FiLMEncoder,
    FiLMScheduledUnet,
    GemmInference,
    MatmulConv1d,
    MatmulConvTranspose1d,
    cpu,
)
from lerobot_attention_dp3.inference.gemm import PackedGemm
from tests.test_modeling import ACTION_DIM, batch, config


def inference_unet(policy, b=2):
    """The U-Net ``policy`` samples a batch of ``b`` with (its inference copy where one is configured)."""
    return policy._unet_for_inference(policy.model, b)


def test_training_unet_is_lerobots_and_sampling_uses_the_kernels_on_a_copy():
    policy = DP3Policy(config(DP3Config)).eval()
    trained = policy.model.unet
    convs = [m for m in trained.modules() if isinstance(m, (torch.nn.Conv1d, torch.nn.ConvTranspose1d))]
    assert convs and all(type(m) in (torch.nn.Conv1d, torch.nn.ConvTranspose1d) for m in convs)
    assert not any(isinstance(m, FiLMEncoder) for m in trained.modules())
    fast = inference_unet(policy)
    assert isinstance(fast, FiLMScheduledUnet) and fast.unet is not trained
    assert {type(m) for m in fast.modules() if isinstance(m, torch.nn.Conv1d)} == {MatmulConv1d}
    assert {
        type(m) for m in fast.modules() if isinstance(m, torch.nn.ConvTranspose1d)
    } == {MatmulConvTranspose1d}
    # float32: the copy shares the weights (no second copy), and its state dict keys are the U-Net's.
    assert all(p is q for p, q in zip(fast.unet.parameters(), trained.parameters(), strict=True))
    assert list(fast.unet.state_dict()) == list(trained.state_dict())
    assert inference_unet(policy) is fast  # cached


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_fast_inference_off_gives_the_same_actions(dtype):
    torch.manual_seed(0)
    fast = AttentionDP3Policy(config(inference_dtype=dtype)).eval()
    stock = AttentionDP3Policy(config(inference_dtype=dtype, fast_inference=False)).eval()
    stock.load_state_dict(fast.state_dict())
    if dtype == "float32":
        assert inference_unet(stock) is stock.model.unet
    assert not any(isinstance(m, (GemmInference, FiLMEncoder)) for m in inference_unet(stock).modules())
    noise = torch.randn(2, 16, ACTION_DIM)
    a, b = fast.predict_action_chunk(batch(), noise=noise), stock.predict_action_chunk(batch(), noise=noise)
    assert torch.allclose(a, b, atol=1e-5 if dtype == "float32" else 0.05)


def test_copy_follows_training_updates():
    torch.manual_seed(0)
    policy = DP3Policy(config(DP3Config)).eval()
    noise = torch.randn(2, 16, ACTION_DIM)
    before = policy.predict_action_chunk(batch(), noise=noise)
    with torch.no_grad():
        for p in policy.model.unet.parameters():
            p.mul_(0.5)
    after = policy.predict_action_chunk(batch(), noise=noise)
    stock = DP3Policy(config(DP3Config, fast_inference=False)).eval()
    stock.load_state_dict(policy.state_dict())
    assert not torch.allclose(before, after)
    assert torch.allclose(after, stock.predict_action_chunk(batch(), noise=noise), atol=1e-5)


def test_bf16_inference_is_close_to_fp32():
    torch.manual_seed(0)
    policy = AttentionDP3Policy(config()).eval()
    bf16 = AttentionDP3Policy(config(inference_dtype="bfloat16")).eval()
    bf16.load_state_dict(policy.state_dict())
    noise = torch.randn(2, 16, ACTION_DIM)
    a, b = policy.predict_action_chunk(batch(), noise=noise), bf16.predict_action_chunk(batch(), noise=noise)
    assert b.dtype == torch.float32 and torch.isfinite(b).all()
    assert (a - b).abs().max() < 0.05




@pytest.mark.parametrize(
    "cin, cout, kernel, stride, padding", [(6, 16, 5, 1, 2), (16, 16, 3, 2, 1), (32, 6, 1, 1, 0)]
)
def test_matmul_conv_equals_torch_conv(cin, cout, kernel, stride, padding):
    conv = torch.nn.Conv1d(cin, cout, kernel, stride, padding)
    fast = MatmulConv1d(cin, cout, kernel, stride, padding)
    fast.load_state_dict(conv.state_dict())
    for length in (16, 8, 4):
        x = torch.randn(3, cin, length, requires_grad=True)
        assert torch.allclose(fast(x), conv(x), atol=1e-5)
        grad_fast = torch.autograd.grad(fast(x).sum(), x)[0]
        assert torch.allclose(grad_fast, torch.autograd.grad(conv(x).sum(), x)[0], atol=1e-5)


@pytest.mark.parametrize(
    "cin, cout, kernel, stride, padding, output_padding",
    [(16, 16, 4, 2, 1, 0), (6, 10, 3, 1, 1, 0), (8, 4, 4, 2, 1, 1), (5, 7, 5, 3, 0, 0)],
)
def test_matmul_conv_transpose_equals_torch(cin, cout, kernel, stride, padding, output_padding):
    conv = torch.nn.ConvTranspose1d(cin, cout, kernel, stride, padding, output_padding)
    fast = MatmulConvTranspose1d(cin, cout, kernel, stride, padding, output_padding)
    fast.load_state_dict(conv.state_dict())
    for length in (8, 4, 1):
        x = torch.randn(2, cin, length, requires_grad=True)
        assert fast(x).shape == conv(x).shape
        assert torch.allclose(fast(x), conv(x), atol=1e-5)
        grad_fast = torch.autograd.grad(fast(x).sum(), x)[0]
        assert torch.allclose(grad_fast, torch.autograd.grad(conv(x).sum(), x)[0], atol=1e-5)


def packed_gemms():
    """Every (dtype, pre-packed GEMM) the test suite knows, skipped where this torch lacks it."""
    return [
        pytest.param(
            d, name,
            marks=pytest.mark.skipif(name not in PACKED_GEMMS.get(d, {}), reason=f"no {name} {d} GEMM here"),
        )
        for d, name in ((torch.float32, "mkl"), (torch.float32, "onednn"), (torch.bfloat16, "onednn"))
    ]


@pytest.mark.parametrize(("dtype", "packing"), packed_gemms())
def test_packed_weights_follow_weight_updates_and_stay_out_of_copies(dtype, packing):
    import copy

    conv = torch.nn.Conv1d(32, 64, 5, 1, 2).to(dtype)
    fast = MatmulConv1d(32, 64, 5, 1, 2).to(dtype)
    fast.load_state_dict(conv.state_dict())
    fast.packing = packing
    fast.PACK_MIN_WEIGHTS = 0  # this test's weight is small; the policy packs only large ones
    tol = {"atol": 1e-4} if dtype == torch.float32 else {"atol": 0.1, "rtol": 0.02}
    first_tol = {"atol": 1e-5} if dtype == torch.float32 else tol
    x = torch.randn(1, 32, 16).to(dtype)
    with torch.no_grad():
        reference = torch.nn.functional.conv1d(x.float(), conv.weight.float(), conv.bias.float(), padding=2)
        assert torch.allclose(fast(x).float(), reference, **first_tol)
        assert fast._packed is not None
        packed = fast._packed[1]
        assert torch.equal(fast(x), fast(x)) and fast._packed[1] is packed  # reused
        # An optimiser-style in-place update and a state-dict load both invalidate the packed copy.
        fast.weight.mul_(-2.0)
        assert torch.allclose(fast(x).float(), -2 * reference + 3 * conv.bias.float()[:, None], **tol)
        conv.weight.normal_()
        fast.load_state_dict(conv.state_dict())
        assert torch.allclose(fast(x).float(), conv(x).float(), **tol)
        # Another row count repacks rather than multiplying with the wrong layout.
        x3 = torch.randn(3, 32, 8).to(dtype)
        assert torch.allclose(fast(x3).float(), conv(x3).float(), **tol)
        assert fast._packed[0][:3] == (24, dtype, packing)
        # Another GEMM repacks in its own layout; none gives the plain product.
        for other in (*PACKED_GEMMS[dtype], None):
            fast.packing = other
            assert torch.allclose(fast(x3).float(), conv(x3).float(), **tol)
            assert other is None or fast._packed[0][2] == other
        fast.packing = packing
    assert set(fast.state_dict()) == {"weight", "bias"}
    assert copy.deepcopy(fast)._packed is None and fast._packed is not None
    # Training (gradients on) never uses the packed copy.
    x.requires_grad_(True)
    torch.autograd.grad(fast(x).sum(), x)


@pytest.mark.parametrize("caller", [torch.no_grad, torch.inference_mode])
@pytest.mark.parametrize(("dtype", "packing"), packed_gemms())
def test_packed_and_unpacked_policies_give_the_same_actions(dtype, packing, caller, monkeypatch, caplog):
    """Also under torch.inference_mode(), as LeRobot's sync rollout and the simulated evaluation call the
    policy: a bf16 copy cast there once had no version counter, so its packed GEMM failed and was dropped."""
    monkeypatch.setattr(GemmInference, "PACK_MIN_WEIGHTS", 0)  # pack the tiny preset's layers too
    monkeypatch.setattr(cpu, "MIN_PACKING_SPEEDUP", 0.0)  # the packed path wins whatever the timing says
    monkeypatch.setitem(PACKED_GEMMS, dtype, {packing: PACKED_GEMMS[dtype][packing]})  # the one to test
    name = "float32" if dtype == torch.float32 else "bfloat16"
    torch.manual_seed(0)
    packed = DP3Policy(config(DP3Config, inference_dtype=name)).eval()
    plain = DP3Policy(config(DP3Config, inference_dtype=name, cpu_packed_weights=False)).eval()
    plain.load_state_dict(packed.state_dict())
    noise = torch.randn(2, 16, ACTION_DIM)
    with caller(), caplog.at_level(logging.WARNING, logger=cpu.__name__):
        a = packed.predict_action_chunk(batch(), noise=noise)
        b = plain.predict_action_chunk(batch(), noise=noise)
    assert "fails on this CPU" not in caplog.text

    def layers(policy):
        return [m for m in inference_unet(policy).modules() if isinstance(m, GemmInference)]

    assert all(m._packed is not None and m._packed[0][1:3] == (dtype, packing) for m in layers(packed))
    assert not any(m._packed is not None for m in layers(plain))
    assert torch.allclose(a, b, atol=1e-4 if dtype == torch.float32 else 0.02)


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_a_policy_built_under_inference_mode_is_refused_with_the_fix(dtype):
    with torch.inference_mode():
        policy = DP3Policy(config(DP3Config, inference_dtype=dtype)).eval()
        with pytest.raises(RuntimeError, match=r"build or load the policy outside inference mode"):
            policy.predict_action_chunk(batch())
    # Built outside and called inside, as LeRobot's sync rollout does, it samples.
    policy = DP3Policy(config(DP3Config, inference_dtype=dtype)).eval()
    with torch.inference_mode():
        assert torch.isfinite(policy.predict_action_chunk(batch())).all()


def test_bf16_unet_holds_no_float32_weights():
    policy = AttentionDP3Policy(config(inference_dtype="bfloat16")).eval()
    unet = inference_unet(policy)
    assert {p.dtype for p in unet.parameters()} == {torch.bfloat16}
    assert not any(p.requires_grad for p in unet.parameters())
    assert {p.dtype for p in policy.model.unet.parameters()} == {torch.float32}
    assert all(
        p.data_ptr() != q.data_ptr()
        for p, q in zip(unet.parameters(), policy.model.unet.parameters(), strict=False)
    )


@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_film_encoders_run_once_per_chunk_and_match_step_by_step_sampling(dtype):
    torch.manual_seed(0)
    policy = DP3Policy(config(DP3Config, inference_dtype=dtype)).eval()
    unet = inference_unet(policy)
    encoders = [m for m in unet.modules() if isinstance(m, FiLMEncoder)]
    blocks = [m for m in unet.modules() if isinstance(m, DiffusionConditionalResidualBlock1d)]
    assert encoders and len(encoders) == len(blocks)
    calls = []
    for encoder in encoders:
        encoder[1].register_forward_hook(lambda module, args, out: calls.append(args[0].shape[0]))
    noise = torch.randn(2, 16, ACTION_DIM)
    scheduled = policy.predict_action_chunk(batch(), noise=noise)
    # One product per encoder for the whole chunk, over the 10 DDIM steps x batch 2 rows.
    assert calls == [10 * 2] * len(encoders)
    assert all(e.schedule is None and e._rows is None for e in encoders)  # released after the run
    calls.clear()
    # The same copy called step by step (the wrapped U-Net, no schedule) gives the same chunk.
    global_cond = policy.model._prepare_global_conditioning(batch())
    stepwise = policy.model.conditional_sample(2, global_cond, noise=noise, unet=unet.unet)
    start = policy.config.n_obs_steps - 1
    assert calls == [2] * len(encoders) * 10
    assert torch.allclose(
        scheduled, stepwise[:, start : start + 8].float(), atol=1e-5 if dtype == "float32" else 1e-2
    )
    # Two runs on one global_cond tensor each get their own schedule.
    calls.clear()
    with torch.no_grad():
        first = policy.model.conditional_sample(2, global_cond, noise=noise, unet=unet)
        second = policy.model.conditional_sample(2, global_cond, noise=noise, unet=unet)
    assert calls == [10 * 2] * len(encoders) * 2 and torch.equal(first, second)


def test_film_schedule_falls_back_when_the_unet_is_called_in_another_order(caplog):
    torch.manual_seed(0)
    policy = DP3Policy(config(DP3Config)).eval()
    unet = inference_unet(policy)
    global_cond = torch.randn(1, policy.model.global_cond_dim)
    x = torch.randn(1, 16, ACTION_DIM)
    with torch.no_grad():
        expected = unet.unet(x, torch.tensor([7]), global_cond=global_cond)
        got = unet(x, torch.tensor([7]), global_cond=global_cond)  # the run's first timestep is not 7
    assert unet.timesteps[0] != 7
    assert torch.equal(expected, got)
    assert "computing it per step" in caplog.text


def test_bf16_copy_follows_load_state_dict():
    torch.manual_seed(0)
    policy = DP3Policy(config(DP3Config, inference_dtype="bfloat16")).eval()
    other = DP3Policy(config(DP3Config, inference_dtype="bfloat16")).eval()
    noise = torch.randn(2, 16, ACTION_DIM)
    before = policy.predict_action_chunk(batch(), noise=noise)
    policy.load_state_dict(other.state_dict())
    after = policy.predict_action_chunk(batch(), noise=noise)
    assert not torch.allclose(before, after)
    assert torch.equal(after, other.predict_action_chunk(batch(), noise=noise))


# What inductor compiles its CPU kernels with (its own search: $CXX, else g++).
needs_cpp_compiler = pytest.mark.skipif(
    shutil.which(os.environ.get("CXX", "g++")) is None, reason="torch.compile on CPU needs a C++ compiler"
)


def counting_compile(monkeypatch):
    """Wrap ``torch.compile`` so a test can count the compiles; returns the list of compiled functions."""
    compiled, real = [], torch.compile

    def compile_and_count(fn, **kwargs):
        compiled.append(fn)
        return real(fn, **kwargs)

    monkeypatch.setattr(torch, "compile", compile_and_count)
    return compiled


@needs_cpp_compiler
def test_compiled_fp32_inference_matches_eager(monkeypatch):
    compiles = counting_compile(monkeypatch)
    torch.manual_seed(0)
    eager = AttentionDP3Policy(config()).eval()
    compiled = AttentionDP3Policy(config(compile_model=True)).eval()
    compiled.load_state_dict(eager.state_dict())
    noise = torch.randn(2, 16, ACTION_DIM)
    expected = eager.predict_action_chunk(batch(), noise=noise)
    assert torch.allclose(compiled.predict_action_chunk(batch(), noise=noise), expected, atol=1e-4)
    assert torch.allclose(compiled.predict_action_chunk(batch(), noise=noise), expected, atol=1e-4)
    assert len(compiles) == 1  # compiled once, reused by the second chunk
    # The compiled copy shares the float32 weights and computes its own FiLM rows and packed GEMMs.
    unet = compiles[0].__self__
    assert unet is inference_unet(compiled) and unet is not compiled.model.unet
    assert all(p is q for p, q in zip(unet.parameters(), compiled.model.unet.parameters(), strict=True))
    assert not any(isinstance(m, FiLMEncoder) for m in unet.modules())
    # Frozen weights: inductor packed them itself (the tiny preset's weights are too small for eager
    # packing), and the process-wide inductor setting is left as it was.
    if torch.float32 in PACKED_GEMMS:
        with torch.profiler.profile() as trace:
            compiled.predict_action_chunk(batch(), noise=noise)
        assert "mkl::_mkl_linear" in {event.key for event in trace.key_averages()}
    assert torch._inductor.config.freezing is False


@needs_cpp_compiler
def test_compiled_bf16_inference_is_close_to_eager_and_follows_new_weights(monkeypatch):
    compiles = counting_compile(monkeypatch)
    torch.manual_seed(0)
    eager = DP3Policy(config(DP3Config, inference_dtype="bfloat16")).eval()
    other = DP3Policy(config(DP3Config, inference_dtype="bfloat16")).eval()
    compiled = DP3Policy(config(DP3Config, inference_dtype="bfloat16", compile_model=True)).eval()
    compiled.load_state_dict(eager.state_dict())
    noise = torch.randn(2, 16, ACTION_DIM)
    before = compiled.predict_action_chunk(batch(), noise=noise)
    if torch.bfloat16 in PACKED_GEMMS:  # frozen: inductor packed the bf16 weights itself
        with torch.profiler.profile() as trace:
            compiled.predict_action_chunk(batch(), noise=noise)
        assert "mkldnn::_linear_pointwise" in {event.key for event in trace.key_averages()}
    assert before.dtype == torch.float32
    # bf16 rounding differs between the compiled and the eager graph.
    assert torch.allclose(before, eager.predict_action_chunk(batch(), noise=noise), atol=0.05)
    # Frozen weights are constants of the compiled graph: new weights must give a new compile.
    compiled.load_state_dict(other.state_dict())
    after = compiled.predict_action_chunk(batch(), noise=noise)
    assert len(compiles) == 2
    assert not torch.allclose(before, after, atol=0.05)
    assert torch.allclose(after, other.predict_action_chunk(batch(), noise=noise), atol=0.05)


def test_compile_failure_warns_and_runs_eagerly(monkeypatch, caplog):
    def broken_compile(fn, **kwargs):
        def fail(*args, **kw):
            raise RuntimeError("no C++ compiler found")

        return fail

    monkeypatch.setattr(torch, "compile", broken_compile)
    torch.manual_seed(0)
    eager = DP3Policy(config(DP3Config)).eval()
    policy = DP3Policy(config(DP3Config, compile_model=True)).eval()
    policy.load_state_dict(eager.state_dict())
    noise = torch.randn(2, 16, ACTION_DIM)
    got = policy.predict_action_chunk(batch(), noise=noise)
    assert "torch.compile failed (RuntimeError: no C++ compiler found)" in caplog.text
    assert "compile_model=false" in caplog.text
    assert torch.equal(got, eager.predict_action_chunk(batch(), noise=noise))
    assert isinstance(inference_unet(policy), FiLMScheduledUnet)  # no retry: the eager copy from now on
    assert policy._inference_unets.compile_failed


def test_lerobot_rollout_compile_wrapper_leaves_the_policy_method_eager():
    # `lerobot-rollout --use_torch_compile=true` wraps predict_action_chunk in torch.compile (LeRobot's
    # rollout/context.py); the method opts out, so the only compile is compile_model's U-Net.
    graphs = []

    def recording_backend(graph_module, example_inputs):
        graphs.append(graph_module)
        return graph_module.forward

    torch.manual_seed(0)
    policy = DP3Policy(config(DP3Config)).eval()
    noise = torch.randn(2, 16, ACTION_DIM)
    expected = policy.predict_action_chunk(batch(), noise=noise)
    policy.predict_action_chunk = torch.compile(policy.predict_action_chunk, backend=recording_backend)
    assert torch.equal(policy.predict_action_chunk(batch(), noise=noise), expected)
    assert graphs == []


def test_auto_precision_is_bf16_for_large_unets_on_a_cpu_with_bf16_units(monkeypatch):
    assert cpu.cpuinfo_has_bf16("processor : 0\nflags : fpu sse2 avx512f avx512_bf16 amx_tile\n")
    assert cpu.cpuinfo_has_bf16("Features : fp asimd sve bf16 i8mm\n")
    assert not cpu.cpuinfo_has_bf16("flags : fpu sse2 avx2 avx512f avx512bw\nmodel name : bf16 chip\n")
    on_cpu, on_cuda = torch.device("cpu"), torch.device("cuda")
    large, small = 1_020_000_000, 22_000_000  # DP3's U-Net and the small preset, float32 bytes
    assert cpu.inference_dtype("float32", on_cpu, True, large) == (torch.float32, "inference_dtype=float32")
    assert cpu.inference_dtype("bfloat16", on_cuda, True, small)[0] == torch.bfloat16
    monkeypatch.setattr(cpu, "native_bf16_cpu", lambda: False)
    assert cpu.inference_dtype("auto", on_cpu, True, large) == (
        torch.float32, "auto: float32, no native bf16 GEMM on this CPU")
    monkeypatch.setattr(cpu, "native_bf16_cpu", lambda: True)
    assert cpu.inference_dtype("auto", on_cuda, True, large) == (torch.float32, "auto: float32 on cuda")
    # LeRobot's stock bf16 convolutions are slow on CPU.
    assert cpu.inference_dtype("auto", on_cpu, False, large)[0] == torch.float32
    if torch.bfloat16 in PACKED_GEMMS:
        assert cpu.inference_dtype("auto", on_cpu, True, large) == (
            torch.bfloat16, "auto: bfloat16 for 973 MB of float32 U-Net weights on a CPU with native bf16 "
            "units")
        assert cpu.inference_dtype("auto", on_cpu, True, small) == (
            torch.float32, "auto: float32 for 21 MB of float32 U-Net weights (bf16 from 256 MB)")
        assert cpu.inference_dtype("auto", on_cpu, True, cpu.BF16_MIN_WEIGHT_BYTES)[0] == torch.float32
        assert cpu.inference_dtype("auto", on_cpu, True, cpu.BF16_MIN_WEIGHT_BYTES + 4)[0] == torch.bfloat16
    with pytest.raises(ValueError, match=r"inference_dtype='fp16'.*auto, float32, bfloat16"):
        cpu.inference_dtype("fp16", on_cpu, True, small)
    with pytest.raises(ValueError, match="inference_dtype='fp16'"):
        config(DP3Config, inference_dtype="fp16")


def _timed_by_path(monkeypatch, seconds):
    """Make choose_packing's timing deterministic: a timed call "takes" ``seconds(dtype, packing)``, read off
    the GEMM convolutions it ran through. Returns the list of the (dtype, packing) paths timed."""
    timed, ran = [], []
    real_forward = MatmulConv1d.forward

    def forward(self, x):
        ran.append((self.weight.dtype, self.packing))
        return real_forward(self, x)

    def fastest_call_s(call, repeats=3):
        ran.clear()
        with torch.no_grad():
            call()
        timed.append(ran[0])
        return seconds(*ran[0])

    monkeypatch.setattr(MatmulConv1d, "forward", forward)
    monkeypatch.setattr(cpu, "fastest_call_s", fastest_call_s)
    return timed


FLOAT32_GEMMS = list(PACKED_GEMMS.get(torch.float32, {}))


@pytest.mark.skipif(not FLOAT32_GEMMS, reason="no packed float32 GEMM here")
@pytest.mark.parametrize("fastest", [None, *FLOAT32_GEMMS])
def test_packing_is_chosen_by_timing_once_and_logged(fastest, monkeypatch, caplog):
    monkeypatch.setattr(GemmInference, "PACK_MIN_WEIGHTS", 0)
    policy = DP3Policy(config(DP3Config, inference_dtype="float32")).eval()
    timed = _timed_by_path(monkeypatch, lambda dtype, packing: 0.5 if packing == fastest else 1.0)
    with caplog.at_level(logging.INFO, logger=cpu.__name__):
        unet = inference_unet(policy)
    # Every path, plain first, each GEMM of this torch after it.
    assert timed == [(torch.float32, None), *((torch.float32, name) for name in FLOAT32_GEMMS)]
    layers = [m for m in unet.modules() if isinstance(m, GemmInference)]
    assert layers and all(m.packing == fastest for m in layers)
    assert list(policy._inference_unets.paths.values()) == [(torch.float32, fastest)]
    names = {None: "float32 plain", "mkl": "float32 with MKL pre-packed weights",
             "onednn": "float32 with oneDNN pre-packed weights"}
    times = ", ".join(f"{names[p]} {500.0 if p == fastest else 1000.0} ms" for p in (None, *FLOAT32_GEMMS))
    assert f"{times}; using {names[fastest]}." in caplog.text
    with torch.no_grad():
        next(policy.model.unet.parameters()).add_(1e-3)
    assert inference_unet(policy) is not unet and len(timed) == 1 + len(FLOAT32_GEMMS)  # not timed again
    noise = torch.randn(2, 16, ACTION_DIM)
    assert torch.isfinite(policy.predict_action_chunk(batch(), noise=noise)).all()


def test_packing_needs_a_clear_gain_and_a_failing_gemm_is_skipped(monkeypatch, caplog):
    monkeypatch.setattr(GemmInference, "PACK_MIN_WEIGHTS", 0)

    def broken_pack(weight, rows):
        raise RuntimeError("could not create a primitive")

    def unused_product(rows, packed, weight, bias):
        raise AssertionError("never reached: the pack failed")

    def copying_pack(weight, rows):  # a "packed layout" that is a copy of the weight
        return weight.clone()

    def product(rows, packed, weight, bias):
        return torch.nn.functional.linear(rows, packed, bias)

    seconds = {None: 1.0, "close": 0.97, "broken": 0.1}
    monkeypatch.setitem(PACKED_GEMMS, torch.float32, {
        "close": PackedGemm(copying_pack, product), "broken": PackedGemm(broken_pack, unused_product),
    })
    timed = _timed_by_path(monkeypatch, lambda dtype, packing: seconds[packing])
    policy = DP3Policy(config(DP3Config, inference_dtype="float32")).eval()
    with caplog.at_level(logging.INFO, logger=cpu.__name__):
        unet = inference_unet(policy)
    assert timed == [(torch.float32, None), (torch.float32, "close")]  # "broken" raised while warming up
    assert ("float32 with broken pre-packed weights fails on this CPU (could not create a primitive)"
            in caplog.text)
    # 0.97 s against 1.0 s is under MIN_PACKING_SPEEDUP: the plain product, one copy of the weights.
    assert list(policy._inference_unets.paths.values()) == [(torch.float32, None)]
    layers = [m for m in unet.modules() if isinstance(m, GemmInference)]
    assert layers and all(m.packing is None and m._packed is None for m in layers)
    noise = torch.randn(2, 16, ACTION_DIM)
    assert torch.isfinite(policy.predict_action_chunk(batch(), noise=noise)).all()


@pytest.mark.skipif(torch.bfloat16 not in PACKED_GEMMS, reason="no bf16 GEMM here")
@pytest.mark.parametrize("large", [True, False])
def test_auto_precision_follows_the_unets_size_whatever_the_timing(large, monkeypatch, caplog):
    monkeypatch.setattr(cpu, "native_bf16_cpu", lambda: True)
    monkeypatch.setattr(GemmInference, "PACK_MIN_WEIGHTS", 0)  # time the tiny preset's packing too
    policy = DP3Policy(config(DP3Config, inference_dtype="auto")).eval()
    weight_bytes = sum(p.numel() * 4 for p in policy.model.unet.parameters())
    monkeypatch.setattr(cpu, "BF16_MIN_WEIGHT_BYTES", weight_bytes - 1 if large else weight_bytes)
    # Timed as if float32 were far faster: the precision is not a timing's outcome.
    timed = _timed_by_path(monkeypatch, lambda dtype, packing: 0.1 if dtype == torch.float32 else 1.0)
    with caplog.at_level(logging.INFO, logger="lerobot_attention_dp3.inference"):
        unet = inference_unet(policy)
    chosen = torch.bfloat16 if large else torch.float32
    assert {p.dtype for p in unet.parameters()} == {chosen}
    assert timed and {dtype for dtype, _ in timed} == {chosen}  # only the chosen precision's GEMMs
    assert f"auto: {'bfloat16' if large else 'float32'} for" in caplog.text
    noise = torch.randn(2, 16, ACTION_DIM)
    assert torch.isfinite(policy.predict_action_chunk(batch(), noise=noise)).all()


@needs_cpp_compiler
@pytest.mark.skipif("mkl" not in PACKED_GEMMS.get(torch.float32, {}), reason="no MKL float32 GEMM here")
@pytest.mark.parametrize("fastest", ["mkl", "copy"])
def test_compiled_copy_runs_the_gemm_timed_fastest(fastest, monkeypatch):
    """A compiled float32 copy runs its products on the GEMM the first chunk timed fastest: left to
    inductor where that is inductor's own (MKL's), through packed_linear with the layers' packed weights
    otherwise, each packed once."""
    monkeypatch.setattr(GemmInference, "PACK_MIN_WEIGHTS", 0)
    packs = []

    def copying_pack(weight, rows):  # a "packed layout" that is a copy of the weight, counted
        packs.append(weight.shape)
        return weight.clone()

    def product(rows, packed, weight, bias):
        return torch.nn.functional.linear(rows, packed, bias)

    gemms = {"mkl": PACKED_GEMMS[torch.float32]["mkl"], "copy": PackedGemm(copying_pack, product)}
    monkeypatch.setitem(PACKED_GEMMS, torch.float32, gemms)
    torch.manual_seed(0)
    eager = DP3Policy(config(DP3Config, inference_dtype="float32", cpu_packed_weights=False)).eval()
    compiled = DP3Policy(config(DP3Config, inference_dtype="float32", compile_model=True)).eval()
    compiled.load_state_dict(eager.state_dict())
    model = compiled.model
    with pytest.MonkeyPatch.context() as timing:  # the timing's hooks stay out of the compiled graph
        timed = _timed_by_path(timing, lambda dtype, packing: 0.5 if packing == fastest else 1.0)
        unets = compiled._inference_unets
        path = unets.path(model.unet, model.sampling_timesteps(), 2, model.global_cond_dim)
    assert path == (torch.float32, fastest)
    assert timed == [(torch.float32, None), (torch.float32, "mkl"), (torch.float32, "copy")]  # eagerly
    noise = torch.randn(2, 16, ACTION_DIM)
    expected = eager.predict_action_chunk(batch(), noise=noise)
    assert torch.allclose(compiled.predict_action_chunk(batch(), noise=noise), expected, atol=1e-4)
    assert list(compiled._inference_unets.paths.values()) == [(torch.float32, fastest)]  # not timed again
    packs.clear()
    with torch.profiler.profile() as trace:
        chunk = compiled.predict_action_chunk(batch(), noise=noise)
    assert torch.allclose(chunk, expected, atol=1e-4)
    ops = {event.key for event in trace.key_averages()}
    layers = [m for m in inference_unet(compiled).modules() if isinstance(m, GemmInference)]
    if fastest == "mkl":
        assert "mkl::_mkl_linear" in ops and "lerobot_attention_dp3::packed_linear" not in ops
        assert all(m.packing is None and m._packed is None for m in layers)
    else:
        assert "lerobot_attention_dp3::packed_linear" in ops
        assert layers and all(m.packing == "copy" and m._packed is not None for m in layers)
        assert packs == []  # packed on the first chunk, not again


def test_nothing_is_timed_with_one_path(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("timed")

    monkeypatch.setattr(cpu, "fastest_call_s", fail)
    off = DP3Policy(config(DP3Config, inference_dtype="float32", cpu_packed_weights=False)).eval()
    assert not any(m.packing for m in inference_unet(off).modules() if isinstance(m, GemmInference))
    small = DP3Policy(config(DP3Config, inference_dtype="float32")).eval()  # no layer large enough to pack
    assert cpu.packable_layers(inference_unet(small)) == []
    assert list(small._inference_unets.paths.values()) == [(torch.float32, None)]
