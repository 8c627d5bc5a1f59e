"""Both junction policies' cost on the Fig. 6 case, back to back in one process.

``python experiments/junction_policy/speed_check.py [--t-max 20] [--seeds 8] [--repeats 1]``
runs the budding job of :mod:`run` (c = 0, ``--seeds`` seeds, 3D, one thread, eager) to
``--t-max`` under ``paper`` and ``resolve``, alternately, and writes ``speed_check.csv``:
per run the steps, tissue-steps, wall and process CPU seconds, tissue-steps per CPU second
and CPU seconds per tissue and unit of simulated time (the cost of the same physics). CPU
time is what a loaded machine disturbs least; compare rows of one file only.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import pandas as pd
import torch

from torchvertex.settings import TopologyConfig
from torchvertex.studies import budding

HERE = Path(__file__).resolve().parent


def config(policy: str, t_max: float, seeds: int) -> budding.Config:
    """The Fig. 6 case at c = 0 (as ``run.command`` builds it) under ``policy``."""
    base = budding.Config()
    sheet = dataclasses.replace(base.tissue, nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16)
    topo = TopologyConfig(policy="stochastic", min_threshold=0.05, t2_area=0.05, junctions=policy)
    dyn = dataclasses.replace(base.dynamics, t_max=t_max, max_steps=int(300 * t_max), check_every=50, dt_max=0.03,
                              max_step=0.03, compile=False)
    return dataclasses.replace(base, T=(5.5,), f=0.5, c=(0.0,), n_seeds=seeds, compare_2d=False, tissue=sheet,
                               topology=topo, dynamics=dyn)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--t-max", type=float, default=20.0)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for rep in range(args.repeats):
        for policy in ("paper", "resolve"):
            with tempfile.TemporaryDirectory() as out:
                wall, cpu = time.perf_counter(), time.process_time()
                result = budding.run(config(policy, args.t_max, args.seeds), out_dir=out)
                wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            res = result["results"]
            ts = int(res["step_end"].sum())
            rows.append({"policy": policy, "repeat": rep, "tissues": len(res), "t_max": args.t_max,
                         "steps": int(res["step_end"].max()), "tissue_steps": ts, "t_simulated": res["t_end"].sum(),
                         "wall_s": wall, "cpu_s": cpu, "tissue_steps_per_cpu_s": ts / cpu,
                         "cpu_s_per_tissue_time": cpu / res["t_end"].sum(), "n_t1_median": res["n_t1"].median()})
            print(rows[-1], flush=True)
    pd.DataFrame(rows).to_csv(HERE / "speed_check.csv", index=False)


if __name__ == "__main__":
    main()
