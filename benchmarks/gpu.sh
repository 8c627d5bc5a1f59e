#!/usr/bin/env bash
# GPU checks of issue 30 (item 6) in under 3 minutes: the queued phase-diagram subset (the
# committed f = 0.5 row of `experiment=pinchoff`, t <= 30) as one batched job, and the bytes
# per tissue of the budding state and step peak (benchmarks/bench_memory.py), on CUDA.
# Usage (from the repository root, with a CUDA build of torch and torchvertex installed):
#   bash benchmarks/gpu.sh [OUT_DIR]      # default: $OUT, else gpu_results
# Writes under OUT_DIR: card.txt, gpu_pinchoff/ (the job's tables, job_summary.json and
# figures), pinchoff.log, memory.txt. Commit the printed figures with the card's name
# (the first line names it). The tables of issue 12 (bench_energy, bench_step) have their
# own commands in those files' docstrings.
set -euo pipefail
OUT=${1:-${OUT:-gpu_results}}
mkdir -p "$OUT"
PY=${PYTHON:-python}
$PY -c "import torch; assert torch.cuda.is_available(), 'no CUDA device'; print('card:', torch.cuda.get_device_name(0), '| torch', torch.__version__)" | tee "$OUT/card.txt"
# 1. the queued diagram subset: one job, every (c, T, seed) point of f = 0.5 in one batch (<= 120 s)
start=$(date +%s)
timeout 120 $PY -m torchvertex experiment=pinchoff experiment.device=cuda experiment.points=null experiment.f=0.5 \
  "experiment.c=[0,0.05,0.1,0.15,0.2]" "experiment.T=[3.5,4.5,5.5,6.5,7.5]" \
  experiment.dynamics.t_max=30 progress=false hydra.run.dir="$OUT/gpu_pinchoff" > "$OUT/pinchoff.log" 2>&1 \
  || echo "pinchoff subset: timed out or failed (tail of $OUT/pinchoff.log below)"
echo "pinchoff subset: $(( $(date +%s) - start )) s wall"
tail -n 5 "$OUT/pinchoff.log"
[ -f "$OUT/gpu_pinchoff/job_summary.json" ] && cat "$OUT/gpu_pinchoff/job_summary.json"
ls "$OUT"/gpu_pinchoff/*.png 2>/dev/null || true
# 2. bytes per tissue of the budding state and step peak, float64 and float32, and the batch for 80 GB (<= 45 s)
timeout 45 $PY benchmarks/bench_memory.py --device cuda --batches 64 256 2>&1 | tee "$OUT/memory.txt" \
  || echo "memory table: timed out or failed"
