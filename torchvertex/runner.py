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
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable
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
from .geometry import max_height
from .params import Params, resolve_params
from .results import STANDARD_COLUMNS, TIMESERIES_COLUMNS, TableFile, write_npz, write_text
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
    """What :func:`run_ensemble` returns: the job's tables, final ensemble and figures."""

    results: pd.DataFrame
    timeseries: pd.DataFrame
    events: pd.DataFrame
    state: RunState
    summary: dict = field(default_factory=dict)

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
    if len(ids) == full.tissue.batch_size:
        return sub
    idx = torch.as_tensor(ids, dtype=torch.long, device=sub.stiffness.device)

    def put(a: Any, b: Any) -> Any:
        return a.index_copy(0, idx, b) if isinstance(a, torch.Tensor) else a

    tissue = Tissue(**{f.name: put(getattr(full.tissue, f.name), getattr(sub.tissue, f.name))
                       for f in dataclasses.fields(Tissue)})
    return RunState(tissue, put(full.stiffness, sub.stiffness), put(full.t_mark, sub.t_mark),
                    put(full.stop_step, sub.stop_step), sub.step)


def state_at(trajectory: Any, frame: int = -1) -> RunState:
    """The :class:`RunState` of a trajectory frame (:class:`~torchvertex.trajectory.Trajectory`):
    tissue, global step and the controller state stored with it."""
    return RunState.restore(trajectory.tissue(frame), int(trajectory.steps[frame]), trajectory.controller(frame))


class _Job:
    """The job's tables as they grow; every change rewrites its file atomically."""

    def __init__(self, ensemble: Ensemble, cfg: DynamicsConfig, out: Path | None, save_geometry: bool) -> None:
        self.ensemble, self.cfg, self.out, self.save_geometry = ensemble, cfg, out, save_geometry
        B = ensemble.tissue.batch_size
        self.done = np.zeros(B, dtype=bool)
        self.rows: list[pd.DataFrame] = []
        self.series: list[pd.DataFrame] = []
        self.written: list[pd.DataFrame] = []
        self.events: list[pd.DataFrame] = []
        self.geometry: dict[str, np.ndarray] | None = None
        self.start = time.perf_counter()
        self.files = None
        if out is not None:
            columns = {"results": list(ensemble.table.columns) + STANDARD_COLUMNS, "timeseries": TIMESERIES_COLUMNS,
                       "events": list(_empty_events(ensemble.topology).columns)}
            self.files = {name: TableFile(out / f"{name}.parquet", cols) for name, cols in columns.items()}
            for t in self.files.values():
                t.touch()

    def events_of(self, ids: np.ndarray) -> pd.DataFrame:
        live = [e for e in self.events if len(e)]
        if not live:
            return _empty_events(self.ensemble.topology)
        ev = pd.concat(live, ignore_index=True)
        return _sort_events(ev[ev["tissue"].isin(ids)])

    def collect(self, state: RunState, ids: np.ndarray, records: list[torch.Tensor]) -> None:
        """Take the chunk's time-series rows and the pass's new events (local rows -> ids)."""
        if records:
            ts = timeseries_table(records)
            self.series.append(ts.assign(tissue=ids[ts["tissue"].to_numpy()]))
        take = getattr(self.ensemble.topology, "take_events", None)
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
        stop = state.stop_step[torch.as_tensor(local, device=state.stop_step.device)]
        last = timeseries_table([record_row(sub, e, f, torch.ones_like(sub.status, dtype=torch.bool), stop)])
        last = last.assign(tissue=gid[last["tissue"].to_numpy()])
        series = pd.concat([*[s[s["tissue"].isin(gid)] for s in self.series], last], ignore_index=True)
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
        if self.ensemble.measures is not None:
            for k, v in self.ensemble.measures(Finished(gid, sub, params, events)).items():
                rows[k] = v
        rows["wall_time"] = time.perf_counter() - self.start
        self.rows.append(rows)
        self.written.append(series[TIMESERIES_COLUMNS])
        self.series = [s[~s["tissue"].isin(gid)] for s in self.series]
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
        events = self.events_of(np.arange(len(self.done)))
        series = series[TIMESERIES_COLUMNS].sort_values(["tissue", "step"]).reset_index(drop=True)
        if self.files is not None:
            self.files["results"].replace(results)
            self.files["timeseries"].replace(series)
            self.files["events"].replace(events)
        return {"results": results, "timeseries": series, "events": events}


def _select_ext(ext: ExternalForce, ids: np.ndarray) -> ExternalForce:
    return ext[torch.as_tensor(ids, device=ext.device)] if isinstance(ext, torch.Tensor) else ext


def _sort_events(ev: pd.DataFrame) -> pd.DataFrame:
    return ev.sort_values(["tissue", "time", "edge"], kind="stable").reset_index(drop=True)


def _empty_events(topology: Any) -> pd.DataFrame:
    take = getattr(topology, "events", None)
    return take().iloc[:0] if take is not None else pd.DataFrame(columns=["tissue", "time", "edge", "kind"])


def run_ensemble(ensemble: Ensemble, cfg: DynamicsConfig, out_dir: Path | str | None = None, *,
                 compact_every: int = 0, trajectory_every: int = 0, save_geometry: bool = True,
                 config: Any = None, state: RunState | None = None, progress: bool = False) -> Solution:
    """Run an ensemble to the end and write the job's standard outputs (module docstring).

    Args:
        ensemble: the batch and what the study adds (:class:`Ensemble`).
        cfg: the dynamics; ``check_every`` sets how often tissues are checked and written.
        out_dir: where the files go (None: nothing is written).
        compact_every: steps between compactions (a multiple of ``cfg.check_every``; 0: never).
        trajectory_every: steps between frames of ``trajectory.h5`` (multiple of
            ``check_every``; 0: no trajectory).
        save_geometry: write ``final_geometry.npz`` and ``final.h5``.
        config: the study's config (a dataclass), written to ``config.json``.
        state: continue this run state of the whole ensemble (a resumed run) instead of
            starting ``ensemble.tissue``.
        progress: a progress bar of finished tissues.
    """
    for name, every in (("compact_every", compact_every), ("trajectory_every", trajectory_every)):
        if every < 0 or every % cfg.check_every:
            raise ValueError(f"{name} = {every} must be >= 0 and a multiple of dynamics.check_every = "
                             f"{cfg.check_every}")
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        write_job_files(out, config=config)
    t0 = time.perf_counter()
    full = RunState.start(ensemble.tissue, cfg) if state is None else state
    job = _Job(ensemble, cfg, out, save_geometry)
    rec = _trajectory(out, ensemble, trajectory_every)
    full, tissue_steps = _loop(full, ensemble, cfg, job, rec, compact_every, trajectory_every, progress)
    tables = job.tables()
    if rec is not None:
        rec.write(full.tissue, full.step, full.controller)
        rec.close()
    if out is not None and save_geometry:
        from .trajectory import TrajectoryWriter

        with TrajectoryWriter(out / "final.h5", every=None, final=False, source=ensemble.source, run="final",
                              mode="w") as final:
            final.write(full.tissue, full.step, full.controller)
    wall = time.perf_counter() - t0
    summary = {"tissues": full.tissue.batch_size, "steps": full.step, "tissue_steps": tissue_steps,
               "wall_time": wall, "steps_per_second": full.step / max(wall, 1e-12),
               "tissue_steps_per_second": tissue_steps / max(wall, 1e-12), "threads": torch.get_num_threads()}
    if out is not None:
        write_job_files(out, summary=summary)
    return Solution(tables["results"], tables["timeseries"], tables["events"], full, summary)


def write_job_files(out_dir: Path | str, config: Any = None, summary: dict | None = None) -> None:
    """Write a job's ``config.json`` (the study's config dataclass) and ``job_summary.json``
    (written last: its presence marks a finished job), each atomically, into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if config is not None:
        write_text(json.dumps(dataclasses.asdict(config), indent=2, default=str), out / "config.json")
    if summary is not None:
        write_text(json.dumps(summary, indent=2), out / "job_summary.json")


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
    """1 if the kept rows ``status [n]`` hold a stopped tissue kept only as the running
    one's companion (:func:`_kept_rows`; not counted in the tissue-steps), else 0."""
    return int(compiled and status.numel() == 2 and int((status == RUNNING).sum()) == 1)


def _loop(full: RunState, ensemble: Ensemble, cfg: DynamicsConfig, job: _Job, rec: Any, compact_every: int,
          trajectory_every: int, progress: bool) -> tuple[RunState, int]:
    """Step, check, write and compact until every tissue stopped; returns the final
    whole-ensemble state and the tissue-steps taken."""
    stopped = (full.tissue.status != RUNNING).cpu().numpy()
    ids = _kept_rows(stopped, cfg.compile)
    padded = _padded(full.tissue.status[torch.as_tensor(ids, device=full.tissue.device)], cfg.compile)
    job.finish(full, np.arange(full.tissue.batch_size), ensemble.source, np.flatnonzero(stopped))
    state, source, ext, topo = full.select(ids), _select_source(ensemble.source, ids, full.tissue.batch_size), \
        _select_ext(ensemble.ext, ids), ensemble.topology
    if hasattr(topo, "select") and len(ids) < full.tissue.batch_size:
        topo.select(ids)
    if rec is not None:
        rec.write(full.tissue, full.step, full.controller)
    bar = _bar(progress, full.tissue.batch_size)
    tissue_steps = 0
    while len(ids) and state.step < cfg.max_steps:
        until = min((state.step // cfg.check_every + 1) * cfg.check_every, cfg.max_steps)
        records: list[torch.Tensor] = []
        tissue_steps += (until - state.step) * (len(ids) - padded)
        state = integrate(state, source, cfg, ext, topo, until, records)
        if state.step >= cfg.max_steps:
            left = state.tissue.status == RUNNING
            state = state.replace(tissue=state.tissue.replace(status=torch.where(left, MAX_STEPS,
                                                                                 state.tissue.status)))
        job.collect(state, ids, records)
        if ensemble.observe is not None:
            ensemble.observe(state, ids)
        stopped = (state.tissue.status != RUNNING).cpu().numpy()
        job.finish(state, ids, source, np.flatnonzero(stopped & ~job.done[ids]))
        full = _scatter(full, ids, state)
        if rec is not None and state.step % trajectory_every == 0:
            rec.write(full.tissue, full.step, full.controller)
        if bar is not None:
            bar.n = int(job.done.sum())
            bar.refresh()
        if stopped.all():
            break
        if compact_every and state.step % compact_every == 0:
            keep = _kept_rows(stopped, cfg.compile)
            if len(keep) < len(ids):
                if hasattr(topo, "select"):
                    topo.select(keep)
                state, source, ext = state.select(keep), _select_source(source, keep, len(ids)), _select_ext(ext,
                                                                                                              keep)
                ids = ids[keep]
            padded = _padded(state.tissue.status, cfg.compile)
    if bar is not None:
        bar.close()
    return full.replace(step=state.step), tissue_steps


def _bar(progress: bool, total: int) -> Any:
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, desc="tissues", unit="tissue", leave=False)


__all__ = ["Ensemble", "Finished", "STANDARD_COLUMNS", "Solution", "TIMESERIES_COLUMNS", "run_ensemble", "state_at",
           "write_job_files"]
