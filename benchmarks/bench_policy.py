"""Policy latency and memory: dp3 vs attention_dp3 at the same U-Net, fp32 vs bf16, and the CPU floor.

On CPU each precision runs with each pre-packed GEMM this torch has for it, forced on
(``float32-mkl``, ``float32-onednn``, ``bfloat16-onednn``), and with a single copy of the weights
(``-single``: ``cpu_packed_weights=false``), and ``auto`` runs the defaults (``inference_dtype=auto``:
the precision by the CPU's bf16 units and the U-Net's size, the packing by timing on the first chunk):
the lines at the end say which path it took and whether that was the fastest measured. ``--compile``
adds both dtypes with ``compile_model`` (``float32-compiled``, ``bfloat16-compiled``); their first call,
which compiles, is printed apart.

Each configuration runs in its own subprocess (clean peak-memory figures). For each it prints the median
latency of a chunk-producing ``select_action`` call (batch 1, preprocessed observation, 10 DDIM steps,
under ``torch.inference_mode()`` as LeRobot's sync rollout calls it),
the fastest such call (less exposed to a shared machine's bursts of noise) and the process's peak
resident memory. On CPU each run also measures the memory read bandwidth right after its chunks, and
for DP3's U-Net every path is set against the floor its own run's bandwidth implies (fp32 weights
streamed once per denoising step; bf16 half the bytes). It also prints the action difference bf16
inference causes for the same noise.

    python benchmarks/bench_policy.py [--presets dp3 small] [--device cuda] [--repeats 5] [--compile]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time

import numpy as np
import torch

from lerobot_attention_dp3.inference import cpu
from lerobot_attention_dp3.inference.gemm import PACKED_GEMMS

# Variant suffixes that name no pre-packed GEMM ("float32", "float32-single", "float32-compiled").
NOT_A_GEMM = ("", "single", "compiled")


def read_bandwidth_gbs(size_mb: int = 1024, repeats: int = 5) -> float:
    """Memory read bandwidth measured with a large torch reduction (all threads), GB/s."""
    a = torch.ones(size_mb * 2**20 // 4)
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        a.sum()
        best = min(best, time.perf_counter() - start)
    return a.numel() * 4 / best / 1e9


def force_packing(dtype: torch.dtype, name: str) -> None:
    """Make ``name`` the only pre-packed GEMM of ``dtype`` in this process, and let it win the first
    chunk's timing whatever it measures: a forced path."""
    PACKED_GEMMS[dtype] = {name: PACKED_GEMMS[dtype][name]}
    cpu.MIN_PACKING_SPEEDUP = 0.0


def peak_rss_mb() -> float:
    """This process's peak resident memory, MB. ``VmHWM`` rather than ``ru_maxrss``: on Linux a child's
    ``ru_maxrss`` keeps the parent's peak across ``exec``."""
    try:
        with open("/proc/self/status") as status:
            return next(int(line.split()[1]) for line in status if line.startswith("VmHWM:")) / 1024
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(policy_type: str, preset: str, variant: str, device: str, repeats: int) -> dict:
    sys.path.insert(0, "tests")
    from test_modeling import ACTION_DIM, batch, config

    from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy

    cfg_cls, policy_cls = (
        (DP3Config, DP3Policy) if policy_type == "dp3" else (AttentionDP3Config, AttentionDP3Policy)
    )
    torch.manual_seed(0)
    dtype_name, _, path = variant.partition("-")
    if path not in NOT_A_GEMM:
        force_packing(getattr(torch, dtype_name), path)
    policy = policy_cls(config(
        cfg_cls, unet_preset=preset, inference_dtype=dtype_name, num_points=1024, device=device,
        cpu_packed_weights=path != "single", compile_model=path == "compiled",
    ))
    policy = policy.to(device).eval()
    obs = {k: v[:1, -1].to(device) for k, v in batch(b=1).items() if k != "action"}
    noise = torch.randn(1, 16, ACTION_DIM, generator=torch.Generator().manual_seed(1)).to(device)
    times = []
    with torch.inference_mode():  # as LeRobot's sync rollout engine calls the policy
        for i in range(repeats + 1):
            policy.reset()
            if device == "cuda":
                torch.cuda.synchronize()
            start = time.perf_counter()
            action = policy.select_action(obs, noise=noise)
            if device == "cuda":
                torch.cuda.synchronize()
            if i:
                times.append(time.perf_counter() - start)
            else:
                first = time.perf_counter() - start
        chunk = policy.predict_action_chunk(obs, noise=noise).cpu()
    peak = peak_rss_mb()
    if device == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
    # This run's own read bandwidth, right after its chunks (and after its peak memory was read): on a
    # shared machine it moved 28-61 GB/s within a day, so a floor measured once would not be this run's.
    bandwidth = read_bandwidth_gbs() if device == "cpu" else float("nan")
    return {
        "policy": policy_type, "preset": preset, "dtype": variant, "device": device, "first_s": first,
        "params_m": sum(p.numel() for p in policy.model.parameters()) / 1e6,
        "latency_s": statistics.median(times), "fastest_s": min(times), "peak_mb": peak,
        "bandwidth_gbs": bandwidth,
        "chunk": chunk.tolist(), "action": action.tolist(),
        **dict(zip(("resolved_dtype", "packing"), _path_taken(policy), strict=True)),
    }


def _path_taken(policy) -> tuple[str, str | None]:
    """The (dtype, packing) the policy's batch-1 chunks ran with (see InferenceUnets.path)."""
    paths = policy._inference_unets.paths
    dtype, packing = next(iter(paths.values())) if paths else (torch.float32, None)
    return str(dtype).removeprefix("torch."), packing


def fastest_path(runs: dict, variants: list[str], policy_type: str, dtype: str) -> tuple[str, dict]:
    """The fastest measured eager path of ``dtype`` (by median chunk): its variant name and run."""
    names = [v for v in variants if v.startswith(dtype) and not v.endswith("-compiled")]
    name = min(names, key=lambda v: runs[policy_type, v]["latency_s"])
    return name, runs[policy_type, name]


def run_subprocess(args: list[str]) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--child", *args], capture_output=True, text=True, check=True
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", nargs="+", default=["dp3", "small"])
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=3, help="interleaved runs per configuration (median)")
    parser.add_argument("--compile", action="store_true", help="also run both dtypes with compile_model")
    parser.add_argument("--child", nargs=4, metavar=("TYPE", "PRESET", "VARIANT", "DEVICE"))
    args = parser.parse_args()
    if args.child:
        print(json.dumps(measure(*args.child, repeats=args.repeats)))
        return
    mem = "peak GPU MB" if args.device == "cuda" else "peak RSS MB"
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, device {args.device}")
    if args.device == "cpu":
        variants = [
            f"{name}-{path}" for dtype, name in ((torch.float32, "float32"), (torch.bfloat16, "bfloat16"))
            for path in (*PACKED_GEMMS.get(dtype, {}), "single")
        ]
        variants.append("auto")
    else:
        variants = ["float32", "bfloat16", "auto"]
    if args.compile:
        variants += ["float32-compiled", "bfloat16-compiled"]
    for preset in args.presets:
        # Interleave the configurations over several rounds and keep the median: one run can be slowed
        # by the machine, and the dp3 / attention_dp3 gap is a few percent.
        rounds: dict[tuple[str, str], list[dict]] = {}
        for _ in range(args.rounds):
            for policy_type in ("dp3", "attention_dp3"):
                for variant in variants:
                    r = run_subprocess(
                        [policy_type, preset, variant, args.device, "--repeats", str(args.repeats)]
                    )
                    rounds.setdefault((policy_type, variant), []).append(r)
        runs = {}
        for key, results in rounds.items():
            r = dict(results[0])
            r["latency_s"] = statistics.median(x["latency_s"] for x in results)
            r["peak_mb"] = statistics.median(x["peak_mb"] for x in results)
            r["fastest_s"] = min(x["fastest_s"] for x in results)
            r["first_s"] = statistics.median(x["first_s"] for x in results)
            # Against the floor each run implies (fp32 weights streamed once per denoising step at the
            # bandwidth measured right after it): the median over the rounds, and the fastest chunk's.
            floors = [x["params_m"] * 1e6 * 4 / 1e9 * 10 / x["bandwidth_gbs"] for x in results]
            r["floor_x"] = statistics.median(x["latency_s"] / f for x, f in zip(results, floors, strict=True))
            r["fastest_floor_x"] = min(x["fastest_s"] / f for x, f in zip(results, floors, strict=True))
            r["bandwidths"] = [x["bandwidth_gbs"] for x in results]
            runs[key] = r
            compiled = f"  first call (compiles) {r['first_s']:.1f} s" if key[1].endswith("-compiled") else ""
            print(f"{preset:6s} {key[0]:14s} {key[1]:17s} {r['params_m']:8.2f} M params  "
                  f"chunk {r['latency_s']:.3f} s "
                  f"(runs {', '.join(f'{x['latency_s']:.3f}' for x in results)}; "
                  f"fastest {r['fastest_s']:.3f})  "
                  f"{mem} {r['peak_mb']:.0f}{compiled}")
        def fastest(policy_type: str, dtype: str, runs: dict = runs) -> tuple[str, dict]:
            return fastest_path(runs, variants, policy_type, dtype)

        base, attn = runs["dp3", "auto"], runs["attention_dp3", "auto"]
        print(f"{preset}: attention branch (default path) "
              f"{(attn['latency_s'] / base['latency_s'] - 1) * 100:+.1f} % latency "
              f"({(attn['fastest_s'] / base['fastest_s'] - 1) * 100:+.1f} % fastest chunk), "
              f"{attn['peak_mb'] - base['peak_mb']:+.0f} MB peak memory, "
              f"+{attn['params_m'] - base['params_m']:.2f} M params")
        for policy_type in ("dp3", "attention_dp3"):
            (_, fp32), (_, bf16) = fastest(policy_type, "float32"), fastest(policy_type, "bfloat16")
            diff = np.abs(np.array(fp32["chunk"]) - np.array(bf16["chunk"]))
            print(f"{preset}: {policy_type} bf16 {bf16['latency_s']:.3f} s vs fp32 {fp32['latency_s']:.3f} s "
                  f"({fp32['latency_s'] / bf16['latency_s']:.2f}x); "
                  f"normalised action difference max {diff.max():.4f}, "
                  f"mean {diff.mean():.4f}")
        for policy_type in ("dp3", "attention_dp3") if args.compile else ():
            _, fp32 = fastest(policy_type, "float32")
            for variant in ("float32-compiled", "bfloat16-compiled"):
                r = runs[policy_type, variant]
                diff = np.abs(np.array(fp32["chunk"]) - np.array(r["chunk"]))
                print(f"{preset}: {policy_type} {variant} {r['latency_s']:.3f} s "
                      f"vs eager fp32 {fp32['latency_s']:.3f} s "
                      f"({fp32['latency_s'] / r['latency_s']:.2f}x; "
                      f"fastest {fp32['fastest_s'] / r['fastest_s']:.2f}x); "
                      f"action difference max {diff.max():.4f}")
        if args.device == "cpu":
            for policy_type in ("dp3", "attention_dp3"):
                for variant in variants:
                    dtype, _, path = variant.partition("-")
                    if path in NOT_A_GEMM:
                        continue
                    packed, single = runs[policy_type, variant], runs[policy_type, f"{dtype}-single"]
                    print(f"{preset}: {policy_type} {dtype} {path} pre-packed weights "
                          f"{packed['latency_s']:.3f} s vs single copy {single['latency_s']:.3f} s "
                          f"({single['latency_s'] / packed['latency_s']:.2f}x), "
                          f"{packed['peak_mb'] - single['peak_mb']:+.0f} MB peak memory")
        for policy_type in ("dp3", "attention_dp3"):
            auto = runs[policy_type, "auto"]
            best = min((v for v in variants if not v.endswith("-compiled") and v != "auto"),
                       key=lambda v: runs[policy_type, v]["latency_s"])
            took = f"{auto['resolved_dtype']}, " + (
                f"{auto['packing']} pre-packed weights" if auto["packing"] else "single copy")
            print(f"{preset}: {policy_type} default path (auto) took {took}: {auto['latency_s']:.3f} s; "
                  f"fastest measured path {best} {runs[policy_type, best]['latency_s']:.3f} s "
                  f"({auto['latency_s'] / runs[policy_type, best]['latency_s']:.2f}x)")
        if preset == "dp3" and args.device == "cpu":
            weights_gb = base["params_m"] * 1e6 * 4 / 1e9
            print(f"floor: fp32 weights {weights_gb:.2f} GB streamed once per denoising step, 10 steps, at "
                  f"the read bandwidth each run measured right after its chunks (bf16: half the bytes)")
            for dtype, share in (("float32", 1.0), ("bfloat16", 0.5)):
                for name in [v for v in variants if v.startswith(dtype)] + ["auto"]:
                    r = runs["dp3", name]
                    if name == "auto" and r["resolved_dtype"] != dtype:
                        continue
                    print(f"dp3 {dtype} {name}: {r['latency_s']:.3f} s = {r['floor_x'] / share:.2f}x its "
                          f"floor (fastest chunk {r['fastest_floor_x'] / share:.2f}x); bandwidth "
                          f"{', '.join(f'{b:.1f}' for b in r['bandwidths'])} GB/s")
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')}, "
          f"max RSS of this parent {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024} MB)")


if __name__ == "__main__":
    main()
