"""Training update on LeRobot's stock U-Net layers against the inference package's GEMM convolutions.

The model that trains uses LeRobot's ``nn.Conv1d`` / ``nn.ConvTranspose1d``;
``lerobot_attention_dp3.inference`` runs the same weights as unfold + GEMM for sampling. This measures
one AdamW update (forward, backward, step) both ways, interleaved in one process, for dp3 and
attention_dp3 at the small preset:

    python benchmarks/bench_update_layers.py [--batch-size 16] [--rounds 6]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.inference import use_matmul_convs
from tests.test_modeling import batch, config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=6,
                        help="rounds of 5 updates per variant (the first is a warm-up)")
    args = parser.parse_args()
    torch.manual_seed(0)
    data = batch(b=args.batch_size)  # the tests' synthetic batch: 64 points per frame
    policies = (("dp3", DP3Policy, DP3Config), ("attention_dp3", AttentionDP3Policy, AttentionDP3Config))
    for name, cls, cfg_cls in policies:
        variants = {}
        for gemm in (False, True):
            policy = cls(config(cfg_cls, unet_preset="small"))
            if gemm:
                use_matmul_convs(policy.model.unet, None)
            variants[gemm] = (policy, torch.optim.AdamW(policy.parameters(), lr=1e-4), [])
        for _ in range(args.rounds):
            for policy, optimizer, times in variants.values():
                start = time.perf_counter()
                for _ in range(5):
                    loss, _ = policy.forward(data)
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                times.append((time.perf_counter() - start) / 5 * 1000)
        median = {gemm: sorted(t[1:])[len(t[1:]) // 2] for gemm, (_, _, t) in variants.items()}
        print(f"{name}: update {median[False]:.0f} ms on stock layers, {median[True]:.0f} ms with GEMM "
              f"convolutions (batch {args.batch_size}, 64 points, small preset, median of "
              f"{args.rounds - 1} rounds)")
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
