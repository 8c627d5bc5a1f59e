#!/usr/bin/env bash
# GPU tables of issue 12 in under 3 minutes: energy+force evaluation against the naive
# baseline, the phases of a dynamics step, and the default budding job, all on CUDA.
# Usage (from the repository root, with a CUDA build of torch and torchvertex installed):
#   bash benchmarks/gpu.sh [OUT_DIR]        # prints the tables, keeps the logs in OUT_DIR
# Commit the printed tables with the card's name (the first line names it).
set -euo pipefail
OUT=${1:-gpu_results}
mkdir -p "$OUT"
PY=${PYTHON:-python}
$PY -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print('card:', torch.cuda.get_device_name(0), '| torch', torch.__version__)" | tee "$OUT/card.txt"
# 1. energy + forces, float64 and float32, naive baseline vs eager vs compiled (~80 s)
timeout 110 $PY benchmarks/bench_energy.py --device cuda --batches 1 256 1024 4096 --blocks 4 --no-profile \
  --json "$OUT/energy.json" 2>&1 | grep -v -i warn | tee "$OUT/energy.txt" || echo "energy table: timed out or failed"
# 2. the phases of a step of the default budding batch (~25 s)
timeout 40 $PY benchmarks/bench_step.py --device cuda --steps 200 --no-profile 2>&1 | tee "$OUT/step.txt" \
  || echo "step table: timed out or failed"
# 3. the default budding job on the GPU, capped at 1500 steps (~30 s); tissue-steps/s in job_summary.json
timeout 50 $PY -m torchvertex device=cuda experiment.dynamics.max_steps=1500 progress=false \
  hydra.run.dir="$OUT/budding" > "$OUT/budding.log" 2>&1 || echo "budding job: timed out or failed"
[ -f "$OUT/budding/job_summary.json" ] && cat "$OUT/budding/job_summary.json"
