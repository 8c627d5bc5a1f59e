#!/usr/bin/env bash
# Fig. 6C–E case of docs/physics.md §6.5 on the §8 sheet: f = 0.5, T = 5.5, c in {0, 0.1, 0.2},
# 4 seeds, each in 3D and confined to the plane (one Hydra job per c, 8 tissues), t <= 40;
# then the figures and tables of this directory.
# Usage: experiments/budding_fig6/run.sh [sweep dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-multirun/budding_fig6}
start=$(date +%s)
CI=true python -m torchvertex -m hydra/launcher=joblib hydra.launcher.n_jobs=2 \
  tissue=budding experiment.topology.junctions=paper 'experiment.T=[5.5]' experiment.n_seeds=4 experiment.compare_2d=true experiment.f=0.5 \
  experiment.dynamics.t_max=40 experiment.dynamics.max_steps=12000 experiment.dynamics.check_every=50 \
  experiment.c=0,0.1,0.2 hydra.sweep.dir="$OUT"
python experiments/budding_fig6/figures.py "$OUT"
echo "total wall time: $(( $(date +%s) - start )) s"
