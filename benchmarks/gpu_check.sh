#!/usr/bin/env bash
# The GPU checks of issue 21 §4, sized for one 10-minute device call (run from the repository root on the lent
# machine, after `make install`; prints, never asserts beyond the tests):
#   1. the two CUDA tests; 2. one official-width training step at batch 8 (time, peak memory);
#   3. inference frames per second at official widths (the paper: 64.1 FPS on an RTX 3090);
#   4. a short official-width fidelity run (hybrid vs deform-only, 1 seed, curve 30/75) on demo-longdress.
# Usage: bash benchmarks/gpu_check.sh [OUT_DIR]   (OUT_DIR default: $OUT or /tmp/gpu-check)
set -uo pipefail
cd "$(dirname "$0")/.."
OUT=${1:-${OUT:-/tmp/gpu-check}}
mkdir -p "$OUT"
PY=.venv/bin/python
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
echo "== 1. CUDA tests"
timeout 120 $PY -m pytest -q tests/test_model_ops.py::test_ops_on_cuda_match_cpu \
  tests/test_model_modules.py::test_modules_move_to_cuda_with_their_topology 2>&1 | tail -3 | tee "$OUT/cuda-tests.txt"
echo "== 2. one official training step at batch 8"
timeout 180 $PY benchmarks/train_step.py --subject demo-longdress --presets official --batch 8 --steps 3 \
  --generated-points garment --device cuda 2>&1 | grep -v "━" | tee "$OUT/train-step.txt"
echo "== 3. inference FPS at official widths"
if [ -f benchmarks/animate.py ]; then
  timeout 120 $PY benchmarks/animate.py --device cuda 2>&1 | tail -20 | tee "$OUT/animate.txt"
fi
echo "== 4. a short official-width fidelity run"
cat > "$OUT/fidelity_gpu.yaml" <<'YAML'
preset: official
train: {epochs: 100000, batch_size: 8, device: cuda, checkpoint_every: 0, log_every: 5, generated_points: garment}
curve: [30, 75]
seeds: [0]
subjects: {demo-longdress: {}}
variants: {hybrid: {}, deform-only: {deform_only: true}}
eval: {split: test, frames: 4, views: [front, back, left, right], pictures: 1, gt_mesh: false, protocols: [official], device: cuda}
YAML
timeout 240 $PY benchmarks/fidelity.py --config "$OUT/fidelity_gpu.yaml" --out "$OUT/fidelity" 2>&1 | grep -v "━" \
  | tail -40 | tee "$OUT/fidelity.txt"
