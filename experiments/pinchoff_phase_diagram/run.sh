#!/usr/bin/env bash
# The pinch-off phase diagram T_crit(c, f) with T2 extrusion on the DESIGN.md §8 sheet
# (20 x 23 hexagons, 34-cell patch): f in {1, 0.5, 0.2, 0.1} x c in {0, 0.05, 0.1, 0.15, 0.2},
# 5 cable tensions per f that bracket the onset x 4 seeds = 400 simulations, window
# t <= T_MAX, DESIGN's step (dt <= 0.01, max_step 0.02).
#
# Resumable: every (f, c, T) point is its own `python -m torchvertex` job of 4 seeds in its
# own directory `f<f>_c<c>_T<T>`, and a job whose job_summary.json exists is skipped, so
# re-running this script after an interruption (or in a later session) runs only the jobs
# still missing (an interrupted job starts again). When all 100 jobs are there it
# aggregates with `python -m torchvertex.sweep` and copies the tables next to this script.
# The jobs' tables (results, events, time series, job_summary.json, config, commit) are
# committed under jobs/; their geometry files are git-ignored.
# After the grid, a refinement: the extra cable tensions of refine() below, between the
# grid points where the ring-closure or pinch-off fraction changes (chosen from the grid's
# outcomes.csv), so each onset is bracketed more finely.
# Usage: experiments/pinchoff_phase_diagram/run.sh [sweep dir]   (N_JOBS=2 side by side)
#        F="0.5" C="0 0.2" experiments/pinchoff_phase_diagram/run.sh   (a subset)
#        POINTS="0.5 0.1 5.5,0.5 0.2 5.5" ... run.sh   (only these (f c T) points, comma-separated)
#        AGGREGATE_ONLY=1 experiments/pinchoff_phase_diagram/run.sh    (the tables of the jobs there)
#        NO_AGGREGATE=1 ... run.sh                     (run only; used by ablation.sh)
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/pinchoff_phase_diagram
OUT=${1:-experiments/pinchoff_phase_diagram/jobs}   # the committed jobs: a re-run continues them
N_JOBS=${N_JOBS:-2}
T_MAX=${T_MAX:-120}
grid() {  # the cable tensions of stiffness $1, bracketing the onset of ring closure without T2
  case $1 in 1) echo "5 6 7 8.5 10" ;; 0.5) echo "3.5 4.5 5.5 6.5 7.5" ;;
             0.2) echo "2.5 3.5 4.5 5.5 6.5" ;; 0.1) echo "2 3 4 5 6" ;; esac
}
refine() {  # $1 = f, $2 = c: the refinement's extra cable tensions at that (f, c)
  case "$1 $2" in
    "0.5 0"|"0.5 0.05") echo "4" ;;
    "0.5 0.1") echo "5" ;;
    "0.5 0.15"|"0.5 0.2") echo "5 6" ;;
    "1 0") echo "6.5" ;;
    "1 0.05"|"1 0.1"|"1 0.15"|"1 0.2") echo "7.75" ;;
    "0.2 0"|"0.2 0.05"|"0.2 0.1") echo "3" ;;
    "0.2 0.15"|"0.2 0.2") echo "4" ;;
    "0.1 0"|"0.1 0.05"|"0.1 0.1") echo "2.5" ;;
    "0.1 0.15"|"0.1 0.2") echo "3.5" ;;
    *) echo "" ;;
  esac
}
points() {  # every (f, c, T) point of this call, one "f c T" line each
  if [[ -n "${POINTS:-}" ]]; then tr ',' '\n' <<< "$POINTS"; return; fi
  for f in ${F:-0.5 1 0.2 0.1}; do for c in ${C:-0 0.05 0.1 0.15 0.2}; do for T in $(grid "$f") $(refine "$f" "$c"); do
    echo "$f $c $T"
  done; done; done
}
run_job() {  # $1 = f, $2 = c, $3 = T
  local name="f$1_c$2_T$3"
  if [[ -f "$OUT/$name/job_summary.json" ]]; then echo "skip $name (done)"; return 0; fi
  rm -rf "${OUT:?}/$name"
  CI=true python -m torchvertex threads=1 tissue=budding "experiment.T=[$3]" experiment.n_seeds=4 \
    experiment.compare_2d=false experiment.f="$1" experiment.c="$2" \
    experiment.dynamics.t_max="$T_MAX" experiment.dynamics.max_steps=40000 \
    experiment.dynamics.dt_max=0.01 experiment.dynamics.max_step=0.02 experiment.dynamics.check_every=50 \
    ${EXTRA:-} hydra.run.dir="$OUT/$name" > /dev/null
  git rev-parse HEAD > "$OUT/$name/commit.txt" 2>/dev/null || true
  echo "done $name"
}
export -f run_job
export OUT T_MAX EXTRA
start=$(date +%s)
if [[ -z "${AGGREGATE_ONLY:-}" ]]; then
  points | xargs -P "$N_JOBS" -L 1 bash -c 'run_job "$@"' _
  echo "wall time of this call: $(( $(date +%s) - start )) s"
fi
n=$(find "$OUT" -name job_summary.json | wc -l)
expected=$(F="" C="" POINTS="" points | wc -l)
[[ -n "${NO_AGGREGATE:-}" ]] && exit 0
# aggregation (also of a partial sweep: AGGREGATE=1 after running, AGGREGATE_ONLY=1 without
# running): T_crit of pinch-off and of ring closure per (f, c). Remove the directory of an
# interrupted job (no job_summary.json) first, or its finished tissues are counted.
if [[ "$n" -ge "$expected" || -n "${AGGREGATE:-}${AGGREGATE_ONLY:-}" ]]; then
  python -m torchvertex.sweep "$OUT" --by c f --where dim=3 --onset tcrit T pinched \
    --onset tcrit_closure T pinched,closed_flat,collapsed
  mv "$OUT"/tcrit.csv "$OUT"/tcrit_closure.csv "$OUT"/phase_diagram.png "$OUT"/outcomes.png "$HERE"/
  rm -f "$OUT"/sweep_results.parquet "$OUT"/job_status.csv "$OUT"/jobs.csv
  python "$HERE"/summarize.py "$OUT" "$HERE"
fi
[[ "$n" -ge "$expected" ]] || echo "$n of $expected jobs done; run this script again to continue"
