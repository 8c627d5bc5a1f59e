"""Tables of the pinch-off phase diagram from its run directory.

``python experiments/pinchoff_phase_diagram/summarize.py RUN_DIR [OUT_DIR]`` (RUN_DIR: the
``experiment=pinchoff`` job's directory, or any directory of finished jobs below it) writes
into OUT_DIR (default: this directory):

* ``runs.csv``: one row per simulation (f, c, T, seed, outcome, times, heights, counts, and
  the T1-storm measures below);
* ``outcomes.csv``: simulations per outcome for every (f, c, T), and how many were still
  running at the end of the window (``max_time``/``max_steps``);
* ``t1_by_outcome.csv``: T1 statistics per outcome — T1s, ``kept`` re-extensions, distinct
  junctions, the fraction of attempts that re-form a junction seen before (flip-backs), the
  largest number of attempts of one junction;
* ``jobs.csv``: per job, tissues, steps, wall time and tissue-steps/s (``job_summary.json``);
* ``onsets.csv`` (when OUT_DIR holds the ``tcrit.csv`` and ``tcrit_closure.csv`` that
  ``python -m torchvertex.sweep RUN_DIR`` writes): per (f, c), the T values run, the onsets
  of ring closure and of pinch-off with their intervals, whether the pinch-off fraction is
  monotone in T, the outcome counts, and the runs still open at the end (in all and at
  T >= the closure onset) — the README's table.

``python experiments/pinchoff_phase_diagram/summarize.py --ablation [DIR]`` (DIR: this
directory) reads the jobs ``DIR/ablation/<choice>/`` of ``ablation.sh`` and writes
``ablation.csv`` (one row per simulation, with its choice) and ``ablation_summary.csv`` (per
choice and c: simulations per outcome, median times, T1s, kept re-extensions and merges,
bud height).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pandas as pd

from torchvertex.stats import junction_attempts

RUN_COLUMNS = ["f", "c", "T", "seed", "outcome", "reason", "t_end", "step_end", "bud_height", "overhang",
               "neck_radius", "ring_edges", "n_t1", "n_t2", "n_t2_patch", "energy"]
OPEN = ("max_time", "max_steps")


def storm_measures(events: pd.DataFrame) -> pd.DataFrame:
    """Per tissue: kept re-extensions, distinct junctions, flip-back fraction, largest attempts."""
    moves = events[events["kind"].isin(["t1", "kept"])]
    g = junction_attempts(moves, attempt=None).groupby("tissue")["attempts"]
    out = pd.DataFrame({"junctions": g.size(), "max_attempts": g.max(), "attempts": g.sum()})
    out["kept"] = moves[moves["kind"] == "kept"].groupby("tissue").size().reindex(out.index, fill_value=0)
    out["repeat_fraction"] = 1 - out["junctions"] / out["attempts"]
    out["merges"] = events[events["kind"] == "merge"].groupby("tissue").size().reindex(out.index, fill_value=0)
    return out


def collect(sweep: Path, only: tuple[str, ...] | None = None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Every finished simulation (one row each) and every finished job (one row each), of
    the jobs named in ``only`` if given."""
    runs, jobs = [], []
    for job in sorted(p.parent for p in sweep.rglob("job_summary.json") if (p.parent / "results.parquet").exists()):
        if only is not None and job.name not in only:
            continue
        res = pd.read_parquet(job / "results.parquet")
        storms = storm_measures(pd.read_parquet(job / "events.parquet"))
        res = res.join(storms, on="tissue").fillna({"junctions": 0, "max_attempts": 0, "attempts": 0, "kept": 0,
                                                     "merges": 0, "repeat_fraction": 0.0})
        runs.append(res.assign(job=job.name))
        summary = json.loads((job / "job_summary.json").read_text())
        commit = (job / "commit.txt").read_text().strip() if (job / "commit.txt").exists() else ""
        jobs.append({"job": job.name, **{k: summary.get(k) for k in ("tissues", "steps", "tissue_steps", "wall_time",
                                                                     "tissue_steps_per_second")}, "commit": commit})
    if not runs:
        raise SystemExit(f"no finished job under {sweep}")
    cols = RUN_COLUMNS + ["kept", "junctions", "repeat_fraction", "max_attempts", "merges", "job"]
    return pd.concat(runs, ignore_index=True)[cols].sort_values(["f", "c", "T", "seed"]), pd.DataFrame(jobs)


def outcome_table(runs: pd.DataFrame) -> pd.DataFrame:
    """Simulations per outcome for every (f, c, T), with the number still open at the end."""
    table = pd.crosstab([runs["f"], runs["c"], runs["T"]], runs["outcome"])
    table["still_running"] = runs.assign(o=runs["outcome"].isin(OPEN)).groupby(["f", "c", "T"])["o"].sum()
    return table.reset_index()


def t1_by_outcome(runs: pd.DataFrame) -> pd.DataFrame:
    """T1-storm statistics per outcome (median and range over the simulations)."""
    g = runs.groupby("outcome")
    out = g.size().rename("runs").to_frame()
    for col in ("n_t1", "kept", "junctions", "repeat_fraction", "max_attempts", "n_t2"):
        out[f"{col}_median"] = g[col].median()
        out[f"{col}_min"] = g[col].min()
        out[f"{col}_max"] = g[col].max()
    return out.reset_index()


def onset_table(runs: pd.DataFrame, out: Path) -> pd.DataFrame:
    """Per (f, c): the onsets of ``tcrit_closure.csv`` and ``tcrit.csv`` in ``out`` beside
    the outcome counts, the monotonicity of the pinch-off fraction in T and the open runs."""
    keep = ["f", "c", "T_crit", "T_crit_lo", "T_crit_hi"]
    close = pd.read_csv(out / "tcrit_closure.csv")[keep].rename(columns=lambda k: k.replace("T_crit", "T_close"))
    pinch = pd.read_csv(out / "tcrit.csv")[keep].rename(columns=lambda k: k.replace("T_crit", "T_pinch"))
    runs = runs.merge(close, on=["f", "c"])
    rows = []
    for (f, c), g in runs.groupby(["f", "c"]):
        frac = g.groupby("T")["outcome"].apply(lambda o: (o == "pinched").mean())
        is_open = g["outcome"].isin(OPEN)
        rows.append({"f": f, "c": c, "T_values": " ".join(f"{t:g}" for t in frac.index),
                     "pinch_fraction_monotone": bool(frac.is_monotonic_increasing),
                     **{k: int((g["outcome"] == k).sum()) for k in ("pinched", "closed_flat", "collapsed")},
                     "open_at_end": int(is_open.sum()),
                     "open_above_onset": int((is_open & (g["T"] >= g["T_close"])).sum())})
    table = pd.DataFrame(rows).merge(close, on=["f", "c"]).merge(pinch, on=["f", "c"])
    return table.sort_values(["f", "c"], ascending=[False, True])


def main(sweep: Path, out: Path) -> None:
    runs, jobs = collect(sweep)
    runs.to_csv(out / "runs.csv", index=False)
    outcome_table(runs).to_csv(out / "outcomes.csv", index=False)
    t1_by_outcome(runs).to_csv(out / "t1_by_outcome.csv", index=False)
    jobs.to_csv(out / "jobs.csv", index=False)
    if (out / "tcrit.csv").exists() and (out / "tcrit_closure.csv").exists():
        onset_table(runs, out).to_csv(out / "onsets.csv", index=False)
    print(outcome_table(runs).to_string(index=False))
    print(t1_by_outcome(runs)[["outcome", "runs", "n_t1_median", "kept_median", "repeat_fraction_median"]]
          .to_string(index=False))
    print(f"{len(jobs)} jobs, {len(runs)} simulations, {jobs['wall_time'].sum():.0f} s of job wall time")


def ablation(here: Path) -> None:
    """``ablation.csv`` and ``ablation_summary.csv`` of ``ablation.sh``'s choices (one
    batched job each in ``ablation/<choice>/``; ``baseline`` first)."""
    dirs = sorted((p for p in (here / "ablation").iterdir() if p.is_dir() and (p / "job_summary.json").exists()),
                  key=lambda p: (p.name != "baseline", p.name))
    parts = [collect(d)[0].assign(choice=d.name) for d in dirs]
    runs = pd.concat(parts, ignore_index=True)
    cols = ["choice", "c", "seed", "outcome", "reason", "t_end", "bud_height", "overhang", "neck_radius", "n_t1",
            "kept", "merges", "n_t2", "repeat_fraction", "max_attempts"]
    runs[cols].to_csv(here / "ablation.csv", index=False)
    g = runs.groupby(["choice", "c"], sort=False)
    table = pd.crosstab([runs["choice"], runs["c"]], runs["outcome"]).reindex(g.size().index).fillna(0).astype(int)
    pinched = runs[runs["outcome"] == "pinched"].groupby(["choice", "c"])["t_end"]
    table["t_pinch_median"] = pinched.median().reindex(table.index)
    for col in ("n_t1", "kept", "merges", "bud_height"):
        table[f"{col}_median"] = g[col].median()
    table.reset_index().to_csv(here / "ablation_summary.csv", index=False)
    print(table.reset_index().to_string(index=False))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--ablation"]:
        ablation(Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent)
    else:
        main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent)
