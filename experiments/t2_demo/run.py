"""T2 demonstration: one budding run with and without extrusion (issue 11).

``python experiments/t2_demo/run.py [OUT_DIR]`` (default: this directory) runs the budding
study's sheet (DESIGN.md §8: 20 × 23 hexagons, 34-cell patch, z-noise 0.1, f = 0.5, c = 0,
the study's default dynamics) at cable tension T = 6, seed 3 — a run that ended
``collapsed`` at t = 4.5 in the committed pre-T2 phase diagram — twice: as before T2s existed (a cell crushed below
``min_area`` ends the run as ``collapsed``) and with T2 extrusion (``topology.t2_area =
0.05``). It writes ``t2_demo.png`` (energy traces with T1s and T2s marked, 3D renders of the
old run's end, the T2 run just before and just after its first extrusion, and its end),
``t2_demo.csv`` (one row per run) and ``events.csv`` (the T2 run's T2 events).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from torchvertex.config import SheetConfig, TopologyConfig
from torchvertex.dynamics import simulate
from torchvertex.render import plot_tissue_3d
from torchvertex.studies import budding
from torchvertex.tissue import REASON_NAMES, STATUS_NAMES, Tissue

SHEET = SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16)


def config(t2: bool) -> budding.Config:
    dyn = dataclasses.replace(budding.Config().dynamics, t_max=40.0, max_steps=12000, check_every=10,
                              record_every=10, area_outcome="failed" if t2 else "collapsed")
    topo = TopologyConfig(min_threshold=0.05, t2_area=0.05 if t2 else None)
    return budding.Config(T=(6.0,), seed=3, n_seeds=1, compare_2d=False, tissue=SHEET, dynamics=dyn, topology=topo)


def run(t2: bool) -> dict:
    cfg = config(t2)
    tissue, pat, _ = budding.build(cfg)
    topo = cfg.topology.build(cfg.dynamics.mobility, pat, patch="patch")
    snaps: dict[str, Tissue] = {}

    def watch(t: Tissue, step: int) -> None:
        key = "before" if int(t.n_t2[0]) == 0 else "after"
        if key == "before" or "after" not in snaps:
            snaps[key] = t
    sim = simulate(tissue, pat, cfg.dynamics, topology=topo, on_check=watch)
    return {"sim": sim, "events": topo.events(), "snaps": snaps, "pattern": pat}


def main(out: Path) -> None:
    torch.set_num_threads(1)
    old, new = run(False), run(True)
    fig = Figure(figsize=(15, 9), layout="constrained")
    gs = fig.add_gridspec(2, 4, height_ratios=(1, 1.2))
    ax = fig.add_subplot(gs[0, :])
    for name, res, colour in (("without T2", old, "tab:grey"), ("with T2", new, "tab:blue")):
        ts, ev = res["sim"].timeseries, res["events"]
        ax.plot(ts["t"], ts["energy"], color=colour, label=f"{name}: {res['sim'].outcomes[0]}")
        t1 = ev[ev["kind"] == "t1"]["time"]
        ax.plot(t1, [ts["energy"].max() + (0.5 if colour == "tab:blue" else 1.0)] * len(t1), "|", color=colour,
                ms=6, alpha=0.3)
        for t in ev[ev["kind"] == "t2"]["time"]:
            ax.axvline(t, color="tab:red", lw=0.8, ls="--")
    ax.set_xlabel("t")
    ax.set_ylabel("E")
    ax.set_title("budding, T = 6: energy (ticks above: T1s; dashed red: T2 extrusions)", fontsize="medium")
    ax.legend()
    snaps = new["snaps"]
    panels = [(old["sim"].tissue, "without T2: end"), (snaps["before"], "with T2: just before the first T2"),
              (snaps["after"], "with T2: just after it"), (new["sim"].tissue, "with T2: end")]
    x0 = new["sim"].tissue.x[0].detach().numpy()
    lim = np.array([[-7.0, -7.0, x0[:, 2].min() - 0.5], [7.0, 7.0, x0[:, 2].max() + 0.5]])
    for k, (t, title) in enumerate(panels):
        a3 = fig.add_subplot(gs[1, k], projection="3d")
        plot_tissue_3d(t, 0, new["pattern"], ax=a3, colorbar=False, elev=20, limits=lim,
                       title=f"{title}\nt = {float(t.t[0]):.2f}, {STATUS_NAMES[int(t.status[0])]}")
    fig.savefig(out / "t2_demo.png", dpi=110)
    rows = []
    for name, res in (("without_t2", old), ("with_t2", new)):
        t = res["sim"].tissue
        rows.append({"run": name, "outcome": res["sim"].outcomes[0], "reason": REASON_NAMES[int(t.reason[0])],
                     "t_end": float(t.t[0]), "n_t1": int(t.n_t1[0]), "n_t2": int(t.n_t2[0]),
                     "steps": res["sim"].steps})
    table = pd.DataFrame(rows)
    table.to_csv(out / "t2_demo.csv", index=False)
    new["events"].query("kind == 't2'").to_csv(out / "events.csv", index=False)
    print(table.to_string(index=False))


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
