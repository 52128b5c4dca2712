"""Where a chunk's time goes at DP3's U-Net: the convolutions' matrix products, shape by shape.

Records every matrix product of the U-Net's convolutions during one denoising step (batch 1), replays
them (same rows, same weights, same packed copies) and prints the time and weight bandwidth of each
shape next to this machine's read bandwidth, and how many PyTorch calls one chunk makes. The sum,
times 10 steps, is the part of a chunk that only faster matrix products can shorten; the rest of
``bench_policy.py``'s chunk time is everything else. ``--compile`` profiles a ``compile_model``
chunk instead (its products run inside the compiled graph, so there is nothing to replay).

``--packing`` forces one pre-packed GEMM (``mkl``, ``onednn``) or none instead of the one timed fastest.

    python benchmarks/bench_gemm.py [--dtype float32|bfloat16] [--packing auto|none|mkl|onednn]
        [--repeats 7] [--compile]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from bench_policy import force_packing, read_bandwidth_gbs
from test_modeling import ACTION_DIM, batch, config

from lerobot_attention_dp3 import DP3Config, DP3Policy
from lerobot_attention_dp3.inference import PACKED_GEMMS, GemmInference

GEMM_OPS = ("mkl::_mkl_linear", "mkldnn::_linear_pointwise", "aten::addmm", "aten::mm")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--packing", default="auto", choices=["auto", "none", "mkl", "onednn"],
                        help="the pre-packed GEMM to use (auto: the one timed fastest on the first chunk)")
    parser.add_argument("--compile", action="store_true", help="profile a compile_model chunk, no replay")
    args = parser.parse_args()
    if args.packing not in ("auto", "none"):
        dtype = getattr(torch, args.dtype)
        if args.packing not in PACKED_GEMMS.get(dtype, {}):
            parser.error(f"this torch has no {args.packing} {args.dtype} GEMM")
        force_packing(dtype, args.packing)
    policy = DP3Policy(config(
        DP3Config, unet_preset="dp3", inference_dtype=args.dtype, num_points=1024, compile_model=args.compile,
        cpu_packed_weights=args.packing != "none",
    )).eval()
    obs = {k: v[:1, -1] for k, v in batch(b=1).items() if k != "action"}
    noise = torch.randn(1, 16, ACTION_DIM)
    start = time.perf_counter()
    policy.select_action(obs, noise=noise)  # builds the packed / bf16 / compiled copies
    first_s = time.perf_counter() - start
    _, packing = next(iter(policy._inference_unets.paths.values()))
    how = "timed fastest" if args.packing == "auto" else "forced"
    print(f"{args.dtype}{', compiled' if args.compile else ''}, {torch.get_num_threads()} threads, "
          f"{packing or 'no'} pre-packed weights ({how}); "
          f"first chunk (builds the packed, bf16 or compiled copies) {first_s:.1f} s")
    if not args.compile:
        replay(policy, obs, noise, args.repeats)
    chunks = []
    for _ in range(args.repeats):
        policy.reset()
        start = time.perf_counter()
        policy.select_action(obs, noise=noise)
        chunks.append(time.perf_counter() - start)
    print(f"chunk: fastest {min(chunks):.3f} s of {args.repeats}")
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as trace:
        policy.reset()
        policy.select_action(obs, noise=noise)
    events = [e for e in trace.key_averages() if e.key.startswith(("aten::", "mkl::", "mkldnn::"))]
    gemms = [e for e in events if e.key in GEMM_OPS]
    profiled_ms = sum(e.self_cpu_time_total for e in trace.key_averages()) / 1e3
    gemm_ms = sum(e.self_cpu_time_total for e in gemms) / 1e3
    print(f"one chunk under torch.profiler: {sum(e.count for e in events)} PyTorch calls "
          f"(views and allocations included), {sum(e.count for e in gemms)} of them matrix products; "
          f"{gemm_ms:.0f} ms of the {profiled_ms:.0f} ms profiled are in the matrix products")
    rest = sorted((e for e in events if e.key not in GEMM_OPS),
                  key=lambda e: e.self_cpu_time_total, reverse=True)
    print("the rest, by self time: " + ", ".join(
        f"{e.key} {e.self_cpu_time_total / 1e3:.1f} ms (x{e.count})" for e in rest[:6]))
    print(f"read bandwidth {read_bandwidth_gbs():.1f} GB/s (torch reduction over 1 GB)")
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')})")


def replay(policy: DP3Policy, obs: dict, noise: torch.Tensor, repeats: int) -> None:
    """Record one denoising step's convolution products, replay them and print each shape's rate."""
    calls = []
    matmul = GemmInference._matmul

    def record(self, rows, weight, bias):
        calls.append((self, rows.clone(), weight, bias))
        return matmul(self, rows, weight, bias)

    GemmInference._matmul = record
    try:
        policy.reset()
        policy.select_action(obs, noise=noise)
    finally:
        GemmInference._matmul = matmul
    step = calls[: len(calls) // policy.config.num_inference_steps]

    seconds: dict[tuple, float] = defaultdict(float)
    count: dict[tuple, int] = defaultdict(int)
    with torch.no_grad():
        for _ in range(repeats):
            for module, rows, weight, bias in step:
                key = (tuple(rows.shape), tuple(weight.shape))
                start = time.perf_counter()
                matmul(module, rows, weight, bias)
                seconds[key] += (time.perf_counter() - start) / repeats
        for _, rows, weight, _ in step:
            count[(tuple(rows.shape), tuple(weight.shape))] += 1
    element = torch.empty((), dtype=step[0][2].dtype).element_size()
    print(f"{len(step)} matrix products per denoising step")
    total_s = total_bytes = 0.0
    for key in sorted(seconds, key=seconds.get, reverse=True):
        (m, k), (n, _) = key
        nbytes = n * k * element * count[key]
        total_s += seconds[key]
        total_bytes += nbytes
        print(f"  rows ({m:2d}, {k:5d}) x weight ({n:4d}, {k:5d}) x{count[key]}: "
              f"{seconds[key] * 1e3:6.2f} ms, {nbytes / 1e6:5.0f} MB, "
              f"{nbytes / seconds[key] / 1e9:5.1f} GB/s")
    steps = policy.config.num_inference_steps
    print(f"step: {total_s * 1e3:.1f} ms for {total_bytes / 1e9:.3f} GB of weights "
          f"({total_bytes / total_s / 1e9:.1f} GB/s); x{steps} steps = {total_s * steps:.3f} s per chunk")


if __name__ == "__main__":
    main()
