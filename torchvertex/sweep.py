"""Aggregate a Hydra sweep of budding jobs: one tidy table and the phase diagram ``T_crit(c, f)``.

``python -m torchvertex.sweep <sweep dir>`` (and :class:`AggregateCallback`, which Hydra
calls at the end of a multirun) gathers every job's ``results.parquet`` below the sweep
directory into ``sweep_results.parquet``, whatever jobs finished: a job that failed or was
killed contributes the rows it wrote before. Then, per outer point (``c``, ``f`` by default),
it estimates the critical cable tension ``T_crit`` at which pinch-off starts (3D tissues
only, when a ``dim`` column says which):

* **bracket**: ``T_lo`` the largest simulated T below every pinching T (no seed pinched at
  it or below), ``T_hi`` the smallest T at which some seed pinched;
* **logistic fit** of the pinch-off probability ``p(T) = 1 / (1 + exp(−(T − T50) / w))``:
  the posterior of ``(T50, w)`` on a grid, flat in ``T50`` over the simulated range of T
  (the sweep says nothing about T beyond it), log-uniform in ``w`` from a twentieth of the
  smallest grid step to the range.
  ``T_crit`` is the posterior median of ``T50`` and ``[T_crit_lo, T_crit_hi]`` its central
  95 % interval. With complete separation (every seed pinches above some T, none below) the
  maximum-likelihood fit has no finite answer, while this posterior spreads ``T50`` over the
  gap between ``T_lo`` and ``T_hi``: the interval then says how well the grid and the seeds
  pin ``T_crit`` down. Points where nothing (or everything) pinched are censored: ``T_crit``
  is NaN and ``censored`` says ``above`` (or ``below``) the range.

The same estimate with "the ring closed" (``pinched`` or ``collapsed``: the cable either
pinched the bud off or crushed a patch cell first) as the event gives ``T_close``, the onset
of ring closure, in ``tcrit_closure.csv``; pinch-off and collapse compete above it.

It writes ``tcrit.csv`` (one row per outer point), ``phase_diagram.png`` (``T_crit`` against
``c``, one line per ``f``, error bars from the interval; a second panel with ``T_close``),
``outcomes.png`` (per ``(c, f)`` the fraction of each outcome against T) and, when 2D twins were run,
``energy_3d_vs_2d.csv`` (final energies of each 3D tissue and its confined twin) and
``jobs.csv`` (each job's ``job_summary.json``: tissues, steps, wall time, steps/s).

Completeness (:func:`job_status`, ``job_status.csv``): each job is ``complete`` (its
``job_summary.json`` is written and ``results.parquet`` holds a row for each of its
``tissues``), ``partial`` (summary written, rows missing), ``unfinished`` (no summary: the
job failed, was killed or still runs; the rows it wrote count) or ``missing`` (no job
directory: a gap in Hydra's job numbers, or fewer directories than the jobs the sweep
overrides in ``multirun.yaml`` describe). The command prints every job that is not
complete, and ``tcrit.csv`` / ``tcrit_closure.csv`` say per ``(c, f)`` whether all its
jobs are complete (``complete``) and which are not (``incomplete_jobs``).
"""

from __future__ import annotations

import argparse
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

log = logging.getLogger(__name__)

RESULTS = "results.parquet"
SWEEP_RESULTS = "sweep_results.parquet"
TCRIT = "tcrit.csv"
TCLOSE = "tcrit_closure.csv"
#: Outcomes that count as "the ring closed" for ``T_close``.
CLOSURE = ("pinched", "closed_flat", "collapsed")
PHASE_DIAGRAM = "phase_diagram.png"
OUTCOMES = "outcomes.png"
#: Colours of the outcomes in :func:`plot_outcomes`.
OUTCOME_COLOURS = {"equilibrated": "#4c72b0", "max_time": "#8fb0d8", "max_steps": "#c8d6e8", "pinched": "#55a868",
                   "closed_flat": "#dd8452", "collapsed": "#c44e52", "stalled": "#937860", "failed": "#333333"}
ENERGY_COMPARISON = "energy_3d_vs_2d.csv"
JOBS = "jobs.csv"
JOB_STATUS = "job_status.csv"
SUMMARY = "job_summary.json"
#: Files whose presence makes a directory below the sweep a job directory.
_JOB_MARKERS = (".hydra", RESULTS, SUMMARY, "budding_config.json")
DEFAULT_BY = ("c", "f")


def collect(sweep_dir: Path | str) -> pd.DataFrame:
    """Every job's ``results.parquet`` below ``sweep_dir``, concatenated, with a ``job`` column.

    Files that cannot be read (a job killed before its first write completes leaves none;
    a foreign file may be corrupt) are skipped with a warning.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep directory {root} does not exist")
    frames = []
    for path in sorted(root.rglob(RESULTS)):
        if path.parent == root:
            continue
        try:
            df = pd.read_parquet(path)
        except (OSError, ValueError) as exc:
            log.warning("skipping unreadable %s: %s", path, exc)
            continue
        df.insert(0, "job", str(path.parent.relative_to(root)))
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=["job"])
    return pd.concat([f for f in frames if len(f)] or frames[:1], ignore_index=True)


def job_summaries(sweep_dir: Path | str) -> pd.DataFrame:
    """Every job's ``job_summary.json`` (tissues, steps, wall time, steps/s), one row per job."""
    import json

    root = Path(sweep_dir)
    rows = []
    for path in sorted(root.rglob("job_summary.json")):
        try:
            rows.append({"job": str(path.parent.relative_to(root)), **json.loads(path.read_text())})
        except (OSError, ValueError) as exc:
            log.warning("skipping unreadable %s: %s", path, exc)
    return pd.DataFrame(rows)


def _job_dirs(root: Path) -> list[Path]:
    """The job directories below ``root`` (outside hidden folders such as ``.submitit``)."""
    dirs = set()
    for marker in _JOB_MARKERS:
        for path in root.rglob(marker):
            job = path.parent
            if job != root and not any(part.startswith(".") for part in job.relative_to(root).parts):
                dirs.add(job)
    return sorted(dirs, key=lambda d: (len(d.parts), int(d.name) if d.name.isdigit() else math.inf, str(d)))


def expected_jobs(sweep_dir: Path | str) -> int | None:
    """Number of jobs the sweep overrides in ``multirun.yaml`` describe (the product of the
    sweep lengths), or None without the file or for a sweep that cannot be enumerated."""
    path = Path(sweep_dir) / "multirun.yaml"
    if not path.is_file():
        return None
    try:
        from hydra.core.override_parser.overrides_parser import OverridesParser
        from omegaconf import OmegaConf

        task = OmegaConf.select(OmegaConf.load(path), "hydra.overrides.task") or []
        n = 1
        for override in OverridesParser.create().parse_overrides(list(task)):
            if override.is_sweep_override():
                n *= len(list(override.sweep_string_iterator()))
        return n
    except Exception as exc:  # noqa: BLE001 - an unreadable or non-enumerable sweep: no count
        log.warning("cannot count the jobs of %s: %s", path, exc)
        return None


def _job_point(job: Path, rows: pd.DataFrame, by: Sequence[str]) -> dict[str, Any]:
    """The outer point (``by`` values) of a job: from its rows, else its ``budding_config.json``."""
    if len(rows):
        return {k: rows[k].iloc[0] for k in by if k in rows}
    import json

    try:
        config = json.loads((job / "budding_config.json").read_text())
    except (OSError, ValueError):
        return {}
    return {k: config[k] for k in by if k in config}


def job_status(sweep_dir: Path | str, results: pd.DataFrame | None = None,
               by: Sequence[str] = DEFAULT_BY) -> pd.DataFrame:
    """One row per job of the sweep: ``job``, the ``by`` values (when known), ``expected``
    (``tissues`` of its ``job_summary.json``), ``found`` (its rows in ``results``, default
    :func:`collect`) and ``status`` (``complete``, ``partial``, ``unfinished``, ``missing``)."""
    import json

    root = Path(sweep_dir)
    results = collect(root) if results is None else results
    counts = results.groupby("job").size() if len(results) else pd.Series(dtype=int)
    rows = []
    for job in _job_dirs(root):
        name = str(job.relative_to(root))
        mine = results[results["job"] == name] if len(results) else results
        try:
            expected = int(json.loads((job / SUMMARY).read_text())["tissues"])
        except (OSError, ValueError, KeyError, TypeError):
            expected = None
        found = int(counts.get(name, 0))
        status = "unfinished" if expected is None else "complete" if found >= expected else "partial"
        rows.append({"job": name, **_job_point(job, mine, by), "expected": expected, "found": found,
                     "status": status})
    names = {r["job"] for r in rows}
    numbered = sorted(int(n) for n in names if n.isdigit())
    total = expected_jobs(root)
    top = max([*numbered, -1]) + 1
    gaps = [str(i) for i in range(max(top, total or 0)) if str(i) not in names] if numbered or not names else []
    n_missing = max(len(gaps), (total or 0) - len(rows))
    for i in range(n_missing):
        rows.append({"job": gaps[i] if i < len(gaps) else f"(unnamed {i + 1})", "expected": None, "found": 0,
                     "status": "missing"})
    table = pd.DataFrame(rows, columns=["job", *[k for k in by if any(k in r for r in rows)], "expected", "found",
                                        "status"])
    return table.astype({"expected": "Int64"})


def mark_complete(table: pd.DataFrame, status: pd.DataFrame, by: Sequence[str] = DEFAULT_BY) -> pd.DataFrame:
    """``table`` (one row per outer point) with ``complete`` (every job of the point is
    complete) and ``incomplete_jobs`` (``job:status`` of the others, ``;``-separated)."""
    keys = [k for k in by if k in table and k in status]
    bad = status[status["status"] != "complete"]
    flags, names = [], []
    for _, row in table.iterrows():
        hit = bad
        for k in keys:
            hit = hit[np.isclose(hit[k].astype(float), float(row[k]))] if len(hit) else hit
        flags.append(hit.empty)
        names.append(";".join(f"{j}:{s}" for j, s in zip(hit["job"], hit["status"])))
    return table.assign(complete=flags, incomplete_jobs=names)


def completeness_report(status: pd.DataFrame) -> str:
    """Lines saying how many jobs are complete and which are not (and why)."""
    counts = status["status"].value_counts()
    head = (f"jobs: {len(status)}; " + ", ".join(f"{counts.get(s, 0)} {s}" for s in
                                                ("complete", "partial", "unfinished", "missing")))
    lines = [head]
    point_keys = [c for c in status.columns if c not in ("job", "expected", "found", "status")]
    for _, r in status[status["status"] != "complete"].iterrows():
        point = ", ".join(f"{k}={r[k]:g}" for k in point_keys if pd.notna(r[k]))
        where = f"job {r['job']}" + (f" ({point})" if point else "")
        why = {"partial": f"{r['found']} of {r['expected']} tissues in {RESULTS}",
               "unfinished": f"no {SUMMARY} (failed, killed or still running); {r['found']} tissues written",
               "missing": "no job directory (or nothing in it)"}[r["status"]]
        lines.append(f"  {r['status']}: {where}: {why}")
    return "\n".join(lines)


def logistic_posterior(T: Sequence[float], pinched: Sequence[bool], n_grid: int = 401,
                       n_width: int = 60) -> dict[str, float]:
    """Posterior median and 95 % interval of the 50 % point of a logistic pinch-off curve.

    Args:
        T: cable tension of each tissue.
        pinched: whether each tissue pinched off.
        n_grid, n_width: grid points in ``T50`` and in ``log w``.
    Returns:
        ``{"T_crit", "T_crit_lo", "T_crit_hi", "width"}`` (``width`` the posterior median of
        ``w``); all NaN for fewer than two distinct T.
    """
    T = np.asarray(T, dtype=float)
    y = np.asarray(pinched, dtype=float)
    levels = np.unique(T)
    nan = {"T_crit": math.nan, "T_crit_lo": math.nan, "T_crit_hi": math.nan, "width": math.nan}
    if len(levels) < 2:
        return nan
    step = float(np.min(np.diff(levels)))
    span = float(levels[-1] - levels[0])
    t50 = np.linspace(levels[0], levels[-1], n_grid)
    width = np.geomspace(step / 20, span, n_width)
    z = (T[None, None, :] - t50[:, None, None]) / width[None, :, None]
    # log p = -softplus(-z), log(1 - p) = -softplus(z)
    loglik = -(y * np.logaddexp(0, -z) + (1 - y) * np.logaddexp(0, z)).sum(-1)
    post = np.exp(loglik - loglik.max())
    post /= post.sum()
    cdf = np.cumsum(post.sum(1))
    wcdf = np.cumsum(post.sum(0))

    def quantile(grid: np.ndarray, c: np.ndarray, q: float) -> float:
        return float(np.interp(q, c, grid))

    return {"T_crit": quantile(t50, cdf, 0.5), "T_crit_lo": quantile(t50, cdf, 0.025),
            "T_crit_hi": quantile(t50, cdf, 0.975), "width": quantile(width, wcdf, 0.5)}


def tcrit_table(results: pd.DataFrame, by: Sequence[str] = DEFAULT_BY, tension: str = "T",
                events: Sequence[str] = ("pinched",)) -> pd.DataFrame:
    """``T_crit`` per outer point of ``results`` (one row per tissue, with ``outcome``).

    ``events`` are the outcomes that count as the event whose onset is estimated (pinch-off
    by default; :data:`CLOSURE` for ring closure). Only 3D tissues count when a ``dim``
    column is present. Columns: the ``by`` keys, ``event`` (the outcomes joined by ``|``),
    ``n_tissues``, ``n_T``, ``n_seeds``, ``n_pinched``, ``n_collapsed``, ``n_event``,
    ``T_min``, ``T_max``, ``T_lo``, ``T_hi`` (the bracket), ``T_crit``, ``T_crit_lo``,
    ``T_crit_hi``, ``width``, ``censored`` ("", "above" or "below").
    """
    if tension not in results or "outcome" not in results:
        raise KeyError(f"results need columns {tension!r} and 'outcome' to compute T_crit")
    df = results[results["dim"] == 3] if "dim" in results else results
    keys = [k for k in by if k in df]
    rows = []
    groups = df.groupby(keys, sort=True) if keys else [((), df)]
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        T = g[tension].to_numpy(float)
        hit_mask = g["outcome"].isin(list(events)).to_numpy()
        row: dict[str, Any] = dict(zip(keys, key, strict=True))
        levels = np.unique(T)
        row.update(event="|".join(events), n_tissues=len(g), n_T=len(levels),
                   n_seeds=int(g.groupby(tension).size().max()) if len(g) else 0,
                   n_pinched=int((g["outcome"] == "pinched").sum()),
                   n_collapsed=int((g["outcome"] == "collapsed").sum()),
                   n_event=int(hit_mask.sum()), T_min=float(levels.min()), T_max=float(levels.max()))
        hit = T[hit_mask]
        t_hi = float(hit.min()) if hit.size else math.nan
        below = levels[levels < t_hi] if hit.size else levels
        row.update(T_lo=float(below.max()) if below.size else math.nan, T_hi=t_hi)
        fit = logistic_posterior(T, hit_mask)
        censored = "above" if not hit_mask.any() else "below" if hit_mask.all() else ""
        if censored:
            fit = {k: math.nan for k in fit}
        row.update(fit, censored=censored)
        rows.append(row)
    return pd.DataFrame(rows)


def energy_comparison(results: pd.DataFrame, tension: str = "T") -> pd.DataFrame:
    """Final energy of each 3D tissue next to its 2D-confined twin (same job, T and seed)."""
    if "dim" not in results or not {2, 3} <= set(results["dim"].unique()):
        return pd.DataFrame()
    keys = [k for k in ("job", tension, "seed") if k in results]
    cols = [*keys, *[k for k in DEFAULT_BY if k in results and k not in keys]]
    three = results[results["dim"] == 3][[*cols, "energy", "outcome"]]
    two = results[results["dim"] == 2][[*keys, "energy", "outcome"]]
    out = three.merge(two, on=keys, suffixes=("_3d", "_2d"))
    out["energy_difference"] = out["energy_3d"] - out["energy_2d"]
    return out


def plot_phase_diagram(tcrit: pd.DataFrame, path: Path | str, x: str = "c", line: str = "f",
                       closure: pd.DataFrame | None = None) -> Path:
    """Save ``T_crit`` against ``x`` with one line per ``line`` value and the 95 % intervals;
    with ``closure`` (a :func:`tcrit_table` of :data:`CLOSURE`) a second panel shows it."""
    from matplotlib.figure import Figure

    path = Path(path)
    panels = [(tcrit, "budding: onset of pinch-off", "no pinch-off up to")]
    if closure is not None and len(closure):
        panels.append((closure, "onset of ring closure (pinched or collapsed)", "no closure up to"))
    fig = Figure(figsize=(5.5 * len(panels), 4), layout="constrained")
    axes = fig.subplots(1, len(panels), squeeze=False, sharey=True)
    for ax, (table, title, none) in zip(axes[0], panels, strict=True):
        _phase_panel(ax, table, x, line, title, none)
    fig.savefig(path, dpi=130)
    return path


def _phase_panel(ax: Any, tcrit: pd.DataFrame, x: str, line: str, title: str, none: str) -> None:
    """One panel of :func:`plot_phase_diagram`."""
    lines = sorted(tcrit[line].unique(), reverse=True) if line in tcrit else [None]
    for value in lines:
        g = tcrit if value is None else tcrit[tcrit[line] == value]
        g = g.sort_values(x) if x in g else g
        xs = g[x].to_numpy(float) if x in g else np.zeros(len(g))
        y = g["T_crit"].to_numpy(float)
        err = np.stack([y - g["T_crit_lo"].to_numpy(float), g["T_crit_hi"].to_numpy(float) - y])
        label = "" if value is None else f"{line} = {value:g}"
        bar = ax.errorbar(xs, y, yerr=err, marker="o", capsize=3, label=label)
        above = g["censored"].to_numpy() == "above"
        if above.any():
            ax.scatter(xs[above], g["T_max"].to_numpy(float)[above], marker="^", color=bar[0].get_color(),
                       label=f"{label}: {none}" if label else none)
    ax.set_xlabel(f"bending {x}" if x == "c" else x)
    ax.set_ylabel("critical cable tension $T_{crit}$")
    ax.set_title(f"{title} (95 % interval)", fontsize=10)
    if any(lines):
        ax.legend(fontsize=8)


def plot_outcomes(results: pd.DataFrame, path: Path | str, x: str = "c", y: str = "f", tension: str = "T") -> Path:
    """Save a grid of panels (rows ``y``, columns ``x``), each the fraction of 3D tissues
    per outcome against ``tension`` (stacked bars over the seeds)."""
    from matplotlib.figure import Figure

    df = results[results["dim"] == 3] if "dim" in results else results
    xs = sorted(df[x].unique()) if x in df else [None]
    ys = sorted(df[y].unique(), reverse=True) if y in df else [None]
    levels = np.unique(df[tension].to_numpy(float))
    names = [o for o in OUTCOME_COLOURS if (df["outcome"] == o).any()]
    names += sorted(set(df["outcome"]) - set(names))
    fig = Figure(figsize=(2.2 * len(xs) + 1, 1.6 * len(ys) + 0.8), layout="constrained")
    axes = fig.subplots(len(ys), len(xs), sharex=True, sharey=True, squeeze=False)
    pos = np.arange(len(levels))
    for r, yv in enumerate(ys):
        for col, xv in enumerate(xs):
            ax = axes[r, col]
            g = df[((df[x] == xv) if xv is not None else True) & ((df[y] == yv) if yv is not None else True)]
            counts = pd.crosstab(g[tension], g["outcome"]).reindex(index=levels, columns=names, fill_value=0)
            frac = counts.div(counts.sum(axis=1).replace(0, 1), axis=0)
            bottom = np.zeros(len(levels))
            for name in names:
                ax.bar(pos, frac[name].to_numpy(), bottom=bottom, width=0.9, label=name,
                       color=OUTCOME_COLOURS.get(name, "#999999"))
                bottom += frac[name].to_numpy()
            if r == 0 and xv is not None:
                ax.set_title(f"{x} = {xv:g}", fontsize=9)
            if col == 0:
                ax.set_ylabel(f"{y} = {yv:g}" if yv is not None else "fraction", fontsize=9)
            ax.set_xticks(pos, [f"{v:g}" for v in levels], fontsize=7)
            ax.set_yticks([0, 0.5, 1])
    fig.supxlabel(f"cable tension {tension}", fontsize=9)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=len(names), fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def aggregate(sweep_dir: Path | str, by: Sequence[str] = DEFAULT_BY, plot: bool = True) -> dict[str, Any]:
    """Gather a sweep and write its tables and figure into ``sweep_dir``.

    Returns ``{"results", "tcrit", "closure"`` (both None without T and outcome columns),
    ``"energy", "jobs", "job_status"}`` DataFrames and the ``paths`` written.
    """
    root = Path(sweep_dir)
    results = collect(root)
    paths = []
    from .results import write_parquet

    paths.append(write_parquet(results, root / SWEEP_RESULTS))
    status = job_status(root, results, by)
    if len(status):
        status.to_csv(root / JOB_STATUS, index=False)
        paths.append(root / JOB_STATUS)
    tcrit = closure = None
    if {"T", "outcome"} <= set(results.columns) and len(results):
        tcrit = mark_complete(tcrit_table(results, by), status, by)
        tcrit.to_csv(root / TCRIT, index=False)
        closure = mark_complete(tcrit_table(results, by, events=CLOSURE), status, by)
        closure.to_csv(root / TCLOSE, index=False)
        paths += [root / TCRIT, root / TCLOSE]
        if plot:
            paths.append(plot_phase_diagram(tcrit, root / PHASE_DIAGRAM, closure=closure))
            paths.append(plot_outcomes(results, root / OUTCOMES))
    jobs = job_summaries(root)
    if len(jobs):
        jobs.to_csv(root / JOBS, index=False)
        paths.append(root / JOBS)
    energy = energy_comparison(results) if len(results) else pd.DataFrame()
    if len(energy):
        energy.to_csv(root / ENERGY_COMPARISON, index=False)
        paths.append(root / ENERGY_COMPARISON)
    log.info("aggregated %d rows from %s", len(results), root)
    return {"results": results, "tcrit": tcrit, "closure": closure, "energy": energy, "jobs": jobs,
            "job_status": status, "paths": paths}


try:
    from hydra.experimental.callback import Callback as _Callback
except ImportError:  # pragma: no cover - hydra is a dependency
    _Callback = object


class AggregateCallback(_Callback):
    """Hydra callback: :func:`aggregate` the sweep directory when a multirun ends.

    Hydra calls it only when every job succeeded; run ``python -m torchvertex.sweep <dir>``
    by hand on a partial sweep.
    """

    def __init__(self, by: Sequence[str] = DEFAULT_BY) -> None:
        self.by = tuple(by)

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        """Aggregate ``config.hydra.sweep.dir``."""
        out = aggregate(config.hydra.sweep.dir, self.by)
        print(f"aggregated {len(out['results'])} tissues into {Path(config.hydra.sweep.dir) / SWEEP_RESULTS}")
        if len(out["job_status"]):
            print(completeness_report(out["job_status"]))


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: ``python -m torchvertex.sweep SWEEP_DIR [--by c f] [--no-plot]``."""
    parser = argparse.ArgumentParser(prog="python -m torchvertex.sweep", description=__doc__.split("\n")[0])
    parser.add_argument("sweep_dir", type=Path, help="a Hydra multirun directory (hydra.sweep.dir)")
    parser.add_argument("--by", nargs="+", default=list(DEFAULT_BY), help="outer parameters (default: c f)")
    parser.add_argument("--no-plot", action="store_true", help="skip the phase-diagram figure")
    args = parser.parse_args(argv)
    out = aggregate(args.sweep_dir, args.by, plot=not args.no_plot)
    print(f"{len(out['results'])} tissues from {out['results']['job'].nunique() if len(out['results']) else 0} jobs")
    if len(out["job_status"]):
        print(completeness_report(out["job_status"]))
    jobs = out["jobs"]
    if len(jobs):
        print(f"wall time per job: mean {jobs['wall_time'].mean():.1f} s, max {jobs['wall_time'].max():.1f} s, "
              f"sum {jobs['wall_time'].sum():.1f} s; {jobs['tissues'].mean():.0f} tissues per job; "
              f"{jobs['steps_per_second'].mean():.1f} steps/s, "
              f"{jobs['tissue_steps_per_second'].mean():.0f} tissue-steps/s per job")
    for name in ("tcrit", "closure"):
        if out[name] is not None:
            with pd.option_context("display.width", 180, "display.max_columns", 24):
                print(out[name].to_string(index=False))
    for p in out["paths"]:
        print(f"wrote {p}")


__all__ = ["CLOSURE", "AggregateCallback", "aggregate", "collect", "completeness_report", "energy_comparison",
           "expected_jobs", "job_status", "job_summaries", "logistic_posterior", "mark_complete", "plot_outcomes",
           "plot_phase_diagram", "tcrit_table"]


if __name__ == "__main__":
    main()
