#!/usr/bin/env bash
# The pinch-off phase diagram T_crit(c, f) with T2 extrusion on the DESIGN.md §8 sheet
# (20 x 23 hexagons, 34-cell patch): f in {1, 0.5, 0.2, 0.1} x c in {0, 0.05, 0.1, 0.15, 0.2},
# 5 cable tensions per f that bracket the onset x 4 seeds = 20 tissues per (c, f) job,
# 400 simulations, window t <= T_MAX.
#
# Resumable: every (c, f) job is its own `python -m torchvertex` run in its own directory
# and a job whose job_summary.json exists is skipped, so re-running this script after an
# interruption (or in several sessions) only runs the jobs still missing. When every job
# is there it aggregates with `python -m torchvertex.sweep` and copies the tables here.
# Usage: experiments/pinchoff_phase_diagram/run.sh [sweep dir]   (N_JOBS=2 side by side)
#        JOBS="f=0.5,c=0 f=1,c=0.2" experiments/pinchoff_phase_diagram/run.sh   (a subset)
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/pinchoff_phase_diagram
OUT=${1:-multirun/pinchoff_phase_diagram}
N_JOBS=${N_JOBS:-2}
T_MAX=${T_MAX:-120}
grid() {  # the cable tensions of stiffness $1, bracketing the onset of ring closure without T2
  case $1 in 1) echo "[5,6,7,8.5,10]" ;; 0.5) echo "[3.5,4.5,5.5,6.5,7.5]" ;;
             0.2) echo "[2.5,3.5,4.5,5.5,6.5]" ;; 0.1) echo "[2,3,4,5,6]" ;; esac
}
all=""
for f in 0.5 1 0.2 0.1; do for c in 0 0.05 0.1 0.15 0.2; do all="$all f=$f,c=$c"; done; done
JOBS=${JOBS:-$all}
run_job() {  # $1 = "f=F,c=C"
  local f c name
  f=${1#f=}; f=${f%%,*}; c=${1#*c=}; name="f${f}_c${c}"
  if [[ -f "$OUT/$name/job_summary.json" ]]; then echo "skip $name (done)"; return 0; fi
  rm -rf "$OUT/$name"
  CI=true python -m torchvertex threads=1 tissue=budding "experiment.T=$(grid "$f")" experiment.n_seeds=4 \
    experiment.compare_2d=false experiment.f="$f" experiment.c="$c" \
    experiment.dynamics.t_max="$T_MAX" experiment.dynamics.max_steps=40000 \
    experiment.dynamics.dt_max=0.01 experiment.dynamics.max_step=0.02 experiment.dynamics.check_every=50 \
    ${EXTRA:-} hydra.run.dir="$OUT/$name" > /dev/null && echo "done $name"
}
export -f run_job grid
export OUT T_MAX EXTRA
start=$(date +%s)
printf '%s\n' $JOBS | xargs -P "$N_JOBS" -I{} bash -c 'run_job "$@"' _ {}
echo "wall time of this call: $(( $(date +%s) - start )) s"
n=$(find "$OUT" -name job_summary.json | wc -l)
if [[ "$n" -ge 20 ]]; then
  python -m torchvertex.sweep "$OUT"
  cp "$OUT"/tcrit.csv "$OUT"/phase_diagram.png "$OUT"/outcomes.png "$OUT"/sweep_results.parquet "$OUT"/jobs.csv "$HERE"/
else
  echo "$n of 20 jobs done; run this script again to continue"
fi
