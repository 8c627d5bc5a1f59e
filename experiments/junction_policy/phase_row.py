"""One row of the pinch-off phase diagram (f = 0.5) under ``topology.junctions = resolve``
against the paper's rule (the committed diagram, ``experiments/pinchoff_phase_diagram/run``).

``python experiments/junction_policy/phase_row.py RUN_DIR`` reads the ``resolve`` job in
``RUN_DIR`` (the command is in this directory's README; a job stopped after a checkpoint
counts to the time all its running runs reached, :func:`stopped_job`) and writes (``--name``,
default ``phase_row``) ``phase_row_runs.csv``
(one row per run of both rules, cut to the resolve job's window: an outcome after it is
``open``, T1s and attempts counted up to it), ``phase_row.csv`` (per rule, c and T: runs,
T1s per run, repeat fraction, failures, outcome counts) and ``phase_row_fisher.csv``
(per (c, T) and per T pooled over c: Fisher's exact two-sided p of each outcome against the
others, paper vs resolve).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pandas as pd
from run import storm_measures
from scipy.stats import fisher_exact

HERE = Path(__file__).resolve().parent
PAPER = HERE.parents[1] / "experiments" / "pinchoff_phase_diagram" / "run"
OUTCOMES = ("pinched", "closed_flat", "collapsed", "open", "failed", "stalled", "max_steps")


def read_job(path: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Results and events of a job (its shards, if any), tissue ids made unique per shard."""
    dirs = sorted(p.parent for p in path.rglob("results.parquet"))
    res, ev = [], []
    for k, d in enumerate(dirs):
        r, e = pd.read_parquet(d / "results.parquet"), pd.read_parquet(d / "events.parquet")
        res.append(r.assign(tissue=r["tissue"] + 100_000 * k))
        ev.append(e.assign(tissue=e["tissue"] + 100_000 * k))
    return pd.concat(res, ignore_index=True), pd.concat(ev, ignore_index=True)


def runs(path: Path, policy: str, window: float, points: pd.DataFrame | None = None,
         extra: tuple[pd.DataFrame, pd.DataFrame] | None = None) -> pd.DataFrame:
    """One row per run of the job at ``path`` (f = 0.5; the (c, T) of ``points`` if given), cut
    to ``window``: outcome (``open`` if still running then), T1s and storm measures up to it.
    ``extra``: rows and events of runs still running when the job stopped (:func:`stopped_job`)."""
    res, ev = read_job(path)
    if extra is not None:  # (runs that finished after the checkpoint are in the results)
        rows, more = extra[0][~extra[0]["tissue"].isin(res["tissue"])], extra[1]
        res = pd.concat([res, rows], ignore_index=True)
        ev = pd.concat([ev, more[more["tissue"].isin(rows["tissue"])]], ignore_index=True)
    res = res[res["f"] == 0.5]
    if points is not None:
        res = res.merge(points, on=["c", "T"])
    ev = ev[ev["tissue"].isin(res["tissue"]) & (ev["time"] <= window)]
    late = (res["t_end"] > window) | (res["outcome"] == "max_time")
    out = res[["tissue", "c", "T", "seed", "t_end"]].assign(policy=policy,
                                                             outcome=res["outcome"].where(~late, "open"))
    storms = storm_measures(ev)
    out = out.join(storms, on="tissue").fillna({k: 0 for k in storms.columns})
    t1 = ev[ev["kind"] == "t1"].groupby("tissue").size()
    split_t1 = ev[(ev["kind"] == "split") & (ev["lost_a"] >= 0)].groupby("tissue").size()
    out["n_t1"] = out["tissue"].map(t1).fillna(0) + out["tissue"].map(split_t1).fillna(0)
    return out


def by_point(table: pd.DataFrame) -> pd.DataFrame:
    rows = []
    for (policy, c, T), g in table.groupby(["policy", "c", "T"]):
        row = {"policy": policy, "c": c, "T": T, "runs": len(g), "n_t1_median": g["n_t1"].median(),
               "n_t1_min": g["n_t1"].min(), "n_t1_max": g["n_t1"].max(),
               "repeat_fraction_median": g["repeat_fraction"].median(), "max_attempts": g["max_attempts"].max()}
        row.update({o: int((g["outcome"] == o).sum()) for o in OUTCOMES})
        rows.append(row)
    return pd.DataFrame(rows)


def fisher(table: pd.DataFrame) -> pd.DataFrame:
    rows = []
    groups = [((c, T), g) for (c, T), g in table.groupby(["c", "T"])] + [
        (("all", T), g) for T, g in table.groupby("T")]
    for (c, T), g in groups:
        a, b = g[g["policy"] == "paper"], g[g["policy"] == "resolve"]
        for o in OUTCOMES:
            ka, kb = int((a["outcome"] == o).sum()), int((b["outcome"] == o).sum())
            if ka == kb == 0 or a.empty or b.empty:
                continue
            p = fisher_exact([[ka, len(a) - ka], [kb, len(b) - kb]])[1]
            rows.append({"c": c, "T": T, "outcome": o, "paper": f"{ka}/{len(a)}", "resolve": f"{kb}/{len(b)}", "p": p})
    return pd.DataFrame(rows)


def stopped_job(run_dir: Path) -> tuple[pd.DataFrame, pd.DataFrame, float] | None:
    """A job stopped before its end (killed after a checkpoint): the rows of its running runs
    at the checkpoint (outcome ``open``, ``t_end`` the time they had reached), their events
    so far, and the window they all reached (the least of those times). None if the job
    holds no checkpoint."""
    pointer = run_dir / "checkpoint.json"
    if not pointer.exists():
        return None
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from torchvertex.__main__ import CONFIG_DIR
    from torchvertex.app import study_config
    from torchvertex.config import register_configs
    from torchvertex.studies import budding

    meta = json.loads(pointer.read_text())
    register_configs()
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base=None):
        cfg = compose("config", overrides=list(OmegaConf.load(run_dir / ".hydra" / "overrides.yaml")))
    table = budding.ensemble(study_config(cfg)[1]).set_index("tissue")
    series = pd.read_parquet(run_dir / meta["dir"] / "series.parquet")
    reached = series.groupby("tissue")["t"].max()
    rows = table.loc[reached.index, ["c", "T", "f", "seed"]].assign(outcome="open", t_end=reached)
    rows = rows.rename_axis("tissue").reset_index()
    return rows, pd.read_parquet(run_dir / meta["dir"] / "events.parquet"), float(reached.min())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--name", default="phase_row", help="the tables' name: NAME_runs.csv, NAME.csv, NAME_fisher.csv")
    args = ap.parse_args()
    run_dir = Path(args.run_dir)
    config_file = run_dir / "config.json"  # a job over worker processes: its shards' (the same) config
    if not config_file.exists():
        config_file = next(run_dir.glob("shard-*/config.json"))
    config = json.loads(config_file.read_text())
    window = float(config["dynamics"]["t_max"])
    stopped = stopped_job(run_dir)
    if stopped is not None:
        window = min(window, stopped[2])
    mine = runs(run_dir, "resolve", window, extra=None if stopped is None else stopped[:2])
    paper = runs(PAPER, "paper", window, mine[["c", "T"]].drop_duplicates())
    table = pd.concat([paper, mine], ignore_index=True).sort_values(["policy", "c", "T", "seed"])
    table.to_csv(HERE / f"{args.name}_runs.csv", index=False)
    by_point(table).to_csv(HERE / f"{args.name}.csv", index=False)
    fisher(table).to_csv(HERE / f"{args.name}_fisher.csv", index=False)
    print(f"window t <= {window:.4g}")
    print(by_point(table).to_string())


if __name__ == "__main__":
    main()
