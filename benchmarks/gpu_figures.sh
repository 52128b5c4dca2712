#!/usr/bin/env bash
# The GPU checks and figures: CUDA-vs-CPU agreement tests, then segmentation, policy latency, real-time
# chunking at DP3's U-Net, preprocessing and training speed measured on the GPU. Each stage's log goes
# to OUTDIR/<stage>.txt as it runs (default OUTDIR outputs/gpu_figures), so a run cut short keeps the
# stages it finished.
#
#     bash benchmarks/gpu_figures.sh [OUTDIR] [STAGE ...]
#
# Stages, in the order they run when none is named (the figures issue 27 still lacks come first):
#   segmentation  grounding-dino-tiny + sam2.1-hiera-tiny at their real size (random weights), fp32 and bf16
#   latency       bench_policy.py at DP3's U-Net and the small preset, eager and compiled
#   rtc           the README's main job with DP3's U-Net on CUDA (30 demonstrations, 2000 steps), then
#                 bench_rtc_sim.py on its checkpoint: sync and RTC at d = 0 and 4 ticks
#   checks        tests/test_cuda.py
#   preprocess    bench_preprocess.py
#   train         bench_train.py, small preset and DP3's U-Net at batch 128
set -uo pipefail
cd "$(dirname "$0")/.."
out=${1:-outputs/gpu_figures}
shift || true
all_stages=(segmentation latency rtc checks preprocess train)
stages=("$@")
[ ${#stages[@]} -eq 0 ] && stages=("${all_stages[@]}")
for stage in "${stages[@]}"; do
  if [[ " ${all_stages[*]} " != *" $stage "* ]]; then
    echo "unknown stage $stage: use one of ${all_stages[*]}" >&2
    exit 2
  fi
done
mkdir -p "$out"
python=${PYTHON:-python}
export PYTHONUNBUFFERED=1 MUJOCO_GL=egl
status=0
run() {
  local name=$1
  shift
  echo "== $(date -u +%H:%M:%S) $*" | tee "$out/$name.txt"
  "$@" 2>&1 | tee -a "$out/$name.txt" || status=1
  echo "== $(date -u +%H:%M:%S) done" | tee -a "$out/$name.txt"
}
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$out/gpu.txt"
for stage in "${stages[@]}"; do
  case $stage in
    segmentation)
      run segmentation_fp32 "$python" benchmarks/bench_segmentation.py --real-size --device cuda --calls 10
      run segmentation_bf16 "$python" benchmarks/bench_segmentation.py --real-size --device cuda --calls 10 \
        --dtype bfloat16 ;;
    latency)
      run policy "$python" benchmarks/bench_policy.py --device cuda --presets dp3 small --repeats 10 --rounds 3 \
        --compile ;;
    rtc)
      run rtc_train "$python" -m lerobot_attention_dp3.sim.benchmark --quick --unet-preset dp3 --device cuda \
        --output "$out/rtc_dp3_unet"
      run rtc_sim "$python" benchmarks/bench_rtc_sim.py --device cuda --delays 0 4 --episodes 20 \
        --max-guidance-weight 100 --out "$out/rtc_sim.json" \
        --checkpoint "$out/rtc_dp3_unet/train/attention_dp3/checkpoints/last/pretrained_model" ;;
    checks)
      run test_cuda "$python" -m pytest -q tests/test_cuda.py ;;
    preprocess)
      run preprocess "$python" benchmarks/bench_preprocess.py --device cuda --repeats 30 ;;
    train)
      run train_small "$python" benchmarks/bench_train.py --device cuda --preset small --steps 30 --batch-size 16
      run train_dp3 "$python" benchmarks/bench_train.py --device cuda --preset dp3 --steps 30 --batch-size 128 ;;
  esac
done
exit $status
