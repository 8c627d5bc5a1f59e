#!/usr/bin/env bash
# T2 demonstration (issue 11): one budding tissue of the docs/physics.md §8 sheet (f = 0.5, c = 0,
# T = 6, seed 3) through the app twice — without T2 (a cell crushed below min_area ends the
# run as `collapsed`, as before T2s existed) and with T2 extrusion (the study default),
# recording a trajectory of the second — then figures.py writes t2_demo.png, t2_demo.csv and
# events.csv next to this script.
# Usage: experiments/t2_demo/run.sh [out dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-multirun/t2_demo}
BASE=(threads=1 tissue=budding 'experiment.T=[6]' experiment.seed=3 experiment.n_seeds=1 experiment.compare_2d=false
      experiment.f=0.5 experiment.c=0 experiment.dynamics.t_max=40 experiment.dynamics.max_steps=12000
      experiment.dynamics.dt_max=0.01 experiment.dynamics.max_step=0.02
      experiment.dynamics.check_every=10 experiment.dynamics.record_every=10 experiment.topology.junctions=paper)
CI=true python -m torchvertex "${BASE[@]}" experiment.topology.t2_area=null experiment.dynamics.area_outcome=collapsed \
  hydra.run.dir="$OUT/without_t2" > /dev/null
CI=true python -m torchvertex "${BASE[@]}" experiment.trajectory_every=10 hydra.run.dir="$OUT/with_t2" > /dev/null
python experiments/t2_demo/figures.py "$OUT"
