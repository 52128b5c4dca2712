"""Training update: PyTorch's convolutions and AdamW loop against the GEMM convolutions and the fused step.

The model that trains keeps LeRobot's ``nn.Conv1d`` / ``nn.ConvTranspose1d``. This measures one update
(forward, backward, optimizer step) of dp3 and attention_dp3 three ways, interleaved in one process:

- ``stock``: PyTorch's CPU convolutions and torch's default AdamW (a loop over the parameters on CPU),
  as the plugin trained until 2026-12-21;
- ``gemm layers``: the training U-Net's layers swapped for the inference package's GEMM convolutions
  (``use_matmul_convs``), torch's default AdamW;
- ``default``: what training runs now (``lerobot_attention_dp3.training``): the optimizer preset's fused
  AdamW, and the convolutions of at least ``MATMUL_CONV_MIN_WEIGHTS`` weights as matrix products
  (DP3's U-Net has them; the small preset none).

    python benchmarks/bench_update_layers.py [--preset small|dp3] [--batch-size 16] [--rounds 6]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy, training
from lerobot_attention_dp3.inference import use_matmul_convs
from tests.test_modeling import N, batch, config

VARIANTS = ("stock", "gemm layers", "default")
NEVER = 2**62  # a convolution-size threshold no layer reaches: PyTorch's convolutions throughout


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=6,
                        help="rounds of 5 updates per variant (the first is a warm-up)")
    args = parser.parse_args()
    torch.manual_seed(0)
    data = batch(b=args.batch_size)  # the tests' synthetic batch
    policies = (("dp3", DP3Policy, DP3Config), ("attention_dp3", AttentionDP3Policy, AttentionDP3Config))
    default_threshold = training.MATMUL_CONV_MIN_WEIGHTS
    for name, cls, cfg_cls in policies:
        variants = {}
        for variant in VARIANTS:
            policy = cls(config(cfg_cls, unet_preset=args.preset))
            if variant == "gemm layers":
                use_matmul_convs(policy.model.unet, None)
            optimizer = (
                policy.config.get_optimizer_preset().build(policy.get_optim_params()) if variant == "default"
                else torch.optim.AdamW(policy.parameters(), lr=1e-4)
            )
            variants[variant] = (policy, optimizer, [])
        for _ in range(args.rounds):
            for variant, (policy, optimizer, times) in variants.items():
                training.MATMUL_CONV_MIN_WEIGHTS = default_threshold if variant == "default" else NEVER
                start = time.perf_counter()
                for _ in range(5):
                    loss, _ = policy.forward(data)
                    optimizer.zero_grad()
                    loss.backward()
                    optimizer.step()
                times.append((time.perf_counter() - start) / 5 * 1000)
        training.MATMUL_CONV_MIN_WEIGHTS = default_threshold
        timed = {variant: sorted(t[1:]) for variant, (_, _, t) in variants.items()}
        figures = ", ".join(f"{v} {t[len(t) // 2]:.0f} ms (fastest {t[0]:.0f})" for v, t in timed.items())
        print(f"{name}: update {figures} (batch {args.batch_size}, {N} points, {args.preset} preset, median "
              f"of {args.rounds - 1} rounds)", flush=True)
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
