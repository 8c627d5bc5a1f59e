"""Ensemble statistics of simulation outcomes, on pandas tables (docs/physics.md §3, §7).

The inputs are the tables a run writes (the Hydra app's ``results.parquet``,
``timeseries.parquet`` and ``events.parquet``, or a study's own DataFrames):

* **results**: one row per tissue. Key columns identify the tissue (default ``tissue``;
  for a gathered sweep e.g. ``("job", "tissue")``), parameter columns say which
  parameter point it belongs to, and the outputs are ``seed``, ``outcome`` (a status
  name such as ``equilibrated``, ``pinched``, ``max_time``), ``t_end``, ``energy``,
  ``height`` and ``n_t1``.
* **timeseries**: ``key…, t, energy, force_norm, height, n_t1``.
* **events**: one row per topology change: ``key…, time, edge`` and optionally an
  attempt number (``attempt``) and the cells that lost and gained contact.

Every function takes the grouping columns ``by`` (the parameter point; ``()`` is one
group over everything, ``None`` infers them with :func:`parameter_columns`) and the tissue
key ``key``. Events and time series carry no parameters; they are joined to the results
on ``key``.

Intervals:

* binomial proportions by Wilson's score interval (:func:`wilson_interval`) or the exact
  Clopper–Pearson interval (:func:`clopper_pearson_interval`), both scipy's
  ``binomtest(...).proportion_ci``;
* means, medians and other statistics of a sample by the percentile bootstrap
  (:func:`bootstrap_interval`, ``scipy.stats.bootstrap``) with an explicit
  :class:`numpy.random.Generator`, so a table is reproducible from its seed. Groups are
  processed in sorted order and draw from one generator in turn;
* right-censored times by the Kaplan–Meier estimate (:func:`kaplan_meier`,
  ``scipy.stats.ecdf`` on ``CensoredData``).

Figures are :class:`matplotlib.figure.Figure` objects made without pyplot (no display,
no global state); ``savefig`` renders them with Agg.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from scipy import stats as sps

from .errors import ConfigError, FileFormatError
from .results import STANDARD_COLUMNS, TABLE_FILES, read_table, write_csv, write_figure, write_text

#: Columns that identify a tissue (or its job), never a parameter point.
IDENTIFIERS = ("job", "tissue", "seed")
#: The outputs the runner adds to every results row, and its clock.
RUNNER_OUTPUTS = (*STANDARD_COLUMNS, "wall_time")
#: Outcome names in display order (others are appended alphabetically).
OUTCOME_ORDER = ("equilibrated", "pinched", "closed_flat", "collapsed", "max_time", "max_steps", "stalled", "failed",
                 "running")

RNGLike = int | np.random.Generator | None
Statistic = Callable[..., np.ndarray]


# ------------------------------------------------------------------ helpers
def _columns(by: str | Sequence[str] | None) -> list[str]:
    if by is None:
        return []
    return [by] if isinstance(by, str) else list(by)


def _require(df: pd.DataFrame, cols: Sequence[str], table: str) -> None:
    missing = [c for c in cols if c not in df.columns]
    if missing:
        raise ConfigError(f"{table} table lacks column(s) {missing}; it has {list(df.columns)}")


def _generator(rng: RNGLike) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None:
        raise ConfigError("pass a seed or a numpy Generator: bootstrap intervals must be reproducible")
    return np.random.default_rng(rng)


def parameter_columns(results: pd.DataFrame, exclude: Sequence[str] = (), settings: Sequence[str] = ()
                      ) -> list[str]:
    """Columns of ``results`` that describe the parameter point, in table order.

    The runner writes each row as the study's ensemble table (parameters and metadata),
    then its outputs (:data:`RUNNER_OUTPUTS`, from ``outcome`` on), then the study's own
    measures. The parameters are the ensemble-table columns (all columns but the runner's
    outputs when the table has no ``outcome``), less the :data:`IDENTIFIERS`, ``exclude``,
    and any column that names each tissue of a job alone (a replica number) unless it is
    one of the job's ``settings`` (the names of its config, e.g. a swept ``T`` with one seed).
    """
    cols = list(results.columns)
    head = cols[:cols.index("outcome")] if "outcome" in cols else [c for c in cols if c not in RUNNER_OUTPUTS]
    skip = set(IDENTIFIERS) | set(exclude)
    out = []
    for c in head:
        if c in skip:
            continue
        per_job = results.groupby("job")[c] if "job" in results else None
        distinct = per_job.nunique().min() if per_job is not None else results[c].nunique()
        rows = per_job.size().min() if per_job is not None else len(results)
        if c in settings or rows < 2 or distinct < rows:
            out.append(c)
    return out


def _by(results: pd.DataFrame, by: str | Sequence[str] | None, key: Sequence[str] = ()) -> list[str]:
    cols = parameter_columns(results, exclude=key) if by is None else _columns(by)
    _require(results, cols, "results")
    return cols


def _grouped(df: pd.DataFrame, by: list[str]):
    """``(values, sub-frame)`` per group in sorted order; one group when ``by`` is empty."""
    if not by:
        yield (), df
        return
    for values, sub in df.groupby(by, sort=True, dropna=False):
        yield (values if isinstance(values, tuple) else (values,)), sub


def _join_params(table: pd.DataFrame, results: pd.DataFrame | None, by: list[str], key: list[str],
                 name: str) -> pd.DataFrame:
    """``table`` with the parameter columns ``by`` of its tissue (from ``results``) attached."""
    _require(table, key, name)
    need = [c for c in by if c not in table.columns]
    if not need:
        return table
    if results is None:
        raise ConfigError(f"grouping by {need} needs the results table to join on {key}")
    _require(results, key + need, "results")
    params = results[key + need].drop_duplicates(subset=key)
    return table.merge(params, on=key, how="left", validate="many_to_one")


# ------------------------------------------------------------ proportions
def _proportion_ci(k: np.ndarray | int, n: np.ndarray | int, confidence: float, method: str, name: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.stats.binomtest(k, n).proportion_ci(confidence, method)`` elementwise over the
    broadcast ``k`` and ``n``; NaN where ``n == 0``, exact 0 / 1 bounds at ``k = 0`` / ``k = n``."""
    k = np.asarray(k, dtype=float)
    n = np.asarray(n, dtype=float)
    if np.any(k < 0) or np.any(k > n) or np.any(k != np.round(k)) or np.any(n != np.round(n)):
        raise ConfigError(f"{name} needs whole numbers 0 <= k <= n")
    k, n = np.broadcast_arrays(k, n)
    lo, hi = np.full(k.shape, np.nan), np.full(k.shape, np.nan)
    for i in np.ndindex(k.shape):
        if n[i] == 0:
            continue
        ci = sps.binomtest(int(k[i]), int(n[i])).proportion_ci(confidence_level=confidence, method=method)
        lo[i] = 0.0 if k[i] == 0 else min(max(ci.low, 0.0), 1.0)
        hi[i] = 1.0 if k[i] == n[i] else min(max(ci.high, 0.0), 1.0)
    return lo, hi


def wilson_interval(k: np.ndarray | int, n: np.ndarray | int, confidence: float = 0.95
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Wilson score interval of a binomial proportion ``k / n`` (Wilson 1927), by scipy's
    ``binomtest(k, n).proportion_ci(method="wilson")``.

    Returns ``(lower, upper)`` arrays of the broadcast shape of ``k`` and ``n``; NaN where
    ``n == 0``.
    """
    return _proportion_ci(k, n, confidence, "wilson", "wilson_interval")


def clopper_pearson_interval(k: np.ndarray | int, n: np.ndarray | int, confidence: float = 0.95
                             ) -> tuple[np.ndarray, np.ndarray]:
    """Exact (Clopper–Pearson) interval of a binomial proportion ``k / n``, by scipy's
    ``binomtest(k, n).proportion_ci(method="exact")``: ``Beta⁻¹(α/2; k, n−k+1)`` to
    ``Beta⁻¹(1−α/2; k+1, n−k)``, ``α = 1 − confidence``. NaN where ``n == 0``.
    """
    return _proportion_ci(k, n, confidence, "exact", "clopper_pearson_interval")


_INTERVALS = {"wilson": wilson_interval, "clopper_pearson": clopper_pearson_interval}


def binomial_interval(k: np.ndarray | int, n: np.ndarray | int, confidence: float = 0.95,
                      method: str = "wilson") -> tuple[np.ndarray, np.ndarray]:
    """Interval of a proportion by ``method`` (``"wilson"`` or ``"clopper_pearson"``)."""
    if method not in _INTERVALS:
        raise ConfigError(f"unknown interval method {method!r}; choose one of {sorted(_INTERVALS)}")
    return _INTERVALS[method](k, n, confidence)


# --------------------------------------------------------------- bootstrap
def bootstrap_interval(sample: Sequence[float] | np.ndarray, statistic: Statistic = np.mean,
                       n_resamples: int = 2000, confidence: float = 0.95, rng: RNGLike = 0
                       ) -> tuple[float, float, float]:
    """Percentile-bootstrap interval of ``statistic`` of a 1D sample, by
    ``scipy.stats.bootstrap(method="percentile")``.

    scipy draws the resamples as one index array ``rng.integers(0, n, size=(n_resamples, n))``,
    evaluates ``statistic(resamples, axis=-1)`` and takes the ``(1 ∓ confidence)/2``
    quantiles (linear interpolation).

    Args:
        sample: finite values (NaNs are dropped).
        statistic: a numpy reduction accepting ``axis`` (``np.mean``, ``np.median``, ...).
        rng: a seed or a :class:`numpy.random.Generator` (advanced in place).
    Returns:
        ``(estimate, lower, upper)``: the statistic of the sample and the interval; all NaN
        for an empty sample, the value itself for a sample of one.
    """
    x = np.asarray(sample, dtype=float).ravel()
    x = x[~np.isnan(x)]
    if n_resamples < 1:
        raise ConfigError(f"n_resamples must be >= 1, got {n_resamples}")
    if not 0 < confidence < 1:
        raise ConfigError(f"confidence must lie in (0, 1), got {confidence}")
    gen = _generator(rng)
    if x.size == 0:
        return np.nan, np.nan, np.nan
    estimate = float(statistic(x))
    if x.size == 1:  # scipy needs two observations; every resample is the sample itself
        return estimate, estimate, estimate
    res = sps.bootstrap((x,), statistic, n_resamples=n_resamples, confidence_level=confidence,
                        method="percentile", vectorized=True, axis=-1, rng=gen)
    return estimate, float(res.confidence_interval.low), float(res.confidence_interval.high)


# ----------------------------------------------------------------- outcomes
def outcome_fractions(results: pd.DataFrame, by: str | Sequence[str] | None = None, outcome: str = "outcome",
                      outcomes: Sequence[str] | None = None, confidence: float = 0.95,
                      method: str = "wilson") -> pd.DataFrame:
    """Fraction of tissues with each outcome, per parameter point, with intervals.

    Args:
        results: one row per tissue.
        by: grouping (parameter) columns.
        outcome: the outcome column.
        outcomes: outcomes to report (default: every outcome seen in the table); each group
            gets a row for each, zero counts included.
        method: ``"wilson"`` or ``"clopper_pearson"``.
    Returns:
        Columns ``by…, outcome, count, n, fraction, lower, upper``.
    """
    cols = _by(results, by)
    _require(results, [outcome], "results")
    seen = set(results[outcome].dropna().astype(str))
    names = list(outcomes) if outcomes is not None else (
        [o for o in OUTCOME_ORDER if o in seen] + sorted(seen - set(OUTCOME_ORDER)))
    rows = []
    for values, sub in _grouped(results, cols):
        counts = sub[outcome].astype(str).value_counts()
        for name in names:
            rows.append((*values, name, int(counts.get(name, 0)), len(sub)))
    table = pd.DataFrame(rows, columns=[*cols, outcome, "count", "n"])
    lo, hi = binomial_interval(table["count"].to_numpy(), table["n"].to_numpy(), confidence, method)
    table["fraction"] = table["count"] / table["n"].where(table["n"] > 0)
    table["lower"], table["upper"] = lo, hi
    return table


def outcome_table(fractions: pd.DataFrame, outcome: str = "outcome", digits: int = 2) -> pd.DataFrame:
    """A wide, readable view of :func:`outcome_fractions`: one row per parameter point, a
    column ``n`` and one column per outcome holding ``"k/n = f [lower, upper]"``."""
    fixed = [c for c in fractions.columns if c not in {outcome, "count", "n", "fraction", "lower", "upper"}]
    cell = fractions.apply(lambda r: f"{r['count']}/{r['n']} = {r['fraction']:.{digits}f} "
                                     f"[{r['lower']:.{digits}f}, {r['upper']:.{digits}f}]", axis=1)
    wide = fractions.assign(_cell=cell)
    names = list(dict.fromkeys(fractions[outcome]))
    if fixed:
        table = wide.pivot_table(index=fixed, columns=outcome, values="_cell", aggfunc="first", sort=True)
        n = wide.groupby(fixed, sort=True)["n"].first()
        table = table.reindex(columns=names)
        table.insert(0, "n", n)
        table.columns.name = None
        return table.reset_index()
    row = {"n": int(fractions["n"].iloc[0]) if len(fractions) else 0}
    row.update(dict(zip(wide[outcome], wide["_cell"], strict=True)))
    return pd.DataFrame([row])


# --------------------------------------------------------------- T1 counts
def count_distribution(results: pd.DataFrame, by: str | Sequence[str] | None = None, count: str = "n_t1"
                       ) -> pd.DataFrame:
    """Histogram of an integer count per tissue (default the number of T1s).

    Returns columns ``by…, <count>, tissues, fraction`` with every value from 0 to the
    group's maximum (zero rows included).
    """
    cols = _by(results, by)
    _require(results, [count], "results")
    rows = []
    for values, sub in _grouped(results, cols):
        c = sub[count].dropna().astype(int).to_numpy()
        hist = np.bincount(c, minlength=1) if c.size else np.zeros(1, dtype=int)
        for v, m in enumerate(hist):
            rows.append((*values, v, int(m), m / max(c.size, 1)))
    return pd.DataFrame(rows, columns=[*cols, count, "tissues", "fraction"])


def count_summary(results: pd.DataFrame, by: str | Sequence[str] | None = None, count: str = "n_t1",
                  confidence: float = 0.95, n_resamples: int = 2000, rng: RNGLike = 0) -> pd.DataFrame:
    """Per parameter point: mean count with a bootstrap interval, median, range, and the
    fraction of tissues with at least one (Wilson interval).

    Returns columns ``by…, n, mean, mean_lower, mean_upper, median, min, max, any,
    any_fraction, any_lower, any_upper``.
    """
    cols = _by(results, by)
    _require(results, [count], "results")
    gen = _generator(rng)
    rows = []
    for values, sub in _grouped(results, cols):
        c = sub[count].dropna().to_numpy(dtype=float)
        mean, lo, hi = bootstrap_interval(c, np.mean, n_resamples, confidence, gen)
        k = int((c > 0).sum())
        alo, ahi = wilson_interval(k, c.size, confidence)
        rows.append((*values, c.size, mean, lo, hi, np.median(c) if c.size else np.nan,
                     c.min() if c.size else np.nan, c.max() if c.size else np.nan, k,
                     k / c.size if c.size else np.nan, float(alo), float(ahi)))
    return pd.DataFrame(rows, columns=[*cols, "n", "mean", "mean_lower", "mean_upper", "median", "min", "max",
                                       "any", "any_fraction", "any_lower", "any_upper"])


# ----------------------------------------------------------------- junctions
def junction_attempts(events: pd.DataFrame, key: Sequence[str] = ("tissue",), junction: str = "edge",
                      attempt: str | None = "attempt", time: str = "time") -> pd.DataFrame:
    """Attempts per junction: one row per ``(key…, junction)`` that had a topology change.

    A junction is an edge id (ids are permanent, so the same edge flipping back and
    forth is one junction). Its number of attempts is the largest value of the ``attempt``
    column when the log has one, else the number of its events.

    Returns columns ``key…, junction, attempts, events, first_time, last_time``.
    """
    key = _columns(key)
    _require(events, [*key, junction, time], "events")
    grouped = events.groupby([*key, junction], sort=True)
    table = grouped[time].agg(events="size", first_time="min", last_time="max").reset_index()
    if attempt is not None and attempt in events.columns:
        table.insert(len(key) + 1, "attempts", grouped[attempt].max().to_numpy().astype(int))
    else:
        table.insert(len(key) + 1, "attempts", table["events"].astype(int))
    return table


def attempts_distribution(events: pd.DataFrame, results: pd.DataFrame | None = None,
                          by: str | Sequence[str] | None = None, key: Sequence[str] = ("tissue",),
                          junction: str = "edge", attempt: str | None = "attempt", zeros: bool = True
                          ) -> pd.DataFrame:
    """Histogram of attempts per junction per parameter point.

    Returns columns ``by…, attempts, junctions, fraction`` (from 1 to the group's maximum;
    with ``zeros=False`` only the attempt numbers that occur). Parameter points whose
    tissues had no events do not appear.
    """
    key = _columns(key)
    cols = [] if by is None and results is None else (_by(results, by, key) if results is not None else _columns(by))
    table = _join_params(junction_attempts(events, key, junction, attempt), results, cols, key, "events")
    rows = []
    for values, sub in _grouped(table, cols):
        hist = np.bincount(sub["attempts"].to_numpy(dtype=int))
        for v in range(1, hist.size):
            if zeros or hist[v]:
                rows.append((*values, v, int(hist[v]), hist[v] / len(sub)))
    return pd.DataFrame(rows, columns=[*cols, "attempts", "junctions", "fraction"])


# ------------------------------------------------------------ event times
def first_event_times(results: pd.DataFrame, events: pd.DataFrame, key: Sequence[str] = ("tissue",),
                      time: str = "time", t_end: str = "t_end") -> pd.DataFrame:
    """Time of each tissue's first event, or its censoring time when it had none.

    Returns ``results`` with columns ``first_time`` (NaN when no event), ``had_event`` and
    ``observed_time`` (first event time, else ``t_end``: right-censored).
    """
    key = _columns(key)
    _require(results, [*key, t_end], "results")
    _require(events, [*key, time], "events")
    first = events.groupby(key, sort=True)[time].min().rename("first_time").reset_index()
    out = results.merge(first, on=key, how="left", validate="one_to_one")
    out["had_event"] = out["first_time"].notna()
    out["observed_time"] = out["first_time"].fillna(out[t_end])
    return out


def kaplan_meier(time: Sequence[float] | np.ndarray, observed: Sequence[bool] | np.ndarray) -> pd.DataFrame:
    """Kaplan–Meier estimate of the survival ``S(t) = P(T > t)`` from right-censored times,
    by ``scipy.stats.ecdf`` on :class:`scipy.stats.CensoredData`.

    ``time`` is each tissue's event time, or its censoring time (e.g. ``t_end`` of a run
    that never pinched) where ``observed`` is false. At a time with both, events count
    before censorings. Returns one row per distinct event time: ``time, at_risk, events,
    survival`` (``S`` just after that time).
    """
    t = np.asarray(time, dtype=float)
    d = np.asarray(observed, dtype=bool)
    if t.shape != d.shape:
        raise ConfigError(f"time and observed differ in shape: {t.shape} vs {d.shape}")
    keep = ~np.isnan(t)
    t, d = t[keep], d[keep]
    grid = np.unique(t[d])
    at_risk = (t[None, :] >= grid[:, None]).sum(1)
    events = ((t[None, :] == grid[:, None]) & d[None, :]).sum(1)
    if grid.size:
        survival = sps.ecdf(sps.CensoredData(uncensored=t[d], right=t[~d])).sf.evaluate(grid)
    else:
        survival = np.zeros(0)
    return pd.DataFrame({"time": grid, "at_risk": at_risk.astype(int), "events": events.astype(int),
                         "survival": survival})


def kaplan_meier_median(time: Sequence[float] | np.ndarray, observed: Sequence[bool] | np.ndarray) -> float:
    """The first time at which the Kaplan–Meier survival falls to 0.5 or below (NaN when it
    never does: fewer than half the tissues had the event before they were censored)."""
    km = kaplan_meier(time, observed)
    hit = km.loc[km["survival"] <= 0.5 + 1e-12, "time"]
    return float(hit.iloc[0]) if len(hit) else np.nan


def _time_summary(df: pd.DataFrame, cols: list[str], time_col: str, hit_col: str, censor_col: str,
                  confidence: float, n_resamples: int, gen: np.random.Generator) -> pd.DataFrame:
    rows = []
    for values, sub in _grouped(df, cols):
        times = sub.loc[sub[hit_col], time_col].to_numpy(dtype=float)
        mean, mlo, mhi = bootstrap_interval(times, np.mean, n_resamples, confidence, gen)
        med, dlo, dhi = bootstrap_interval(times, np.median, n_resamples, confidence, gen)
        k, n = times.size, len(sub)
        flo, fhi = wilson_interval(k, n, confidence)
        km = kaplan_meier_median(sub[censor_col].to_numpy(dtype=float), sub[hit_col].to_numpy(dtype=bool))
        rows.append((*values, n, k, k / n if n else np.nan, float(flo), float(fhi), mean, mlo, mhi, med, dlo, dhi,
                     km))
    return pd.DataFrame(rows, columns=[*cols, "n", "events", "fraction", "fraction_lower", "fraction_upper",
                                       "mean", "mean_lower", "mean_upper", "median", "median_lower",
                                       "median_upper", "km_median"])


def time_to_first_t1(results: pd.DataFrame, events: pd.DataFrame, by: str | Sequence[str] | None = None,
                     key: Sequence[str] = ("tissue",), time: str = "time", t_end: str = "t_end",
                     confidence: float = 0.95, n_resamples: int = 2000, rng: RNGLike = 0) -> pd.DataFrame:
    """Time to the first T1 per parameter point, with bootstrap intervals.

    Mean and median are over the tissues that had a T1 (``events`` of them); tissues
    without one are right-censored at ``t_end`` and counted in ``n`` only, so read the
    times together with ``fraction`` (Wilson interval). ``km_median`` is the
    Kaplan–Meier median over all tissues, censored ones included (:func:`kaplan_meier`).

    Returns columns ``by…, n, events, fraction, fraction_lower, fraction_upper, mean,
    mean_lower, mean_upper, median, median_lower, median_upper, km_median``.
    """
    key = _columns(key)
    cols = _by(results, by, key)
    df = first_event_times(results, events, key, time, t_end)
    return _time_summary(df, cols, "first_time", "had_event", "observed_time", confidence, n_resamples,
                         _generator(rng))


def time_to_outcome(results: pd.DataFrame, by: str | Sequence[str] | None = None, outcome_value: str = "pinched",
                    outcome: str = "outcome", t_end: str = "t_end", confidence: float = 0.95,
                    n_resamples: int = 2000, rng: RNGLike = 0) -> pd.DataFrame:
    """Time to an outcome (default pinch-off: ``t_end`` of the tissues whose outcome is
    ``pinched``), per parameter point, with the same columns as :func:`time_to_first_t1`."""
    cols = _by(results, by)
    _require(results, [outcome, t_end], "results")
    df = results.assign(_hit=results[outcome].astype(str) == outcome_value)
    return _time_summary(df, cols, t_end, "_hit", t_end, confidence, n_resamples, _generator(rng))


# -------------------------------------------------------- aligned profiles
def align_profiles(timeseries: pd.DataFrame, events: pd.DataFrame, key: Sequence[str] = ("tissue",),
                   value: str = "energy", event_index: int = 0, window: tuple[float, float] | None = None,
                   n_points: int = 201, t: str = "t", time: str = "time", relative: bool = True) -> pd.DataFrame:
    """Time series of each tissue shifted onto its ``event_index``-th event (0: first T1).

    ``tau = t − t_event``; each tissue's ``value`` is interpolated linearly onto a common
    grid of ``n_points`` values of ``tau`` over ``window`` (default: the widest span any
    tissue covers) and is NaN outside the span its own series covers. With ``relative``
    the value at the event (interpolated) is subtracted, so profiles meet at (0, 0).
    Tissues with fewer events are left out.

    Returns a long table ``key…, tau, <value>, event_time``.
    """
    key = _columns(key)
    _require(timeseries, [*key, t, value], "timeseries")
    _require(events, [*key, time], "events")
    if event_index < 0:
        raise ConfigError(f"event_index must be >= 0, got {event_index}")
    ev = events.sort_values([*key, time], kind="stable")
    ev = ev[ev.groupby(key, sort=False).cumcount() == event_index]
    ev_times = {tuple(r[:-1]): r[-1] for r in ev[[*key, time]].itertuples(index=False)}
    series = []
    for k, sub in timeseries.groupby(key, sort=True):
        k = k if isinstance(k, tuple) else (k,)
        if k in ev_times:
            s = sub.sort_values(t)
            series.append((k, s[t].to_numpy(float) - ev_times[k], s[value].to_numpy(float), ev_times[k]))
    if window is None:
        if not series:
            window = (0.0, 0.0)
        else:
            window = (min(s[1][0] for s in series), max(s[1][-1] for s in series))
    grid = np.linspace(window[0], window[1], n_points)
    frames = []
    for k, tau, y, te in series:
        vals = np.interp(grid, tau, y, left=np.nan, right=np.nan)
        if relative:
            vals = vals - np.interp(0.0, tau, y)
        frame = pd.DataFrame({"tau": grid, value: vals, "event_time": te})
        for name, v in zip(key, k, strict=True):
            frame.insert(key.index(name), name, v)
        frames.append(frame)
    if not frames:
        return pd.DataFrame(columns=[*key, "tau", value, "event_time"])
    return pd.concat(frames, ignore_index=True)


def profile_summary(aligned: pd.DataFrame, results: pd.DataFrame | None = None,
                    by: str | Sequence[str] | None = None, key: Sequence[str] = ("tissue",),
                    value: str = "energy", quantiles: tuple[float, float] = (0.1, 0.9)) -> pd.DataFrame:
    """Mean, median and a quantile band of aligned profiles per parameter point and ``tau``.

    Returns columns ``by…, tau, n, mean, median, lower, upper`` (``lower``/``upper`` the
    ``quantiles`` across tissues).
    """
    key = _columns(key)
    cols = [] if by is None and results is None else (_by(results, by, key) if results is not None else _columns(by))
    df = _join_params(aligned, results, cols, key, "aligned")
    df = df.dropna(subset=[value]).astype({value: "float64"})  # no profile at all: an empty float column
    g = df.groupby([*cols, "tau"], sort=True)[value]
    out = g.agg(n="count", mean="mean", median="median").reset_index()
    out["lower"] = g.quantile(quantiles[0]).to_numpy()
    out["upper"] = g.quantile(quantiles[1]).to_numpy()
    return out


# ----------------------------------------------------------------- figures
def _axes(ax: Axes | None, figsize: tuple[float, float] = (6, 4)) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.figure, ax
    fig = Figure(figsize=figsize, layout="constrained")
    return fig, fig.add_subplot()


def _label(values: tuple, cols: list[str]) -> str:
    return ", ".join(f"{c}={v:g}" if isinstance(v, (int, float, np.number)) else f"{c}={v}"
                     for c, v in zip(cols, values, strict=True)) or "all"


def plot_outcome_fractions(table: pd.DataFrame, x: str | None = None, outcome: str = "outcome",
                           ax: Axes | None = None) -> Figure:
    """Outcome fractions with their intervals: against a parameter ``x`` (one line per
    outcome and per value of the other grouping columns), or as grouped bars."""
    fig, ax = _axes(ax)
    fixed = [c for c in table.columns if c not in {outcome, "count", "n", "fraction", "lower", "upper", x}]
    if x is not None:
        for values, sub in _grouped(table, [*fixed, outcome]):
            sub = sub.sort_values(x)
            err = np.vstack([sub["fraction"] - sub["lower"], sub["upper"] - sub["fraction"]])
            ax.errorbar(sub[x], sub["fraction"], yerr=err, marker="o", capsize=3, label=_label(values, [*fixed,
                                                                                                         outcome]))
        ax.set_xlabel(x)
    else:
        groups = list(_grouped(table, fixed))
        names = list(dict.fromkeys(table[outcome]))
        width = 0.8 / max(len(names), 1)
        for j, name in enumerate(names):
            f = [sub.loc[sub[outcome] == name, ["fraction", "lower", "upper"]].to_numpy()[0] for _, sub in groups]
            f = np.asarray(f, dtype=float).reshape(-1, 3)
            pos = np.arange(len(groups)) + (j - (len(names) - 1) / 2) * width
            ax.bar(pos, f[:, 0], width, yerr=np.vstack([f[:, 0] - f[:, 1], f[:, 2] - f[:, 0]]), capsize=3,
                   label=name)
        ax.set_xticks(np.arange(len(groups)), [_label(v, fixed) for v, _ in groups], rotation=30, ha="right")
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel("fraction of tissues")
    ax.legend(fontsize="small")
    return fig


def plot_count_distribution(table: pd.DataFrame, count: str = "n_t1", ax: Axes | None = None,
                            title: str | None = None) -> Figure:
    """Histogram(s) from :func:`count_distribution` or :func:`attempts_distribution`."""
    fig, ax = _axes(ax)
    fixed = [c for c in table.columns if c not in {count, "tissues", "junctions", "fraction"}]
    groups = list(_grouped(table, fixed))
    width = 0.8 / max(len(groups), 1)
    for j, (values, sub) in enumerate(groups):
        ax.bar(sub[count] + (j - (len(groups) - 1) / 2) * width, sub["fraction"], width, label=_label(values, fixed))
    ax.set_xlabel(count)
    ax.set_ylabel("fraction of junctions" if "junctions" in table.columns else "fraction of tissues")
    if title:
        ax.set_title(title, fontsize="medium")
    if len(groups) > 1:
        ax.legend(fontsize="small")
    return fig


def plot_time_to_event(table: pd.DataFrame, x: str, stat: str = "median", ax: Axes | None = None,
                       ylabel: str = "time") -> Figure:
    """``stat`` (``mean`` or ``median``) of a time-to-event table against parameter ``x``."""
    fig, ax = _axes(ax)
    skip = {"n", "events", "fraction", "fraction_lower", "fraction_upper", "mean", "mean_lower", "mean_upper",
            "median", "median_lower", "median_upper", "km_median", x}
    fixed = [c for c in table.columns if c not in skip]
    for values, sub in _grouped(table, fixed):
        sub = sub.sort_values(x)
        err = np.vstack([sub[stat] - sub[f"{stat}_lower"], sub[f"{stat}_upper"] - sub[stat]])
        ax.errorbar(sub[x], sub[stat], yerr=err, marker="o", capsize=3, label=_label(values, fixed))
    ax.set_xlabel(x)
    ax.set_ylabel(f"{ylabel} ({stat})")
    if fixed:
        ax.legend(fontsize="small")
    return fig


def plot_aligned_profiles(aligned: pd.DataFrame, summary: pd.DataFrame | None = None,
                          key: Sequence[str] = ("tissue",), value: str = "energy",
                          ax: Axes | None = None) -> Figure:
    """Aligned profiles, one thin line per tissue, with the summary's median and band."""
    fig, ax = _axes(ax)
    for _, sub in aligned.groupby(_columns(key), sort=True):
        ax.plot(sub["tau"], sub[value], color="0.6", lw=0.7)
    if summary is not None and len(summary):
        fixed = [c for c in summary.columns if c not in {"tau", "n", "mean", "median", "lower", "upper"}]
        for values, sub in _grouped(summary, fixed):
            line, = ax.plot(sub["tau"], sub["median"], lw=2, label=_label(values, fixed))
            ax.fill_between(sub["tau"], sub["lower"], sub["upper"], color=line.get_color(), alpha=0.2)
        ax.legend(fontsize="small")
    ax.axvline(0, color="k", lw=0.8, ls=":")
    ax.set_title("profiles aligned on the first T1 (median and 10–90 % band)", fontsize="medium")
    ax.set_xlabel("time from event")
    ax.set_ylabel(f"{value} − {value} at event")
    return fig


# ------------------------------------------------------------------ report
def ensemble_report(results: pd.DataFrame, events: pd.DataFrame | None = None,
                    timeseries: pd.DataFrame | None = None, by: str | Sequence[str] | None = None,
                    key: Sequence[str] = ("tissue",), x: str | None = None, out_dir: str | Path | None = None,
                    confidence: float = 0.95, method: str = "wilson", n_resamples: int = 2000,
                    rng: RNGLike = 0, kind: str = "kind") -> dict[str, pd.DataFrame | Figure]:
    """All the tables and figures of this module for one ensemble.

    Tables: ``outcomes`` (and its wide view ``outcomes_wide``), ``t1_counts``,
    ``t1_summary``, ``pinch_time``; with ``events`` also ``attempts`` and ``first_t1``;
    with ``timeseries`` too ``aligned`` and ``aligned_summary`` (energy on the first T1).
    When the event log has a ``kind`` column (the topology pass's ``t1`` / ``kept`` /
    ``merge``), attempts per junction count every event, and the first-T1 times and the
    alignment use the ``t1`` rows only. Figures (``fig_…``): outcome fractions (against
    ``x`` when given), T1-count histogram, attempts histogram, aligned profiles. With
    ``out_dir``, tables are written as ``<name>.csv`` and ``<name>.txt`` (aligned text
    columns) and figures as ``<name>.png``.
    """
    key = _columns(key)
    cols = _by(results, by, key)
    if x is not None and x not in cols:
        raise ConfigError(f"x = {x!r} is not one of the grouping columns {cols} (the outcome figure's x axis "
                          "must be one); add it to by or leave x out")
    gen = _generator(rng)
    out: dict[str, pd.DataFrame | Figure] = {}
    out["outcomes"] = outcome_fractions(results, cols, confidence=confidence, method=method)
    out["outcomes_wide"] = outcome_table(out["outcomes"])
    out["fig_outcomes"] = plot_outcome_fractions(out["outcomes"], x=x)
    if "n_t1" in results.columns:
        out["t1_counts"] = count_distribution(results, cols)
        out["t1_summary"] = count_summary(results, cols, confidence=confidence, n_resamples=n_resamples, rng=gen)
        out["fig_t1_counts"] = plot_count_distribution(out["t1_counts"], title="number of T1s per tissue")
    if "t_end" in results.columns:
        out["pinch_time"] = time_to_outcome(results, cols, confidence=confidence, n_resamples=n_resamples, rng=gen)
    if events is not None:
        t1 = events[events[kind].astype(str) == "t1"] if kind in events.columns else events
        out["attempts"] = attempts_distribution(events, results, cols, key, zeros=False)
        out["fig_attempts"] = plot_count_distribution(out["attempts"], count="attempts",
                                                      title="topology attempts per junction (edge)")
        if "t_end" in results.columns:
            out["first_t1"] = time_to_first_t1(results, t1, cols, key, confidence=confidence,
                                               n_resamples=n_resamples, rng=gen)
        if timeseries is not None:
            out["aligned"] = align_profiles(timeseries, t1, key)
            out["aligned_summary"] = profile_summary(out["aligned"], results, cols, key)
            out["fig_aligned"] = plot_aligned_profiles(out["aligned"], out["aligned_summary"], key)
    if out_dir is not None:
        write_outputs(out, out_dir)
    return out


def load_tables(path: str | Path) -> tuple[dict[str, pd.DataFrame | None], list[str]]:
    """The ``results``, ``events`` and ``timeseries`` tables of a job or of a whole sweep.

    ``path`` is a job directory (it holds ``results.parquet``): the tables are read as
    they are and the tissue key is ``["tissue"]``. Otherwise every job directory below
    ``path`` is read (:func:`torchvertex.sweep.collect`, strict: a ``job`` column, the
    directory relative to ``path``, and the swept parameters), and the key is
    ``["job", "tissue"]``. Every table is checked for its schema and its job's identity
    (:func:`torchvertex.results.read_table`). An absent events or time-series file gives
    None, but only where no job has one: a sweep whose jobs hold it only in part would
    count the others' tissues as without events.

    Returns ``(tables, key)``.
    Raises:
        FileNotFoundError: no ``results.parquet`` at or below ``path``.
        FileFormatError: a table is unreadable, not the table its name says, of another
            job (:class:`~torchvertex.errors.ForeignJobError`), holds a run twice or runs
            its job does not have, or some jobs of a sweep lack a table others have.
    """
    from .sweep import collect

    root = Path(path)
    if (root / TABLE_FILES["results"]).is_file():
        results, identity = read_table(root / TABLE_FILES["results"], "results")
        dup = results["tissue"].duplicated() if "tissue" in results else pd.Series(False, index=results.index)
        if dup.any():
            raise FileFormatError(f"{root / TABLE_FILES['results']}: {int(dup.sum())} duplicate row(s) (runs "
                                  f"{sorted(results.loc[dup, 'tissue'].unique().tolist())[:5]})")
        tables: dict[str, pd.DataFrame | None] = {"results": results}
        for name in ("events", "timeseries"):
            tables[name] = _read(root / TABLE_FILES[name], name, identity)
        return tables, ["tissue"]
    results = collect(root, strict=True) if root.is_dir() else pd.DataFrame()
    if not len(results):
        raise FileNotFoundError(f"no {TABLE_FILES['results']} with rows at or below {root}")
    tables = {"results": results}
    for name in ("events", "timeseries"):
        tables[name] = _gather(root, results["job"].unique(), name)
    return tables, ["job", "tissue"]


def _gather(root: Path, jobs: Sequence[str], name: str) -> pd.DataFrame | None:
    """The ``name`` table of every job of a sweep, with its ``job`` column (None: no job has one)."""
    frames, lacking = [], []
    for job in jobs:
        path = root / job / TABLE_FILES[name]
        identity = read_table(root / job / TABLE_FILES["results"], "results")[1]
        df = _read(path, name, identity)
        if df is None:
            lacking.append(job)
        else:
            frames.append(df.assign(job=job))
    if frames and lacking:
        raise FileFormatError(f"{root}: the jobs {lacking[:5]} have no {TABLE_FILES[name]} where the others have "
                              f"one: their tissues would count as without {name}; restore the files or gather the "
                              "jobs that have them")
    return pd.concat(frames, ignore_index=True) if frames else None


def settings_of(path: str | Path) -> list[str]:
    """The setting names of a job, or of every job of a sweep: the leaves of each job's
    ``config.json`` and Hydra overrides, and the sweep's swept parameters
    (:func:`torchvertex.sweep.job_values`, :func:`torchvertex.sweep.swept_parameters`)."""
    from .sweep import job_values, swept_parameters

    root = Path(path)
    if (root / TABLE_FILES["results"]).is_file():
        return list(job_values(root))
    names = dict.fromkeys(swept_parameters(root))
    for results in sorted(root.rglob(TABLE_FILES["results"])):
        names.update(dict.fromkeys(job_values(results.parent)))
    return list(names)


def _read(path: Path, kind: str, identity: dict | None = None) -> pd.DataFrame | None:
    """The ``kind`` table at ``path`` (None if there is none), checked against the job's
    ``identity`` (its results table's); unreadable or foreign: an error naming the file."""
    if not path.is_file():
        return None
    return read_table(path, kind, identity)[0]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchvertex.stats RUN_OR_SWEEP_DIR [--by COL ...] [--x COL] [--out DIR]``:
    the ensemble report of a job or a sweep, printed and written to ``--out``."""
    import argparse

    parser = argparse.ArgumentParser(prog="python -m torchvertex.stats", description=main.__doc__)
    parser.add_argument("path", help="a job directory (results.parquet) or a sweep directory")
    parser.add_argument("--by", nargs="*", default=None,
                        help="grouping (parameter) columns; default: the parameter columns (parameter_columns, "
                             "with the job's settings); give none for one group")
    parser.add_argument("--x", default=None, help="parameter on the x axis of the outcome figure")
    parser.add_argument("--out", default=None, help="where to write the tables and figures (default PATH/stats)")
    parser.add_argument("--method", default="wilson", choices=sorted(_INTERVALS))
    parser.add_argument("--confidence", type=float, default=0.95)
    parser.add_argument("--seed", type=int, default=0, help="seed of the bootstrap generator")
    args = parser.parse_args(argv)
    try:
        tables, key = load_tables(args.path)
        results = tables["results"]
        by = parameter_columns(results, key, settings_of(args.path)) if args.by is None else args.by
        out_dir = Path(args.out) if args.out else Path(args.path) / "stats"
        report = ensemble_report(results, tables["events"], tables["timeseries"], by=by, key=key, x=args.x,
                                 out_dir=out_dir, confidence=args.confidence, method=args.method, rng=args.seed)
    except (FileNotFoundError, ConfigError, FileFormatError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for name in ("outcomes_wide", "t1_summary", "first_t1", "pinch_time"):
        if name in report:
            print(f"== {name}")
            print(report[name].to_string(index=False, float_format=lambda v: f"{v:.4g}"))
    print(f"tables and figures written to {out_dir}")
    return 0


def write_outputs(outputs: dict[str, pd.DataFrame | Figure], out_dir: str | Path) -> None:
    """Write DataFrames as ``<name>.csv`` plus a readable ``<name>.txt``, figures as PNG,
    each atomically."""
    path = Path(out_dir)
    path.mkdir(parents=True, exist_ok=True)
    for name, obj in outputs.items():
        if isinstance(obj, pd.DataFrame):
            write_csv(obj, path / f"{name}.csv")
            write_text(obj.to_string(index=False, float_format=lambda v: f"{v:.4g}") + "\n", path / f"{name}.txt")
        elif isinstance(obj, Figure):
            write_figure(obj, path / f"{name}.png", dpi=120)


__all__ = [
    "IDENTIFIERS", "OUTCOME_ORDER", "RUNNER_OUTPUTS", "TABLE_FILES", "align_profiles", "attempts_distribution",
    "binomial_interval", "bootstrap_interval", "clopper_pearson_interval", "count_distribution", "count_summary",
    "ensemble_report", "first_event_times", "junction_attempts", "kaplan_meier", "kaplan_meier_median",
    "load_tables", "main", "outcome_fractions", "outcome_table", "parameter_columns", "plot_aligned_profiles",
    "plot_count_distribution", "plot_outcome_fractions", "plot_time_to_event", "profile_summary",
    "time_to_first_t1", "time_to_outcome", "wilson_interval", "write_outputs",
]


if __name__ == "__main__":
    raise SystemExit(main())
