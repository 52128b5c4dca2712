"""What one training update costs by recipe size: batch, points, observation frames, U-Net preset.

One AdamW update (forward, backward, step, EMA) of dp3 or attention_dp3 on random preprocessed batches
(normalised xyz, fields and state, as the observation step and the normalizer hand them to the policy),
median of ``--repeats`` after 3 warm-up updates, for each row of ``--rows``
(``policy:batch:points:obs_frames:preset``). Needs no dataset: the features are the simulated
benchmark's (6 joint targets, one RGB-D camera):

    python benchmarks/bench_update_cost.py [--repeats 10] \\
        [--rows dp3:16:512:2:small dp3:16:512:1:small attention_dp3:16:512:1:small ...]
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from lerobot.configs import FeatureType, PolicyFeature

from lerobot_attention_dp3 import AttentionDP3Config, AttentionDP3Policy, DP3Config, DP3Policy
from lerobot_attention_dp3.keys import OBS_ATTENTION_FIELDS, OBS_POINT_CLOUD
from lerobot_attention_dp3.perception.geometry import tri_field
from lerobot_attention_dp3.sim.benchmark.settings import WORKSPACE_MAX, WORKSPACE_MIN
from lerobot_attention_dp3.tools.synthetic import make_calibration

ROWS = [
    "dp3:16:512:2:small", "dp3:64:512:2:small", "dp3:16:256:2:small", "dp3:16:512:1:small",
    "dp3:16:512:2:simple", "attention_dp3:16:512:2:small", "attention_dp3:16:512:1:small",
]


def update_ms(policy_type: str, batch_size: int, points: int, n_obs: int, preset: str, repeats: int) -> float:
    cfg_cls, policy_cls = (DP3Config, DP3Policy) if policy_type == "dp3" else (AttentionDP3Config,
                                                                              AttentionDP3Policy)
    calib = make_calibration(320, 240)
    color, depth = (calib.color.height, calib.color.width), (calib.depth.height, calib.depth.width)
    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (6,)),
        "observation.images.front": PolicyFeature(FeatureType.VISUAL, (3, *color)),
        "observation.images.front_depth": PolicyFeature(FeatureType.VISUAL, (1, *depth)),
        "observation.images.front_mask": PolicyFeature(FeatureType.VISUAL, (3, *color)),
    }
    cfg = cfg_cls(calibration=calib.to_dict(), workspace_min=WORKSPACE_MIN, workspace_max=WORKSPACE_MAX,
                  unet_preset=preset, num_points=points, n_obs_steps=n_obs, device="cpu",
                  rollout_safety=False, input_features=features,
                  output_features={"action": PolicyFeature(FeatureType.ACTION, (6,))})
    policy = policy_cls(cfg)
    policy.train()
    optimizer = cfg.get_optimizer_preset().build(policy.get_optim_params())
    g = torch.Generator().manual_seed(0)
    # Fields as the simulated benchmark's frames have them: about 8 % of the points on the cube, with
    # about 20 distinct saliency values per frame (median of 40 preprocessed frames).
    on_target = torch.rand(batch_size, n_obs, points, generator=g) < 0.08
    saliency = torch.randint(1, 21, (batch_size, n_obs, points), generator=g) / 20
    batch = {
        "observation.state": torch.rand(batch_size, n_obs, 6, generator=g) * 2 - 1,
        OBS_POINT_CLOUD: torch.rand(batch_size, n_obs, points, 3, generator=g) * 0.3,
        OBS_ATTENTION_FIELDS: tri_field(on_target, on_target * saliency),
        "action": torch.rand(batch_size, cfg.horizon, 6, generator=g) * 2 - 1,
        "action_is_pad": torch.zeros(batch_size, cfg.horizon, dtype=torch.bool),
    }
    times = []
    for i in range(3 + repeats):
        t0 = time.perf_counter()
        loss, _ = policy.forward(batch)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        policy.update()
        if i >= 3:
            times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--rows", nargs="+", default=ROWS, help="policy:batch:points:obs_frames:preset")
    args = parser.parse_args()
    torch.manual_seed(0)
    print(f"{torch.get_num_threads()} threads; median of {args.repeats} updates after 3 warm-ups")
    for row in args.rows:
        policy_type, batch_size, points, n_obs, preset = row.split(":")
        ms = update_ms(policy_type, int(batch_size), int(points), int(n_obs), preset, args.repeats)
        print(f"{policy_type:13s} batch {batch_size:>3s}  points {points:>4s}  frames {n_obs}  {preset:6s}: "
              f"{ms:6.0f} ms per update, {int(batch_size) / ms * 1e3:5.0f} samples/s", flush=True)
    print(f"(run at {time.strftime('%Y-%m-%d %H:%M')})")


if __name__ == "__main__":
    main()
