"""Single intercalation (docs/physics.md §6.3): one edge of raised tension in a flat sheet.

A flat sheet of ``nx × ny`` flat-top hexagons (16 × 19 = 304 cells) at the equilibrium
side ℓ0 of the reference parameters, boundary fixed. The two cells that share the
horizontal interior edge nearest the sheet centre get the type ``pair``; all other cells
are ``cell``. The tension of an edge between two ``pair`` cells (that one edge, as long as
it separates its original two cells) is raised, every other edge has σ = 1; after a T1 the
edge lies between two ``cell`` cells and its tension is 1 again. Four cases run in one
batch:

* ``A``: σ = ``high`` from t = 0, policy ``intercalate``;
* ``B``: as A with policy ``merge`` (the edge collapses into a 4-fold vertex, no T1);
* ``C``: σ ramped linearly from 1 to ``high`` over ``0 ≤ t ≤ ramp_c``;
* ``D``: the same ramp over ``0 ≤ t ≤ ramp_d``.

(The ramps formally start at ``t = −dt``: at exactly σ = 1 the flat sheet is an
equilibrium and :func:`~torchvertex.simulate` would stop C and D at once as
``equilibrated``, since its stopping rule does not know that a parameter is ramping.)

Dynamics: explicit Euler with a fixed step ``dt`` (η = 1). Outputs: the time series of
``E(t) − E_uniform`` (``E_uniform`` the energy of the same sheet with σ = 1 everywhere,
the flat uniform equilibrium), ``|F|(t)`` (norm of the concatenated free-vertex force
vector) and the number of T1s; the event log; a per-case summary with the T1 time of the
highlighted edge; a four-panel energy/force figure and an overlay of the four energies.

The run directory belongs to the job (:func:`torchvertex.runner.claim_run_dir`): locked
while the study runs; another job's files there are refused
(:class:`~torchvertex.errors.ForeignJobError`) unless ``overwrite`` clears them first; the
same job again is a re-run (its old files are cleared: the four cases have no resume). The
runner's tables and ``intercalation_timeseries.parquet`` carry the job's identity.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ..dynamics import DynamicsConfig
from ..energy import energy
from ..errors import ConfigError
from ..field_types import check_field_types
from ..geometry import edge_midpoints
from ..patterning import Pattern, uniform_pattern
from ..results import table_identity, write_csv, write_figure, write_parquet
from ..rng import check_seed
from ..runner import Ensemble, locked, run_ensemble
from ..tissue import STATUS_NAMES, Tissue, hex_sheet
from ..topology import T1Pass

log = logging.getLogger(__name__)

CASES = ("A", "B", "C", "D")
TYPES = ("cell", "pair")


@dataclass(frozen=True)
class Config:
    """Settings of the single-intercalation study (defaults: docs/physics.md §6.3, §8).

    ``overwrite``: a run directory holding another job's files is cleared first instead of
    refused (:func:`torchvertex.runner.claim_run_dir`).
    """

    nx: int = 16
    ny: int = 19
    high: float = 3.0
    ramp_c: float = 1.0
    ramp_d: float = 10.0
    dt: float = 1e-3
    t_max: float = 10.5
    force_tol: float = 1e-6
    record_every: int = 10
    threshold: float | None = None
    seed: int = 0
    overwrite: bool = False

    def __post_init__(self) -> None:
        check_field_types(self, "experiment")
        check_seed(self.seed, "experiment.seed")
        if self.nx < 4 or self.ny < 4:
            raise ConfigError(f"the sheet needs at least 4 x 4 cells, got {self.nx} x {self.ny}")
        for name in ("high", "ramp_c", "ramp_d", "dt", "t_max", "force_tol"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"intercalation.{name} must be positive, got {getattr(self, name)}")
        if self.record_every < 1:
            raise ConfigError("intercalation.record_every must be >= 1")


@dataclass
class Result:
    """Tables and figures of one run of the study.

    Attributes:
        timeseries: one row per case and record: ``case, t, energy, excess_energy
            (E − E_uniform), force_norm, n_t1``.
        events: the T1 event log (:meth:`~torchvertex.topology.T1Pass.events`) with a
            ``case`` column.
        summary: one row per case: ``case, policy, t1_time`` (first T1 of the highlighted
            edge, NaN if none), ``edge_t1s`` (T1s of that edge), ``n_t1`` (all T1s),
            ``merges``, ``final_excess_energy``, ``status``.
        edge: id of the highlighted edge. e_uniform: ``E_uniform``.
        final: the final batch (tissue ``b`` is case ``CASES[b]``).
        wall_time: seconds for the whole study; cpu_time: CPU seconds of this process (on
            a shared machine the wall time also counts other people's work).
        figures: paths of the PNG files written (empty without ``out_dir``).
    """

    timeseries: pd.DataFrame
    events: pd.DataFrame
    summary: pd.DataFrame
    edge: int
    e_uniform: float
    final: Tissue
    wall_time: float
    cpu_time: float
    figures: dict[str, Path] = field(default_factory=dict)


def central_edge(tissue: Tissue) -> int:
    """Id of the horizontal interior edge whose midpoint is nearest the sheet centre."""
    ends = tissue.x[0].index_select(0, tissue.edge_vertices[0].flatten().long()).view(-1, 2, 3)
    horizontal = (ends[:, 0, 1] - ends[:, 1, 1]).abs() < 1e-9
    interior = tissue.interior_edges[0]
    centre = (tissue.x[0, :, :2].amax(0) + tissue.x[0, :, :2].amin(0)) / 2
    dist = torch.linalg.vector_norm(edge_midpoints(tissue)[0, :, :2] - centre, dim=-1)
    dist = torch.where(horizontal & interior, dist, torch.inf)
    return int(dist.argmin())


def build(config: Config) -> tuple[Tissue, Pattern, T1Pass, int]:
    """The batch of the four cases, their pattern, the topology pass and the edge id."""
    sheet = hex_sheet(config.nx, config.ny, batch_size=len(CASES), type_names=TYPES, seed=config.seed)
    edge = central_edge(sheet)
    pair = sheet.edge_faces[0, edge].long()
    types = sheet.cell_type.clone()
    types[:, pair] = 1
    sheet = sheet.replace(cell_type=types)
    ramps = {"A": (1.0, config.high, config.high), "B": (1.0, config.high, config.high),
             "C": (config.ramp_c, 1.0, config.high), "D": (config.ramp_d, 1.0, config.high)}
    # the ramps start one step before t = 0: at exactly σ = 1 the flat sheet is in
    # equilibrium and simulate would stop C and D at once as "equilibrated"
    pattern = Pattern.stack([
        uniform_pattern(TYPES, ramps=[{"pair": ("pair", "pair"), "t0": -config.dt, "t1": t1, "start": s, "end": e}])
        for t1, s, e in (ramps[c] for c in CASES)
    ])
    policies = ["merge" if c == "B" else "intercalate" for c in CASES]
    return sheet, pattern, T1Pass(policies, threshold=config.threshold, pattern=pattern), edge


def run(config: Config = Config(), out_dir: str | Path | None = None, progress: bool = False) -> Result:
    """Run the four cases in one batch; write tables and figures to ``out_dir`` if given
    (locked and claimed for the job: module docstring).

    Raises:
        ForeignJobError: ``out_dir`` holds another job's files and ``config.overwrite`` is off.
        RunDirectoryBusyError: another live job holds ``out_dir``.
    """
    with locked(out_dir):
        return _run(config, out_dir, progress)


def _run(config: Config, out_dir: str | Path | None, progress: bool) -> Result:
    """:func:`run` with the run directory locked."""
    start, cpu_start = time.perf_counter(), time.process_time()
    sheet, pattern, t1_pass, edge = build(config)
    uniform = uniform_pattern(TYPES)
    e_uniform = float(energy(sheet, uniform.resolve(sheet))[0])
    dyn = DynamicsConfig(integrator="euler", dt0=config.dt, dt_min=config.dt, dt_max=config.dt,
                         t_max=config.t_max, force_tol=config.force_tol, record_every=config.record_every,
                         max_steps=int(round(config.t_max / config.dt)) + 10)
    table = pd.DataFrame({"tissue": np.arange(len(CASES)), "case": list(CASES), "policy": list(t1_pass.policies)})
    sol = run_ensemble(Ensemble(sheet, pattern, table, topology=t1_pass), dyn, out_dir, save_geometry=False,
                       config=config, progress=progress, overwrite=config.overwrite)
    names = np.asarray(CASES)
    ts = sol.timeseries.copy()
    ts.insert(0, "case", names[ts["tissue"].to_numpy()])
    ts["excess_energy"] = ts["energy"] - e_uniform
    ts = ts[["case", "tissue", "step", "t", "energy", "excess_energy", "force_norm", "n_t1"]]
    events = sol.events
    events.insert(0, "case", names[events["tissue"].to_numpy()])
    rows = []
    for b, case in enumerate(CASES):
        ev = events[events["tissue"] == b]
        mine = ev[(ev["edge"] == edge) & (ev["kind"] == "t1")]
        last = ts[ts["tissue"] == b].iloc[-1]
        rows.append({
            "case": case, "policy": t1_pass.policies[b], "t1_time": float(mine["time"].min()) if len(mine) else np.nan,
            "edge_t1s": len(mine), "n_t1": int(sol.tissue.n_t1[b]), "merges": int((ev["kind"] == "merge").sum()),
            "final_time": float(last["t"]), "final_excess_energy": float(last["excess_energy"]),
            "status": STATUS_NAMES[int(sol.tissue.status[b])],
        })
    summary = pd.DataFrame(rows)
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
    result = Result(ts.reset_index(drop=True), events, summary, edge, e_uniform, sol.tissue, wall, cpu)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        identity = {**(table_identity(out / "results.parquet") or {}), "table": "intercalation_timeseries"}
        write_parquet(ts, out / "intercalation_timeseries.parquet", identity)
        write_csv(events.assign(policy=events["policy"].astype(str), kind=events["kind"].astype(str)),
                  out / "intercalation_events.csv")
        write_csv(summary, out / "intercalation_summary.csv")
        result.figures = plot(result, out)
    log.info("single intercalation: %d cases, %d steps, wall time %.1f s (CPU %.1f s)", len(CASES),
             sol.summary["steps"], wall, cpu)
    return result


def plot(result: Result, out_dir: str | Path) -> dict[str, Path]:
    """Write the four-panel energy/force figure and the energy overlay; returns their paths."""
    from matplotlib.figure import Figure

    out = Path(out_dir)
    ts, summary = result.timeseries, result.summary.set_index("case")
    fig = Figure(figsize=(10, 7))
    axes = fig.subplots(2, 2, sharex=True)
    for ax, case in zip(axes.flat, CASES, strict=True):
        d = ts[ts["case"] == case]
        ax.plot(d["t"], d["excess_energy"], color="C0")
        ax.set_ylabel("E − E_uniform", color="C0")
        ax2 = ax.twinx()
        ax2.plot(d["t"], d["force_norm"], color="C3", lw=0.8)
        ax2.set_ylabel("|F|", color="C3")
        t1 = summary.loc[case, "t1_time"]
        if np.isfinite(t1):
            ax.axvline(t1, color="k", ls=":", lw=0.8)
        ax.set_title(f"case {case} ({summary.loc[case, 'policy']})"
                     + (f", T1 at t = {t1:.3f}" if np.isfinite(t1) else ", no T1"))
    for ax in axes[-1]:
        ax.set_xlabel("t")
    fig.tight_layout()
    panels = out / "intercalation_cases.png"
    write_figure(fig, panels, dpi=120)
    fig = Figure(figsize=(6, 4))
    ax = fig.subplots()
    for case in CASES:
        d = ts[ts["case"] == case]
        ax.plot(d["t"], d["excess_energy"], label=case)
    ax.set_xlabel("t")
    ax.set_ylabel("E − E_uniform")
    ax.legend(title="case")
    fig.tight_layout()
    overlay = out / "intercalation_energy.png"
    write_figure(fig, overlay, dpi=120)
    return {"cases": panels, "overlay": overlay}


__all__ = ["CASES", "Config", "Result", "build", "central_edge", "plot", "run"]
