#!/usr/bin/env bash
# Ablation on the f = 0.5 row at T = 5.5, c in {0, 0.1, 0.2} (the Fig. 6 case at the phase
# diagram's settings), where bending turns two-sided closures into pinch-offs: one choice
# changed at a time against experiment=pinchoff's settings, each one batched app job of
# 3 points x 4 seeds in ablation/<choice>/ (re-running continues an interrupted job):
# the diagram's own settings (baseline), the small initial noise of docs/physics.md §8
# (z_noise 0.015 against 0.1), no T1 threshold floor (pure 2 sigma eta dt), deterministic T1
# resolution, the T2 threshold 0.1 A0 (against 0.05), and stubborn junctions kept as
# four-fold vertices after 3 attempts (merge_after = 3). Then ablation.csv (one row per
# simulation) and ablation_summary.csv (outcomes per choice and c).
# Usage: experiments/pinchoff_phase_diagram/ablation.sh        (AGGREGATE_ONLY=1: tables only)
set -euo pipefail
cd "$(dirname "$0")/../.."
HERE=experiments/pinchoff_phase_diagram
CHOICES="baseline|
z_noise_0.015|experiment.tissue.z_noise=0.015
no_floor|experiment.topology.min_threshold=0
deterministic|experiment.topology.policy=intercalate
t2_0.1|experiment.topology.t2_area=0.1
merge_after_3|experiment.topology.merge_after=3"
if [[ -z "${AGGREGATE_ONLY:-}" ]]; then
  while IFS='|' read -r name override; do
    dir="$HERE/ablation/$name"
    mkdir -p "$dir"
    printf '# geometry and logs stay local; the tables are committed\n.lock\ncheckpoint*\n*.h5\n*.npz\n*.png\n*.log\n.hydra/\n' > "$dir/.gitignore"
    CI=true python -m torchvertex experiment=pinchoff experiment.points=null experiment.f=0.5 experiment.T=5.5 \
      "experiment.c=[0,0.1,0.2]" $override experiment.run_dir="$dir" > /dev/null
    echo "done $name"
  done <<< "$CHOICES"
fi
python "$HERE"/summarize.py --ablation "$HERE"
