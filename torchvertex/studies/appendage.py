"""Appendage (docs/physics.md §6.4): a row of stiff cells on a row of floor cells, pulled by a
midline cable; an ensemble of replicas in one batch.

The paper's figure is not available; :class:`Config` states our reading of its legend. In
short: a flat sheet of soft *surrounding* cells holds a horizontal row of *appendage*
cells lying along (just below) a longer row of *floor* cells. The edges between appendage
and floor cells are the cable, whose tension ``T(φ) = 1.4 + 2 exp(−φ²/200)`` peaks where
the cable crosses the vertical line through the appendage's centre and is re-evaluated
every step from the current positions (an active parameter, see
:mod:`torchvertex.patterning`). The central cable edge shrinks, the appendage cell under it
intercalates away from the floor (a T1; the energy shows a kink), its neighbours close
over it and their cable edges move towards the midline, where they gain tension. Each
replica differs only in its seed: the seed draws the initial z-noise of the free vertices
and, under the paper's junction rule, the stochastic resolution of stubborn junctions
(:class:`~torchvertex.topology.StochasticResolution`), so the replicas share their main
features and differ in detail. ``Config.junctions`` chooses the rule: ``paper`` in Python
(``Config()``), ``resolve`` (merge, then split by force) in the app's
``experiment=appendage``; :class:`Config` says why.

Outputs (:func:`run`): a per-replica results table, the time series, the T1 event log, the
ensemble statistics of :mod:`torchvertex.stats`, a figure of the energy profiles with the
intercalation times marked and a rendering of the final 3D configurations.

The run directory belongs to the job (:func:`torchvertex.runner.claim_run_dir`): locked
while the study runs; another job's files there are refused
(:class:`~torchvertex.errors.ForeignJobError`) unless ``overwrite`` clears them first; the
same job again is a re-run (its old files are cleared: the ensemble has no resume). Every
table it writes carries the job's identity.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from matplotlib import colormaps
from matplotlib.figure import Figure

from .. import stats
from ..dynamics import DynamicsConfig, RunState
from ..energy import energy
from ..errors import ConfigError
from ..field_types import check_field_types
from ..geometry import max_height, tissue_geometry
from ..params import Params
from ..patterning import Pattern
from ..results import table_identity, write_figure, write_parquet, write_text
from ..rng import check_seed
from ..runner import Ensemble, Finished, locked, run_ensemble
from ..settings import JUNCTION_POLICIES, torch_dtype
from ..tissue import COLLAPSED, RUNNING, Tissue, check_batch_memory, hex_sheet, hex_sheet_sizes, state_bytes
from ..topology import StochasticResolution, T1Pass

TYPES = ("surrounding", "floor", "appendage")
SURROUNDING, FLOOR, APPENDAGE = 0, 1, 2

RESULT_COLUMNS = ["tissue", "replica", "seed", "z_noise", "cable_amp", "outcome", "reason", "t_end", "energy",
                  "energy_start", "height", "appendage_height", "n_t1", "n_t2", "n_attempts", "first_t1",
                  "appendage_floor_edges", "appendage_off_floor"]


def _default_dynamics() -> DynamicsConfig:
    return DynamicsConfig(integrator="euler", dt0=0.01, dt_max=0.01, max_step=0.01, t_max=60.0, force_tol=1e-5,
                          record_every=5, check_every=5)


@dataclass(frozen=True)
class Config:
    """Settings of the appendage study, with our reading of docs/physics.md §6.4.

    Sheet: ``nx × ny`` flat-top regular hexagons (hex_sheet: columns of cells, odd columns
    half a cell up) at the reference equilibrium side ℓ0, outer boundary fixed. Column
    ``i`` and row ``j`` count from the sheet's lower-left cell; ``c0 = nx // 2`` is the
    central column (it must be even, so that the central appendage cell's top edge is a
    horizontal cable edge whose midpoint lies on the midline). The *appendage* cells are
    the ``n_appendage`` cells of row ``appendage_row`` in the columns centred on ``c0``;
    the *floor* cells are the ``n_floor`` cells of row ``appendage_row + 1`` in the
    columns centred on ``c0``, so the floor row lies along the upper side of the appendage
    row and overhangs it by ``(n_floor − n_appendage) / 2`` cells at each end. Every
    other cell is *surrounding*.

    Mechanics (c = 0 everywhere):

    * appendage cells ``a = 1, b = 0.1`` (A0 = 3√3/2 for every type), σ = 1 between two
      appendage cells;
    * floor cells: not given by the legend; we give them the appendage's mechanics,
      ``a = 1, b = 0.1``, σ = 1 between two floor cells;
    * surrounding cells ``a = 0.1, b = 0.01``, σ = 0.1 between two surrounding cells and
      on the outer boundary. That is the reference scaled by 0.1, so its equilibrium side is
      ℓ0 and the fixed boundary is at equilibrium size;
    * floor–surrounding edges σ = 1.4; appendage–surrounding edges: not given; we take
      the same 1.4, so the stiff region (appendage ∪ floor) is ringed by σ = 1.4;
    * appendage–floor edges: the cable, ``T(φ) = cable_base + cable_amp exp(−φ²/cable_width)``
      with φ in degrees between the +y axis through the appendage centre (the centroid of
      the appendage cells at t = 0, fixed) and the line from that centre to the edge's
      midpoint. A T1 that turns a cable edge into an appendage–appendage edge drops its
      tension to 1: the appendage cell has left the floor.

    Out-of-plane seed: the free vertices start with a uniform z-noise in
    ``[−z_noise, z_noise]`` drawn from each replica's own seed (the first draw of its
    counter-based stream). Replica ``k`` has seed ``seed + k``. The default 0.02 is about
    2.6 % of ℓ0 ≈ 0.767: small enough that the sheet starts flat for all purposes, and it
    breaks the up–down symmetry so that an out-of-plane instability can grow.

    Topology: ``junctions`` (as ``topology.junctions`` of the other studies,
    docs/physics.md §3.7) chooses how short junctions are resolved, always with the
    default threshold ``2 σ η Δt``:

    * ``"paper"`` (the default of ``Config()`` in Python): the paper's rule, policy
      ``"stochastic"``: a junction that is short again within ``stubborn_steps`` steps of
      its last change is resolved with a flip probability ``flip_probability``, a random
      rotation of the new edge by up to ``max_angle`` degrees and a random length up to
      ``(1 + length_spread)`` × 2.2 × the old length
      (:class:`~torchvertex.topology.StochasticResolution`); with ``merge_after = n`` a
      stubborn junction that has made ``n`` attempts is merged into a 4-fold vertex
      instead (off by default; experiments/appendage/README.md says why);
    * ``"resolve"`` (the default of the app's ``experiment=appendage``,
      ``conf/experiment/appendage.yaml``): every short edge merges into a many-fold
      vertex, which splits by its forces when the split holds
      (:mod:`torchvertex.topology.junctions`); the stochastic settings are not used;
    * ``"energy"``: the paper's rule with the energy rule (a T1 kept only if it does not
      raise the energy, :mod:`torchvertex.flipcheck`).

    The two defaults differ as budding's do (``budding.Config()`` keeps ``TopologyConfig``'s
    ``paper``; its app config takes ``resolve``): the Python default reproduces the
    committed paper-rule tables of experiments/appendage and the tests written for them;
    the app's job takes the rule the evidence favours (experiments/appendage_resolve: 6 T1s
    per replica against 792–861, the midline floor cell still extruded, a kink of E(t) at
    each loss of floor contact, median height 1.00 against 0.50, no failure).
    ``max_events`` caps the candidate T1s per tissue and step (further short edges wait a
    step).

    Crushing: the cable converges on the midline and squeezes the floor cell there (after
    the central appendage cell has left the floor, that floor cell has two cable edges
    meeting at the midline). Its apical area shrinks towards zero, the model's picture of a
    floor cell slipping beneath the appendage. T1s on its short edges make it a triangle and
    a T2 extrudes it (``t2_area``, :mod:`torchvertex.extrusion`); the run goes on. With
    ``crush_fraction > 0`` (0 by default: off) a tissue instead stops as ``collapsed`` once
    any cell's area falls below ``crush_fraction · A0`` (checked every ``crush_every``
    topology passes).

    Dynamics (``dynamics``, the app's ``dynamics`` group applies: ``dynamics=heun``):
    by default displacement-limited explicit Euler (no vertex moves more than ``max_step``
    per step, ``dt ≤ dt_max``, first step ``dt_max``) up to ``t_max = 60``, or until the
    largest force is below ``force_tol``, checked and recorded every 5 steps. ``device``
    and ``dtype`` (the ``device`` group) say where and in which precision it runs.

    Run directory: ``overwrite`` clears another job's files there first instead of refusing
    them (:func:`torchvertex.runner.claim_run_dir`).
    """

    nx: int = 13
    ny: int = 10
    n_appendage: int = 5
    n_floor: int = 7
    appendage_row: int = 4
    replicas: int = 12
    seed: int = 0
    z_noise: float = 0.02
    appendage_a: float = 1.0
    appendage_b: float = 0.1
    appendage_sigma: float = 1.0
    floor_a: float = 1.0
    floor_b: float = 0.1
    floor_sigma: float = 1.0
    surrounding_a: float = 0.1
    surrounding_b: float = 0.01
    surrounding_sigma: float = 0.1
    floor_surrounding_sigma: float = 1.4
    appendage_surrounding_sigma: float = 1.4
    cable_base: float = 1.4
    cable_amp: float | tuple[float, ...] = 2.0
    cable_width: float = 200.0
    stubborn_steps: float = 20.0
    flip_probability: float = 0.5
    max_angle: float = 30.0
    length_spread: float = 1.0
    merge_after: int | None = None
    junctions: str = "paper"
    max_events: int = 16
    t2_area: float | None = 0.05
    crush_fraction: float = 0.0
    crush_every: int = 5
    dynamics: DynamicsConfig = field(default_factory=_default_dynamics)
    device: str = "cpu"
    dtype: str = "float64"
    overwrite: bool = False

    def __post_init__(self) -> None:
        check_field_types(self, "experiment")
        if self.nx < 5 or self.ny < 4:
            raise ConfigError(f"appendage.nx, ny must be at least 5 x 4, got {self.nx} x {self.ny}")
        if (self.nx // 2) % 2:
            raise ConfigError(f"appendage.nx = {self.nx} puts the central column nx // 2 = {self.nx // 2} in an "
                              "odd (shifted) column; choose nx with nx // 2 even (e.g. 9, 13, 17)")
        for name in ("n_appendage", "n_floor"):
            n = getattr(self, name)
            if n < 1 or n % 2 == 0:
                raise ConfigError(f"appendage.{name} must be a positive odd number (centred rows), got {n}")
        if self.n_floor > self.nx - 2 or self.n_appendage > self.n_floor:
            raise ConfigError(f"need n_appendage ({self.n_appendage}) <= n_floor ({self.n_floor}) <= nx - 2 "
                              f"({self.nx - 2})")
        if not 1 <= self.appendage_row <= self.ny - 3:
            raise ConfigError(f"appendage.appendage_row must lie in 1..{self.ny - 3} (floor row above it and "
                              f"surrounding cells around both), got {self.appendage_row}")
        if self.replicas < 1:
            raise ConfigError(f"appendage.replicas must be >= 1, got {self.replicas}")
        check_seed(self.seed, "experiment.seed")
        check_seed(self.seed + self.replicas - 1, "experiment.seed + replicas - 1 (the last replica's seed)")
        amps = self.cable_amp if isinstance(self.cable_amp, (list, tuple)) else (self.cable_amp,)
        if not amps or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                               for v in amps):
            raise ConfigError(f"appendage.cable_amp must be a number or a non-empty list of numbers, got "
                              f"{self.cable_amp!r}")
        if len(amps) > 1 or isinstance(self.cable_amp, (list, tuple)):
            object.__setattr__(self, "cable_amp", tuple(float(v) for v in amps))
        if not self.cable_width > 0:
            raise ConfigError(f"appendage.cable_width must be positive, got {self.cable_width}")
        if self.z_noise < 0:
            raise ConfigError(f"appendage.z_noise must be >= 0, got {self.z_noise}")
        if self.junctions not in JUNCTION_POLICIES:
            raise ConfigError(f"appendage.junctions = {self.junctions!r} (experiment.junctions); choose one of "
                              f"{JUNCTION_POLICIES}")
        torch_dtype(self.dtype)
        for name in ("max_events", "crush_every"):
            if getattr(self, name) < 1:
                raise ConfigError(f"appendage.{name} must be >= 1, got {getattr(self, name)}")
        if not 0 <= self.crush_fraction < 1:
            raise ConfigError(f"appendage.crush_fraction must lie in [0, 1), got {self.crush_fraction}")
        if torch.device(self.device).type == "cpu":  # a GPU batch is checked on the GPU, when it is built
            check_batch_memory(self.replicas * len(self.amps), state_bytes(*hex_sheet_sizes(self.nx, self.ny), 10,
                                                                           torch_dtype(self.dtype)),
                               "cpu", "experiment.replicas x len(cable_amp)")

    @property
    def amps(self) -> tuple[float, ...]:
        """The cable profile amplitudes of the job (one, or the list ``cable_amp``)."""
        return self.cable_amp if isinstance(self.cable_amp, tuple) else (float(self.cable_amp),)

    @property
    def seeds(self) -> list[int]:
        """Seed of each tissue of the batch: ``replicas`` seeds per amplitude (amplitudes outer)."""
        return [self.seed + k for _ in self.amps for k in range(self.replicas)]


# ----------------------------------------------------------------- building
def cell_types(config: Config) -> np.ndarray:
    """``(nx · ny,)`` type of each cell of the sheet (indices into :data:`TYPES`).

    Cell ``c`` of :func:`~torchvertex.hex_sheet` sits in column ``c // ny`` and row
    ``c % ny``.
    """
    col, row = np.divmod(np.arange(config.nx * config.ny), config.ny)
    c0 = config.nx // 2
    types = np.full(col.shape, SURROUNDING, dtype=np.int64)
    types[(row == config.appendage_row + 1) & (np.abs(col - c0) <= config.n_floor // 2)] = FLOOR
    types[(row == config.appendage_row) & (np.abs(col - c0) <= config.n_appendage // 2)] = APPENDAGE
    return types


def build(config: Config) -> tuple[Tissue, Pattern]:
    """The batch (``config.replicas`` sheets per cable amplitude, one seed each, z-noise
    drawn) and its pattern, the profile amplitude per tissue."""
    dtype = torch_dtype(config.dtype)
    B = len(config.seeds)
    tissue = hex_sheet(config.nx, config.ny, z_noise=config.z_noise, batch_size=B, seed=config.seeds,
                       device=config.device,
                       type_names=TYPES, dtype=dtype)
    types = torch.as_tensor(cell_types(config), device=tissue.device).expand(B, -1).clone()
    tissue = tissue.replace(cell_type=types)
    s, f, a = TYPES
    pat = Pattern.build(
        TYPES,
        cells={s: {"a": config.surrounding_a, "b": config.surrounding_b},
               f: {"a": config.floor_a, "b": config.floor_b},
               a: {"a": config.appendage_a, "b": config.appendage_b}},
        tension={(s, s): config.surrounding_sigma, (f, f): config.floor_sigma, (a, a): config.appendage_sigma,
                 (f, s): config.floor_surrounding_sigma, (a, s): config.appendage_surrounding_sigma,
                 (a, f): config.cable_base},
        profiles=[{"pair": (a, f), "base": config.cable_base, "amp": config.amps[0],
                   "width": config.cable_width}],
        dtype=dtype, device=config.device,
    )
    pat = pat.expand(B).with_centre_from(tissue, a)
    if len(config.amps) > 1:
        amp = torch.tensor(config.amps, dtype=dtype, device=tissue.device).repeat_interleave(config.replicas)
        pat = dataclasses.replace(pat, profiles=(dataclasses.replace(pat.profiles[0], amp=amp),))
    return tissue, pat


def t1_pass(config: Config, pattern: Pattern | None = None) -> T1Pass:
    """The T1 pass of the study's ``junctions`` rule (:class:`Config`, "Topology").

    ``"paper"``: policy ``"stochastic"`` with the study's stochastic settings, no pattern;
    ``"resolve"``: policy ``"resolve"``, the pattern giving the tension of a split's new
    edge; ``"energy"``: ``"stochastic"`` with the energy rule, judged with the pattern. All
    three with the study's ``t2_area`` and ``max_events``. ``pattern``: the run's pattern
    (:func:`build`; built from ``config`` when None and the rule needs one).
    """
    if config.junctions == "resolve":
        return T1Pass("resolve", pattern=build(config)[1] if pattern is None else pattern,
                      t2_area=config.t2_area, max_events=config.max_events)
    stochastic = StochasticResolution(window_steps=config.stubborn_steps, flip_probability=config.flip_probability,
                                      max_angle=config.max_angle, length_spread=config.length_spread,
                                      merge_after=config.merge_after)
    if config.junctions == "energy":
        return T1Pass("stochastic", stochastic=stochastic, pattern=build(config)[1] if pattern is None else pattern,
                      energy_rule=True, t2_area=config.t2_area, max_events=config.max_events)
    return T1Pass("stochastic", stochastic=stochastic, t2_area=config.t2_area, max_events=config.max_events)


class CrushedCellStop:
    """Topology hook: the T1 pass, then ``COLLAPSED`` for running tissues with a crushed cell.

    A cell is crushed when its area is below ``fraction · A0``; the test runs every
    ``every`` calls (tensor ops only, no host sync). ``events()`` is the T1 pass's log.
    """

    def __init__(self, t1: T1Pass, fraction: float, every: int) -> None:
        self.t1, self.fraction, self.every = t1, fraction, every
        self._calls = 0

    def __call__(self, tissue: Tissue, params: Params) -> Tissue:
        tissue = self.t1(tissue, params)
        self._calls += 1
        if self.fraction > 0 and self._calls % self.every == 0:
            area = tissue_geometry(tissue).area
            crushed = (area < self.fraction * params.A0).any(1) & (tissue.status == RUNNING)
            tissue = tissue.replace(status=torch.where(crushed, COLLAPSED, tissue.status))
        return tissue

    def events(self) -> pd.DataFrame:
        """The T1 event log (:meth:`~torchvertex.topology.T1Pass.events`)."""
        return self.t1.events()

    def sync(self, step: int) -> None:
        """Set the call counters (this hook's and the T1 pass's) to the run's ``step``."""
        self._calls = int(step)
        self.t1.sync(step)

    def take_events(self) -> pd.DataFrame:
        """The event log so far, then forgotten (:meth:`~torchvertex.topology.T1Pass.take_events`)."""
        return self.t1.take_events()

    def select(self, index: Sequence[int]) -> None:
        """Follow a compaction of the batch (:meth:`~torchvertex.topology.T1Pass.select`)."""
        self.t1.select(index)


def topology_pass(config: Config, pattern: Pattern | None = None) -> CrushedCellStop:
    """The study's topology hook: the T1 pass of ``config.junctions`` (:func:`t1_pass`, with
    the run's ``pattern``) and the crushed-cell stop."""
    return CrushedCellStop(t1_pass(config, pattern), config.crush_fraction, config.crush_every)


def dynamics(config: Config) -> DynamicsConfig:
    """The integrator settings of the study (``config.dynamics``)."""
    return config.dynamics


# ------------------------------------------------------------------ measures
def appendage_height(tissue: Tissue) -> torch.Tensor:
    """``[B]`` largest |z| of an appendage-cell vertex above the plane of the fixed boundary."""
    return max_height(tissue, vertices=tissue.vertices_of(tissue.cell_type == APPENDAGE))


def contacts(tissue: Tissue) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B]`` number of live appendage–floor edges and of appendage cells with no floor contact."""
    faces = tissue.edge_faces.long()
    t = tissue.edge_cell_types
    cable = tissue.type_pair_edges(FLOOR, APPENDAGE)
    touch = torch.zeros(tissue.batch_size, tissue.n_cells + 1, dtype=torch.long, device=tissue.device)
    app_side = torch.where(t == APPENDAGE, faces, tissue.n_cells)
    touch.scatter_add_(1, torch.where(cable.unsqueeze(-1), app_side, tissue.n_cells).flatten(1),
                       torch.ones_like(faces).flatten(1))
    touch = touch[:, :-1]
    off = ((tissue.cell_type == APPENDAGE) & (touch == 0)).sum(1)
    return cable.sum(1), off


# ---------------------------------------------------------------------- run
def measures(config: Config, e_start: np.ndarray) -> Callable[[Finished], dict[str, np.ndarray]]:
    """The study's result columns of finished replicas (see :func:`ensemble_of`)."""

    def measure(done: Finished) -> dict[str, np.ndarray]:
        ev = done.events
        t1 = ev[ev["kind"] == "t1"]
        first = t1.groupby("tissue")["time"].min()
        attempts = ev[ev["kind"].isin(["t1", "kept"])].groupby("tissue").size()
        n_cable, off = contacts(done.tissue)
        return {"energy_start": e_start[done.ids],
                "appendage_height": appendage_height(done.tissue).detach().cpu().double().numpy(),
                "n_attempts": attempts.reindex(done.ids).fillna(0).to_numpy(dtype=np.int64),
                "first_t1": first.reindex(done.ids).to_numpy(dtype=float),
                "appendage_floor_edges": n_cable.cpu().numpy().astype(np.int64),
                "appendage_off_floor": off.cpu().numpy().astype(np.int64)}

    return measure


class HeightSamples:
    """Observer: the appendage height of every replica at every check (``tissue, step, t,
    appendage_height``)."""

    def __init__(self) -> None:
        self.samples: list[pd.DataFrame] = []

    def __call__(self, state: RunState, ids: np.ndarray) -> None:
        t = state.tissue
        self.samples.append(pd.DataFrame({"tissue": ids, "step": state.step, "t": t.t.detach().cpu().double().numpy(),
                                          "appendage_height": appendage_height(t).detach().cpu().double().numpy()}))

    def table(self) -> pd.DataFrame:
        """The samples, one row per replica and distinct time."""
        df = pd.concat(self.samples, ignore_index=True).sort_values(["step", "tissue"], kind="stable")
        return df.drop_duplicates(["tissue", "t"]).reset_index(drop=True)


def ensemble_of(config: Config) -> tuple[Ensemble, HeightSamples]:
    """The job for :func:`torchvertex.runner.run_ensemble` and its height observer.

    Results (:data:`RESULT_COLUMNS`, deterministic given the seeds): ``tissue``/``replica``
    index in the batch; ``seed``; the parameters ``z_noise`` and ``cable_amp``; the runner's
    ``outcome, reason, t_end, energy, height, n_t1, n_t2``; ``energy_start``;
    ``appendage_height`` (largest |z| of an appendage-cell vertex above the plane of the
    fixed boundary); ``n_attempts`` (logged T1s and stochastic attempts that kept the
    neighbours); ``first_t1`` (time of the first T1, NaN when none);
    ``appendage_floor_edges`` and ``appendage_off_floor`` (live cable edges, appendage
    cells without floor contact, at the end).
    """
    tissue, pat = build(config)
    e_start = energy(tissue, pat.resolve(tissue)).detach().cpu().double().numpy()
    B = tissue.batch_size
    table = pd.DataFrame({"tissue": np.arange(B), "replica": np.arange(B) % config.replicas,
                          "seed": tissue.seed.cpu().numpy().astype(np.int64), "z_noise": config.z_noise,
                          "cable_amp": np.repeat(config.amps, config.replicas)})
    heights = HeightSamples()
    ens = Ensemble(tissue, pat, table, topology=topology_pass(config, pat), measures=measures(config, e_start),
                   observe=heights)
    return ens, heights


def run(config: Config = Config(), out_dir: str | Path | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the ensemble in one batch through :func:`torchvertex.runner.run_ensemble`; write
    its tables and figures into ``out_dir``.

    Returns ``{"results", "timeseries", "events", "appendage_height", "stats", "figures",
    "tissue", "pattern", "steps", "wall_time"}``. ``results`` has one row per replica
    (:data:`RESULT_COLUMNS`); ``timeseries`` the runner's columns plus ``energy_change``
    (E − E(0)); ``appendage_height`` is ``tissue, step, t, appendage_height`` sampled every
    ``record_every`` steps; ``stats`` the tables of :func:`torchvertex.stats.ensemble_report`;
    ``figures`` the ``energy_profiles``, ``final_3d`` (close-up of the most raised replica)
    and ``final_3d_all`` (every replica) figures. Files in ``out_dir``: the runner's
    standard outputs, ``appendage_height.parquet``, ``appendage_config.json``, ``stats/``
    and ``<figure>.png``. ``wall_time`` (seconds) is kept out of the results table so that
    the table is reproducible bit for bit. ``out_dir`` is locked and claimed for the job
    (module docstring).

    Raises:
        ForeignJobError: ``out_dir`` holds another job's files and ``config.overwrite`` is off.
        RunDirectoryBusyError: another live job holds ``out_dir``.
    """
    with locked(out_dir):
        return _run(config, out_dir, progress)


def _run(config: Config, out_dir: str | Path | None, progress: bool) -> dict[str, Any]:
    """:func:`run` with the run directory locked."""
    t0 = time.perf_counter()
    ens, heights = ensemble_of(config)
    sol = run_ensemble(ens, dynamics(config), out_dir, save_geometry=False, config=config, progress=progress,
                       overwrite=config.overwrite)
    results = sol.results[RESULT_COLUMNS]
    e_start = dict(zip(results["tissue"], results["energy_start"], strict=True))
    ts = sol.timeseries.copy()
    ts["energy_change"] = ts["energy"] - ts["tissue"].map(e_start)
    hz = heights.table()[["tissue", "step", "t", "appendage_height"]]
    report = stats.ensemble_report(results, sol.events, ts, by=("cable_amp",) if len(config.amps) > 1 else (),
                                   rng=config.seed)
    tables = {k: v for k, v in report.items() if isinstance(v, pd.DataFrame)}
    top = int(results["appendage_height"].to_numpy().argmax())
    pat = ens.source
    figures = {"energy_profiles": plot_energy_profiles(ts, sol.events),
               "final_3d": plot_close_up(sol.tissue, pat, top), "final_3d_all": plot_final(sol.tissue, pat)}
    wall = time.perf_counter() - t0
    if out_dir is not None:
        out = Path(out_dir)
        write_text(json.dumps(dataclasses.asdict(config), indent=2), out / "appendage_config.json")
        for table, name in ((results, "results"), (ts, "timeseries")):  # keep the runner's job identity
            write_parquet(table, out / f"{name}.parquet", table_identity(out / f"{name}.parquet"))
        write_parquet(hz, out / "appendage_height.parquet",
                      {**(table_identity(out / "results.parquet") or {}), "table": "appendage_height"})
        stats.write_outputs(report, out / "stats")
        for name, fig in figures.items():
            write_figure(fig, out / f"{name}.png", dpi=120)
    return {"results": results, "timeseries": ts, "events": sol.events, "appendage_height": hz, "stats": tables,
            "figures": figures, "tissue": sol.tissue, "pattern": pat, "steps": sol.summary["steps"],
            "wall_time": wall}


# ------------------------------------------------------------------ figures
def plot_energy_profiles(timeseries: pd.DataFrame, events: pd.DataFrame) -> Figure:
    """``E(t) − E(0)`` of every replica overlaid, T1 times marked (dots) and stochastic
    attempts that kept the neighbours marked (crosses); below, the number of T1s."""
    fig = Figure(figsize=(8, 6.5), layout="constrained")
    ax, ax2 = fig.subplots(2, 1, sharex=True, height_ratios=(3, 1))
    n = timeseries["tissue"].nunique()
    cmap = colormaps["tab20" if n > 10 else "tab10"].resampled(max(n, 1))
    for k, (b, sub) in enumerate(timeseries.groupby("tissue", sort=True)):
        colour = cmap(k)
        t = np.concatenate([[0.0], sub["t"].to_numpy(dtype=float)])
        e = np.concatenate([[0.0], sub["energy_change"].to_numpy(dtype=float)])
        ax.plot(t, e, color=colour, lw=1.0, label=f"replica {b}")
        ax2.step(t, np.concatenate([[0.0], sub["n_t1"].to_numpy(dtype=float)]), where="post", color=colour, lw=1.0)
        ev = events[events["tissue"] == b] if len(events) else events
        for kind, marker in (("t1", "o"), ("kept", "x")):
            times = ev.loc[ev["kind"] == kind, "time"].to_numpy(dtype=float) if len(ev) else np.zeros(0)
            if times.size:
                ax.plot(times, np.interp(times, t, e), marker, color=colour, ms=4,
                        mfc="none" if kind == "kept" else colour)
    t1_times = events.loc[events["kind"] == "t1", "time"].to_numpy(dtype=float) if len(events) else np.zeros(0)
    if t1_times.size:
        _zoom_first_t1(ax, timeseries, float(t1_times.min()), cmap)
    ax.set_ylabel("E(t) − E(0)")
    ax.set_title("appendage replicas: energy (o: T1, x: stochastic attempt that kept the neighbours)",
                 fontsize="medium")
    ax.legend(fontsize="x-small", ncol=3)
    ax2.set_xlabel("time")
    ax2.set_ylabel("T1s")
    return fig


def _zoom_first_t1(ax: Any, timeseries: pd.DataFrame, t_first: float, cmap: Any, before: float = 0.3,
                   after: float = 0.6) -> None:
    """Inset of the energy around the first T1 of the ensemble (its kink)."""
    inset = ax.inset_axes((0.3, 0.42, 0.32, 0.4))
    for k, (_, sub) in enumerate(timeseries.groupby("tissue", sort=True)):
        near = sub[(sub["t"] >= t_first - before) & (sub["t"] <= t_first + after)]
        inset.plot(near["t"], near["energy_change"], color=cmap(k), lw=0.8, marker=".", ms=2)
    inset.axvline(t_first, color="k", lw=0.6, ls=":")
    inset.set_title("first T1 (dotted)", fontsize="x-small")
    inset.tick_params(labelsize="x-small")


def _region(tissue: Tissue, b: int, margin: float = 1.5) -> np.ndarray:
    """``(2, 3)`` box around the floor and appendage cells of tissue ``b``."""
    x = tissue.x[b].detach().cpu().double().numpy()
    sel = ((tissue.cell_type[b] != SURROUNDING).unsqueeze(-1) & tissue.loop_mask[b]).cpu().numpy()
    pts = x[tissue.loops[b].cpu().numpy()[sel]]
    lo, hi = pts.min(0), pts.max(0)
    lo[:2] -= margin
    hi[:2] += margin
    return np.stack([lo, hi])


def plot_close_up(tissue: Tissue, pat: Pattern, b: int = 0, z_scale: float = 6.0) -> Figure:
    """Tissue ``b`` at the end: a 3D close-up of the patterned region (z exaggerated
    ``z_scale`` times, edges coloured by tension) and its top view
    (:mod:`torchvertex.render`)."""
    from ..render import plot_tissue_3d, plot_top_view

    fig = Figure(figsize=(12, 5), layout="constrained")
    lim = _region(tissue, b)
    ax3 = fig.add_subplot(1, 2, 1, projection="3d")
    plot_tissue_3d(tissue, b, pat, ax=ax3, limits=lim, z_scale=z_scale, elev=25, azim=-70, colorbar=False)
    ax3.set_title(f"replica {b}, final 3D shape (z × {z_scale:g})", fontsize="medium")
    ax2 = fig.add_subplot(1, 2, 2)
    plot_top_view(tissue, b, pat, ax=ax2, limits=lim)
    ax2.set_title(f"replica {b}, top view", fontsize="medium")
    return fig


def plot_final(tissue: Tissue, pat: Pattern, indices: list[int] | None = None) -> Figure:
    """The final 3D configuration of the replicas side by side (at most 12), with
    :func:`torchvertex.render.plot_batch`."""
    from ..render import plot_batch

    idx = list(range(min(tissue.batch_size, 12))) if indices is None else indices
    return plot_batch(tissue, pat, indices=idx, view="3d", ncols=4, z_scale=3.0)


__all__ = ["Config", "CrushedCellStop", "RESULT_COLUMNS", "TYPES", "appendage_height", "build", "cell_types",
           "contacts", "dynamics", "ensemble_of", "measures", "plot_close_up", "plot_energy_profiles", "plot_final",
           "run", "t1_pass", "topology_pass"]

