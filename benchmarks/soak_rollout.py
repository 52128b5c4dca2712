"""Soak test of the rollout path: a mocked SO-101 and a fake RGB-D camera for one simulated hour.

Runs ``attention-dp3-rollout``'s context (LeRobot's rollout code, sync inference, our holding
wrappers and the checkpoint's safety steps) tick by tick as fast as the CPU allows, on LeRobot's
mocked Feetech bus and a fake RealSense (``tests/fake_so101.py``), with faults injected on a schedule:
lost frames, frozen depth, frozen colour, empty masks, segmenter errors, NaN state, a camera unplugged
and plugged back. Reports resident memory over time, every fault with the tick its hold began, its
cause and the ticks to recover, and any hold outside a fault. The checkpoint is a tiny attention_dp3
trained for 2 steps on a synthetic dataset (the policy's weights do not matter here, its path does).

    python benchmarks/soak_rollout.py --minutes 60 --out benchmarks/results/soak_60min.json

Target: memory growth under 50 MB over the hour (after the first simulated minute), no exception
reaching the loop, every fault held within its bound.
"""

import argparse
import json
import sys
import tempfile
from pathlib import Path

from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/ holds the fake robot

from lerobot_attention_dp3.tools.synthetic import make_dataset
from tests.fake_so101 import FAULTS, make_robot_checkpoint, soak


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--minutes", type=float, default=60.0, help="simulated rollout time")
    parser.add_argument("--fps", type=int, default=30, help="control rate of the simulated time")
    parser.add_argument("--fault-every-s", type=float, default=20.0, help="seconds between injected faults")
    parser.add_argument("--out", type=Path, help="write the report as JSON here")
    args = parser.parse_args()

    ticks = round(args.minutes * 60 * args.fps)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        dataset = make_dataset(work / "dataset", num_episodes=3, episode_length=12)
        checkpoint = make_robot_checkpoint(dataset, work / "ckpt", max_repeated_depth_frames=10,
                                           max_repeated_rgb_frames=10)
        with tqdm(total=ticks, unit="tick", mininterval=5) as bar:
            report = soak(checkpoint, work, ticks, round(args.fault_every_s * args.fps),
                          memory_every=args.fps * 60, progress=lambda _: bar.update())
    report["command"] = " ".join(sys.argv)
    memory = report["memory_mb"]
    warm = next((mb for tick, mb in memory if tick >= args.fps * 60), memory[0][1])
    report["memory_growth_mb"] = round(memory[-1][1] - warm, 1)
    by_kind: dict[str, list[dict]] = {}
    for fault in report["faults"]:
        by_kind.setdefault(fault["kind"], []).append(fault)

    print(f"{report['ticks']} ticks ({report['ticks'] / args.fps / 60:.1f} simulated min) in "
          f"{report['wall_s']:.0f} s; exception: {report['exception']}")
    print(f"resident memory: {memory[0][1]:.0f} MB at start, {warm:.0f} MB after 1 min, "
          f"{memory[-1][1]:.0f} MB at the end: growth {report['memory_growth_mb']:+.1f} MB")
    print(f"spurious holds: {len(report['spurious_holds'])}")
    print("| fault | injected | held within bound | first hold after (ticks) | bound | held ticks "
          "| recovery (ticks) |")
    print("|---|---|---|---|---|---|---|")
    for kind in FAULTS:
        faults = by_kind.get(kind, [])
        if not faults:
            continue
        within = sum(f["held_within_bound"] for f in faults)
        first = sorted({f["first_hold_after"] for f in faults if f["first_hold_after"] is not None})
        held = sorted({f["held_ticks"] for f in faults})
        recovery = max(f["recovery_ticks"] for f in faults)
        print(f"| {kind} | {len(faults)} | {within}/{len(faults)} | {first[0]}-{first[-1]} "
              f"| {faults[0]['bound']} | {held[0]}-{held[-1]} | <= {recovery} |")
    for kind, faults in by_kind.items():
        print(f"{kind}: {faults[0]['reasons'][0] if faults[0]['reasons'] else '(no hold)'}")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
