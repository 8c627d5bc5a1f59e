#!/usr/bin/env bash
# The Fig. 6 movie: f = 0.5, T = 5.5, c = 0.1, seed 0 in 3D through the app at the reference step (docs/physics.md §8)
# (the phase diagram's settings, where this case pinched 4 of 4), a trajectory every 100
# steps, t <= 80; then movie.py renders the GIFs here.
# Usage: experiments/budding_fig6/movie.sh [job dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
JOB=${1:-multirun/budding_fig6_movie}
CI=true python -m torchvertex threads=1 tissue=budding experiment.topology.junctions=paper 'experiment.T=[5.5]' experiment.seed=0 experiment.n_seeds=1 \
  experiment.compare_2d=false experiment.f=0.5 experiment.c=0.1 experiment.dynamics.t_max=80 \
  experiment.dynamics.dt_max=0.01 experiment.dynamics.max_step=0.02 \
  experiment.dynamics.max_steps=20000 experiment.dynamics.check_every=50 experiment.trajectory_every=100 \
  hydra.run.dir="$JOB" > /dev/null
python experiments/budding_fig6/movie.py "$JOB"
