#!/usr/bin/env bash
# The budding phase diagram T_crit(c, f) on the sheet of docs/physics.md §8 (20 x 23 hexagons,
# 34-cell patch, initial z-noise 0.1): 4 f x 5 c = 20 Hydra jobs (joblib, N_JOBS in
# parallel, one torch thread each), each one batch of 8 cable tensions x 4 seeds, so 640
# 3D budding simulations; then the aggregation, whose tables and figure are copied next to
# this script.
# Usage: experiments/budding_phase_diagram/run.sh [sweep dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/budding_phase_diagram
OUT=${1:-multirun/budding_phase_diagram}
N_JOBS=${N_JOBS:-2}
start=$(date +%s)
CI=true python -m torchvertex -m hydra/launcher=joblib hydra.launcher.n_jobs="$N_JOBS" \
  tissue=budding experiment.topology.junctions=paper 'experiment.T=[2,3,4,5,6,7,8.5,10]' experiment.n_seeds=4 experiment.compare_2d=false \
  experiment.dynamics.t_max=40 experiment.dynamics.max_steps=12000 \
  experiment.dynamics.dt_max=0.01 experiment.dynamics.max_step=0.02 experiment.dynamics.check_every=50 \
  experiment.f=1,0.5,0.2,0.1 experiment.c=0,0.05,0.1,0.15,0.2 \
  hydra.sweep.dir="$OUT"
python -m torchvertex.sweep "$OUT"
cp "$OUT"/tcrit.csv "$OUT"/tcrit_closure.csv "$OUT"/phase_diagram.png "$OUT"/outcomes.png "$OUT"/sweep_results.parquet \
  "$OUT"/jobs.csv "$HERE"/
echo "total wall time: $(( $(date +%s) - start )) s"
