"""The clutter benchmark: confidence intervals, and a miniature of the whole path (record, train,
evaluate)."""

import json

import pytest

from lerobot_attention_dp3.sim.benchmark.cli import main
from lerobot_attention_dp3.sim.benchmark.evaluation import mask_condition
from lerobot_attention_dp3.sim.benchmark.report import claims_markdown
from lerobot_attention_dp3.sim.benchmark.stats import claims_per_policy, paper_claims, wilson_interval
from lerobot_attention_dp3.sim.delayed import DelayedArmPolicy
from lerobot_attention_dp3.sim.evaluate import SimulatedArmPolicy, evaluate
from lerobot_attention_dp3.sim.outcomes import OUTCOMES
from lerobot_attention_dp3.sim.scene import RGBDCameraConfig


def test_wilson_interval_hand_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert wilson_interval(50, 50) == pytest.approx((0.9287, 1.0), abs=1e-4)


def summary_of(rates: dict[int, tuple[int, int]]) -> dict:
    """A summarise()-shaped entry: successes / episodes per level."""
    return {"levels": {str(level): {"successes": s, "episodes": n, "success_rate": s / n}
                       for level, (s, n) in rates.items()}}


def test_paper_claims_pool_levels_4_and_5_with_fisher_exact():
    dp3 = summary_of({0: (40, 50), 4: (20, 50), 5: (15, 50)})  # pooled 35/100, drops 0.50
    attention = summary_of({0: (42, 50), 4: (36, 50), 5: (37, 50)})  # pooled 73/100, drops 0.10
    claims = paper_claims({"dp3": dp3, "attention_dp3": attention})
    assert claims["pooled"] == {"dp3": {"successes": 35, "episodes": 100},
                                "attention_dp3": {"successes": 73, "episodes": 100}}
    assert claims["difference"] == pytest.approx(0.38)
    assert claims["drop_0_to_5"] == pytest.approx({"dp3": 0.5, "attention_dp3": 0.1})
    assert claims["ahead_by_margin"] and claims["robust_to_clutter"]
    assert claims["fisher_p_two_sided"] < 1e-6
    text = claims_markdown(claims)
    assert "73/100 against dp3 35/100: difference +0.38" in text and text.count("holds") == 2
    # A small 2x2 table, by hand: [[3, 1], [1, 3]] gives p = 34/70.
    small = paper_claims({"dp3": summary_of({0: (1, 2), 4: (1, 2), 5: (0, 2)}),
                          "attention_dp3": summary_of({0: (2, 2), 4: (2, 2), 5: (1, 2)})})
    assert small["fisher_p_two_sided"] == pytest.approx(34 / 70)
    assert small["ahead_by_margin"]  # +0.50 >= 0.15
    assert not small["robust_to_clutter"]  # attention loses 0.5 from 0 to 5
    assert paper_claims({"attention_dp3": attention}) is None
    assert paper_claims({"dp3": summary_of({0: (1, 2)}), "attention_dp3": summary_of({0: (1, 2)})}) is None


def test_every_policy_is_tested_against_dp3():
    summary = {
        "dp3": summary_of({0: (40, 50), 4: (20, 50), 5: (15, 50)}),
        "attention_dp3": summary_of({0: (42, 50), 4: (36, 50), 5: (37, 50)}),
        "attn_geometric / hsv": summary_of({0: (30, 50), 4: (10, 50), 5: (5, 50)}),  # pooled 15/100
        "attn_target_points": summary_of({0: (30, 50), 3: (10, 50)}),  # no level 4 or 5: not tested
    }
    claims = claims_per_policy(summary)
    assert list(claims) == ["attention_dp3", "attn_geometric / hsv"]
    worse = claims["attn_geometric / hsv"]
    assert worse["baseline"] == "dp3" and worse["difference"] == pytest.approx(-0.20)
    assert not worse["ahead_by_margin"] and not worse["robust_to_clutter"]  # drops 0.50, as dp3 does
    assert "attn_geometric / hsv against dp3:" in claims_markdown(worse)
    assert claims_per_policy({"attention_dp3": summary["attention_dp3"]}) == {}


def test_mask_conditions():
    assert mask_condition("gt") == {}
    assert mask_condition("dropout:0.5") == {"mask_dropout_p": 0.5}
    assert callable(mask_condition("hsv")["mask_fn"])
    with pytest.raises(ValueError, match="mask condition"):
        mask_condition("perfect")


@pytest.mark.slow
def test_miniature_benchmark_writes_json_table_and_plot(tmp_path):
    out = tmp_path / "bench"
    mini = [
        "--output", str(out), "--variants", "attention_dp3", "--episodes", "2", "--steps", "2",
        "--save-freq", "2", "--batch-size", "4", "--unet-preset", "tiny", "--num-points", "128",
        "--eval-episodes", "1", "--max-episode-steps", "12", "--width", "160", "--height", "120",
        "--curve-episodes", "2", "--steps-after-success", "3",
    ]
    main([*mini, "--levels", "0", "3"])
    saved = json.loads((out / "results.json").read_text())
    assert saved["config"]["action_space"] == "joint"  # the real arm's action space by default
    assert saved["config"]["steps_after_success"] == 3
    assert "it goes on for\n3 more steps" in (out / "dataset" / "README.md").read_text()
    info = json.loads((out / "dataset" / "meta" / "info.json").read_text())
    assert info["features"]["action"]["names"] == info["features"]["observation.state"]["names"]
    levels = saved["results"]["attention_dp3"]["levels"]
    assert sorted(levels) == ["0", "3"]
    for row in levels.values():
        assert row["episodes"] == 1 and row["successes"] in (0, 1)
        assert row["ci95"] == pytest.approx(list(wilson_interval(row["successes"], 1)))
        assert list(row["outcomes"]) == list(OUTCOMES) and sum(row["outcomes"].values()) == 1
        assert row["outcomes"]["success"] == row["successes"]
    table = (out / "results.md").read_text()
    assert "| attention_dp3 |" in table and "| attention_dp3 | 3 |" in table and "closed on nothing" in table
    assert (out / "clutter.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    curve = json.loads((out / "learning_curve.json").read_text())["attention_dp3"]
    assert [p["step"] for p in curve] == [2] and curve[0]["episodes"] == 2
    assert sum(curve[0]["outcomes"].values()) == 2
    assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    eval_file = out / "eval" / "attention_dp3__gt.json"
    before = eval_file.stat().st_mtime
    main([*mini, "--levels", "0", "3"])
    assert eval_file.stat().st_mtime == before  # a complete stage is not run again
    first = json.loads(eval_file.read_text())
    main([*mini, "--levels", "0", "3", "5"])
    grown = json.loads(eval_file.read_text())  # only level 5 was evaluated; levels 0 and 3 kept as they were
    assert [row["level"] for row in grown["levels"]] == [0, 3, 5]
    assert grown["levels"][:2] == first["levels"] and grown["steps"] > first["steps"]
    assert sorted(json.loads((out / "results.json").read_text())["results"]["attention_dp3"]["levels"]) == [
        "0", "3", "5"
    ]
    assert saved["config"]["perception"] is None  # a clean run records no perception condition
    # The realistic-perception evaluation and masks missed in half the calls, through the robot's pipeline.
    main([*mini, "--levels", "0", "--masks", "gt", "dropout:0.5", "--perception", "clean", "realistic"])
    saved = json.loads((out / "results.json").read_text())
    assert sorted(saved["results"]) == sorted([
        "attention_dp3 / gt", "attention_dp3 / gt / realistic", "attention_dp3 / dropout:0.5",
        "attention_dp3 / dropout:0.5 / realistic",
    ])
    realistic = saved["config"]["perception"]["realistic"]
    assert realistic["depth"]["subpixel_rms"] == pytest.approx(0.08) and realistic["masks"]["miss_p"] > 0
    assert (out / "eval" / "attention_dp3__dropout0.5__realistic.json").is_file()
    # Every mask missed: with no good mask to reuse, the robot's fault path holds the arm on every tick.
    arm = SimulatedArmPolicy(out / "train" / "attention_dp3" / "checkpoints" / "last" / "pretrained_model")
    evaluate(arm, levels=[0], episodes_per_level=1, camera=RGBDCameraConfig(width=160, height=120),
             max_episode_steps=6, mask_dropout_p=1.0, progress=False)
    segmentation = next(step for step in arm.preprocessor.steps if hasattr(step, "mask_fault"))
    assert (segmentation.mask_fault.held, segmentation.mask_fault.reused) == (6, 0)
    assert next(step for step in arm.postprocessor.steps if hasattr(step, "holds")).holds == 6
    # A world that does not wait, chunks taking 2 ticks: the sync engine idles 2 ticks before each chunk of
    # 4 (ticks 0-1 and 6-7 of 12); real-time chunking only until its first chunk lands (ticks 0-1).
    checkpoint = out / "train" / "attention_dp3" / "checkpoints" / "last" / "pretrained_model"
    for execution, idle in (("sync", 4), ("rtc", 2)):
        delayed = DelayedArmPolicy(checkpoint, execution=execution, inference_delay=2, n_action_steps=4,
                                   queue_threshold=12)
        evaluate(delayed, levels=[0], episodes_per_level=1, camera=RGBDCameraConfig(width=160, height=120),
                 max_episode_steps=12, progress=False)
        counters = delayed.counters()
        assert (counters["ticks"], counters["idle_ticks"]) == (12, idle), execution
        assert 0 <= counters["boundary_jump"] < 360 and 0 <= counters["within_jump"] < 360
    # Every mask missed under real-time chunking: every chunk is held, so the arm stays where it started,
    # and no chunk is scored against a held chunk's leftover, which the arm never executed.
    delayed = DelayedArmPolicy(checkpoint, execution="rtc", inference_delay=2, queue_threshold=12)
    evaluate(delayed, levels=[0], episodes_per_level=1, camera=RGBDCameraConfig(width=160, height=120),
             max_episode_steps=12, mask_dropout_p=1.0, progress=False)
    counters = delayed.counters()
    assert counters["held_chunks"] >= 2 and counters["prefix_error"] == 0.0
    assert counters["boundary_jump"] < 0.5 and counters["within_jump"] < 0.5
    # An output folder recorded with other settings is refused before anything trains on it.
    with pytest.raises(SystemExit, match="holds 2 demonstrations but --episodes is 30"):
        main(["--output", str(out), "--quick"])
    with pytest.raises(SystemExit) as refused:
        main([*mini, "--seed", "1", "--dart-sigma", "0.2", "--width", "320", "--height", "240"])
    for text in ("base seed 0 but --seed is 1", "DART noise 0.1 but --dart-sigma is 0.2",
                 "160x120 images but --width/--height are 320x240"):
        assert text in str(refused.value)
    assert "steps after each success" not in str(refused.value)
    with pytest.raises(SystemExit, match="3 steps after each success but --steps-after-success is 10"):
        main([*mini[:-2], "--levels", "0"])
    refusal = "recorded under clean perception but --record-perception is realistic"
    with pytest.raises(SystemExit, match=refusal):
        main([*mini, "--record-perception", "realistic"])
    # Demonstrations recorded before the expert grasped beside the cube's centre are refused too.
    record_file = out / "dataset" / "meta" / "recording.json"
    record = json.loads(record_file.read_text())
    assert record["settings"].pop("jaw_clearance_m") == 0.008
    record_file.write_text(json.dumps(record))
    with pytest.raises(SystemExit, match=r"jaw_clearance_m 0\.0 where the benchmark records 0\.008"):
        main(mini)
    # A dataset recorded before meta/recording.json existed is checked on what meta/info.json holds.
    (out / "dataset" / "meta" / "recording.json").unlink()
    with pytest.raises(SystemExit, match="joint actions but --action-space is ee_delta"):
        main([*mini, "--action-space", "ee_delta", "--dart-sigma", "0.2"])
    with pytest.raises(SystemExit, match="160x120 images but --width/--height are 320x240"):
        main([*mini, "--width", "320", "--height", "240"])
    main([*mini, "--levels", "0", "3", "5", "--dart-sigma", "0.2"])  # not recorded there: not checked
    # A meta/recording.json this package did not write is named in a one-line error, not a traceback.
    (out / "dataset" / "meta" / "recording.json").write_text('{"schema": "someone_else/2"}')
    with pytest.raises(SystemExit, match=r"^error: .*recording\.json has schema 'someone_else/2'"):
        main(mini)
