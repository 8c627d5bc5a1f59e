"""Figures and tables of the Fig. 6C–E case (docs/physics.md §6.5) from its Hydra jobs.

``python experiments/budding_fig6/figures.py SWEEP_DIR [OUT_DIR]`` reads the jobs of
``run.sh`` (one job per c, each 4 seeds in 3D and their 2D-confined twins) and writes into
OUT_DIR (default: this directory): ``fig6_results.csv`` (one row per tissue),
``fig6_energy.png`` (E(t) of every tissue, one colour per c, 3D solid and 2D dashed: Fig. 6E),
``fig6_sections.png`` (side sections of the final 3D states: Fig. 6D) and
``fig6_3d_vs_2d.csv`` (final energy of each 3D tissue against its 2D twin) and
``fig6_t1_storms.csv`` (per tissue: T1s, stochastic attempts that kept the neighbours,
distinct junctions, the fraction of attempts that re-form a junction seen before, the
largest number of attempts of one junction, T2s).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
from matplotlib.figure import Figure

from torchvertex.render import plot_side_section
from torchvertex.trajectory import Trajectory

COLUMNS = ["c", "dim", "seed", "outcome", "t_end", "energy", "height", "bud_height", "overhang", "neck_radius",
           "ring_edges", "n_t1", "n_t2", "n_t2_patch", "n_patch_left"]


def jobs(sweep: Path) -> list[Path]:
    return sorted((p for p in sweep.iterdir() if (p / "results.parquet").exists()), key=lambda p: int(p.name))


def storms(sweep: Path) -> pd.DataFrame:
    """T1-storm statistics of every tissue of the sweep (one row each)."""
    rows = []
    for job in jobs(sweep):
        res, ev = pd.read_parquet(job / "results.parquet"), pd.read_parquet(job / "events.parquet")
        for t in res.itertuples():
            mine = ev[ev["tissue"] == t.tissue]
            moves = mine[mine["kind"].isin(["t1", "kept"])]
            per = moves.groupby("edge").size()
            rows.append(dict(c=t.c, dim=t.dim, seed=t.seed, outcome=t.outcome, n_t1=int((mine["kind"] == "t1").sum()),
                             kept=int((mine["kind"] == "kept").sum()), junctions=len(per),
                             repeat_fraction=1 - len(per) / max(len(moves), 1),
                             max_attempts=int(per.max()) if len(per) else 0, n_t2=int((mine["kind"] == "t2").sum())))
    return pd.DataFrame(rows).sort_values(["c", "dim", "seed"])


def main(sweep: Path, out: Path) -> None:
    results, series = [], []
    for job in jobs(sweep):
        r = pd.read_parquet(job / "results.parquet").assign(job=job.name)
        ts = pd.read_parquet(job / "timeseries.parquet").merge(r[["tissue", "c", "dim", "seed"]], on="tissue")
        results.append(r)
        series.append(ts.assign(job=job.name))
    res = pd.concat(results, ignore_index=True).sort_values(["c", "dim", "seed"])
    res[COLUMNS].to_csv(out / "fig6_results.csv", index=False)
    ts = pd.concat(series, ignore_index=True)
    fig = Figure(figsize=(9, 5), layout="constrained")
    ax = fig.subplots()
    colours = dict(zip(sorted(res["c"].unique()), ("tab:blue", "tab:orange", "tab:green", "tab:red")))
    for (c, dim, seed), sub in ts.groupby(["c", "dim", "seed"]):
        ax.plot(sub["t"], sub["energy"], color=colours[c], ls="-" if dim == 3 else "--", lw=0.9,
                label=f"c = {c:g}, {dim}D" if seed == 0 else None)
    ax.set_xlabel("t")
    ax.set_ylabel("E")
    ax.set_title("f = 0.5, T = 5.5: energy of each seed (solid 3D, dashed 2D-confined twin)", fontsize="medium")
    ax.legend(fontsize="small")
    fig.savefig(out / "fig6_energy.png", dpi=110)
    three = res[res["dim"] == 3]
    fig = Figure(figsize=(4 * three["seed"].nunique(), 2.6 * three["c"].nunique()), layout="constrained")
    axs = fig.subplots(three["c"].nunique(), three["seed"].nunique(), squeeze=False)
    for i, (job, sub) in enumerate(three.groupby("job", sort=True)):
        final = Trajectory(sweep / job / "final.h5").tissue(-1)
        for k, row in enumerate(sub.sort_values("seed").itertuples()):
            plot_side_section(final, int(row.tissue), ax=axs[i, k], colorbar=False)
            axs[i, k].set_xlim(-6, 6)
            axs[i, k].set_title(f"c = {row.c:g}, seed {row.seed}: {row.outcome} (t = {row.t_end:.1f})",
                                fontsize="small")
    fig.savefig(out / "fig6_sections.png", dpi=100)
    pair = three.merge(res[res["dim"] == 2], on=["c", "seed"], suffixes=("_3d", "_2d"))
    pair = pair.assign(difference=pair["energy_3d"] - pair["energy_2d"])
    pair[["c", "seed", "outcome_3d", "t_end_3d", "energy_3d", "energy_2d", "difference"]].to_csv(
        out / "fig6_3d_vs_2d.csv", index=False)
    storms(sweep).to_csv(out / "fig6_t1_storms.csv", index=False)
    print(res[COLUMNS].to_string(index=False))


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent)
