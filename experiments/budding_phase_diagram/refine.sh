#!/usr/bin/env bash
# Refinement of the budding phase diagram near the onset of ring closure: for each f a
# T grid of 7 values 0.25 apart across the bracket that run.sh found, x 5 c x 4 seeds
# (4 multiruns of 5 jobs, 560 simulations), same sheet and dynamics as run.sh; then one
# aggregation over the four multiruns, copied here with the suffix _refined.
# Usage: experiments/budding_phase_diagram/refine.sh [parent dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/budding_phase_diagram
OUT=${1:-multirun/budding_refine}
N_JOBS=${N_JOBS:-2}
start=$(date +%s)
declare -A GRID=(
  [0.1]='[2.25,2.5,2.75,3,3.25,3.5,3.75]'
  [0.2]='[2.75,3,3.25,3.5,3.75,4,4.25]'
  [0.5]='[4,4.25,4.5,4.75,5,5.25,5.5]'
  [1]='[6,6.25,6.5,6.75,7,7.25,7.5]'
)
for f in 0.1 0.2 0.5 1; do
  CI=true python -m torchvertex -m hydra/launcher=joblib hydra.launcher.n_jobs="$N_JOBS" \
    tissue=budding experiment.topology.junctions=paper "experiment.T=${GRID[$f]}" experiment.n_seeds=4 experiment.compare_2d=false \
    experiment.dynamics.t_max=40 experiment.dynamics.max_steps=12000 \
    experiment.dynamics.dt_max=0.01 experiment.dynamics.max_step=0.02 experiment.dynamics.check_every=50 \
    experiment.save_geometry=false experiment.f="$f" experiment.c=0,0.05,0.1,0.15,0.2 \
    hydra.sweep.dir="$OUT/f$f"
done
python -m torchvertex.sweep "$OUT"
for name in tcrit tcrit_closure jobs; do cp "$OUT/$name.csv" "$HERE/${name}_refined.csv"; done
cp "$OUT"/phase_diagram.png "$HERE"/phase_diagram_refined.png
cp "$OUT"/outcomes.png "$HERE"/outcomes_refined.png
cp "$OUT"/sweep_results.parquet "$HERE"/sweep_results_refined.parquet
echo "total wall time: $(( $(date +%s) - start )) s"
