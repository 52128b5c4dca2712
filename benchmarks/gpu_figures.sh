#!/usr/bin/env bash
# The GPU checks and figures in one run: CUDA-vs-CPU agreement tests, then preprocessing, policy latency
# and training speed measured on the GPU. Each log goes to OUTDIR (default outputs/gpu_figures).
#
#     bash benchmarks/gpu_figures.sh [OUTDIR]
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-outputs/gpu_figures}
mkdir -p "$out"
python=${PYTHON:-python}
export PYTHONUNBUFFERED=1
status=0
run() {
  local name=$1
  shift
  echo "== $*" | tee "$out/$name.txt"
  "$@" 2>&1 | tee -a "$out/$name.txt" || status=1
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
run test_cuda "$python" -m pytest -q tests/test_cuda.py
run preprocess "$python" benchmarks/bench_preprocess.py --device cuda --repeats 30
run policy "$python" benchmarks/bench_policy.py --device cuda --presets dp3 small --repeats 10 --rounds 3 --compile
run train_small "$python" benchmarks/bench_train.py --device cuda --preset small --steps 30 --batch-size 16
run train_dp3 "$python" benchmarks/bench_train.py --device cuda --preset dp3 --steps 30 --batch-size 128
# The simulated benchmark end to end at the paper's scale (DP3's U-Net, batch 128), kept short: it checks
# that recording, lerobot-train on CUDA, checkpoint loading and evaluation run, and times each part.
run sim_benchmark env MUJOCO_GL=egl "$python" -m lerobot_attention_dp3.sim.benchmark --unet-preset dp3 \
  --device cuda --batch-size 128 --steps 200 --save-freq 200 --episodes 10 --eval-episodes 5 --levels 0 5 \
  --curve-episodes 0 --variants dp3 attention_dp3 --output "$out/sim_benchmark"
exit $status
