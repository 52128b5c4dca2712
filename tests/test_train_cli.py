"""End to end through LeRobot's own CLIs: `lerobot-train` with `attention_dp3` and `dp3` on CPU, the
checkpoints it writes, loading them in a fresh process, `--resume`, fine-tuning from `--policy.path`,
2-process training through `accelerate launch`, and checkpoints that must not load.

Every CLI runs as a subprocess (the console scripts next to ``sys.executable``), so plugin discovery
goes through LeRobot's real ``register_third_party_plugins``. The training runs are shared between
tests by module-scoped fixtures; independent runs go concurrently to keep the file short on 2 cores.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

from lerobot_attention_dp3.tools.synthetic import STATE_NAMES

pytestmark = pytest.mark.slow

BIN = Path(sys.executable).parent
REPO_ID = "local/synthetic_rgbd"
STEPS = 2  # first training run of each policy
RESUME_STEPS = 3  # --resume continues to this many steps
# Fine-tuning steps. Not 1: the cosine schedule's warm-up gives the first optimizer step lr = 0, so one
# step leaves the weights exactly as loaded.
FINETUNE_STEPS = 2
NUM_POINTS = 256
WORKSPACE_MIN = [0.0, -0.3, 0.002]
WORKSPACE_MAX = [0.45, 0.3, 0.3]
FRAME_INDEX = 17  # a frame of episode 1 of the synthetic dataset
TYPES = ("attention_dp3", "dp3")
CAMERA = "observation.images.front"
DEPTH_KEY = f"{CAMERA}_depth"
MASK_KEY = f"{CAMERA}_mask"
TIMEOUT_S = 600
TRAINING_STEP = "training_step.json"
# Before `--resume`, this tensor of the checkpoint's live weights is shifted by LIVE_OFFSET, so that a
# run resumed from the live weights and one resumed from the EMA weights end far apart.
OFFSET_KEY = "model.point_encoder.mlp.0.bias"
LIVE_OFFSET = 0.5

# The rollout computation, run both in a fresh interpreter (as a script) and in the test process
# (exec'd), so the two sides do exactly the same thing.
ROLLOUT_SNIPPET = r'''
import json
import sys
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

import lerobot_attention_dp3  # noqa: F401  (library users import the plugin; the CLIs discover it)
from lerobot.policies import make_pre_post_processors
from lerobot_attention_dp3 import AttentionDP3Policy, DP3Policy


def rollout_chunk(checkpoint, observation_file, noise_file):
    """Load a checkpoint, preprocess one rollout observation, sample a chunk with a fixed noise."""
    checkpoint = Path(checkpoint)
    policy_type = json.loads((checkpoint / "config.json").read_text())["type"]
    policy_class = {"attention_dp3": AttentionDP3Policy, "dp3": DP3Policy}[policy_type]
    policy = policy_class.from_pretrained(checkpoint)
    preprocessor, postprocessor = make_pre_post_processors(policy.config, pretrained_path=str(checkpoint))
    observation = load_file(observation_file)
    # safetensors files hold the raw depth as int32; a robot hands the policy uint16.
    observation[policy.config.depth_key] = observation[policy.config.depth_key].to(torch.uint16)
    batch = preprocessor(observation)
    policy.reset()
    chunk = policy.predict_action_chunk(batch, noise=load_file(noise_file)["noise"])
    out = {"chunk": chunk, "actions": postprocessor(chunk), "point_cloud": batch["observation.point_cloud"]}
    if "observation.attention_fields" in batch:
        out["attention_fields"] = batch["observation.attention_fields"]
    return {k: v.detach().cpu().contiguous() for k, v in out.items()}


if __name__ == "__main__":
    # argv: OUT_FILE then groups of NAME CHECKPOINT OBSERVATION_FILE NOISE_FILE
    out_file, *jobs = sys.argv[1:]
    results = {}
    for i in range(0, len(jobs), 4):
        name, checkpoint, observation_file, noise_file = jobs[i : i + 4]
        for key, value in rollout_chunk(checkpoint, observation_file, noise_file).items():
            results[f"{name}/{key}"] = value
    save_file(results, out_file)
'''


def _load_snippet() -> dict:
    namespace = {"__name__": "rollout_snippet"}
    exec(compile(ROLLOUT_SNIPPET, "rollout_snippet", "exec"), namespace)
    return namespace


def _console(name: str, module: str) -> list[str]:
    script = BIN / name
    return [str(script)] if script.exists() else [sys.executable, "-m", module]


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ)
    env.update(HF_HUB_OFFLINE="1", HF_DATASETS_OFFLINE="1", WANDB_MODE="disabled", TQDM_DISABLE="1")
    env.update(extra)
    return env


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Cli:
    """A CLI subprocess whose stdout and stderr go to a log file; ``wait`` asserts it succeeded."""

    def __init__(self, cmd: list[str], cwd: Path, log_path: Path, env: dict[str, str]):
        self.cmd, self.log_path = cmd, log_path
        cwd.mkdir(parents=True, exist_ok=True)
        with open(log_path, "w") as log:
            self.proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=log, stderr=subprocess.STDOUT)

    def wait(self) -> str:
        try:
            rc = self.proc.wait(timeout=TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
            tail = self.log_path.read_text()[-6000:]
            pytest.fail(f"timed out after {TIMEOUT_S} s: {' '.join(self.cmd)}\n{tail}")
        log = self.log_path.read_text()
        assert rc == 0, f"exit status {rc}: {' '.join(self.cmd)}\n--- log tail ---\n{log[-8000:]}"
        return log


def run_all(clis: list[Cli]) -> list[str]:
    try:
        return [cli.wait() for cli in clis]
    finally:
        for cli in clis:
            if cli.proc.poll() is None:
                cli.proc.kill()
                cli.proc.wait()


def train_args(
    policy_type: str, dataset: Path, calibration: Path, output_dir: Path, steps: int, batch_size: int = 4
) -> list[str]:
    return [
        f"--policy.type={policy_type}",
        f"--policy.calibration_file={calibration}",
        f"--policy.workspace_min=[{','.join(map(str, WORKSPACE_MIN))}]",
        f"--policy.workspace_max=[{','.join(map(str, WORKSPACE_MAX))}]",
        "--policy.unet_preset=tiny",
        # One precision in every process: "auto" may time float32 and bf16 differently in two processes
        # on a CPU with bf16 units, and the tests compare their actions at float32 tolerances.
        "--policy.inference_dtype=float32",
        f"--policy.num_points={NUM_POINTS}",
        f"--dataset.repo_id={REPO_ID}",
        f"--dataset.root={dataset}",
        "--policy.push_to_hub=false",
        "--policy.device=cpu",
        f"--policy.point_cloud_cache_dir={output_dir.parent / 'point_cloud_cache'}",
        f"--output_dir={output_dir}",
        f"--steps={steps}",
        f"--batch_size={batch_size}",
        "--num_workers=0",
        f"--save_freq={steps}",
        "--log_freq=1",
    ]


def logged_steps(log: str) -> list[int]:
    return [int(s) for s in re.findall(r"step:(\d+) smpl:", log)]


def logged_losses(log: str) -> list[float]:
    return [float(v) for v in re.findall(r" loss:(\S+) ", log)]


def step_dir(output_dir: Path, step: int) -> Path:
    return output_dir / "checkpoints" / f"{step:06d}"


def assert_same_numbers(actual, expected, where: str = "calibration") -> None:
    """Deep equality of JSON values, floats to 1e-12."""
    if isinstance(expected, dict):
        assert isinstance(actual, dict), f"{where}: {actual!r} is not an object"
        assert set(actual) == set(expected), f"{where}: keys {sorted(actual)} != {sorted(expected)}"
        for key in expected:
            assert_same_numbers(actual[key], expected[key], f"{where}.{key}")
    elif isinstance(expected, list):
        assert isinstance(actual, list) and len(actual) == len(expected), f"{where}: {actual} != {expected}"
        for i, (a, e) in enumerate(zip(actual, expected, strict=True)):
            assert_same_numbers(a, e, f"{where}[{i}]")
    elif isinstance(expected, float) or (isinstance(expected, int) and not isinstance(expected, bool)):
        assert isinstance(actual, (int, float)), f"{where}: {actual!r} is not a number"
        assert abs(actual - expected) <= 1e-12, f"{where}: {actual} != {expected}"
    else:
        assert actual == expected, f"{where}: {actual!r} != {expected!r}"


def check_checkpoint(pretrained: Path, policy_type: str, calibration: dict) -> dict[str, torch.Tensor]:
    """The layout and content of one ``pretrained_model/`` directory; returns its weights."""
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    for name in ("config.json", "model.safetensors", "live_model.safetensors", "policy_preprocessor.json",
                 "policy_postprocessor.json", "train_config.json"):
        assert (pretrained / name).is_file(), f"{pretrained} has no {name}: {sorted(os.listdir(pretrained))}"

    config = json.loads((pretrained / "config.json").read_text())
    assert config["type"] == policy_type
    assert config["calibration_file"] is None, "a checkpoint must not point at a file of the training machine"
    assert_same_numbers(config["calibration"], calibration)
    assert config["workspace_min"] == WORKSPACE_MIN and config["workspace_max"] == WORKSPACE_MAX
    assert config["num_points"] == NUM_POINTS
    assert config["down_dims"] == [16, 32, 64]
    if policy_type == "attention_dp3":
        assert config["fields"] == ["T", "I", "B"]
    else:  # dp3 has no attention settings
        assert "fields" not in config and "mask_source" not in config

    # The EMA weights in model.safetensors (what rollout and the Hub load) and the live weights in
    # live_model.safetensors (what --resume trains on), each under `model.`, exactly the modules a
    # policy built from this config has.
    weights = load_file(pretrained / "model.safetensors")
    live = load_file(pretrained / "live_model.safetensors")
    assert [k for k in weights if not k.startswith("model.")] == []
    loaded_config = PreTrainedConfig.from_pretrained(pretrained)
    assert loaded_config.type == policy_type and loaded_config.calibration_file is None
    # The dataset's names came with the config. The synthetic state and action are end-effector values
    # (ee_x, ...), not joint positions, so no rollout safety steps are added below (tests/test_safety.py).
    assert loaded_config.action_names == loaded_config.state_names == STATE_NAMES
    assert not loaded_config.commands_joint_positions
    model = get_policy_class(policy_type).model_class(loaded_config)
    expected = {"model." + k: v.shape for k, v in model.state_dict().items()}
    assert {k: v.shape for k, v in weights.items()} == expected
    assert {k: v.shape for k, v in live.items()} == expected
    assert all(torch.isfinite(v).all() for w in (weights, live) for v in w.values() if v.is_floating_point())
    field_keys = [k for k in weights if k.startswith("model.field_encoder.")]
    if policy_type == "dp3":
        assert field_keys == []
    else:
        assert len(field_keys) > 0
    torch.testing.assert_close(weights["model.workspace_min"], torch.tensor(WORKSPACE_MIN))
    torch.testing.assert_close(weights["model.workspace_max"], torch.tensor(WORKSPACE_MAX))

    # The preprocessor: the segmentation and observation steps after the device move, before the normalizer.
    pre = json.loads((pretrained / "policy_preprocessor.json").read_text())
    names = [step["registry_name"] for step in pre["steps"]]
    assert names == [
        "rename_observations_processor",
        "to_batch_processor",
        "device_processor",
        "attention_dp3_segmentation_processor",
        "attention_dp3_observation_processor",
        "normalizer_processor",
    ], names
    assert pre["steps"][3]["config"]["mask_source"] == "observation"
    step_config = pre["steps"][names.index("attention_dp3_observation_processor")]["config"]
    assert step_config["use_mask"] is (policy_type == "attention_dp3")
    assert step_config.get("calibration_file") is None
    assert_same_numbers(step_config["calibration"], calibration, "preprocessor calibration")
    assert step_config["num_points"] == NUM_POINTS
    assert step_config["workspace_min"] == WORKSPACE_MIN and step_config["workspace_max"] == WORKSPACE_MAX
    normalizer = pre["steps"][names.index("normalizer_processor")]
    assert (pretrained / normalizer["state_file"]).is_file()

    post = json.loads((pretrained / "policy_postprocessor.json").read_text())
    assert [step["registry_name"] for step in post["steps"]] == [
        "unnormalizer_processor",
        "device_processor",
    ]
    return weights


@dataclass
class Run:
    output_dir: Path
    log: str

    def checkpoint(self, step: int) -> Path:
        return step_dir(self.output_dir, step) / "pretrained_model"


# ----------------------------------------------------------------------------------------------------
# Fixtures


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("train_cli")


@pytest.fixture(scope="module")
def calibration_reference(synthetic_dataset) -> dict:
    return json.loads((synthetic_dataset / "calibration.json").read_text())


@pytest.fixture(scope="module")
def calibration_file(synthetic_dataset, workdir) -> Path:
    """A private copy of the calibration that the runs train with (tests delete it afterwards)."""
    path = workdir / "calibration" / "front.json"
    path.parent.mkdir()
    shutil.copy(synthetic_dataset / "calibration.json", path)
    return path


@pytest.fixture(scope="module")
def trained(synthetic_dataset, calibration_file, workdir) -> dict[str, Run]:
    """`lerobot-train` with each policy type for STEPS steps (the two runs go concurrently)."""
    clis = {
        policy_type: Cli(
            _console("lerobot-train", "lerobot.scripts.lerobot_train")
            + train_args(
                policy_type, synthetic_dataset, calibration_file, workdir / f"out_{policy_type}", STEPS
            ),
            cwd=workdir / f"cwd_{policy_type}",
            log_path=workdir / f"train_{policy_type}.log",
            env=_env(OMP_NUM_THREADS="1"),
        )
        for policy_type in TYPES
    }
    logs = run_all(list(clis.values()))
    return {t: Run(workdir / f"out_{t}", log) for t, log in zip(clis, logs, strict=True)}


@pytest.fixture(scope="module")
def followups(trained, synthetic_dataset, calibration_file, workdir) -> dict[str, Run]:
    """`--resume` to RESUME_STEPS (in a copy of the attention_dp3 run) and fine-tuning from `--policy.path`.

    Both run after the calibration file used in training is deleted: they must work from what the
    checkpoint stores. ``--seed`` differs from the first run's so that a policy that was re-initialised
    instead of loaded would have visibly different weights. The copy's live weights get OFFSET_KEY
    shifted by LIVE_OFFSET (see test_resume_continues_from_the_live_weights).
    """
    calibration_file.unlink(missing_ok=True)
    source = trained["attention_dp3"].output_dir
    resumed = workdir / "resumed"
    shutil.copytree(source, resumed, symlinks=True)
    live_file = step_dir(resumed, STEPS) / "pretrained_model" / "live_model.safetensors"
    live = load_file(live_file)
    live[OFFSET_KEY] += LIVE_OFFSET
    save_file(live, live_file)
    train = _console("lerobot-train", "lerobot.scripts.lerobot_train")
    clis = {
        "resume": Cli(
            [
                *train,
                "--resume=true",
                f"--config_path={resumed}/checkpoints/last/pretrained_model/train_config.json",
                f"--output_dir={resumed}",  # the copy, not the output_dir recorded in train_config.json
                f"--steps={RESUME_STEPS}",
                "--seed=123",
            ],
            cwd=workdir / "cwd_resume",
            log_path=workdir / "resume.log",
            env=_env(OMP_NUM_THREADS="1"),
        ),
        "finetune": Cli(
            [
                *train,
                f"--policy.path={source}/checkpoints/last/pretrained_model",
                f"--dataset.repo_id={REPO_ID}",
                f"--dataset.root={synthetic_dataset}",
                f"--output_dir={workdir / 'finetuned'}",
                f"--steps={FINETUNE_STEPS}",
                "--batch_size=4",
                "--num_workers=0",
                f"--save_freq={FINETUNE_STEPS}",
                "--log_freq=1",
                "--seed=123",
            ],
            cwd=workdir / "cwd_finetune",
            log_path=workdir / "finetune.log",
            env=_env(OMP_NUM_THREADS="1"),
        ),
    }
    logs = run_all(list(clis.values()))
    return {
        "resume": Run(resumed, logs[0]),
        "finetune": Run(workdir / "finetuned", logs[1]),
    }


@pytest.fixture(scope="module")
def rollout_inputs(synthetic_dataset, workdir) -> dict[str, Path]:
    """One dataset frame as a robot would hand it over, and a fixed initial noise, saved to files."""
    from lerobot.datasets import LeRobotDataset

    frame = LeRobotDataset(REPO_ID, root=synthetic_dataset)[FRAME_INDEX]
    depth_mm = frame[DEPTH_KEY]
    assert depth_mm.dtype == torch.float32 and depth_mm.ndim == 3
    raw = torch.round(depth_mm)
    assert torch.equal(raw, depth_mm), "the synthetic depth is whole millimetres (uint16 raw units)"
    observation = {
        DEPTH_KEY: raw.to(torch.int32)[None],  # (1, 1, h, w); the snippet casts it to uint16
        CAMERA: frame[CAMERA][None].float(),  # (1, 3, H, W) in [0, 1]
        MASK_KEY: frame[MASK_KEY][None].float(),
        "observation.state": frame["observation.state"][None].float(),  # (1, 6)
    }
    assert observation[DEPTH_KEY].shape == (1, 1, 96, 128) and observation[CAMERA].shape == (1, 3, 120, 160)
    files: dict[str, Path] = {}
    for name, seed in (("noise", 7), ("other_noise", 8)):  # (B, horizon, action dim)
        files[name] = workdir / f"{name}.safetensors"
        noise = torch.randn(1, 16, 6, generator=torch.Generator().manual_seed(seed))
        save_file({"noise": noise}, files[name])
    files["attention_dp3"] = workdir / "observation_attention_dp3.safetensors"
    save_file(observation, files["attention_dp3"])
    files["dp3"] = workdir / "observation_dp3.safetensors"  # dp3 needs no mask at rollout
    save_file({k: v for k, v in observation.items() if k != MASK_KEY}, files["dp3"])
    return files


def fresh_process_rollout(jobs: list[tuple[str, Path, Path, Path]], cwd: Path, out_file: Path) -> dict:
    cwd.mkdir(parents=True, exist_ok=True)
    args = [str(out_file)] + [str(x) for job in jobs for x in job]
    proc = subprocess.run(
        [sys.executable, "-c", ROLLOUT_SNIPPET, *args], cwd=cwd, env=_env(), capture_output=True, text=True,
        timeout=TIMEOUT_S,
    )
    assert proc.returncode == 0, f"fresh process failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}"
    results = load_file(out_file)
    by_job: dict[str, dict[str, torch.Tensor]] = {name: {} for name, *_ in jobs}
    for key, value in results.items():
        name, field = key.split("/", 1)
        by_job[name][field] = value
    return by_job


# ----------------------------------------------------------------------------------------------------
# 1. Training writes a complete, self-describing checkpoint


@pytest.mark.parametrize("policy_type", TYPES)
def test_train_writes_checkpoint(trained, policy_type, calibration_reference):
    run = trained[policy_type]
    assert logged_steps(run.log) == list(range(1, STEPS + 1))
    losses = logged_losses(run.log)
    assert len(losses) == STEPS and all(math.isfinite(x) and x > 0 for x in losses), losses
    assert (run.output_dir / "checkpoints" / "last").resolve() == step_dir(run.output_dir, STEPS).resolve()
    state = json.loads((step_dir(run.output_dir, STEPS) / "training_state" / TRAINING_STEP).read_text())
    assert state["step"] == STEPS and state["num_processes"] == 1
    check_checkpoint(run.checkpoint(STEPS), policy_type, calibration_reference)


def test_train_config_records_the_plugin_policy(trained):
    for policy_type, run in trained.items():
        train_config = json.loads((run.checkpoint(STEPS) / "train_config.json").read_text())
        assert train_config["policy"]["type"] == policy_type
        assert train_config["steps"] == STEPS and train_config["resume"] is False
        assert train_config["policy"]["calibration"] is not None
        # Read by lerobot-train's EpisodeAwareSampler: horizon - n_action_steps - n_obs_steps + 1.
        assert train_config["policy"]["drop_n_last_frames"] == 7
        assert train_config["policy"]["do_mask_loss_for_padding"] is False


def test_training_reads_the_point_cloud_cache(trained, followups):
    """Each policy type builds its cache once; --resume and --policy.path reload the first run's."""
    for run in trained.values():
        assert "Point-cloud cache: computing 36 frames once" in run.log
        assert "are not decoded in training" in run.log
    for run in followups.values():
        assert "computing" not in run.log and "Point-cloud cache: 36 frames from" in run.log


# ----------------------------------------------------------------------------------------------------
# 2. A fresh process reproduces the actions; the checkpoint needs no side file


def _assert_rollout_matches(fresh: dict, here: dict, policy_type: str) -> None:
    assert set(fresh) == set(here)
    assert here["chunk"].shape == (1, 8, 6) and here["actions"].shape == (1, 8, 6)
    assert torch.isfinite(here["actions"]).all()
    for key in here:
        torch.testing.assert_close(fresh[key], here[key], atol=1e-5, rtol=0, msg=f"{policy_type} {key}")


def test_fresh_process_reproduces_actions(trained, rollout_inputs, workdir):
    snippet = _load_snippet()
    jobs = [(t, trained[t].checkpoint(STEPS), rollout_inputs[t], rollout_inputs["noise"]) for t in TYPES]
    fresh = fresh_process_rollout(jobs, workdir / "cwd_fresh", workdir / "fresh.safetensors")
    for policy_type, checkpoint, observation, noise in jobs:
        here = snippet["rollout_chunk"](checkpoint, observation, noise)
        _assert_rollout_matches(fresh[policy_type], here, policy_type)

        cloud = here["point_cloud"]
        assert cloud.shape == (1, NUM_POINTS, 3) and cloud.dtype == torch.float32
        assert (cloud >= torch.tensor(WORKSPACE_MIN) - 1e-6).all()
        assert (cloud <= torch.tensor(WORKSPACE_MAX) + 1e-6).all()
        if policy_type == "attention_dp3":
            fields = here["attention_fields"]
            assert fields.shape == (1, NUM_POINTS, 3)
            targetness, saliency, background = fields.unbind(-1)
            assert set(targetness.unique().tolist()) <= {0.0, 1.0}
            torch.testing.assert_close(background, 1 - targetness)
            assert ((saliency >= 0) & (saliency <= 1) & ((targetness > 0) | (saliency == 0))).all()
        else:
            assert "attention_fields" not in here

        # The noise matters: another noise gives another chunk, so the equality above is not vacuous.
        other = snippet["rollout_chunk"](checkpoint, observation, rollout_inputs["other_noise"])
        assert (other["chunk"] - here["chunk"]).abs().max() > 1e-3


def test_checkpoint_is_self_contained(trained, rollout_inputs, calibration_file, workdir):
    """Moved elsewhere, with the training calibration file deleted, the checkpoint gives the same actions."""
    source = trained["attention_dp3"].checkpoint(STEPS)
    here = _load_snippet()["rollout_chunk"](source, rollout_inputs["attention_dp3"], rollout_inputs["noise"])
    moved = workdir / "elsewhere" / "pretrained_model"
    shutil.copytree(source, moved)
    calibration_file.unlink(missing_ok=True)
    assert not calibration_file.exists()
    for name in ("config.json", "policy_preprocessor.json", "policy_postprocessor.json"):
        assert str(calibration_file) not in (moved / name).read_text(), f"{name} names the calibration file"
    fresh = fresh_process_rollout(
        [("attention_dp3", moved, rollout_inputs["attention_dp3"], rollout_inputs["noise"])],
        workdir / "cwd_self_contained",
        workdir / "self_contained.safetensors",
    )
    _assert_rollout_matches(fresh["attention_dp3"], here, "attention_dp3")


# ----------------------------------------------------------------------------------------------------
# 3. --resume and fine-tuning from --policy.path


def test_resume_continues_to_more_steps(trained, followups, calibration_reference):
    run = followups["resume"]
    # train_config.json still names the deleted calibration file; the stored calibration is used.
    assert "not found; using the calibration stored in the policy config" in run.log
    assert logged_steps(run.log) == list(range(STEPS + 1, RESUME_STEPS + 1)), run.log[-3000:]
    assert all(math.isfinite(x) for x in logged_losses(run.log))
    last = (run.output_dir / "checkpoints" / "last").resolve()
    assert last == step_dir(run.output_dir, RESUME_STEPS).resolve()
    state_dir = step_dir(run.output_dir, RESUME_STEPS) / "training_state"
    assert json.loads((state_dir / "training_step.json").read_text())["step"] == RESUME_STEPS
    # The optimizer and scheduler states were restored: their counters went on from STEPS.
    optimizer = load_file(state_dir / "optimizer_state.safetensors")
    adam_steps = {float(v) for k, v in optimizer.items() if k.endswith("/step")}
    assert adam_steps == {float(RESUME_STEPS)}
    assert json.loads((state_dir / "scheduler_state.json").read_text())["last_epoch"] == RESUME_STEPS
    train_config = json.loads((run.checkpoint(RESUME_STEPS) / "train_config.json").read_text())
    assert train_config["resume"] is True and train_config["steps"] == RESUME_STEPS

    after = check_checkpoint(run.checkpoint(RESUME_STEPS), "attention_dp3", calibration_reference)
    before = load_file(trained["attention_dp3"].checkpoint(STEPS) / "model.safetensors")
    # (OFFSET_KEY: see test_resume_continues_from_the_live_weights.)
    keys = [k for k in before if before[k].is_floating_point() and k != OFFSET_KEY]
    delta = max(float((after[k] - before[k]).abs().max()) for k in keys)
    # Loaded from the checkpoint (a re-initialisation with seed 123 would be far off) and trained on.
    assert 0 < delta < 1e-3, delta


def test_resume_continues_from_the_live_weights(trained, followups):
    """The resumed run trains the checkpoint's live weights (shifted by LIVE_OFFSET in OFFSET_KEY, which
    a run restarted from the EMA weights would not have) and moves its EMA on from the saved EMA."""
    saved = trained["attention_dp3"].checkpoint(STEPS)
    ema_before = load_file(saved / "model.safetensors")
    live_before = load_file(saved / "live_model.safetensors")
    resumed = followups["resume"].checkpoint(RESUME_STEPS)
    ema_after = load_file(resumed / "model.safetensors")
    live_after = load_file(resumed / "live_model.safetensors")
    # One optimizer step in the warm-up moves a weight by about 1e-6: the offset must survive it.
    shifted = live_before[OFFSET_KEY] + LIVE_OFFSET
    torch.testing.assert_close(live_after[OFFSET_KEY], shifted, atol=1e-3, rtol=0)
    # EMA update RESUME_STEPS (diffusers' warm-up decay 1 - RESUME_STEPS^-0.75) from the saved EMA weights.
    assert int(ema_after["model.ema_updates"]) == int(live_after["model.ema_updates"]) == RESUME_STEPS
    decay = 1 - RESUME_STEPS**-0.75
    expected_ema = decay * ema_before[OFFSET_KEY] + (1 - decay) * live_after[OFFSET_KEY]
    torch.testing.assert_close(ema_after[OFFSET_KEY], expected_ema, atol=1e-5, rtol=0)


def test_finetune_from_policy_path(trained, followups, calibration_reference):
    run = followups["finetune"]
    assert logged_steps(run.log) == list(range(1, FINETUNE_STEPS + 1))
    assert all(math.isfinite(x) for x in logged_losses(run.log))
    state_dir = step_dir(run.output_dir, FINETUNE_STEPS) / "training_state"
    assert json.loads((state_dir / "training_step.json").read_text())["step"] == FINETUNE_STEPS
    optimizer = load_file(state_dir / "optimizer_state.safetensors")
    # A new optimizer (fine-tuning does not resume the source run's optimizer).
    assert {float(v) for k, v in optimizer.items() if k.endswith("/step")} == {float(FINETUNE_STEPS)}
    train_config = json.loads((run.checkpoint(FINETUNE_STEPS) / "train_config.json").read_text())
    assert train_config["resume"] is False and train_config["policy"]["type"] == "attention_dp3"
    after = check_checkpoint(run.checkpoint(FINETUNE_STEPS), "attention_dp3", calibration_reference)
    before = load_file(trained["attention_dp3"].checkpoint(STEPS) / "model.safetensors")
    delta = max(float((after[k] - before[k]).abs().max()) for k in before if before[k].is_floating_point())
    assert 0 < delta < 1e-3, delta


# ----------------------------------------------------------------------------------------------------
# 4. Multi-process training through accelerate


@pytest.fixture(scope="module")
def multiprocess_run(synthetic_dataset, workdir) -> Run:
    """`accelerate launch --multi_gpu --num_processes 2 lerobot-train ... --policy.device=cpu`: 2 CPU ranks.

    This is LeRobot's documented multi-GPU command with the policy on CPU (LeRobot then builds its
    Accelerator with ``cpu=True`` and torch.distributed uses gloo). ``accelerate launch --cpu`` is no
    substitute: with ``--cpu`` accelerate's simple launcher starts ONE process unless given an MPI host
    file, and the run logs "Effective batch size: 2 x 1".
    """
    calibration = workdir / "calibration_multiprocess.json"
    shutil.copy(synthetic_dataset / "calibration.json", calibration)
    output_dir = workdir / "out_multiprocess"
    cli = Cli(
        _console("accelerate", "accelerate.commands.launch")
        + (["launch"] if (BIN / "accelerate").exists() else [])
        + ["--multi_gpu", "--num_processes", "2", "--num_machines", "1", "--mixed_precision", "no",
           "--dynamo_backend", "no", "--main_process_port", str(_free_port())]
        + _console("lerobot-train", "lerobot.scripts.lerobot_train")
        + train_args("attention_dp3", synthetic_dataset, calibration, output_dir, STEPS, batch_size=2),
        cwd=workdir / "cwd_multiprocess",
        log_path=workdir / "multiprocess.log",
        env=_env(CUDA_VISIBLE_DEVICES="", OMP_NUM_THREADS="1"),
    )
    return Run(output_dir, run_all([cli])[0])


def test_accelerate_two_processes(multiprocess_run, rollout_inputs, calibration_reference):
    run = multiprocess_run
    assert "Effective batch size: 2 x 2 = 4" in run.log
    assert logged_steps(run.log) == list(range(1, STEPS + 1))
    assert all(math.isfinite(x) for x in logged_losses(run.log))
    state = json.loads((step_dir(run.output_dir, STEPS) / "training_state" / TRAINING_STEP).read_text())
    assert state == {"step": STEPS, "num_processes": 2, "batch_size": 2}
    check_checkpoint(run.checkpoint(STEPS), "attention_dp3", calibration_reference)
    result = _load_snippet()["rollout_chunk"](
        run.checkpoint(STEPS), rollout_inputs["attention_dp3"], rollout_inputs["noise"]
    )
    assert result["actions"].shape == (1, 8, 6) and torch.isfinite(result["actions"]).all()


# ----------------------------------------------------------------------------------------------------
# 5. Checkpoints that must not load


def test_dp3_checkpoint_as_attention_dp3_raises(trained):
    from lerobot_attention_dp3 import AttentionDP3Policy, DP3Policy

    with pytest.raises(TypeError, match=r"'dp3' config.*DP3Policy"):
        AttentionDP3Policy.from_pretrained(trained["dp3"].checkpoint(STEPS))
    with pytest.raises(TypeError, match=r"'attention_dp3' config.*AttentionDP3Policy"):
        DP3Policy.from_pretrained(trained["attention_dp3"].checkpoint(STEPS))


def _copy_checkpoint(source: Path, destination: Path) -> Path:
    shutil.rmtree(destination, ignore_errors=True)
    shutil.copytree(source, destination)
    return destination


def test_dp3_weights_under_an_attention_dp3_config_raise(trained, workdir):
    """A dp3 checkpoint whose config was edited to attention_dp3: the weights lack the attention branch."""
    from lerobot_attention_dp3 import AttentionDP3Policy
    from lerobot_attention_dp3.modeling_attention_dp3 import CheckpointMismatchError

    copy = _copy_checkpoint(trained["dp3"].checkpoint(STEPS), workdir / "bad" / "dp3_as_attention")
    config = json.loads((copy / "config.json").read_text())
    assert "observation.images.front_mask" in config["input_features"]
    config.update(type="attention_dp3", fields=["T", "I", "B"])
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointMismatchError, match=r"missing.*dp3 checkpoint; load it as dp3"):
        AttentionDP3Policy.from_pretrained(copy)


def test_attention_weights_under_a_dp3_config_raise(trained, workdir):
    from lerobot_attention_dp3 import DP3Policy
    from lerobot_attention_dp3.modeling_attention_dp3 import CheckpointMismatchError

    copy = _copy_checkpoint(trained["attention_dp3"].checkpoint(STEPS), workdir / "bad" / "attention_as_dp3")
    config = json.loads((copy / "config.json").read_text())
    config.update(type="dp3", fields=[])
    (copy / "config.json").write_text(json.dumps(config))
    with pytest.raises(CheckpointMismatchError, match=r"unexpected.*load it as attention_dp3"):
        DP3Policy.from_pretrained(copy)


CORRUPTIONS = {
    "missing": (lambda w, k: w.pop(k), r": 1 missing \(e\.g\. \['{key}'\]\)"),
    "wrong_shape": (
        lambda w, k: w.__setitem__(k, torch.zeros(w[k].numel() + 1)),
        r"1 with wrong shapes or dtypes \(e\.g\. \['{key}'\]\)",
    ),
    "unexpected": (
        lambda w, k: w.__setitem__("model.extra_layer.weight", torch.zeros(3)),
        r"1 unexpected \(e\.g\. \['model\.extra_layer\.weight'\]\)",
    ),
    # An integer tensor where a float parameter belongs (load_state_dict would cast it silently: the
    # layer's weights would become whole numbers, here all zeros).
    "integer_dtype": (
        lambda w, k: w.__setitem__(k, w[k].to(torch.int64)),
        r"1 with wrong shapes or dtypes \(e\.g\. \['{key}'\]\)",
    ),
}


@pytest.mark.parametrize("corruption", sorted(CORRUPTIONS))
def test_corrupted_weights_raise(trained, workdir, corruption):
    from lerobot_attention_dp3 import AttentionDP3Policy
    from lerobot_attention_dp3.modeling_attention_dp3 import CheckpointMismatchError

    copy = _copy_checkpoint(trained["attention_dp3"].checkpoint(STEPS), workdir / "bad" / corruption)
    weights = load_file(copy / "model.safetensors")
    key = "model.point_encoder.mlp.0.weight"
    assert key in weights
    modify, message = CORRUPTIONS[corruption]
    modify(weights, key)
    save_file(weights, copy / "model.safetensors")
    with pytest.raises(CheckpointMismatchError, match=message.format(key=re.escape(key))):
        AttentionDP3Policy.from_pretrained(copy)


def test_non_finite_weights_never_act(trained, rollout_inputs, workdir):
    """NaN in a weight (not a key or shape mismatch): the policy loads but refuses to return actions."""
    copy = _copy_checkpoint(trained["attention_dp3"].checkpoint(STEPS), workdir / "bad" / "nan")
    weights = load_file(copy / "model.safetensors")
    weights["model.point_encoder.head.0.weight"][0, 0] = float("nan")
    save_file(weights, copy / "model.safetensors")
    with pytest.raises(FloatingPointError, match="non-finite action"):
        _load_snippet()["rollout_chunk"](copy, rollout_inputs["attention_dp3"], rollout_inputs["noise"])


def test_truncated_weights_file_raises(trained, workdir):
    from lerobot_attention_dp3 import AttentionDP3Policy
    from lerobot_attention_dp3.modeling_attention_dp3 import CheckpointMismatchError

    copy = _copy_checkpoint(trained["attention_dp3"].checkpoint(STEPS), workdir / "bad" / "truncated")
    data = (copy / "model.safetensors").read_bytes()
    (copy / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(
        CheckpointMismatchError, match=r"model\.safetensors cannot be read.*copy the checkpoint again"
    ):
        AttentionDP3Policy.from_pretrained(copy)
