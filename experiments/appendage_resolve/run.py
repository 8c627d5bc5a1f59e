"""The appendage (Fig. 5, docs/physics.md §6.4) with the junctions resolved by force.

``python experiments/appendage_resolve/run.py [OUT_DIR]`` runs the appendage study of
``experiments/appendage`` (its config, 12 replicas, t ≤ 60) with ``junctions = "resolve"``
(every short edge merges; many-fold vertices split by force,
:mod:`torchvertex.topology.junctions`; the study's own ``t2_area``, ``max_events`` and T1
threshold ``2 σ η Δt``): the config of the app's ``python -m torchvertex experiment=appendage``.
Writes the study's outputs into ``OUT_DIR`` (default ``multirun/appendage_resolve``), then
:func:`compare` writes ``summary.csv`` here: per replica and rule (``paper``: the committed
run of ``experiments/appendage``), the T1s, merges and splits, whether the midline floor
cell was extruded, the median height, and the energy's kinks at the intercalations of the
appendage cells beside the midline.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from torchvertex.geometry import cell_centroids
from torchvertex.studies import appendage

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
PAPER = ROOT / "experiments" / "appendage"
#: The midline floor cell of the study's layout (experiments/appendage/README.md).
FLOOR_MIDLINE = 65


def kinks(ts: pd.DataFrame, ev: pd.DataFrame, beside: set[int], floor: set[int], half: float = 0.25) -> pd.DataFrame:
    """Every time an appendage cell beside the midline (``beside``) loses its contact with a
    floor cell (``floor``): a T1 or a merge whose lost pair is one of each (a split that
    exchanges neighbours names the pair its merge removed; the contact was lost then). Per
    event the energy's slope ``dE/dt`` (from the time series) over ``half`` before and
    after it, and their difference ``jump`` (a kink: the energy falls faster, or slower,
    from then on)."""
    rows = []
    lost = ev[ev["kind"].isin(["t1", "merge"])]
    for tissue, g in lost.groupby("tissue"):
        s = ts[ts["tissue"] == tissue].sort_values("t")
        t, slope = s["t"].to_numpy(), np.gradient(s["energy"].to_numpy(), s["t"].to_numpy())
        for _, e in g.iterrows():
            pair = {int(e["lost_a"]), int(e["lost_b"])}
            if not (pair & beside and pair & floor):
                continue
            before = slope[(t > e["time"] - half) & (t <= e["time"])]
            after = slope[(t > e["time"]) & (t <= e["time"] + half)]
            if len(before) and len(after):
                rows.append({"tissue": int(tissue), "time": float(e["time"]), "kind": e["kind"],
                             "jump": float(after.mean() - before.mean())})
    return pd.DataFrame(rows, columns=["tissue", "time", "kind", "jump"])


def summary(run_dir: Path, rule: str, beside: set[int], floor: set[int]) -> pd.DataFrame:
    """One row per replica of the run in ``run_dir``: its results, the events per kind, the
    time of the midline floor cell's T2 and the energy it released (``E`` one record before
    minus one after), and the losses of floor contact by the appendage cells beside the
    midline (:func:`kinks`: how many, the first, their times, the median slope jump)."""
    res = pd.read_parquet(run_dir / "results.parquet")
    ev = pd.read_parquet(run_dir / "events.parquet")
    ts = pd.read_parquet(run_dir / "timeseries.parquet")
    out = res[["tissue", "seed", "outcome", "t_end", "n_t1", "n_t2", "appendage_height", "energy",
               "energy_start"]].copy()
    out.insert(0, "rule", rule)
    by = ev.groupby(["tissue", "kind"]).size().unstack(fill_value=0)
    for kind in ("t1", "merge", "split", "t2"):
        out[f"{kind}_events"] = out["tissue"].map(by[kind] if kind in by else {}).fillna(0).astype(int)
    t2 = ev[(ev["kind"] == "t2") & (ev["cell"] == FLOOR_MIDLINE)].groupby("tissue")["time"].min()
    out["floor_extruded_t"] = out["tissue"].map(t2)
    drop = {}
    for tissue, t in t2.items():
        s = ts[ts["tissue"] == tissue].sort_values("t")
        i = int(np.searchsorted(s["t"].to_numpy(), t))
        e = s["energy"].to_numpy()
        drop[tissue] = float(e[max(i - 1, 0)] - e[min(i + 1, len(e) - 1)])
    out["floor_t2_energy_drop"] = out["tissue"].map(drop)
    k = kinks(ts, ev, beside, floor)
    g = k.groupby("tissue")
    out["away_from_floor"] = out["tissue"].map(g.size()).fillna(0).astype(int)
    out["away_first_t"] = out["tissue"].map(g["time"].min())
    out["away_times"] = out["tissue"].map(g["time"].apply(lambda x: ";".join(f"{v:.2f}" for v in x[:8])))
    out["away_median_jump"] = out["tissue"].map(g["jump"].median())
    return out


def beside_midline(config: appendage.Config) -> set[int]:
    """The two appendage cells beside the midline one (their centroids' ``x`` the nearest
    but one and two to the appendage row's centre)."""
    tissue, _ = appendage.build(config)
    app = np.flatnonzero(appendage.cell_types(config) == appendage.TYPES.index("appendage"))
    x = cell_centroids(tissue)[0, :, 0].numpy()
    order = app[np.argsort(np.abs(x[app] - x[app].mean()), kind="stable")]
    return {int(order[1]), int(order[2])}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=str(ROOT / "multirun" / "appendage_resolve"))
    ap.add_argument("--tables-only", action="store_true")
    args = ap.parse_args()
    config = appendage.Config(junctions="resolve", overwrite=True)
    out = Path(args.out)
    if not args.tables_only:
        torch.set_num_threads(1)
        result = appendage.run(config, out_dir=out)
        print(f"{result['steps']} steps, {result['wall_time']:.0f} s", file=sys.stderr)
    beside = beside_midline(config)
    floor = set(np.flatnonzero(appendage.cell_types(config) == appendage.TYPES.index("floor")).tolist())
    table = pd.concat([summary(PAPER, "paper", beside, floor), summary(out, "resolve", beside, floor)],
                      ignore_index=True)
    table.to_csv(HERE / "summary.csv", index=False)
    print(table.groupby("rule")[["n_t1", "merge_events", "split_events", "t2_events", "appendage_height",
                                 "floor_extruded_t", "floor_t2_energy_drop", "away_from_floor",
                                 "away_median_jump"]].median().T)


if __name__ == "__main__":
    main()
