"""The ensemble runner every study goes through (diffrax's ``diffeqsolve`` for a batch of tissues).

A study hands :func:`run_ensemble` an :class:`Ensemble` (the batch, its parameter source,
one metadata row per tissue, the topology pass, the study's own result measures); the
runner owns the rest:

* the loop (:func:`~torchvertex.dynamics.integrate`), in chunks of ``check_every`` steps,
  the only host syncs;
* compaction: every ``compact_every`` steps the stopped tissues leave the batch. The
  :class:`~torchvertex.dynamics.RunState` (tissue *and* step-controller state) is
  selected, not restarted, and the topology pass follows (its call counter is the run's
  step, its event log is taken every check), so a compacted run equals the uncompacted one
  bit for bit. A compiled run keeps a stopped tissue beside its last running one
  (:func:`_kept_rows`: a batch of one would be compiled again);
* the standard outputs of a job in ``out_dir``, each rewritten atomically
  (:mod:`torchvertex.results`) at the check where a tissue is first seen stopped:
  ``results.parquet`` (its row), ``timeseries.parquet`` (its whole record),
  ``events.parquet`` (all its events), ``final_geometry.npz`` (its final geometry); at the
  start ``config.json``; at the end ``final.h5`` (the final ensemble, with its controller
  state), the complete tables and ``job_summary.json``; with ``trajectory_every``, a
  resumable ``trajectory.h5`` of the whole ensemble.

A job killed at any moment therefore leaves readable files holding every tissue that had
finished by the last check, with its row, time series and events; the row is written
last, so a row on disk always comes with all its events and its time series.

A run directory belongs to one job (:func:`claim_run_dir`). Every table, ``job_summary.json``
and ``checkpoint.json`` carry the job's identity (:class:`~torchvertex.results.JobIdentity`:
its config hash, ensemble hash and run count); a job started where another job's files are
(:data:`JOB_FILES`) refuses, naming the directory and the files, unless ``overwrite`` clears
them first; the same job started again is a resume. ``job_summary.json`` is removed as
the job starts, so a killed job never reads as finished.
"""

from __future__ import annotations

import copy
import dataclasses
import fnmatch
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from .dynamics import (
    DynamicsConfig,
    ExternalForce,
    ParamSource,
    RunState,
    TopologyPass,
    evaluate,
    integrate,
    record_row,
    timeseries_table,
)
from .errors import FileFormatError, ForeignJobError, RunDirectoryBusyError
from .geometry import max_height
from .params import Params, resolve_params
from .results import (
    STANDARD_COLUMNS,
    TIMESERIES_COLUMNS,
    JobIdentity,
    TableFile,
    config_hash,
    job_identity,
    read_table,
    table_identity,
    write_npz,
    write_text,
)
from .tissue import MAX_STEPS, REASON_NAMES, RUNNING, STATUS_NAMES, Tissue


@dataclass(frozen=True)
class Finished:
    """Tissues seen stopped at one check, handed to a study's ``measures``.

    Attributes:
        ids: ``[n]`` their ensemble ids. tissue: the ``n`` tissues as they stopped.
        params: their resolved parameters. events: their whole event log (ensemble ids).
    """

    ids: np.ndarray
    tissue: Tissue
    params: Params
    events: pd.DataFrame


@dataclass
class Ensemble:
    """What a study's ``build`` returns: everything the runner needs.

    Attributes:
        tissue: the batch ``[B, ...]``.
        source: its parameter source (a stacked :class:`~torchvertex.Pattern` or Params).
        table: one row per tissue in batch order (first column ``tissue`` = 0..B-1): the
            swept parameters and metadata that head each results row.
        topology: the pass run after every step (None: no topology changes).
        ext: external forces ``[B, V, 3]`` (a tensor, so that it can be compacted).
        measures: the study's own result columns of finished tissues, ``[n]`` arrays by name.
        observe: called at every check with the current (compacted) state and the
            ensemble ids of its rows, e.g. to sample a study's own time series.
    """

    tissue: Tissue
    source: ParamSource
    table: pd.DataFrame
    topology: TopologyPass | None = None
    ext: torch.Tensor | None = None
    measures: Callable[[Finished], dict[str, np.ndarray]] | None = None
    observe: Callable[[RunState, np.ndarray], None] | None = None


@dataclass
class Solution:
    """What :func:`run_ensemble` returns: the job's tables, final ensemble and figures.

    ``known`` ``[B]`` bool: the tissues whose final state ``state`` holds (all but those a
    resumed job found finished on disk, which ``state`` holds at their start)."""

    results: pd.DataFrame
    timeseries: pd.DataFrame
    events: pd.DataFrame
    state: RunState
    summary: dict = field(default_factory=dict)
    known: np.ndarray | None = None

    @property
    def tissue(self) -> Tissue:
        """The final ensemble, in ensemble order."""
        return self.state.tissue


def _select_source(source: ParamSource, index: np.ndarray, batch: int) -> ParamSource:
    if hasattr(source, "select") and not isinstance(source, Params):
        return source.select(index)
    if isinstance(source, Params):
        return source.select(torch.as_tensor(index), batch)
    return source


def _scatter(full: RunState, ids: np.ndarray, sub: RunState) -> RunState:
    """``full`` with the rows ``ids`` replaced by ``sub`` (out of place)."""
    if len(ids) == full.tissue.batch_size and np.array_equal(ids, np.arange(len(ids))):
        return sub
    if not len(ids):
        return full.replace(step=sub.step)
    idx = torch.as_tensor(ids, dtype=torch.long, device=sub.stiffness.device)

    def put(a: Any, b: Any) -> Any:
        return a.index_copy(0, idx, b) if isinstance(a, torch.Tensor) else a

    tissue = Tissue(**{f.name: put(getattr(full.tissue, f.name), getattr(sub.tissue, f.name))
                       for f in dataclasses.fields(Tissue)})
    return RunState(tissue, put(full.stiffness, sub.stiffness), put(full.t_mark, sub.t_mark),
                    put(full.stop_step, sub.stop_step), sub.step)


log = logging.getLogger(__name__)

#: Seconds between the progress lines a job logs (finished runs, running ones, rate).
PROGRESS_EVERY = 60.0

#: The global step limit of a queued job's loop (each run's own limit is ``cfg.max_steps``).
_UNBOUNDED = 1 << 62


def state_at(trajectory: Any, frame: int = -1) -> RunState:
    """The :class:`RunState` of a trajectory frame (:class:`~torchvertex.trajectory.Trajectory`):
    tissue, global step and the controller state stored with it."""
    return RunState.restore(trajectory.tissue(frame), int(trajectory.steps[frame]), trajectory.controller(frame))


class _Job:
    """The job's tables as they grow; every change rewrites its file atomically.

    ``offset[i]`` is the global step at which run ``i`` started (0 unless the work queue
    started it later): its time series, ``step_end`` and controller steps are counted from it.
    """

    def __init__(self, ensemble: Ensemble, cfg: DynamicsConfig, out: Path | None, save_geometry: bool,
                 resume: bool = False, identity: JobIdentity | None = None) -> None:
        self.ensemble, self.cfg, self.out, self.save_geometry = ensemble, cfg, out, save_geometry
        self.identity = identity or job_identity(ensemble.table, dynamics=cfg)
        B = ensemble.tissue.batch_size
        self.done = np.zeros(B, dtype=bool)
        self.loaded = np.zeros(B, dtype=bool)
        self.offset = np.zeros(B, dtype=np.int64)
        self.started: list[int] = []
        self.resumed = 0
        self.rows: list[pd.DataFrame] = []
        self.series: list[pd.DataFrame] = []
        self.written: list[pd.DataFrame] = []
        self.events: list[pd.DataFrame] = []
        self.written_events: list[pd.DataFrame] = []
        self.geometry: dict[str, np.ndarray] | None = None
        self.start = time.perf_counter()
        self.files = None
        if out is not None:
            columns = {"results": list(ensemble.table.columns) + STANDARD_COLUMNS, "timeseries": TIMESERIES_COLUMNS,
                       "events": list(_empty_events(ensemble.topology).columns)}
            self.files = {name: TableFile(out / f"{name}.parquet", cols, self.identity.metadata(name))
                          for name, cols in columns.items()}
            if resume:
                self._load()
            for t in self.files.values():
                t.touch()

    def _load(self) -> None:
        """Take the runs a killed job of the same ensemble wrote (resume): their rows,
        series and events; rows whose keys differ from this ensemble's are refused."""
        paths = {name: t.path for name, t in self.files.items()}
        if not paths["results"].exists():
            return
        rows, _ = read_table(paths["results"], "results")
        table = self.ensemble.table
        keys = [c for c in table.columns if c in rows.columns]
        if len(rows) and ("tissue" not in rows.columns or rows["tissue"].duplicated().any()
                          or not rows["tissue"].between(0, len(table) - 1).all()):
            raise FileFormatError(f"{paths['results']}: its tissue ids are not those of this job's {len(table)} runs")
        if len(rows):
            mine = table.set_index("tissue").loc[rows["tissue"], [k for k in keys if k != "tissue"]]
            theirs = rows.set_index("tissue")[mine.columns]
            if not all(np.array_equal(mine[k].to_numpy(), theirs[k].to_numpy()) for k in mine.columns):
                raise FileFormatError(f"{paths['results']}: its rows are of another job (their parameters differ "
                                      "from this job's runs); use another run directory or remove the old one")
        ids = rows["tissue"].to_numpy(np.int64)
        self.done[ids] = True
        self.loaded[ids] = True
        self.resumed = len(ids)
        if self.save_geometry and (self.out / "final_geometry.npz").exists():
            with np.load(self.out / "final_geometry.npz") as old:
                self.geometry = _grown({k: old[k] for k in old.files}, len(self.done))
        self.rows.append(rows)
        self.files["results"].replace(rows)
        for name, into in (("timeseries", self.written), ("events", self.written_events)):
            if paths[name].exists():
                part, _ = read_table(paths[name], name)
                part = part[part["tissue"].isin(ids)]
                into.append(part)
                self.files[name].replace(part)

    def adopt(self, ids: np.ndarray, offsets: np.ndarray, series: pd.DataFrame, events: pd.DataFrame) -> None:
        """Take over the checkpoint's running runs ``ids``: their start steps and records so far."""
        self.started = [int(i) for i in ids]
        self.offset[ids] = offsets
        self.series.append(series.assign(step=series["step"] + self.offset[series["tissue"].to_numpy()])
                           if len(series) else series)
        self.events.append(events)

    def checkpoint(self, batch: Any, running: np.ndarray) -> None:
        """Write the running rows of ``batch`` and their records (:mod:`torchvertex.checkpoint`)."""
        from . import checkpoint

        rows = np.flatnonzero(running)
        ids = batch.ids[rows]
        live = [s[s["tissue"].isin(ids)] for s in self.series if len(s)]
        series = pd.concat(live, ignore_index=True) if live else pd.DataFrame(columns=TIMESERIES_COLUMNS)
        series = series.assign(step=series["step"] - self.offset[series["tissue"].to_numpy(np.int64)])
        ckpt = checkpoint.Checkpoint(ids, self.offset[ids], batch.state.select(rows), series, self.events_of(ids))
        checkpoint.save(self.out, ckpt, self.ensemble.table, self.identity)

    def report(self, step: int, running: int, pending: int, tissue_steps: int) -> None:
        """Log a progress line (runs finished, running, pending; tissue-steps/s) at most
        every :data:`PROGRESS_EVERY` seconds."""
        now = time.perf_counter()
        if now - getattr(self, "_reported", self.start) < PROGRESS_EVERY:
            return
        self._reported = now
        log.info("step %d: %d of %d runs finished, %d running, %d pending; %.0f tissue-steps/s", step,
                 int(self.done.sum()), len(self.done), running, pending, tissue_steps / max(now - self.start, 1e-9))

    def events_of(self, ids: np.ndarray) -> pd.DataFrame:
        live = [e for e in self.events if len(e)]
        if not live:
            return _empty_events(self.ensemble.topology)
        ev = pd.concat(live, ignore_index=True)
        return _sort_events(ev[ev["tissue"].isin(ids)])

    def collect(self, ids: np.ndarray, records: list[torch.Tensor], topology: Any) -> None:
        """Take the chunk's time-series rows and the pass's new events (batch rows -> ensemble ids)."""
        if records:
            ts = timeseries_table(records)
            gid = ids[ts["tissue"].to_numpy()]
            self.series.append(ts.assign(tissue=gid))
        take = getattr(topology, "take_events", None)
        if take is not None:
            ev = take()
            self.events.append(ev.assign(tissue=ids[ev["tissue"].to_numpy()]))

    def finish(self, state: RunState, ids: np.ndarray, source: ParamSource, local: np.ndarray) -> None:
        """Write the rows, time series, events and geometry of the tissues at rows ``local``."""
        if not local.size:
            return
        gid = ids[local]
        sub = state.tissue.select(torch.as_tensor(local, device=state.tissue.device))
        params = resolve_params(_select_source(source, local, state.tissue.batch_size), sub)
        # eager: a one-off evaluation of a few tissues, not worth a compiled graph of its own
        cfg = dataclasses.replace(self.cfg, compile=False)
        e, f, _, _ = evaluate(sub, params, cfg, _select_ext(self.ensemble.ext, ids[local]))
        offset = torch.as_tensor(self.offset[gid], device=state.stop_step.device)
        stop = state.stop_step[torch.as_tensor(local, device=state.stop_step.device)] - offset
        last = timeseries_table([record_row(sub, e, f, torch.ones_like(sub.status, dtype=torch.bool), stop)])
        last = last.assign(tissue=gid[last["tissue"].to_numpy()])
        series = [s[s["tissue"].isin(gid)] for s in self.series]
        series = [s.assign(step=s["step"] - self.offset[s["tissue"].to_numpy(np.int64)]) for s in series if len(s)]
        series = pd.concat([*series, last], ignore_index=True)
        series = series.drop_duplicates(subset=["tissue", "step"], keep="first").sort_values(["tissue", "step"])
        events = self.events_of(gid)
        rows = self.ensemble.table.iloc[gid].reset_index(drop=True).copy()
        status = sub.status.cpu().numpy()
        rows["outcome"] = [STATUS_NAMES[int(s)] for s in status]
        rows["reason"] = [REASON_NAMES[int(r)] for r in sub.reason.cpu().numpy()]
        rows["t_end"] = sub.t.detach().cpu().double().numpy()
        rows["step_end"] = stop.cpu().numpy().astype(np.int64)
        rows["energy"] = e.detach().cpu().double().numpy()
        rows["height"] = max_height(sub).detach().cpu().double().numpy()
        rows["n_t1"] = sub.n_t1.cpu().numpy().astype(np.int64)
        rows["n_t2"] = sub.n_t2.cpu().numpy().astype(np.int64)
        rows["n_div"] = sub.n_div.cpu().numpy().astype(np.int64)
        rows["n_apoptosis"] = sub.n_apoptosis.cpu().numpy().astype(np.int64)
        rows["n_cells"] = sub.cell_alive.sum(1).cpu().numpy().astype(np.int64)
        if self.ensemble.measures is not None:
            for k, v in self.ensemble.measures(Finished(gid, sub, params, events)).items():
                rows[k] = v
        rows["wall_time"] = time.perf_counter() - self.start
        self.rows.append(rows)
        self.written.append(series[TIMESERIES_COLUMNS])
        self.series = [s[~s["tissue"].isin(gid)] for s in self.series]
        self.events = [e[~e["tissue"].isin(gid)] for e in self.events]
        self.written_events.append(events)
        self.done[gid] = True
        if self.files is not None:  # the row last: a row on disk means its events and series are too
            self.files["events"].append(events)
            self.files["timeseries"].append(series[TIMESERIES_COLUMNS])
            if self.save_geometry:
                self._save_geometry(sub, gid)
            self.files["results"].append(rows)

    def _save_geometry(self, sub: Tissue, ids: np.ndarray) -> None:
        if self.geometry is None:
            B, V, C, K = len(self.done), sub.n_vertices, sub.n_cells, sub.max_sides
            self.geometry = {
                "x": np.full((B, V, 3), np.nan), "loops": np.zeros((B, C, K), dtype=np.int64),
                "loop_mask": np.zeros((B, C, K), dtype=bool), "cell_type": np.zeros((B, C), dtype=np.int64),
                "vertex_alive": np.zeros((B, V), dtype=bool), "finished": np.zeros(B, dtype=bool),
                "type_names": np.array(sub.type_names),
            }
        g = self.geometry
        g["x"][ids] = sub.x.detach().cpu().numpy()
        for name in ("loops", "loop_mask", "vertex_alive", "cell_type"):
            g[name][ids] = getattr(sub, name).cpu().numpy()
        g["finished"][ids] = True
        write_npz(g, self.out / "final_geometry.npz")

    def tables(self) -> dict[str, pd.DataFrame]:
        """The job's complete tables, in ensemble order (written over the growing files)."""
        results = pd.concat(self.rows, ignore_index=True).sort_values("tissue").reset_index(drop=True)
        series = pd.concat(self.written, ignore_index=True)
        live = [e for e in self.written_events if len(e)]
        events = _sort_events(pd.concat(live, ignore_index=True)) if live else _empty_events(self.ensemble.topology)
        series = series[TIMESERIES_COLUMNS].sort_values(["tissue", "step"]).reset_index(drop=True)
        if self.files is not None:
            self.files["results"].replace(results)
            self.files["timeseries"].replace(series)
            self.files["events"].replace(events)
        return {"results": results, "timeseries": series, "events": events}


def _grown(geometry: dict[str, np.ndarray], batch: int) -> dict[str, np.ndarray]:
    """The arrays of a ``final_geometry.npz`` with rows for ``batch`` tissues (a resumed job
    whose ensemble grew, e.g. by a refinement round): new rows unfinished (NaN positions)."""
    out = {}
    for name, a in geometry.items():
        if name == "type_names" or a.shape[0] >= batch:
            out[name] = a
            continue
        fill = np.nan if a.dtype.kind == "f" else 0
        out[name] = np.concatenate([a, np.full((batch - a.shape[0], *a.shape[1:]), fill, dtype=a.dtype)])
    return out


def _select_ext(ext: ExternalForce, ids: np.ndarray) -> ExternalForce:
    return ext[torch.as_tensor(ids, device=ext.device)] if isinstance(ext, torch.Tensor) else ext


def _sort_events(ev: pd.DataFrame) -> pd.DataFrame:
    return ev.sort_values(["tissue", "time", "edge"], kind="stable").reset_index(drop=True)


def _empty_events(topology: Any) -> pd.DataFrame:
    take = getattr(topology, "events", None)
    return take().iloc[:0] if take is not None else pd.DataFrame(columns=["tissue", "time", "edge", "kind"])


def run_ensemble(ensemble: Ensemble, cfg: DynamicsConfig, out_dir: Path | str | None = None, *,
                 compact_every: int = 0, trajectory_every: int = 0, save_geometry: bool = True,
                 config: Any = None, state: RunState | None = None, progress: bool = False,
                 batch_size: int | None = None, checkpoint_every: int = 0, resume: bool = False,
                 summary: dict | None = None, write_summary: bool = True, overwrite: bool = False) -> Solution:
    """Run an ensemble to the end and write the job's standard outputs (module docstring).

    Args:
        ensemble: the runs and what the study adds (:class:`Ensemble`).
        cfg: the dynamics; ``check_every`` sets how often tissues are checked and written,
            ``max_steps`` is each run's own step budget.
        out_dir: where the files go (None: nothing is written).
        compact_every: steps between compactions (a multiple of ``cfg.check_every``; 0: never).
        trajectory_every: steps between frames of ``trajectory.h5`` (multiple of
            ``check_every``; 0: no trajectory).
        save_geometry: write ``final_geometry.npz`` and ``final.h5``.
        config: the study's config (a dataclass), written to ``config.json``.
        state: continue this run state of the whole ensemble (a resumed run) instead of
            starting ``ensemble.tissue``.
        progress: a progress bar of finished tissues.
        batch_size: slots of the work queue (None: every run at once). A slot whose run
            stopped takes the next pending run at the next refill step
            (:func:`refill_period`), so a long job keeps its batch full.
        checkpoint_every: steps between checkpoints of the running rows (a multiple of the
            refill period; 0: none; :mod:`torchvertex.checkpoint`).
        resume: continue the job in ``out_dir``: runs whose row is in ``results.parquet``
            are skipped, the checkpoint's runs continue from it, the others start.
        summary: extra entries for ``job_summary.json`` (e.g. the compile decision).
        write_summary: write ``job_summary.json`` at the end (a study that runs several
            rounds in one job writes it itself after the last).
        overwrite: where ``out_dir`` holds another job's files, clear them first
            (:func:`claim_run_dir`) instead of refusing.

    Raises:
        ForeignJobError: ``out_dir`` holds another job's files (or files of no known job)
            and ``overwrite`` is off.
        RunDirectoryBusyError: another live job holds ``out_dir``.
    """
    for name, every in (("compact_every", compact_every), ("trajectory_every", trajectory_every)):
        if every < 0 or every % cfg.check_every:
            raise ValueError(f"{name} = {every} must be >= 0 and a multiple of dynamics.check_every = "
                             f"{cfg.check_every}")
    period = refill_period(cfg, ensemble.topology)
    if checkpoint_every < 0 or checkpoint_every % period:
        raise ValueError(f"checkpoint_every = {checkpoint_every} must be >= 0 and a multiple of the refill period "
                         f"{period} (the least common multiple of the check, record, progress and pinch schedules)")
    if batch_size is not None and batch_size < 1:
        raise ValueError(f"batch_size must be >= 1 or None (every run at once), got {batch_size}")
    out = Path(out_dir) if out_dir is not None else None
    if (resume or checkpoint_every) and out is None:
        raise ValueError("resume and checkpoint_every need an out_dir")
    with locked(out):
        identity = job_identity(ensemble.table, config, cfg)
        if out is not None:
            claim_run_dir(out, identity, resume=resume, overwrite=overwrite)
        return _run(ensemble, cfg, out, compact_every, trajectory_every, save_geometry, config, state, progress,
                    batch_size, checkpoint_every, resume, {**(summary or {}), **identity.metadata()},
                    write_summary, period, identity)


#: Run directories whose lock this process holds (:func:`locked` is re-entrant).
_HELD: set[Path] = set()


@contextmanager
def locked(out: Path | str | None) -> Iterator[None]:
    """Hold ``out/.lock`` (an exclusive ``flock``) while a job writes into ``out``: a second
    job started in the same directory fails at once with :class:`RunDirectoryBusyError`
    instead of mixing its rows with the first one's. The lock goes with the process, so a
    killed job leaves none behind; a job holding it may take it again (a study's rounds)."""
    if out is None or Path(out).resolve() in _HELD:
        yield
        return
    import fcntl

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / ".lock", "a+") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            fh.seek(0)
            raise RunDirectoryBusyError(f"{out}: another job is running in this directory ({fh.read().strip()}); "
                                        "wait for it to end or use another run directory") from err
        fh.truncate(0)
        fh.write(f"pid {os.getpid()}")
        fh.flush()
        _HELD.add(out.resolve())
        try:
            yield
        finally:
            _HELD.discard(out.resolve())
            fcntl.flock(fh, fcntl.LOCK_UN)


#: A job's own files in its run directory (names, then patterns of a study's own files):
#: a job started where any of them is claims the directory (:func:`claim_run_dir`).
JOB_FILES = ("results.parquet", "timeseries.parquet", "events.parquet", "final.h5", "final_geometry.npz",
             "job_summary.json", "summary.png", "config.json", "checkpoint.json", "checkpoint", "trajectory.h5",
             "*_config.json", "shard-*", "workers.json")
#: What else ``overwrite`` clears of the old job (its figures, tables and reports).
OLD_JOB_FILES = ("*.parquet", "*.png", "*.h5", "*.npz", "*.csv", "stats", ".*.tmp")


def _matching(out: Path, patterns: tuple[str, ...]) -> list[str]:
    """The entries of ``out`` whose names match ``patterns`` (never ``.lock``, ``.hydra`` or logs)."""
    if not out.is_dir():
        return []
    names = sorted(p.name for p in out.iterdir() if p.name not in (".lock", ".hydra") and not p.name.endswith(".log"))
    return [n for n in names if any(fnmatch.fnmatchcase(n, pat) for pat in patterns)]


def run_dir_owners(out: Path) -> tuple[dict[str, dict], list[str]]:
    """Who the files of ``out`` belong to: ``(identities, unknown)``. ``identities``: by file
    name, the identity each names (a table's parquet metadata, the identity keys of
    ``job_summary.json``, ``checkpoint.json`` and ``workers.json``, the config hash of ``config.json`` and
    ``<study>_config.json``); ``unknown``: the files that are unreadable or, but for a
    study's own tables (readable parquet files without identity), name no job."""
    identities: dict[str, dict] = {}
    unknown: list[str] = []
    for name in _matching(out, ("*.parquet",)):
        try:
            found = table_identity(out / name)
        except FileFormatError:
            unknown.append(name)
            continue
        if found is not None:
            identities[name] = found
    for name in _matching(out, ("job_summary.json", "checkpoint.json", "workers.json", "*config.json")):
        try:
            data = json.loads((out / name).read_text())
            if name.endswith("config.json"):
                identities[name] = {"config_hash": config_hash(data), "scope": "study"}
            elif "config_hash" in data:
                identities[name] = data
            else:
                unknown.append(name)
        except (OSError, ValueError, TypeError, AttributeError):
            unknown.append(name)
    return identities, unknown


def job_files(out: Path | str) -> list[str]:
    """The names of the job files (:data:`JOB_FILES`) in ``out`` (empty: none, or no directory)."""
    return _matching(Path(out), JOB_FILES)


def check_run_dir(out: Path | str, identity: JobIdentity, overwrite: bool = False) -> bool:
    """Whether the job files of ``out`` (:data:`JOB_FILES`) are all this job's; touches nothing.

    Returns True when every identity found there (:func:`run_dir_owners`; a study's own
    tables, which name no job, do not count) is this job's
    (:meth:`~torchvertex.results.JobIdentity.same_job`), False when there are none or
    (with ``overwrite``) another job's.

    Raises:
        ForeignJobError: another job's files are there (or files whose job cannot be told,
            such as an unreadable table or a figure alone) and ``overwrite`` is off; the
            message names the directory, the files and what differs.
    """
    out = Path(out)
    found = job_files(out)
    if not found:
        return False
    known, unknown = run_dir_owners(out)
    same = bool(known) and not unknown and all(identity.same_job(v) for v in known.values())
    if not same and not overwrite:
        other = sorted({str(v.get("config_hash")) for v in known.values() if not identity.same_job(v)})
        why = (f"; they name config_hash {', '.join(other)}, this job's is {identity.config_hash}" if other
               else "; none of them names this job")
        why += f"; unreadable or of no known job: {', '.join(sorted(unknown))}" if unknown else ""
        raise ForeignJobError(f"{out}: holds the files of another job ({', '.join(found)}){why}; use another run "
                              "directory, or set overwrite (experiment.overwrite=true) to clear them first")
    return same


def claim_run_dir(out: Path | str, identity: JobIdentity, resume: bool = True, overwrite: bool = False) -> None:
    """Make ``out`` this job's run directory before anything is written into it.

    * No job file (:data:`JOB_FILES`) there: nothing to do.
    * Every job file there is this job's (:func:`check_run_dir`) and ``resume``: a resume,
      nothing is touched.
    * This job's own files without ``resume``, or ``overwrite``: every file of the old job
      (:data:`JOB_FILES`, :data:`OLD_JOB_FILES`) is removed first.

    Raises:
        ForeignJobError: another job's files are there and ``overwrite`` is off
            (:func:`check_run_dir`).
    """
    out = Path(out)
    found = job_files(out)
    if not found:
        return
    same = check_run_dir(out, identity, overwrite)
    if same and resume:
        return
    for name in _matching(out, JOB_FILES + OLD_JOB_FILES):
        path = out / name
        if path.is_dir():
            shutil.rmtree(path)
        else:
            path.unlink(missing_ok=True)
    log.info("%s: cleared the files of %s (%s)", out, "the earlier run of this job" if same else "another job",
             ", ".join(found))


def _run(ensemble: Ensemble, cfg: DynamicsConfig, out: Path | None, compact_every: int, trajectory_every: int,
         save_geometry: bool, config: Any, state: RunState | None, progress: bool, batch_size: int | None,
         checkpoint_every: int, resume: bool, summary: dict | None, write_summary: bool, period: int,
         identity: JobIdentity) -> Solution:
    """:func:`run_ensemble` once its settings are checked and its directory is locked and claimed."""
    if out is not None:
        (out / "job_summary.json").unlink(missing_ok=True)  # this job is running now: not finished
        write_job_files(out, config=config)
    t0 = time.perf_counter()
    full = RunState.start(ensemble.tissue, cfg) if state is None else state
    job = _Job(ensemble, cfg, out, save_geometry, resume=resume, identity=identity)
    plan = _Plan(batch_size or full.tissue.batch_size, period, checkpoint_every, compact_every)
    if state is not None:  # a run continued from a whole-ensemble state: every run started at step 0
        from .trajectory import check_resumes

        check_resumes(state.tissue, ensemble.tissue)
        job.started = list(range(full.tissue.batch_size))
    if resume:
        full = _resume(full, ensemble, job, out)
    rec = _trajectory(out, ensemble, trajectory_every)
    full, tissue_steps = _loop(full, ensemble, cfg, job, rec, plan, trajectory_every, progress)
    tables = job.tables()
    if rec is not None:
        rec.write(full.tissue, full.step, full.controller)
        rec.close()
    known = ~job.loaded
    if out is not None and save_geometry:
        _write_final(out, full, ensemble, known, job.identity.metadata())
    wall = time.perf_counter() - t0
    info = {"tissues": full.tissue.batch_size, "steps": full.step, "tissue_steps": tissue_steps,
            "wall_time": wall, "steps_per_second": full.step / max(wall, 1e-12),
            "tissue_steps_per_second": tissue_steps / max(wall, 1e-12), "threads": torch.get_num_threads(),
            "batch_size": plan.slots, "resumed_runs": int(job.resumed), **(summary or {})}
    if out is not None:
        from . import checkpoint

        checkpoint.clear(out)
        if write_summary:
            write_job_files(out, summary=info)
    return Solution(tables["results"], tables["timeseries"], tables["events"], full, info, known)


def _write_final(out: Path, full: RunState, ensemble: Ensemble, known: np.ndarray,
                 identity: dict | None = None) -> None:
    """``final.h5``: the final ensemble; of a resumed job, only the tissues whose final
    state this process holds (their ensemble ids in the run's metadata ``ids``)."""
    from .trajectory import TrajectoryWriter

    ids = np.flatnonzero(known)
    state, source = full, ensemble.source
    if len(ids) < len(known):
        state = full.select(ids)
        source = _select_source(ensemble.source, ids, len(known))
    if not len(ids):
        return
    with TrajectoryWriter(out / "final.h5", every=None, final=False, source=source, run="final", mode="w",
                          atomic=True, metadata={"ids": [int(i) for i in ids], **(identity or {})}) as final:
        final.write(state.tissue, state.step, state.controller)


#: Tissue-steps from which a study compiles by default (:func:`compile_choice`): compiling
#: costs about a minute once (seconds with a warm cache) and makes the budding step about
#: three times faster, so a job of this size gains several times what it pays.
COMPILE_WORK = 200_000


def compile_choice(requested: bool | None, n_runs: int, cfg: DynamicsConfig) -> tuple[bool, str]:
    """Whether a job of ``n_runs`` runs compiles: ``requested`` when set, else by its size.

    The job's work is estimated as ``n_runs · min(max_steps, t_max / dt_max)`` tissue-steps
    (every run to the end of its window at the largest step); it compiles when that
    estimate reaches :data:`COMPILE_WORK`. Returns the choice and the
    reason (for the log and ``job_summary.json``).
    """
    if requested is not None:
        return bool(requested), "set by dynamics.compile"
    work = n_runs * min(cfg.max_steps, math.ceil(cfg.t_max / cfg.dt_max))
    verb = "compiles" if work >= COMPILE_WORK else "runs eager"
    return work >= COMPILE_WORK, (f"auto: {n_runs} runs of about {work // max(n_runs, 1)} steps, {work} "
                                  f"tissue-steps {'>=' if work >= COMPILE_WORK else '<'} {COMPILE_WORK}: {verb}")


def refill_period(cfg: DynamicsConfig, topology: Any = None) -> int:
    """Steps between the points at which a queued job may start a run: the least common
    multiple of ``check_every``, ``record_every``, the progress window (when on) and the
    topology pass's own schedules (pinch test, crushed-cell test). A run started at a
    multiple of it sees every schedule as a run started at step 0 does, so its result does
    not depend on when it started."""
    periods = [cfg.check_every, cfg.record_every]
    if cfg.stall_threshold is not None:
        periods.append(cfg.progress_window)
    for obj in (topology, getattr(topology, "t1", None)):
        pinch = getattr(obj, "pinch", None)
        if pinch is not None:
            periods.append(int(pinch.every))
        periods.append(int(getattr(obj, "divide_every", 1)))
    if topology is not None and isinstance(getattr(topology, "every", None), int):
        periods.append(int(topology.every))
    return math.lcm(*periods)


def write_job_files(out_dir: Path | str, config: Any = None, summary: dict | None = None) -> None:
    """Write a job's ``config.json`` (the study's config dataclass) and ``job_summary.json``
    (written last: its presence marks a finished job), each atomically, into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config is not None:
        write_text(json.dumps(dataclasses.asdict(config), indent=2, default=str), out / "config.json")
    if summary is not None:
        write_text(json.dumps(summary, indent=2, default=str), out / "job_summary.json")


def _trajectory(out: Path | None, ensemble: Ensemble, every: int) -> Any:
    if out is None or not every:
        return None
    from .trajectory import TrajectoryWriter

    return TrajectoryWriter(out / "trajectory.h5", every=None, final=False, source=ensemble.source, mode="w")


def _kept_rows(stopped: np.ndarray, compiled: bool) -> np.ndarray:
    """The rows a compaction keeps: the running tissues and, compiled, where only one is
    left of a batch of several, one stopped tissue beside it: dynamo would compile every
    function again for a batch of one (it specialises size 1, and then the strides of its
    size-1 dimension). The stopped tissue rides along frozen (no step, T1 or status change
    touches a tissue that is not running) and is written back unchanged."""
    keep = np.flatnonzero(~stopped)
    if compiled and len(keep) == 1 and len(stopped) > 1:
        keep = np.sort(np.append(keep, np.flatnonzero(stopped)[0]))
    return keep


def _padded(status: torch.Tensor, compiled: bool) -> int:
    """1 if the rows ``status [n]`` hold a stopped tissue kept only as the running one's
    companion (:func:`_kept_rows`; not counted in the tissue-steps), else 0; read at each
    compaction. Other stopped rows count until the next compaction takes them out: the
    kernel steps them too."""
    return int(compiled and status.numel() == 2 and int((status == RUNNING).sum()) == 1)


@dataclass
class _Plan:
    """The queue's settings: ``slots`` rows, refills every ``period`` steps, checkpoints."""

    slots: int
    period: int
    checkpoint_every: int
    compact_every: int


@dataclass
class _Batch:
    """The rows in the batch now: their ensemble ids, run state, parameters, forces, pass."""

    ids: np.ndarray
    state: RunState
    source: ParamSource
    ext: ExternalForce
    topo: Any

    def running(self) -> np.ndarray:
        """``[n]`` bool: which rows are running (one host sync)."""
        return (self.state.tissue.status == RUNNING).cpu().numpy()


def _row_free(topo: Any) -> bool:
    """Whether a topology pass holds nothing per row (one policy, no energy rule's or split's
    pattern, no life cycle with a preferred-area table per row)."""
    for obj in (topo, getattr(topo, "t1", None)):
        life = getattr(obj, "life", None)
        if obj is not None and (len(getattr(obj, "policies", ())) > 1 or getattr(obj, "energy_rule", None) is not None
                                or getattr(obj, "split_pattern", None) is not None
                                or (life is not None and life.A0.shape[0] > 1)):
            return False
    return True


def _assemble(full: RunState, ensemble: Ensemble, ids: np.ndarray, state: RunState, topo: Any) -> _Batch:
    """The batch of the ensemble rows ``ids`` in the run state ``state``; a pass that holds
    per-row settings is a copy of the ensemble's own pass (``ensemble.topology``) following them."""
    n = full.tissue.batch_size
    if topo is not None and not _row_free(topo):
        topo = copy.deepcopy(ensemble.topology)
        if len(ids) < n or not np.array_equal(ids, np.arange(n)):
            topo.select(ids)
    return _Batch(ids, state, _select_source(ensemble.source, ids, n), _select_ext(ensemble.ext, ids), topo)


def _concat(states: list[RunState], step: int) -> RunState:
    """The run states of several sub-batches as one batch at the global ``step``."""
    states = [s for s in states if s.tissue.batch_size]
    if len(states) == 1:
        return states[0].replace(step=step)
    return RunState(Tissue.stack([s.tissue for s in states]), torch.cat([s.stiffness for s in states]),
                    torch.cat([s.t_mark for s in states]), torch.cat([s.stop_step for s in states]), step)


def _refill(batch: _Batch, full: RunState, ensemble: Ensemble, job: _Job, pending: list[int], plan: _Plan,
            compiled: bool, running: np.ndarray) -> _Batch:
    """Stopped rows leave the batch and the next pending runs take their slots (at the
    global step of the batch, a multiple of the refill period); without pending runs, a
    compaction (:func:`_kept_rows`)."""
    step = batch.state.step
    free = plan.slots - int(running.sum())
    new = np.asarray(pending[:max(free, 0)], dtype=np.int64)
    del pending[:len(new)]
    if not len(new):
        keep = _kept_rows(~running, compiled)
        if len(keep) == len(batch.ids):
            return batch
        return _assemble(full, ensemble, batch.ids[keep], batch.state.select(keep), batch.topo)
    keep = np.flatnonzero(running)
    state = _concat([batch.state.select(keep), _started(full, job, new, step)], step)
    return _assemble(full, ensemble, np.concatenate([batch.ids[keep], new]), state, batch.topo)


def _started(full: RunState, job: _Job, new: np.ndarray, step: int) -> RunState:
    """The runs ``new`` as they start at the global ``step`` (their steps counted from it)."""
    job.offset[new] = step
    fresh = full.select(new)
    return fresh.replace(stop_step=torch.full_like(fresh.stop_step, step))


def _until(batch: _Batch, job: _Job, cfg: DynamicsConfig, running: np.ndarray) -> int:
    """The global step the next call integrates to: the next check, or the first end of a
    running row's step budget (``cfg.max_steps`` steps after it started)."""
    step = batch.state.step
    nxt = (step // cfg.check_every + 1) * cfg.check_every
    if running.any():
        nxt = min(nxt, int(job.offset[batch.ids[running]].min()) + cfg.max_steps)
    return max(nxt, step + 1)


def _out_of_steps(batch: _Batch, job: _Job, cfg: DynamicsConfig) -> RunState:
    """Running rows whose run took ``cfg.max_steps`` steps are stopped as ``max_steps``."""
    state = batch.state
    offset = torch.as_tensor(job.offset[batch.ids], device=state.tissue.status.device)
    spent = (state.step - offset >= cfg.max_steps) & (state.tissue.status == RUNNING)
    return state.replace(tissue=state.tissue.replace(status=torch.where(spent, MAX_STEPS, state.tissue.status)))


def _loop(full: RunState, ensemble: Ensemble, cfg: DynamicsConfig, job: _Job, rec: Any, plan: _Plan,
          trajectory_every: int, progress: bool) -> tuple[RunState, int]:
    """Step, check, write, refill and compact until every run stopped; returns the final
    whole-ensemble state and the tissue-steps taken."""
    n = full.tissue.batch_size
    compiled = bool(cfg.compile)
    run_cfg = dataclasses.replace(cfg, max_steps=_UNBOUNDED)
    stopped = (full.tissue.status != RUNNING).cpu().numpy()
    job.finish(full, np.arange(n), ensemble.source, np.flatnonzero(stopped & ~job.done))
    started = np.asarray([i for i in job.started if not job.done[i]], dtype=np.int64)
    taken = set(started.tolist())
    pending = [i for i in range(n) if not job.done[i] and i not in taken]
    if rec is not None:
        rec.write(full.tissue, full.step, full.controller)
    if not len(started) and not pending:
        return full, 0
    new = np.asarray(pending[:max(plan.slots - len(started), 0)], dtype=np.int64)
    del pending[:len(new)]
    first = np.concatenate([started, new])
    state = _concat([full.select(started), _started(full, job, new, full.step)], full.step)
    batch = _assemble(full, ensemble, first, state, ensemble.topology)
    bar = _bar(progress, n, int(job.done.sum()))
    tissue_steps = 0
    running = batch.running()
    padded = _padded(batch.state.tissue.status, compiled)  # set at each compaction, as the batch is
    while running.any() or pending:
        if not running.any():  # every row stopped: on to the next refill step at once
            batch.state = batch.state.replace(step=-(-batch.state.step // plan.period) * plan.period)
        else:
            until = _until(batch, job, cfg, running)
            records: list[torch.Tensor] = []
            tissue_steps += (until - batch.state.step) * (len(batch.ids) - padded)
            batch.state = integrate(batch.state, batch.source, run_cfg, batch.ext, batch.topo, until, records)
            batch.state = _out_of_steps(batch, job, cfg)
            job.collect(batch.ids, records, batch.topo)
            if ensemble.observe is not None:
                ensemble.observe(batch.state, batch.ids)
        running = batch.running()
        job.finish(batch.state, batch.ids, batch.source, np.flatnonzero(~running & ~job.done[batch.ids]))
        full = _scatter(full, batch.ids, batch.state)
        step = batch.state.step
        if rec is not None and step % trajectory_every == 0:
            rec.write(full.tissue, full.step, full.controller)
        if bar is not None:
            bar.n = int(job.done.sum())
            bar.refresh()
        job.report(step, int(running.sum()), len(pending), tissue_steps)
        if not running.any() and not pending:
            break
        refill = bool(pending) and step % plan.period == 0
        if refill or (plan.compact_every and step % plan.compact_every == 0):
            batch = _refill(batch, full, ensemble, job, pending if refill else [], plan, compiled, running)
            running = batch.running()
            padded = _padded(batch.state.tissue.status, compiled)
        if plan.checkpoint_every and step % plan.checkpoint_every == 0:
            job.checkpoint(batch, running)
    if bar is not None:
        bar.close()
    return full.replace(step=batch.state.step), tissue_steps


def _resume(full: RunState, ensemble: Ensemble, job: _Job, out: Path) -> RunState:
    """The whole-ensemble state of a job continued in ``out``: the checkpoint's runs at
    their saved state (the rest as they start); ``job`` learns which runs are on disk."""
    from . import checkpoint

    ckpt = checkpoint.load(out, ensemble.table, device=full.tissue.device)
    if ckpt is None:
        return full
    keep = ~job.done[ckpt.ids]
    ids = ckpt.ids[keep]
    sub = ckpt.state.select(np.flatnonzero(keep))
    job.adopt(ids, ckpt.offsets[keep], ckpt.series, ckpt.events)
    return _scatter(full.replace(step=ckpt.state.step), ids, sub)


def _bar(progress: bool, total: int, done: int = 0) -> Any:
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=done, desc="tissues", unit="tissue", leave=False)


__all__ = ["COMPILE_WORK", "JOB_FILES", "OLD_JOB_FILES", "Ensemble", "Finished", "STANDARD_COLUMNS", "Solution",
           "TIMESERIES_COLUMNS", "check_run_dir", "claim_run_dir", "compile_choice", "job_files", "locked",
           "refill_period", "run_dir_owners", "run_ensemble", "state_at", "write_job_files"]
