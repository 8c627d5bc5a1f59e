#!/usr/bin/env bash
# Two more ablations of the Fig. 6 case at c = 0 (f = 0.5, T = 5.5, 4 seeds, 3D, t <= 40):
# the reference step (docs/physics.md §8) (dt_max 0.01, max_step 0.02) without and with the T1 energy rule, side by
# side; then ablation_step_energy_rule.csv next to this script (kept: the re-extensions).
# Usage: experiments/budding_fig6/step_energy_rule.sh [out dir]   (from anywhere)
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=${1:-multirun/budding_fig6_step}
BASE=(threads=1 tissue=budding 'experiment.T=[5.5]' experiment.n_seeds=4 experiment.f=0.5 experiment.compare_2d=false
      experiment.dynamics.t_max=40 experiment.dynamics.max_steps=12000 experiment.dynamics.dt_max=0.01
      experiment.dynamics.max_step=0.02 experiment.dynamics.check_every=50 experiment.c=0
      experiment.topology.junctions=paper)
CI=true python -m torchvertex "${BASE[@]}" hydra.run.dir="$OUT/dt0.01" > /dev/null &
CI=true python -m torchvertex "${BASE[@]}" experiment.topology.energy_rule=true \
  hydra.run.dir="$OUT/dt0.01+energy_rule" > /dev/null &
wait
python - "$OUT" <<'PY'
import sys
from pathlib import Path
import pandas as pd
rows = []
for name in ("dt0.01", "dt0.01+energy_rule"):
    job = Path(sys.argv[1]) / name
    r, e = pd.read_parquet(job / "results.parquet"), pd.read_parquet(job / "events.parquet")
    kept = e[e["kind"] == "kept"].groupby("tissue").size()
    r = r.assign(choice=name, n_kept=r["tissue"].map(kept).fillna(0).astype(int))
    rows.append(r[["choice", "seed", "outcome", "reason", "t_end", "bud_height", "overhang", "neck_radius", "n_t1",
                   "n_kept", "n_t2"]])
df = pd.concat(rows)
df.to_csv("experiments/budding_fig6/ablation_step_energy_rule.csv", index=False)
print(df.to_string(index=False))
PY
