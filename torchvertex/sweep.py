"""Aggregate a Hydra sweep of any study: one tidy table, job completeness, and onset fits.

``python -m torchvertex.sweep <sweep dir>`` (and :class:`AggregateCallback`, which Hydra
calls at the end of a multirun) gathers every job's ``results.parquet`` below the sweep
directory into ``sweep_results.parquet``, whatever jobs finished: a job that failed or was
killed contributes the rows it wrote before. Each row gets the job's ``job`` directory and
the values of the **swept parameters** (:func:`swept_parameters`: the sweep overrides of
``multirun.yaml``, e.g. ``experiment.c=0,0.1`` gives a column ``c``) when its table lacks
them. What is aggregated beyond that is an :class:`Aggregation`: the ``aggregate`` node of
the app's config (``conf/aggregate/<experiment>.yaml``, which ``multirun.yaml`` keeps), or
the command's ``--by``, ``--onset`` and ``--where`` flags. Nothing here knows a study's
column names.

* ``by``: the outer point of each row (default: the swept parameters);
* ``onsets``: each a fit, written as ``<name>.csv``, of the onset of an event (a set of
  outcomes) against a parameter swept inside each point, e.g. the budding study's
  ``tcrit`` (``pinched`` against the cable tension ``T``) and ``tcrit_closure``:

  * **bracket**: ``lo`` the largest simulated value below every event value (no tissue had
    the event at it or below), ``hi`` the smallest value at which some tissue had it;
  * **logistic fit** of the event probability ``p(x) = 1 / (1 + exp(−(x − x50) / w))``:
    the posterior of ``(x50, w)`` on a grid, flat in ``x50`` over the simulated range
    (the sweep says nothing beyond it), log-uniform in ``w`` from a twentieth of the
    smallest grid step to the range. The estimate is the posterior median of ``x50`` and
    the interval its central 95 %. With complete separation the maximum-likelihood fit has
    no finite answer, while this posterior spreads ``x50`` over the gap between ``lo`` and
    ``hi``. Points where nothing (or everything) had the event are censored: the estimate
    is NaN and ``censored`` says ``above`` (or ``below``) the range;

* ``where``: the rows the fits and the outcome figure count (e.g. ``dim = 3``);
* ``pairs``: two kinds of tissue of one job compared row by row (e.g. each 3D tissue and
  its 2D-confined twin), written as ``pairs.file``.

Files: ``sweep_results.parquet``, ``job_status.csv``, ``jobs.csv`` (each job's
``job_summary.json``), ``<onset>.csv``, ``phase_diagram.png`` (each onset against the first
``by`` parameter, one line per value of the second), ``outcomes.png`` (per point, the
fraction of each outcome against the first onset's parameter) and the pairs table.

Completeness (:func:`job_status`, ``job_status.csv``) is read from the jobs' identities
(:class:`~torchvertex.results.JobIdentity`), not counted: each job's ``results.parquet``
is checked for its schema and against the job's ``job_summary.json`` (its ``job_hash``,
and its runs ``0 .. runs - 1``; without a summary, against the config hash of its
``config.json``). A job is

* ``complete``: summary written and exactly the expected runs, each once;
* ``partial``: summary written, runs missing;
* ``unfinished``: no summary (the job failed, was killed or still runs; its runs count);
* ``missing``: no job directory (a gap in Hydra's job numbers, or fewer directories than
  the jobs the sweep overrides in ``multirun.yaml`` describe);
* ``unreadable``: its ``results.parquet`` (or summary) cannot be read or is not a results
  table (e.g. a time series under that name); its rows are left out;
* ``foreign``: its ``results.parquet`` is of another job (another ``job_hash`` or config
  hash); its rows are left out;
* ``duplicate``: a run's row more than once (the first is kept);
* ``extra``: rows of runs the job does not have (they are left out).

``problem`` says what was found. Every file left out is logged as a warning that names it.
A directory whose summary names ``shards`` (:mod:`torchvertex.workers`) is read as its
shards, each a job. The command prints every job that is not complete, and each onset
table says per point whether all its jobs are complete (``complete``) and which are not
(``incomplete_jobs``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import ConfigError, FileFormatError, ForeignJobError
from .results import config_hash, read_table

log = logging.getLogger(__name__)

RESULTS = "results.parquet"
SWEEP_RESULTS = "sweep_results.parquet"
PHASE_DIAGRAM = "phase_diagram.png"
OUTCOMES = "outcomes.png"
#: Colours of the outcomes in :func:`plot_outcomes`.
OUTCOME_COLOURS = {"equilibrated": "#4c72b0", "max_time": "#8fb0d8", "max_steps": "#c8d6e8", "pinched": "#55a868",
                   "closed_flat": "#dd8452", "collapsed": "#c44e52", "stalled": "#937860", "failed": "#333333"}
JOBS = "jobs.csv"
JOB_STATUS = "job_status.csv"
SUMMARY = "job_summary.json"
CONFIG = "config.json"
OVERRIDES = Path(".hydra") / "overrides.yaml"
#: Files whose presence makes a directory below the sweep a job directory.
_JOB_MARKERS = (".hydra", RESULTS, SUMMARY, CONFIG)
#: Job statuses (module docstring), in report order.
STATUSES = ("complete", "partial", "unfinished", "missing", "unreadable", "foreign", "duplicate", "extra")


@dataclass(frozen=True)
class Onset:
    """One onset fit: the outcomes that count as the event, the parameter it is fitted against."""

    parameter: str
    outcomes: tuple[str, ...]
    title: str = ""


@dataclass(frozen=True)
class Pairs:
    """Rows of kind ``first`` and ``second`` of ``column`` matched on ``match`` (and the job),
    side by side with their ``values``; ``difference`` the first's ``values[0]`` minus the second's."""

    column: str
    first: Any
    second: Any
    match: tuple[str, ...]
    values: tuple[str, ...] = ("energy", "outcome")
    suffixes: tuple[str, str] = ("_first", "_second")
    file: str = "pairs.csv"


@dataclass(frozen=True)
class Aggregation:
    """What :func:`aggregate` computes beyond the gathered table and the job status.

    Attributes:
        by: the outer point of a row; None: the swept parameters.
        where: ``column -> value`` the rows that the fits and the outcome figure count.
        onsets: ``name -> Onset``, one table ``<name>.csv`` each.
        pairs: a row-by-row comparison of two kinds of tissue, or None.
    """

    by: tuple[str, ...] | None = None
    where: dict[str, Any] = field(default_factory=dict)
    onsets: dict[str, Onset] = field(default_factory=dict)
    pairs: Pairs | None = None

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any] | None) -> Aggregation:
        """From the app's ``aggregate`` node (plain mapping); unknown keys are errors."""
        from .config import build_config

        data = dict(data or {})
        onsets = {name: build_config(Onset, spec, f"aggregate.onsets.{name}")
                  for name, spec in (data.pop("onsets", None) or {}).items()}
        pairs = data.pop("pairs", None)
        out = build_config(cls, data, "aggregate")
        return dataclasses.replace(out, onsets=onsets, where=dict(out.where or {}),
                                   pairs=None if pairs is None else build_config(Pairs, pairs, "aggregate.pairs"))


def _parse(overrides: Sequence[str]) -> list[Any]:
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return OverridesParser.create().parse_overrides(list(overrides))


def _column(key: str) -> str:
    """The results column of an override key: its last component (``experiment.c`` -> ``c``)."""
    return key.replace("/", ".").rsplit(".", 1)[-1]


def _task_overrides(root: Path) -> list[str] | None:
    """The command-line overrides of the sweep (``multirun.yaml``), or None without the file."""
    path = root / "multirun.yaml"
    if not path.is_file():
        return None
    from omegaconf import OmegaConf

    return [str(o) for o in (OmegaConf.select(OmegaConf.load(path), "hydra.overrides.task") or [])]


def job_values(job: Path | str) -> dict[str, Any]:
    """A job's settings by column name: the leaves of its ``config.json`` (the runner writes
    the study's config there), overridden by its own Hydra overrides (``.hydra/overrides.yaml``)."""
    job = Path(job)
    values: dict[str, Any] = {}

    def leaves(node: Any) -> None:
        for k, v in node.items():
            if isinstance(v, dict):
                leaves(v)
            else:
                values[k] = v

    if (job / CONFIG).is_file():
        try:
            leaves(json.loads((job / CONFIG).read_text()))
        except (OSError, ValueError, AttributeError) as exc:
            log.warning("cannot read %s (%s): the job's settings from it are missing", job / CONFIG, exc)
    if (job / OVERRIDES).is_file():
        from omegaconf import OmegaConf

        try:
            for o in _parse(OmegaConf.to_container(OmegaConf.load(job / OVERRIDES))):
                values[_column(o.key_or_group)] = o.value()
        except Exception as exc:  # noqa: BLE001 - an unreadable override file: the config's values stand
            log.warning("cannot read the overrides of %s: %s", job, exc)
    return values


def swept_parameters(sweep_dir: Path | str) -> list[str]:
    """The columns of the parameters a sweep varies from job to job, in command order.

    From the sweep overrides of ``multirun.yaml`` (``experiment.c=0,0.1`` -> ``c``;
    ``experiment=a,b`` -> ``experiment``); without that file, the override keys whose values
    differ between the jobs' ``.hydra/overrides.yaml``.
    """
    root = Path(sweep_dir)
    task = _task_overrides(root)
    if task is not None:
        try:
            return list(dict.fromkeys(_column(o.key_or_group) for o in _parse(task) if o.is_sweep_override()))
        except Exception as exc:  # noqa: BLE001 - an unparsable command: fall back on the jobs
            log.warning("cannot parse the overrides of %s: %s", root / "multirun.yaml", exc)
    seen: dict[str, set[str]] = {}
    for job in _job_dirs(root):
        if (job / OVERRIDES).is_file():
            for line in (job / OVERRIDES).read_text().splitlines():
                key, _, value = line.lstrip("- ").partition("=")
                seen.setdefault(_column(key), set()).add(value)
    return [k for k, v in seen.items() if len(v) > 1]


def collect(sweep_dir: Path | str, swept: Sequence[str] | None = None, strict: bool = False) -> pd.DataFrame:
    """Every job's ``results.parquet`` below ``sweep_dir``, concatenated, with a ``job`` column
    and, after it, each swept parameter (default :func:`swept_parameters`) that a job's table
    lacks, from the job's settings (:func:`job_values`).

    Each table is checked (:func:`inspect_job`): an unreadable or foreign one, or one with
    rows of runs the job does not have, is left out, a duplicate row is dropped (the first
    kept), each with a warning that names the file and what is missing from the gathered table.

    Raises:
        FileFormatError, ForeignJobError: with ``strict``, for such a file instead of the warning.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sweep directory {root} does not exist")
    swept = swept_parameters(root) if swept is None else list(swept)
    frames = []
    for job in _job_dirs(root):
        found = inspect_job(job)
        if found["status"] == "container" or (found["rows"] is None and found["error"] is None):
            continue
        if found["status"] == "extra":  # rows of runs the job does not have: none of the table can be trusted
            found = {**found, "rows": None}
        if found["error"] is not None or found["dropped"]:
            if strict:
                raise found["error"] or FileFormatError(f"{job / RESULTS}: {found['problem']}")
            left = "all its rows are" if found["rows"] is None else f"{found['dropped']} row(s) are"
            problem = found["problem"] if found["error"] is not None else f"{job / RESULTS}: {found['problem']}"
            log.warning("%s; %s left out of the gathered results and the fits", problem, left)
        df = found["rows"]
        if df is None:
            continue
        missing = [k for k in swept if k not in df]
        values = job_values(job) if missing else {}
        scalar = [k for k in missing if k in values and not isinstance(values[k], (list, dict))]
        for i, k in enumerate(scalar):
            df.insert(i, k, values[k])
        df.insert(0, "job", str(job.relative_to(root)))
        frames.append(df)
    if not frames:
        return pd.DataFrame(columns=["job"])
    return pd.concat([f for f in frames if len(f)] or frames[:1], ignore_index=True)


def _summary(job: Path) -> tuple[dict | None, str | None]:
    """A job's ``job_summary.json`` (None if absent) and, if it is unreadable, why."""
    path = job / SUMMARY
    if not path.is_file():
        return None, None
    try:
        data = json.loads(path.read_text())
        return (data, None) if isinstance(data, dict) else (None, f"{path}: not a JSON object")
    except (OSError, ValueError) as exc:
        return None, f"{path}: unreadable ({exc})"


def _reference(job: Path, summary: dict | None) -> dict | None:
    """The identity a job's tables must carry: its summary's, else its ``config.json``'s hash."""
    if summary is not None and "job_hash" in summary:
        return summary
    try:
        return {"config_hash": config_hash(json.loads((job / CONFIG).read_text()))}
    except (OSError, ValueError, TypeError, AttributeError):
        return None


def inspect_job(job: Path | str) -> dict[str, Any]:
    """What a job directory holds: ``status`` (module docstring, or ``container`` for a
    directory of shards), ``expected`` (its runs, from its summary), ``found`` (its own runs
    found), ``problem`` (text), ``rows`` (its readable rows: duplicates and extra runs
    dropped; None when unreadable, foreign or absent), ``dropped`` (rows dropped) and
    ``error`` (the :class:`~torchvertex.errors.FileFormatError` that left the table out)."""
    job = Path(job)
    summary, bad = _summary(job)
    out: dict[str, Any] = {"expected": None, "found": 0, "problem": bad or "", "rows": None, "dropped": 0,
                           "error": None}
    if summary is not None and "shards" in summary and not (job / RESULTS).is_file():
        return {**out, "status": "container"}
    if summary is not None:
        try:
            out["expected"] = int(summary.get("runs", summary["tissues"]))
        except (KeyError, TypeError, ValueError):
            bad = out["problem"] = f"{job / SUMMARY}: no run count (runs or tissues)"
    if (job / RESULTS).is_file():
        ref = _reference(job, summary)
        try:
            rows = read_table(job / RESULTS, "results", ref)[0]
        except FileFormatError as exc:
            kind = "foreign" if isinstance(exc, ForeignJobError) else "unreadable"
            return {**out, "status": kind, "problem": str(exc), "error": exc}
        out["rows"] = _own_rows(rows, out)
    if bad:
        return {**out, "status": "unreadable", "problem": "; ".join(x for x in (bad, out["problem"]) if x)}
    return {**out, "status": _status(out, summary is not None)}


def _own_rows(rows: pd.DataFrame, out: dict[str, Any]) -> pd.DataFrame:
    """The job's rows less duplicates and runs outside ``0 .. expected - 1``; notes them in ``out``
    (a study's own table without run ids, ``tissue``, is counted by its rows)."""
    if "tissue" not in rows:
        expected = out["expected"]
        out["found"] = len(rows) if expected is None else min(len(rows), expected)
        out["extra"] = expected is not None and len(rows) > expected
        out["problem"] = f"{len(rows)} rows where the job has {expected} runs" if out["extra"] else ""
        return rows
    ids = pd.to_numeric(rows["tissue"], errors="coerce")
    expected = out["expected"]
    inside = ids.notna() & (ids >= 0) & (ids < expected if expected is not None else True)
    dup = rows["tissue"].duplicated(keep="first")
    problems = []
    if (~inside).any():
        problems.append(f"{int((~inside).sum())} row(s) of runs this job does not have "
                        f"(ids {sorted(rows.loc[~inside, 'tissue'].astype(str).unique())[:5]})")
    if (dup & inside).any():
        problems.append(f"{int((dup & inside).sum())} duplicate row(s) (runs "
                        f"{sorted(rows.loc[dup & inside, 'tissue'].unique().tolist())[:5]})")
    out["extra"], out["duplicate"] = bool((~inside).any()), bool((dup & inside).any())
    out["problem"] = "; ".join(problems)
    keep = inside & ~dup
    out["dropped"] = int((~keep).sum())
    out["found"] = int(keep.sum())
    return rows[keep.to_numpy()].reset_index(drop=True)


def _status(found: dict[str, Any], finished: bool) -> str:
    """A readable job's status from what :func:`_own_rows` noted."""
    if found.get("duplicate"):
        return "duplicate"
    if found.get("extra"):
        return "extra"
    if not finished:
        return "unfinished"
    return "complete" if found["found"] == found["expected"] else "partial"


def job_summaries(sweep_dir: Path | str) -> pd.DataFrame:
    """Every job's ``job_summary.json`` (tissues, steps, wall time, steps/s), one row per job."""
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
    if (root / RESULTS).is_file():  # a single (batched) job's own directory (its shards, if any, are jobs below)
        dirs.add(root)
    return sorted(dirs, key=lambda d: (len(d.parts), int(d.name) if d.name.isdigit() else math.inf, str(d)))


def expected_jobs(sweep_dir: Path | str) -> int | None:
    """Number of jobs the sweep overrides in ``multirun.yaml`` describe (the product of the
    sweep lengths), or None without the file or for a sweep that cannot be enumerated."""
    task = _task_overrides(Path(sweep_dir))
    if task is None:
        return None
    try:
        n = 1
        for override in _parse(task):
            if override.is_sweep_override():
                n *= len(list(override.sweep_string_iterator()))
        return n
    except Exception as exc:  # noqa: BLE001 - an unreadable or non-enumerable sweep: no count
        log.warning("cannot count the jobs of %s: %s", sweep_dir, exc)
        return None


def _job_point(job: Path, rows: pd.DataFrame, by: Sequence[str]) -> dict[str, Any]:
    """The outer point (``by`` values) of a job: from its rows, else its settings."""
    if len(rows):
        return {k: rows[k].iloc[0] for k in by if k in rows}
    values = job_values(job)
    return {k: values[k] for k in by if k in values}


def job_status(sweep_dir: Path | str, results: pd.DataFrame | None = None,
               by: Sequence[str] | None = None) -> pd.DataFrame:
    """One row per job of the sweep: ``job``, the ``by`` values (default the swept
    parameters; when known, from ``results`` (default :func:`collect`) or the job's
    settings), ``expected`` (its runs, from ``job_summary.json``), ``found`` (its own runs
    found, each once), ``status`` (module docstring: ``complete`` only for exactly the
    expected runs, each once, of this job) and ``problem``; from each job's files
    (:func:`inspect_job`)."""
    root = Path(sweep_dir)
    by = swept_parameters(root) if by is None else list(by)
    results = collect(root) if results is None else results
    rows, names = [], set()
    for job in _job_dirs(root):
        name = str(job.relative_to(root))
        names.add(name)
        found = inspect_job(job)
        if found["status"] == "container":
            continue
        mine = results[results["job"] == name] if len(results) else results
        rows.append({"job": name, **_job_point(job, mine, by), "expected": found["expected"],
                     "found": found["found"], "status": found["status"], "problem": found["problem"]})
    numbered = sorted(int(n) for n in names if n.isdigit())
    total = expected_jobs(root)
    top = max([*numbered, -1]) + 1
    gaps = [str(i) for i in range(max(top, total or 0)) if str(i) not in names] if numbered or not names else []
    n_missing = max(len(gaps), (total or 0) - len(rows))
    for i in range(n_missing):
        rows.append({"job": gaps[i] if i < len(gaps) else f"(unnamed {i + 1})", "expected": None, "found": 0,
                     "status": "missing", "problem": ""})
    table = pd.DataFrame(rows, columns=["job", *[k for k in by if any(k in r for r in rows)], "expected", "found",
                                        "status", "problem"])
    return table.astype({"expected": "Int64"})


def mark_complete(table: pd.DataFrame, status: pd.DataFrame, by: Sequence[str]) -> pd.DataFrame:
    """``table`` (one row per outer point) with ``complete`` (every job of the point is
    complete) and ``incomplete_jobs`` (``job:status`` of the others, ``;``-separated)."""
    keys = [k for k in by if k in table and k in status]
    bad = status[status["status"] != "complete"]
    flags, names = [], []
    for _, row in table.iterrows():
        hit = bad
        for k in keys:
            hit = hit[_same(hit[k], row[k])] if len(hit) else hit
        flags.append(hit.empty)
        names.append(";".join(f"{j}:{s}" for j, s in zip(hit["job"], hit["status"])))
    return table.assign(complete=flags, incomplete_jobs=names)


def _same(column: pd.Series, value: Any) -> np.ndarray:
    """Rows of ``column`` equal to ``value`` (numbers within rounding, anything else exactly)."""
    try:
        return np.isclose(column.astype(float), float(value))
    except (TypeError, ValueError):
        return (column.astype(str) == str(value)).to_numpy()


def completeness_report(status: pd.DataFrame) -> str:
    """Lines saying how many jobs are complete and which are not (and why)."""
    counts = status["status"].value_counts()
    shown = [s for s in STATUSES if s in STATUSES[:4] or counts.get(s, 0)]
    head = f"jobs: {len(status)}; " + ", ".join(f"{counts.get(s, 0)} {s}" for s in shown)
    lines = [head]
    point_keys = [c for c in status.columns if c not in ("job", "expected", "found", "status", "problem")]
    for _, r in status[status["status"] != "complete"].iterrows():
        point = ", ".join(f"{k}={_fmt(r[k])}" for k in point_keys if pd.notna(r[k]))
        where = f"job {r['job']}" + (f" ({point})" if point else "")
        why = {"partial": f"{r['found']} of {r['expected']} tissues in {RESULTS}",
               "unfinished": f"no {SUMMARY} (failed, killed or still running); {r['found']} tissues written",
               "missing": "no job directory (or nothing in it)"}.get(r["status"], "")
        problem = r.get("problem", "")
        why = "; ".join(x for x in (why, problem if isinstance(problem, str) else "") if x)
        lines.append(f"  {r['status']}: {where}: {why}")
    return "\n".join(lines)


def _fmt(value: Any) -> str:
    return f"{value:g}" if isinstance(value, (int, float, np.number)) and not isinstance(value, bool) else str(value)


def logistic_posterior(T: Sequence[float], pinched: Sequence[bool], n_grid: int = 401,
                       n_width: int = 60) -> dict[str, float]:
    """Posterior median and 95 % interval of the 50 % point of a logistic event curve.

    Args:
        T: the parameter value of each tissue.
        pinched: whether each tissue had the event.
        n_grid, n_width: grid points in ``T50`` and in ``log w``.
    Returns:
        ``{"estimate", "lower", "upper", "width"}``: the posterior median of ``x50``, its 95 %
        interval and the posterior median of ``w``; all NaN for fewer than two distinct values.
    """
    T = np.asarray(T, dtype=float)
    y = np.asarray(pinched, dtype=float)
    levels = np.unique(T)
    nan = {"estimate": math.nan, "lower": math.nan, "upper": math.nan, "width": math.nan}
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

    return {"estimate": quantile(t50, cdf, 0.5), "lower": quantile(t50, cdf, 0.025),
            "upper": quantile(t50, cdf, 0.975), "width": quantile(width, wcdf, 0.5)}


def _where(results: pd.DataFrame, where: Mapping[str, Any]) -> pd.DataFrame:
    """The rows of ``results`` whose ``where`` columns hold the given values (absent columns: no filter)."""
    keep = np.ones(len(results), dtype=bool)
    for k, v in where.items():
        if k in results:
            keep &= _same(results[k], v)
    return results[keep]


def tcrit_table(results: pd.DataFrame, by: Sequence[str], onset: Onset,
                where: Mapping[str, Any] | None = None) -> pd.DataFrame:
    """The onset of ``onset.outcomes`` against ``onset.parameter`` per outer point ``by``.

    ``results`` has one row per tissue with ``outcome``; rows outside ``where`` or without
    a value of the parameter do not count. With ``x`` the parameter, the columns are: the
    ``by`` keys, ``event`` (the outcomes joined by ``|``), ``n_tissues``, ``n_x``,
    ``n_seeds`` (most tissues at one value), ``n_<outcome>`` for each of the outcomes,
    ``n_event``, ``x_min``, ``x_max``, ``x_lo``, ``x_hi`` (the bracket), ``x_crit``,
    ``x_crit_lo``, ``x_crit_hi`` (the logistic fit, module docstring), ``width``,
    ``censored`` ("", "above" or "below").
    """
    x = onset.parameter
    if x not in results or "outcome" not in results:
        raise KeyError(f"results need columns {x!r} and 'outcome' to fit the onset of {onset.outcomes}")
    df = _where(results, where or {})
    df = df[df[x].notna()]
    keys = [k for k in by if k in df and k != x]
    rows = []
    for key, g in (df.groupby(keys, sort=True) if keys else [((), df)]):
        key = key if isinstance(key, tuple) else (key,)
        X = g[x].to_numpy(float)
        hit_mask = g["outcome"].isin(list(onset.outcomes)).to_numpy()
        levels = np.unique(X)
        row: dict[str, Any] = dict(zip(keys, key, strict=True))
        row.update({"event": "|".join(onset.outcomes), "n_tissues": len(g), f"n_{x}": len(levels),
                    "n_seeds": int(g.groupby(x).size().max()) if len(g) else 0})
        row.update({f"n_{o}": int((g["outcome"] == o).sum()) for o in onset.outcomes})
        hit = X[hit_mask]
        x_hi = float(hit.min()) if hit.size else math.nan
        below = levels[levels < x_hi] if hit.size else levels
        row.update({"n_event": int(hit_mask.sum()), f"{x}_min": float(levels.min()),
                    f"{x}_max": float(levels.max()), f"{x}_lo": float(below.max()) if below.size else math.nan,
                    f"{x}_hi": x_hi})
        fit = logistic_posterior(X, hit_mask)
        censored = "above" if not hit_mask.any() else "below" if hit_mask.all() else ""
        row.update({f"{x}_crit": fit["estimate"], f"{x}_crit_lo": fit["lower"], f"{x}_crit_hi": fit["upper"],
                    "width": fit["width"]})
        if censored:
            row.update({f"{x}_crit": math.nan, f"{x}_crit_lo": math.nan, f"{x}_crit_hi": math.nan, "width": math.nan})
        row["censored"] = censored
        rows.append(row)
    return pd.DataFrame(rows)


def pair_table(results: pd.DataFrame, pairs: Pairs, by: Sequence[str] = ()) -> pd.DataFrame:
    """Rows of kind ``pairs.first`` next to their ``pairs.second`` of the same job and
    ``pairs.match`` values (:class:`Pairs`); empty when one kind is absent."""
    col = pairs.column
    if col not in results or not (_same(results[col], pairs.first).any() and _same(results[col], pairs.second).any()):
        return pd.DataFrame()
    keys = [k for k in ("job", *pairs.match) if k in results]
    cols = [*keys, *[k for k in by if k in results and k not in keys]]
    first = results[_same(results[col], pairs.first)][[*cols, *pairs.values]]
    second = results[_same(results[col], pairs.second)][[*keys, *pairs.values]]
    out = first.merge(second, on=keys, suffixes=pairs.suffixes)
    v = pairs.values[0]
    out[f"{v}_difference"] = out[f"{v}{pairs.suffixes[0]}"] - out[f"{v}{pairs.suffixes[1]}"]
    return out


def plot_phase_diagram(tables: Mapping[str, tuple[pd.DataFrame, Onset]], path: Path | str,
                       x: str | None = None, line: str | None = None) -> Path:
    """Save one panel per onset table: its estimate against the outer parameter ``x`` (none:
    one point), one line per value of ``line``, with the 95 % intervals."""
    from matplotlib.figure import Figure

    path = Path(path)
    panels = [(t, o) for t, o in tables.values() if len(t)]
    fig = Figure(figsize=(5.5 * max(len(panels), 1), 4), layout="constrained")
    axes = fig.subplots(1, max(len(panels), 1), squeeze=False, sharey=True)
    for ax, (table, onset) in zip(axes[0], panels):
        _phase_panel(ax, table, onset, x, line)
    fig.savefig(path, dpi=130)
    return path


def _phase_panel(ax: Any, table: pd.DataFrame, onset: Onset, x: str | None, line: str | None) -> None:
    """One panel of :func:`plot_phase_diagram`."""
    p = onset.parameter
    lines = sorted(table[line].unique(), reverse=True) if line in table else [None]
    for value in lines:
        g = table if value is None else table[table[line] == value]
        g = g.sort_values(x) if x in g else g
        xs = g[x].to_numpy(float) if x in g else np.zeros(len(g))
        y = g[f"{p}_crit"].to_numpy(float)
        err = np.stack([y - g[f"{p}_crit_lo"].to_numpy(float), g[f"{p}_crit_hi"].to_numpy(float) - y])
        label = "" if value is None else f"{line} = {_fmt(value)}"
        bar = ax.errorbar(xs, y, yerr=err, marker="o", capsize=3, label=label)
        above = g["censored"].to_numpy() == "above"
        if above.any():
            none = f"no {' or '.join(onset.outcomes)} up to"
            ax.scatter(xs[above], g[f"{p}_max"].to_numpy(float)[above], marker="^", color=bar[0].get_color(),
                       label=f"{label}: {none}" if label else none)
    ax.set_xlabel(x or "")
    ax.set_ylabel(f"onset {p}")
    ax.set_title(f"{onset.title or 'onset of ' + ' | '.join(onset.outcomes)} (95 % interval)", fontsize=10)
    if any(v is not None for v in lines) or len(ax.get_legend_handles_labels()[0]):
        ax.legend(fontsize=8)


def plot_outcomes(results: pd.DataFrame, path: Path | str, parameter: str, x: str | None = None,
                  y: str | None = None) -> Path:
    """Save a grid of panels (rows ``y``, columns ``x``), each the fraction of tissues per
    outcome against ``parameter`` (stacked bars over the seeds)."""
    from matplotlib.figure import Figure

    df = results[results[parameter].notna()]
    xs = sorted(df[x].unique()) if x in df else [None]
    ys = sorted(df[y].unique(), reverse=True) if y in df else [None]
    levels = np.unique(df[parameter].to_numpy(float))
    names = [o for o in OUTCOME_COLOURS if (df["outcome"] == o).any()]
    names += sorted(set(df["outcome"]) - set(names))
    fig = Figure(figsize=(2.2 * len(xs) + 1, 1.6 * len(ys) + 0.8), layout="constrained")
    axes = fig.subplots(len(ys), len(xs), sharex=True, sharey=True, squeeze=False)
    pos = np.arange(len(levels))
    for r, yv in enumerate(ys):
        for col, xv in enumerate(xs):
            ax = axes[r, col]
            g = df[((df[x] == xv) if xv is not None else True) & ((df[y] == yv) if yv is not None else True)]
            counts = pd.crosstab(g[parameter], g["outcome"]).reindex(index=levels, columns=names, fill_value=0)
            frac = counts.div(counts.sum(axis=1).replace(0, 1), axis=0)
            bottom = np.zeros(len(levels))
            for name in names:
                ax.bar(pos, frac[name].to_numpy(), bottom=bottom, width=0.9, label=name,
                       color=OUTCOME_COLOURS.get(name, "#999999"))
                bottom += frac[name].to_numpy()
            if r == 0 and xv is not None:
                ax.set_title(f"{x} = {_fmt(xv)}", fontsize=9)
            if col == 0:
                ax.set_ylabel(f"{y} = {_fmt(yv)}" if yv is not None else "fraction", fontsize=9)
            ax.set_xticks(pos, [f"{v:g}" for v in levels], fontsize=7)
            ax.set_yticks([0, 0.5, 1])
    fig.supxlabel(parameter, fontsize=9)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside upper center", ncol=max(len(names), 1), fontsize=8)
    path = Path(path)
    fig.savefig(path, dpi=120)
    return path


def _write_csv(table: pd.DataFrame, path: Path, paths: list[Path]) -> None:
    table.to_csv(path, index=False)
    paths.append(path)


def _check_spec(spec: Aggregation, results: pd.DataFrame, strict: bool) -> dict[str, Onset]:
    """The onsets of ``spec`` that ``results`` can fit; a parameter or ``where`` column the
    rows lack is a :class:`ConfigError` (``strict``) or a warning naming what is not written."""
    problems = [f"onset {name!r}: no column {o.parameter!r} (its {name}.csv is not written)"
                for name, o in spec.onsets.items() if o.parameter not in results]
    problems += [f"where: no column {k!r} (no row would be filtered by it)" for k in spec.where if k not in results]
    problems += [f"by: no column {k!r}" for k in spec.by or () if k not in results]
    if problems and len(results):
        if strict:
            raise ConfigError(f"the gathered results ({len(results)} rows, columns {list(results.columns)[:12]}"
                              f") cannot be aggregated as asked: {'; '.join(problems)}")
        for problem in problems:
            log.warning("aggregation: %s", problem)
    return {n: o for n, o in spec.onsets.items() if {o.parameter, "outcome"} <= set(results.columns)}


def aggregate(sweep_dir: Path | str, spec: Aggregation | None = None, plot: bool = True,
              strict: bool = False) -> dict[str, Any]:
    """Gather a sweep and write its tables and figures into ``sweep_dir``.

    ``spec`` defaults to the ``aggregate`` node that ``multirun.yaml`` holds
    (:func:`sweep_spec`). Returns ``{"results", "by", "onsets"`` (name -> table),
    ``"pairs", "jobs", "job_status", "paths"}``.

    Raises:
        ConfigError: with ``strict``, an onset parameter, ``where`` or ``by`` column that
            the gathered rows lack (else a warning).
    """
    root = Path(sweep_dir)
    spec = sweep_spec(root) if spec is None else spec
    by = list(spec.by) if spec.by is not None else swept_parameters(root)
    results = collect(root, by)
    fits = _check_spec(spec, results, strict)
    from .results import write_parquet

    paths = [write_parquet(results, root / SWEEP_RESULTS)]
    status = job_status(root, results, by)
    if len(status):
        _write_csv(status, root / JOB_STATUS, paths)
    onsets: dict[str, pd.DataFrame] = {}
    for name, onset in fits.items():
        onsets[name] = mark_complete(tcrit_table(results, by, onset, spec.where), status, by)
        _write_csv(onsets[name], root / f"{name}.csv", paths)
    if plot and fits and len(results):
        outer = [k for k in by if k in results]
        paths.append(plot_phase_diagram({n: (onsets[n], o) for n, o in fits.items()}, root / PHASE_DIAGRAM,
                                        *(outer + [None, None])[:2]))
        first = next(iter(fits.values())).parameter
        paths.append(plot_outcomes(_where(results, spec.where), root / OUTCOMES, first,
                                   *([k for k in outer if k != first] + [None, None])[:2]))
    jobs = job_summaries(root)
    if len(jobs):
        _write_csv(jobs, root / JOBS, paths)
    pairs = pair_table(results, spec.pairs, by) if spec.pairs is not None and len(results) else pd.DataFrame()
    if len(pairs):
        _write_csv(pairs, root / spec.pairs.file, paths)
    log.info("aggregated %d rows from %s", len(results), root)
    return {"results": results, "by": by, "onsets": onsets, "pairs": pairs, "jobs": jobs, "job_status": status,
            "paths": paths}


def sweep_spec(sweep_dir: Path | str) -> Aggregation:
    """The :class:`Aggregation` of a sweep: the ``aggregate`` node of its ``multirun.yaml``, or
    of a single job's ``.hydra/config.yaml`` (a batched job is a sweep of its own; empty
    without the file or the node)."""
    path = Path(sweep_dir) / "multirun.yaml"
    if not path.is_file():
        path = Path(sweep_dir) / ".hydra" / "config.yaml"  # a single job's own directory
    if not path.is_file():
        return Aggregation()
    from omegaconf import OmegaConf

    node = OmegaConf.select(OmegaConf.load(path), "aggregate")
    return Aggregation.from_mapping(None if node is None else OmegaConf.to_container(node, resolve=True))


try:
    from hydra.experimental.callback import Callback as _Callback
except ImportError:  # pragma: no cover - hydra is a dependency
    _Callback = object


class AggregateCallback(_Callback):
    """Hydra callback: :func:`aggregate` the sweep directory when a multirun ends, as the
    app config's ``aggregate`` node says.

    Hydra calls it only when every job succeeded; run ``python -m torchvertex.sweep <dir>``
    by hand on a partial sweep.
    """

    def on_multirun_end(self, config: Any, **kwargs: Any) -> None:
        """Aggregate ``config.hydra.sweep.dir``."""
        from omegaconf import OmegaConf

        node = OmegaConf.select(config, "aggregate")
        spec = Aggregation.from_mapping(None if node is None else OmegaConf.to_container(node, resolve=True))
        out = aggregate(config.hydra.sweep.dir, spec)
        print(f"aggregated {len(out['results'])} tissues into {Path(config.hydra.sweep.dir) / SWEEP_RESULTS}")
        if len(out["job_status"]):
            print(completeness_report(out["job_status"]))


def _cli_spec(args: argparse.Namespace) -> Aggregation:
    """The sweep's own :class:`Aggregation` with the command's flags over it."""
    spec = sweep_spec(args.sweep_dir)
    if args.by is not None:
        spec = dataclasses.replace(spec, by=tuple(args.by))
    if args.where:
        where = dict(spec.where)
        for item in args.where:
            key, sep, value = item.partition("=")
            if not sep:
                raise SystemExit(f"--where takes COLUMN=VALUE, got {item!r}")
            where[key] = value
        spec = dataclasses.replace(spec, where=where)
    if args.onset:
        onsets = {name: Onset(parameter, tuple(outcomes.split(","))) for name, parameter, outcomes in args.onset}
        spec = dataclasses.replace(spec, onsets=onsets)
    return spec


def _print_jobs(jobs: pd.DataFrame) -> None:
    """One line on the jobs' cost from what their ``job_summary.json`` files hold."""
    parts = []
    if "wall_time" in jobs:
        w = jobs["wall_time"]
        parts.append(f"wall time per job: mean {w.mean():.1f} s, max {w.max():.1f} s, sum {w.sum():.1f} s")
    for col, text in (("tissues", "{:.0f} tissues per job"), ("steps_per_second", "{:.1f} steps/s"),
                      ("tissue_steps_per_second", "{:.0f} tissue-steps/s per job")):
        if col in jobs and jobs[col].notna().any():
            parts.append(text.format(jobs[col].mean()))
    if parts:
        print("; ".join(parts))


def main(argv: Sequence[str] | None = None) -> None:
    """Command line: ``python -m torchvertex.sweep SWEEP_DIR [--by C ...] [--onset NAME PARAM OUTCOME,...]
    [--where COL=VALUE ...] [--no-plot]``."""
    parser = argparse.ArgumentParser(prog="python -m torchvertex.sweep", description=__doc__.split("\n")[0])
    parser.add_argument("sweep_dir", type=Path,
                        help="a Hydra multirun directory (hydra.sweep.dir) or one batched job's run directory")
    parser.add_argument("--by", nargs="*", default=None,
                        help="outer parameters (default: the sweep's aggregate node, else its swept parameters)")
    parser.add_argument("--onset", nargs=3, action="append", metavar=("NAME", "PARAMETER", "OUTCOMES"),
                        help="fit the onset of OUTCOMES (comma-separated) against PARAMETER into NAME.csv "
                             "(replaces the sweep's own onsets; repeatable)")
    parser.add_argument("--where", nargs="*", default=None, help="COLUMN=VALUE: the rows the fits count")
    parser.add_argument("--no-plot", action="store_true", help="skip the figures")
    args = parser.parse_args(argv)
    try:
        out = aggregate(args.sweep_dir, _cli_spec(args), plot=not args.no_plot, strict=True)
    except (FileNotFoundError, ConfigError) as exc:
        raise SystemExit(f"error: {exc}") from exc
    print(f"{len(out['results'])} tissues from {out['results']['job'].nunique() if len(out['results']) else 0} jobs"
          f"; outer parameters: {', '.join(out['by']) or 'none'}")
    if len(out["job_status"]):
        print(completeness_report(out["job_status"]))
    if len(out["jobs"]):
        _print_jobs(out["jobs"])
    for table in out["onsets"].values():
        with pd.option_context("display.width", 180, "display.max_columns", 24):
            print(table.to_string(index=False))
    for p in out["paths"]:
        print(f"wrote {p}")


__all__ = ["STATUSES", "Aggregation", "AggregateCallback", "Onset", "Pairs", "aggregate", "collect",
           "completeness_report", "expected_jobs", "inspect_job", "job_status", "job_summaries", "job_values",
           "logistic_posterior", "mark_complete", "pair_table", "plot_outcomes", "plot_phase_diagram",
           "swept_parameters", "sweep_spec", "tcrit_table"]


if __name__ == "__main__":
    main()
