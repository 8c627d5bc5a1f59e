#!/usr/bin/env bash
# Ablation on the f = 0.5 row at T = 5.5, c in {0, 0.1, 0.2} (issue 15, item 4: the Fig. 6
# case at the phase diagram's settings), where bending turns two-sided closures into
# pinch-offs. One choice changed at a time against the phase diagram's settings (whose own
# jobs, jobs/f0.5_c{0,0.1,0.2}_T5.5, are the baseline):
# DESIGN.md section 8's small initial noise (z_noise 0.015, about 0.02 l0, against 0.1), no
# T1 threshold floor (pure 2 sigma eta dt), deterministic T1 resolution, the T2 threshold
# 0.1 A0 (against 0.05), and stubborn junctions kept as four-fold vertices after 3 attempts
# (merge_after = 3). (The step: the Fig. 6 runs of ../budding_fig6 used dt_max = max_step =
# 0.03 on the same points, t <= 120 at c = 0.1 and 0.2; the sweep uses 0.01 / 0.02.)
# Same window (t <= 120), 4 seeds. Each choice is run.sh with EXTRA overrides into its own
# directory ablation/<choice>/ (resumable like the sweep; tables committed); then
# ablation.csv (one row per simulation) and ablation_summary.csv (outcomes per choice and c).
# Usage: experiments/pinchoff_phase_diagram/ablation.sh      (N_JOBS=2 side by side)
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/pinchoff_phase_diagram
CHOICES="z_noise_0.015|experiment.tissue.z_noise=0.015
no_floor|experiment.topology.min_threshold=0
deterministic|experiment.topology.policy=intercalate
t2_0.1|experiment.topology.t2_area=0.1
merge_after_3|experiment.topology.merge_after=3"
run_choice() {  # $1 = "name|overrides": both points of the choice, one after the other
  local name=${1%%|*} dir="$HERE/ablation/${1%%|*}"
  mkdir -p "$dir"
  printf '# geometry and logs stay local; the tables are committed\n*.h5\n*.npz\n*.png\n*.log\n.hydra/\n' > "$dir/.gitignore"
  NO_AGGREGATE=1 N_JOBS=1 POINTS="0.5 0 5.5,0.5 0.1 5.5,0.5 0.2 5.5" EXTRA="${1#*|}" "$HERE"/run.sh "$dir" | sed "s/^/$name: /"
}
export -f run_choice
export HERE
if [[ -z "${AGGREGATE_ONLY:-}" ]]; then
  grep -E "^(${ONLY:-.*})\|" <<< "$CHOICES" | xargs -P "${N_JOBS:-2}" -d '\n' -I{} bash -c 'run_choice "$1"' _ {}
fi
python "$HERE"/summarize.py --ablation "$HERE"
