"""Figures and tables of the T2 demonstration from the two app runs of ``run.sh``.

``python experiments/t2_demo/figures.py OUT [DEST]`` reads ``OUT/without_t2`` and
``OUT/with_t2`` (the second with ``trajectory.h5``) and writes into DEST (default: this
directory) ``t2_demo.png`` (E(t) of both runs with T1s as ticks and T2s as dashed lines;
3D renders of the first run's end, the second run's last frame before and first frame after
its first T2, and its end), ``t2_demo.csv`` (one row per run) and ``events.csv`` (the T2s).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.figure import Figure

from torchvertex.render import plot_tissue_3d
from torchvertex.tissue import STATUS_NAMES
from torchvertex.trajectory import Trajectory

RUNS = (("without_t2", "without T2", "tab:grey"), ("with_t2", "with T2", "tab:blue"))


def load(job: Path) -> dict:
    summary = json.loads((job / "job_summary.json").read_text())
    return {"results": pd.read_parquet(job / "results.parquet"), "series": pd.read_parquet(job / "timeseries.parquet"),
            "events": pd.read_parquet(job / "events.parquet"), "steps": summary["steps"]}


def energy_panel(ax: object, runs: dict) -> None:
    for name, label, colour in RUNS:
        r = runs[name]
        ts, ev = r["series"], r["events"]
        ax.plot(ts["t"], ts["energy"], color=colour, label=f"{label}: {r['results']['outcome'].iloc[0]}")
        t1 = ev[ev["kind"] == "t1"]["time"]
        ax.plot(t1, [ts["energy"].max() + (0.5 if name == "with_t2" else 1.0)] * len(t1), "|", color=colour,
                ms=6, alpha=0.3)
        for t in ev[ev["kind"] == "t2"]["time"]:
            ax.axvline(t, color="tab:red", lw=0.8, ls="--")
    ax.set_xlabel("t")
    ax.set_ylabel("E")
    ax.set_title("budding, T = 6: energy (ticks above: T1s; dashed red: T2 extrusions)", fontsize="medium")
    ax.legend()


def main(out: Path, dest: Path) -> None:
    runs = {name: load(out / name) for name, _, _ in RUNS}
    traj = Trajectory(out / "with_t2" / "trajectory.h5")
    n_t2 = np.array([int(t.n_t2[0]) for t in traj])
    first = int(np.argmax(n_t2 > 0))
    pattern = traj.source()
    final_old = Trajectory(out / "without_t2" / "final.h5")
    panels = [(final_old.tissue(-1), "without T2: end"), (traj.tissue(first - 1), "with T2: just before the first T2"),
              (traj.tissue(first), "with T2: just after it"), (Trajectory(out / "with_t2" / "final.h5").tissue(-1),
                                                                "with T2: end")]
    fig = Figure(figsize=(15, 9), layout="constrained")
    gs = fig.add_gridspec(2, 4, height_ratios=(1, 1.2))
    energy_panel(fig.add_subplot(gs[0, :]), runs)
    x0 = panels[-1][0].x[0].detach().numpy()
    lim = np.array([[-7.0, -7.0, x0[:, 2].min() - 0.5], [7.0, 7.0, x0[:, 2].max() + 0.5]])
    for k, (t, title) in enumerate(panels):
        a3 = fig.add_subplot(gs[1, k], projection="3d")
        plot_tissue_3d(t, 0, pattern, ax=a3, colorbar=False, elev=20, limits=lim,
                       title=f"{title}\nt = {float(t.t[0]):.2f}, {STATUS_NAMES[int(t.status[0])]}")
    fig.savefig(dest / "t2_demo.png", dpi=110)
    cols = ["outcome", "reason", "t_end", "n_t1", "n_t2", "bud_height", "overhang", "neck_radius", "ring_edges"]
    table = pd.concat([r["results"][cols].assign(run=name, steps=r["steps"]) for name, r in runs.items()])
    table = table[["run", *cols, "steps"]]
    table.to_csv(dest / "t2_demo.csv", index=False)
    runs["with_t2"]["events"].query("kind == 't2'").to_csv(dest / "events.csv", index=False)
    print(table.to_string(index=False))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent)
