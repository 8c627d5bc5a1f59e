"""Junction policies on the Fig. 6 case: the paper's rule against merge-then-resolve-by-force.

``python experiments/junction_policy/run.py [OUT_DIR] [--seeds N] [--policies P ...]`` runs, one after the
other and one thread each, the budding job of ``experiments/budding_fig6`` (the §8 sheet,
f = 0.5, T = 5.5, t ≤ 40, 3D) for c ∈ {0, 0.1, 0.2} with ``topology.junctions`` = ``paper``
and ``resolve``, ``N`` seeds each (default 8), into ``OUT_DIR/<policy>_c<c>`` (default
``multirun/junction_policy``), then the paper's rule at c = 0.1 to t = 80 (:data:`LONG`,
``paper_c0.1_t80``). A job whose directory already holds its results is skipped
and an unfinished one is resumed by the app, so a re-run continues where the last stopped.
After every job the tables of this directory are written again from the jobs finished so
far (:func:`tables`): ``runs.csv``, ``by_point.csv``, ``fisher.csv``, ``speed.csv``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import pandas as pd
from scipy.stats import fisher_exact

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
POLICIES = ("paper", "resolve")
CS = (0.0, 0.1, 0.2)
T_MAX = 40.0
#: A longer window for the paper's rule where its rings are still open at t = 40 (policy, c, t_max).
LONG = (("paper", 0.1, 80.0),)
OUTCOMES = ("pinched", "closed_flat", "collapsed", "max_time", "failed", "max_steps", "stalled")


def job_name(policy: str, c: float, t_max: float = T_MAX) -> str:
    return f"{policy}_c{c}" + ("" if t_max == T_MAX else f"_t{t_max:g}")


def command(out: Path, policy: str, c: float, seeds: int, t_max: float = T_MAX) -> list[str]:
    """The app command of one job (``threads=1``: one process, one thread)."""
    return [sys.executable, "-m", "torchvertex", "experiment=budding", "tissue=budding", "threads=1",
            "experiment.T=[5.5]", "experiment.f=0.5", f"experiment.c={c}", f"experiment.n_seeds={seeds}",
            "experiment.compare_2d=false", f"experiment.dynamics.t_max={t_max:g}",
            f"experiment.dynamics.max_steps={int(300 * t_max)}",
            "experiment.dynamics.check_every=50", f"experiment.topology.junctions={policy}",
            f"hydra.run.dir={out}"]


def done(job: Path) -> bool:
    return (job / "results.parquet").exists() and (job / "job_summary.json").exists()


def storm_measures(events: pd.DataFrame) -> pd.DataFrame:
    """Per tissue, for any policy: ``attempts`` (every time a junction reached its threshold
    and was acted on: a T1, a kept re-extension or a merge; a split resolves its merge),
    distinct ``junctions`` (edge ids), ``repeat_fraction`` (attempts that re-form a junction
    seen before), ``max_attempts`` of one junction, and the ``merges``, ``splits`` and the
    splits that exchange neighbours (``split_t1``)."""
    moves = events[events["kind"].isin(["t1", "kept", "merge"])]
    per = moves.groupby(["tissue", "edge"]).size().groupby("tissue")
    out = pd.DataFrame({"attempts": per.sum(), "junctions": per.size(), "max_attempts": per.max()})
    out["repeat_fraction"] = 1 - out["junctions"] / out["attempts"]
    kinds = events.groupby(["tissue", "kind"], observed=True).size().unstack(fill_value=0)
    for k in ("t1", "kept", "merge", "split", "t2"):
        out[f"n_{k}_events"] = kinds[k].reindex(out.index, fill_value=0) if k in kinds else 0
    splits = events[events["kind"] == "split"]
    out["split_t1"] = splits[splits["lost_a"] >= 0].groupby("tissue").size().reindex(out.index, fill_value=0)
    return out


def many_fold_at_end(job: Path) -> pd.Series:
    """Per tissue, the number of vertices of four or more edges in its final state."""
    from torchvertex import trajectory
    from torchvertex.topology.junctions import valences

    t = trajectory.read_tissue(job / "final.h5")
    return pd.Series(((valences(t) >= 4) & t.vertex_alive).sum(1).numpy(), name="many_fold_end")


def runs_table(out: Path) -> tuple[pd.DataFrame, pd.DataFrame]:
    """One row per run of the finished jobs, and one row per job (its speed)."""
    rows, speed = [], []
    for policy, c, t_max in [(p, c, T_MAX) for p in POLICIES for c in CS] + list(LONG):
        job = out / job_name(policy, c, t_max)
        if not done(job):
            continue
        res = pd.read_parquet(job / "results.parquet")
        storms = storm_measures(pd.read_parquet(job / "events.parquet"))
        res = res.join(storms, on="tissue").join(many_fold_at_end(job), on="tissue").fillna(0)
        rows.append(res.assign(policy=policy, t_max=t_max))
        summary = json.loads((job / "job_summary.json").read_text())
        speed.append({"policy": policy, "c": c, "t_max": t_max, **{k: summary.get(k) for k in (
            "tissues", "steps", "tissue_steps", "wall_time", "tissue_steps_per_second", "threads", "compile")}})
    if not rows:
        return pd.DataFrame(), pd.DataFrame()
    cols = ["policy", "c", "t_max", "seed", "outcome", "reason", "t_end", "step_end", "n_t1", "n_t2", "attempts",
            "junctions", "repeat_fraction", "max_attempts", "n_merge_events", "n_split_events", "split_t1",
            "many_fold_end", "bud_height", "overhang", "neck_radius", "energy"]
    return pd.concat(rows, ignore_index=True)[cols].sort_values(["policy", "c", "t_max", "seed"]), pd.DataFrame(speed)


def by_point(runs: pd.DataFrame) -> pd.DataFrame:
    """Per (policy, c): runs, T1s and attempts (median, range), repeat fraction, failures, outcomes."""
    rows = []
    for (policy, c, t_max), g in runs.groupby(["policy", "c", "t_max"]):
        row = {"policy": policy, "c": c, "t_max": t_max, "runs": len(g), "t_end_median": g["t_end"].median(),
               "n_t1_median": g["n_t1"].median(),
               "n_t1_min": g["n_t1"].min(), "n_t1_max": g["n_t1"].max(), "attempts_median": g["attempts"].median(),
               "repeat_fraction_median": g["repeat_fraction"].median(), "max_attempts": g["max_attempts"].max(),
               "failed": int((g["outcome"] == "failed").sum()),
               "failed_with_many_fold": int(((g["outcome"] == "failed") & (g["many_fold_end"] > 0)).sum())}
        row.update({o: int((g["outcome"] == o).sum()) for o in OUTCOMES})
        rows.append(row)
    return pd.DataFrame(rows)


def fisher(runs: pd.DataFrame) -> pd.DataFrame:
    """Per c and outcome: the counts under both policies and Fisher's exact two-sided p-value
    (outcome against the others, paper vs resolve), in the same window and, where the paper's
    rule had a longer one, that against resolve's."""
    rows = []
    for (c, t_max), a in runs[runs["policy"] == "paper"].groupby(["c", "t_max"]):
        b = runs[(runs["policy"] == "resolve") & (runs["c"] == c) & (runs["t_max"] == T_MAX)]
        if b.empty:
            continue
        for o in OUTCOMES:
            ka, kb = int((a["outcome"] == o).sum()), int((b["outcome"] == o).sum())
            if ka == kb == 0:
                continue
            p = fisher_exact([[ka, len(a) - ka], [kb, len(b) - kb]])[1]
            rows.append({"c": c, "paper_t_max": t_max, "resolve_t_max": T_MAX, "outcome": o, "paper": f"{ka}/{len(a)}",
                         "resolve": f"{kb}/{len(b)}", "p": p})
    return pd.DataFrame(rows)


def _with_committed(new: pd.DataFrame, name: str) -> pd.DataFrame:
    """``new`` rows, and the rows of this directory's ``name`` (the committed table) of the
    jobs (policy, c, t_max) that ``new`` lacks: a run of one policy keeps the other's."""
    path = HERE / name
    if not path.exists():
        return new
    old = pd.read_csv(path)
    have = set(zip(new["policy"], new["c"], new["t_max"])) if not new.empty else set()
    keep = old[[k not in have for k in zip(old["policy"], old["c"], old["t_max"])]]
    return pd.concat([keep, new], ignore_index=True).sort_values(["policy", "c", "t_max"], kind="stable")


def tables(out: Path) -> None:
    """Write the tables of this directory from the jobs under ``out`` finished so far (and
    the committed rows of the jobs not there, :func:`_with_committed`)."""
    runs, speed = runs_table(out)
    if runs.empty:
        return
    runs, speed = _with_committed(runs, "runs.csv"), _with_committed(speed, "speed.csv")
    runs.to_csv(HERE / "runs.csv", index=False)
    by_point(runs).to_csv(HERE / "by_point.csv", index=False)
    fisher(runs).to_csv(HERE / "fisher.csv", index=False)
    speed.to_csv(HERE / "speed.csv", index=False)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", nargs="?", default=str(ROOT / "multirun" / "junction_policy"))
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--tables-only", action="store_true")
    ap.add_argument("--policies", nargs="+", default=list(POLICIES), choices=POLICIES,
                    help="run these policies' jobs only (the tables keep the committed rows of the others)")
    args = ap.parse_args()
    out = Path(args.out)
    if not args.tables_only:
        for policy, c, t_max in [(p, c, T_MAX) for c in CS for p in args.policies] + [
                j for j in LONG if j[0] in args.policies]:
            job = out / job_name(policy, c, t_max)
            if not done(job):
                print(f"job {job.name}", flush=True)
                subprocess.run(command(job, policy, c, args.seeds, t_max), check=False, cwd=ROOT,
                               env={**os.environ, "CI": "true", "OMP_NUM_THREADS": "1"})
            tables(out)
    tables(out)


if __name__ == "__main__":
    main()
