#!/usr/bin/env bash
# Ablations of the Fig. 6C–E case at c = 0 (f = 0.5, T = 5.5, 4 seeds, 3D only, t <= 40):
# T2 threshold 0.02 / 0.1 (study default 0.05), deterministic T1 resolution, no threshold
# floor (pure 2 sigma eta dt), half the step (dt_max 0.005, max_step 0.01). One Hydra
# run per choice, two at a time; then ablation.csv next to this script.
# Usage: experiments/budding_fig6/ablation.sh [out dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-multirun/budding_fig6_ablation}
BASE=(tissue=budding 'experiment.T=[5.5]' experiment.n_seeds=4 experiment.compare_2d=false experiment.f=0.5
      experiment.c=0 experiment.dynamics.t_max=40 experiment.dynamics.max_steps=12000 experiment.dynamics.check_every=50
      threads=1 experiment.topology.junctions=paper)
run() { CI=true python -m torchvertex "${BASE[@]}" "${@:2}" hydra.run.dir="$OUT/$1" > /dev/null; }
run t2_0.02 experiment.topology.t2_area=0.02 & run t2_0.1 experiment.topology.t2_area=0.1 & wait
run deterministic experiment.topology.policy=intercalate & run no_floor experiment.topology.min_threshold=0 & wait
run half_step experiment.dynamics.dt_max=0.005 experiment.dynamics.max_step=0.01
python - "$OUT" <<'PY'
import sys
from pathlib import Path
import pandas as pd
out = Path(sys.argv[1])
cols = ["seed", "outcome", "reason", "t_end", "bud_height", "overhang", "neck_radius", "n_t1", "n_t2"]
rows = [pd.read_parquet(d / "results.parquet")[cols].assign(choice=d.name) for d in sorted(out.iterdir())
        if (d / "results.parquet").exists()]
df = pd.concat(rows)[["choice", *cols]]
df.to_csv(Path("experiments/budding_fig6/ablation.csv"), index=False)
print(df.to_string(index=False))
PY
