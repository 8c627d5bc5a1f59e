"""Growth-driven folding: a proliferating patch in a fixed sheet (docs/physics.md §6.6 and
"Growth, division and apoptosis").

A roughly circular patch of cells at the centre of a hexagonal sheet grows (each patch
cell's preferred area ``A0`` rises as ``e^{g τ}``, ``τ`` its age) and divides, while the
cells around it neither grow nor divide and the sheet's outer boundary is fixed at its
equilibrium size. The patch is compressed by its own growth; in 3D it may leave the plane
(buckle, fold, bud), resisted by the bending stiffness ``c``; its 2D-confined twin (the same
seed, z held at 0) can only crowd in the plane.

One job is one batch: every ``g × c × seed`` in 3D and (``compare_2d``) again in 2D, as ``B``
tissues through the runner's work queue (:func:`torchvertex.runner.run_ensemble`).

**Mechanics.** Every cell and edge has the reference values (docs/physics.md §4: a = 1,
b = 0.1, σ = 1, A0 = 3√3/2), bending ``c`` between every pair of adjacent cells; the sheet is
built at the reference equilibrium side ℓ0 with its boundary fixed there; the free vertices
of a 3D tissue start with a uniform z-noise of amplitude ``tissue.z_noise``, and those of
both twins with the same uniform in-plane noise of amplitude ``xy_noise`` (drawn from the
tissue's counter-based stream). Why the in-plane noise: from the exact flat equilibrium
(velocity 0) the step controller's secant stiffness ``|Δv| / |Δx|`` counts the velocity
that the growing ``A0`` creates as stiffness, over a displacement of rounding size, and the
2D twin failed at its second step ("step size underflow"); off equilibrium by ``xy_noise``
it runs (``experiments/growth_folding/README.md``).

**Growth and division** (:mod:`torchvertex.growth`). Trigger ``"clock"``: each patch cell
divides at the end of a cycle of gamma-distributed duration (shape ``cycle_shape``) of mean
``ln 2 / g``, so that an unconstrained cell doubles its ``A0`` over one mean cycle and its
daughters start from half of it; ``"area"``: a patch cell divides once its area reaches
``division_area · A0``. Direction ``"long"`` (Hertwig) or ``"random"``. At ``g = 0`` a patch
neither grows nor divides: the control. The growth tables are per cell type, so each value
of ``g`` has its own patch type (``patch_0, patch_1, ...``: ``g[k]`` grows the cells of type
``patch_k``; mechanics identical) and every tissue of the batch shares one life cycle.

**Capacity.** Each tissue gets spare slots for ``ceil(capacity_factor · n_patch · (e^{g t} − 1))``
divisions, ``g`` the largest rate and ``t = dynamics.t_max`` (the expected divisions of an
unconstrained patch that grows exponentially at ``g``, with a margin); a tissue that runs
out stops ``failed`` with reason "division capacity exhausted".

**Measures** (columns of ``results.parquet``, :data:`RESULT_COLUMNS`):

* ``onset_time``, ``onset_n_patch``: the first recorded time (every ``record_every`` steps)
  at which the sheet's height (the largest |z| of a vertex above the fixed boundary's
  plane, the runner's ``height``) exceeds ``onset_threshold = onset_height · d``, ``d`` the
  initial cells' equivalent-disc diameter ``2√(Ā/π)``, and the live patch cells then;
  NaN where it never does (``folded`` false);
* ``height`` (runner's, final), ``patch_height`` (largest |z| of a patch vertex),
  ``patch_radius`` (``√(A_xy/π)``, ``A_xy`` the patch's area projected on the plane),
  ``aspect = patch_height / patch_radius``, ``fold_sign`` (+1 / −1: the side of the
  boundary plane the most displaced patch vertex lies on; 0 when flat), ``n_lobes`` (the
  connected groups of patch cells whose centroid lies at least half the largest patch
  centroid displacement from the plane, on one side: 1 is one bud, more are several folds;
  0 when the patch is flat, below ``onset_threshold``), ``crowding`` (the patch's area over
  the sum of its cells' ``A0``: below 1 the patch is compressed), ``n_patch_end``, ``n_div``.

Outputs in ``out_dir``: the runner's standard files (``timeseries.parquet`` gains
``n_patch``, the live patch cells at each record), ``growth_config.json``, ``onset.csv``
(:func:`onset_table`), ``summary.png`` (:func:`plot_summary`) and, with ``trajectory_every``,
``trajectory.h5``, ``movie.gif`` and ``frames.png`` of one 3D run (:func:`write_movie`).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from .. import rng
from ..boundary import confine_to_plane
from ..dynamics import DynamicsConfig
from ..errors import ConfigError
from ..field_types import check_field_types
from ..geometry import max_height, tissue_geometry
from ..growth import MAX_GAMMA_SHAPE, GrowthConfig
from ..patterning import Pattern
from ..results import table_identity, write_csv, write_figure, write_parquet, write_text
from ..rng import check_seed
from ..runner import Ensemble, Finished, locked, run_ensemble, write_job_files
from ..settings import PinchConfig, SheetConfig, TopologyConfig, torch_dtype
from ..tissue import Tissue, patch_cells

log = logging.getLogger(__name__)

TRIGGERS = ("clock", "area")
DIRECTIONS = ("long", "random")

RESULT_COLUMNS = ["tissue", "dim", "g", "c", "seed", "nx", "ny", "patch_radius", "n_patch", "capacity",
                  "onset_threshold", "outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "n_t2",
                  "n_div", "n_patch_end", "folded", "onset_time", "onset_n_patch", "patch_height",
                  "patch_radius_end", "aspect", "fold_sign", "n_lobes", "crowding"]

#: Columns of :func:`onset_table` after the group keys ``dim, g, c``.
ONSET_COLUMNS = ["runs", "folded", "folded_lo", "folded_hi", "onset_time", "onset_time_lo", "onset_time_hi",
                 "onset_n_patch", "onset_n_patch_lo", "onset_n_patch_hi", "height", "height_lo", "height_hi",
                 "aspect", "n_lobes", "n_div", "crowding"]


def _default_dynamics() -> DynamicsConfig:
    return DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=20.0, force_tol=1e-3, compile=False,
                          min_area=1e-4, record_every=20, check_every=100)


def _default_sheet() -> SheetConfig:
    return SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.05, max_sides=16)


def _default_topology() -> TopologyConfig:
    return TopologyConfig(min_threshold=0.05, t2_area=0.05, pinch=PinchConfig(enabled=False))


@dataclass(frozen=True)
class Config:
    """A growth-folding ensemble: every run of ``g × c × seeds`` (and its 2D twin) in one batch.

    Attributes:
        g: growth rates of the patch's ``A0`` (1/time; a value or a list; 0 is the control).
        c: bending stiffness between adjacent cells (a value or a list).
        n_seeds: seeds per point, ``seed, seed + 1, ...``.
        seed: the first seed.
        trigger: ``"clock"`` (cycle of mean ``ln 2 / g``) or ``"area"`` (at ``division_area · A0``).
        cycle_shape: the gamma cycle's integer shape (coefficient of variation ``1/√k``).
        division_area: the ``"area"`` trigger's area, a multiple of the reference ``A0``.
        direction: ``"long"`` (Hertwig's rule) or ``"random"``.
        xy_noise: amplitude of the uniform in-plane noise of the free vertices (length; both
            twins alike; module docstring).
        onset_height: the fold onset threshold in initial cell diameters (module docstring).
        capacity_factor: margin on the expected divisions per tissue (module docstring).
        divide_every: steps between the pass's division checks
            (:class:`~torchvertex.topology.T1Pass` ``divide_every``; a due cell divides at most
            ``divide_every · dt`` late). 1: every step.
        max_divisions: the most spare division slots a tissue may be given (a guard on
            ``g · t_max``).
        compare_2d: also run every tissue confined to the plane (``dim = 2`` rows).
        batch_size: slots of the work queue (None: every run at once).
        checkpoint_every: steps between checkpoints (0: none); the same job re-run resumes.
        resume: continue the job in its output directory.
        run_dir: the app's output directory (None: ``outputs/growth/<date>_<time>``).
        overwrite: clear a run directory that holds another job's files.
        tissue: the sheet and its patch. dynamics: integrator and ``t_max``.
        topology: T1 policy, T2 (pinch detection is off: a growing patch is not a budding ring).
        device, dtype: where and in which precision to run.
        save_geometry: write ``final_geometry.npz`` and ``final.h5``.
        compact_every: steps per round; stopped tissues leave the batch between rounds.
        trajectory_every: steps between frames of ``trajectory.h5`` (0: none, no movie).
        movie_g: the growth rate of the run shown in the movie (None: the largest ``g``),
            at the first ``c`` and the first seed, in 3D.
    """

    g: float | tuple[float, ...] = (0.0, 0.05, 0.1)
    c: float | tuple[float, ...] = (0.0, 0.2)
    n_seeds: int = 2
    seed: int = 0
    trigger: str = "clock"
    cycle_shape: int = 8
    division_area: float = 2.0
    direction: str = "long"
    xy_noise: float = 0.01
    onset_height: float = 0.5
    capacity_factor: float = 1.5
    divide_every: int = 1
    max_divisions: int = 2000
    compare_2d: bool = True
    batch_size: int | None = None
    checkpoint_every: int = 0
    resume: bool = True
    run_dir: str | None = None
    overwrite: bool = False
    tissue: SheetConfig = field(default_factory=_default_sheet)
    dynamics: DynamicsConfig = field(default_factory=_default_dynamics)
    topology: TopologyConfig = field(default_factory=_default_topology)
    device: str = "cpu"
    dtype: str = "float64"
    save_geometry: bool = True
    compact_every: int = 200
    trajectory_every: int = 0
    movie_g: float | None = None

    def __post_init__(self) -> None:
        check_field_types(self, "experiment")
        for name, ok, rule in (("g", lambda v: v >= 0, ">= 0"), ("c", lambda v: v >= 0, ">= 0")):
            values = _floats(getattr(self, name), f"experiment.{name}")
            if len(set(values)) != len(values) or not all(ok(v) for v in values):
                raise ConfigError(f"experiment.{name} must hold distinct numbers {rule}, got {list(values)}")
            object.__setattr__(self, name, values)
        if self.n_seeds < 1:
            raise ConfigError(f"experiment.n_seeds must be >= 1, got {self.n_seeds}")
        check_seed(self.seed, "experiment.seed")
        check_seed(self.seed + self.n_seeds - 1, "experiment.seed + n_seeds - 1 (the last seed)")
        for name, options in (("trigger", TRIGGERS), ("direction", DIRECTIONS)):
            if getattr(self, name) not in options:
                raise ConfigError(f"experiment.{name} = {getattr(self, name)!r}; choose one of {options}")
        for name, lo in (("division_area", 1.0), ("onset_height", 0.0), ("capacity_factor", 0.0)):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > lo):
                raise ConfigError(f"experiment.{name} must be a finite number > {lo:g}, got {v!r}")
        if not (math.isfinite(self.xy_noise) and self.xy_noise >= 0):
            raise ConfigError(f"experiment.xy_noise must be a finite length >= 0, got {self.xy_noise!r}")
        for name, lo in (("compact_every", 0), ("checkpoint_every", 0), ("trajectory_every", 0), ("max_divisions", 1),
                         ("divide_every", 1)):
            if getattr(self, name) < lo:
                raise ConfigError(f"experiment.{name} must be >= {lo}, got {getattr(self, name)}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"experiment.batch_size must be >= 1 or null (every run at once), got {self.batch_size}")
        for name in ("compact_every", "trajectory_every"):
            if getattr(self, name) % self.dynamics.check_every:
                raise ConfigError(f"experiment.{name} = {getattr(self, name)} must be a multiple of "
                                  f"experiment.dynamics.check_every = {self.dynamics.check_every}")
        if self.movie_g is not None and self.movie_g not in self.g:
            raise ConfigError(f"experiment.movie_g = {self.movie_g} is not one of experiment.g = {list(self.g)}")
        if not 1 <= self.cycle_shape <= MAX_GAMMA_SHAPE:
            raise ConfigError(f"experiment.cycle_shape must be an integer 1..{MAX_GAMMA_SHAPE}, got {self.cycle_shape}")
        if self.divisions > self.max_divisions:
            raise ConfigError(f"experiment: the largest g = {max(self.g)} over dynamics.t_max = {self.dynamics.t_max} "
                              f"needs {self.divisions} division slots per tissue, more than experiment.max_divisions "
                              f"= {self.max_divisions}; lower g or t_max, or raise max_divisions")
        torch_dtype(self.dtype)

    @property
    def n_patch(self) -> int:
        """Patch cells of the initial sheet."""
        return int(patch_cells(self.tissue.nx, self.tissue.ny, self.tissue.patch_radius).sum())

    @property
    def divisions(self) -> int:
        """Spare division slots per tissue (module docstring, **Capacity**)."""
        grow = math.expm1(min(max(self.g) * self.dynamics.t_max, 50.0))
        return math.ceil(self.capacity_factor * self.n_patch * grow) + (8 if max(self.g) > 0 else 0)

    @property
    def type_names(self) -> tuple[str, ...]:
        """The cell types: ``outside`` and one patch type per growth rate."""
        return ("outside", *(f"patch_{k}" for k in range(len(self.g))))


def _floats(value: Any, where: str) -> tuple[float, ...]:
    """A value or a list of numbers as a non-empty tuple of floats."""
    items = value if isinstance(value, (list, tuple)) else (value,)
    if not items:
        raise ConfigError(f"{where} must be a number or a non-empty list of numbers")
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where} must hold finite numbers, got {v!r}")
    return tuple(float(v) for v in items)


def ensemble(config: Config) -> pd.DataFrame:
    """The job's runs, one row each (``tissue, dim, g, c, seed``): the 3D runs (``g``, then
    ``c``, seeds innermost), then their 2D twins in the same order."""
    dims = (3, 2) if config.compare_2d else (3,)
    seeds = range(config.seed, config.seed + config.n_seeds)
    rows = [(d, g, c, s) for d in dims for g in config.g for c in config.c for s in seeds]
    df = pd.DataFrame(rows, columns=["dim", "g", "c", "seed"])
    df.insert(0, "tissue", np.arange(len(df)))
    return df


def growth_config(config: Config) -> GrowthConfig:
    """The life cycle of the job's types: ``patch_k`` grows at ``g[k]`` and divides (none at 0)."""
    names = config.type_names[1:]
    rates = {n: g for n, g in zip(names, config.g, strict=True) if g > 0}
    if not rates:
        return GrowthConfig()
    A0 = A0_REFERENCE
    if config.trigger == "clock":
        mean = {n: math.log(2) / g for n, g in rates.items()}
        return GrowthConfig(growth_rate=rates, trigger="clock", cycle_mean=mean, cycle_shape=float(config.cycle_shape),
                            direction=config.direction)
    return GrowthConfig(growth_rate=rates, trigger="area", division_area={n: config.division_area * A0 for n in rates},
                        direction=config.direction)


def pattern(config: Config, c: float) -> Pattern:
    """The pattern of one tissue at bending ``c`` (reference mechanics for every type; batch 1)."""
    return Pattern.build(config.type_names, default_bending=c, dtype=torch_dtype(config.dtype),
                         device=config.device).with_life(growth_config(config))


def build(config: Config) -> tuple[Tissue, Pattern, pd.DataFrame]:
    """The initial batch (clocks started, spare slots added), its stacked pattern and the
    ensemble table (:func:`ensemble`)."""
    table = ensemble(config)
    dtype = torch_dtype(config.dtype)
    parts = []
    for dim in (3, 2):
        rows = table[table["dim"] == dim]
        if rows.empty:
            continue
        sheet = _jitter(config.tissue.build(rows["seed"].tolist(), dtype=dtype, device=config.device),
                        config.xy_noise)
        if dim == 2:
            flat = torch.cat([sheet.x[..., :2], torch.zeros_like(sheet.x[..., 2:])], -1)
            sheet = confine_to_plane(sheet.replace(x=flat))
        k = torch.as_tensor([config.g.index(g) for g in rows["g"]], device=sheet.device)
        parts.append(sheet.replace(cell_type=torch.where(sheet.cell_type == 1, 1 + k.unsqueeze(1), 0),
                                   type_names=config.type_names))
    tissue = parts[0] if len(parts) == 1 else Tissue.stack(parts)
    pat = Pattern.stack([pattern(config, c) for c in table["c"]])
    tissue = pat.life.start(tissue.with_capacity(config.divisions))
    return tissue, pat, table


def _jitter(sheet: Tissue, amplitude: float) -> Tissue:
    """``sheet`` with its free vertices moved in x and y by uniform noise in ``[−amplitude,
    amplitude]`` (one draw of each tissue's stream: the same in a tissue's 3D and 2D twins)."""
    u = rng.uniform(sheet.seed, sheet.rng_counter, (sheet.n_vertices, 2), sheet.dtype)
    d = (2 * u - 1) * amplitude * sheet.free[..., :2]
    return sheet.replace(x=torch.cat([sheet.x[..., :2] + d, sheet.x[..., 2:]], -1), rng_counter=sheet.rng_counter + 1)


def topology_pass(config: Config, pat: Pattern) -> Any:
    """The T1/T2 pass of ``config.topology`` with the divisions of ``pat.life``.

    :meth:`~torchvertex.settings.TopologyConfig.build` takes no life cycle, so it is set on
    the pass it builds (the attribute :class:`~torchvertex.topology.T1Pass` keeps it in; the
    runner follows its ``[B, T]`` table of ``A0`` through compactions), and so is
    ``config.divide_every``."""
    tp = config.topology.build(config.dynamics.mobility, pat, patch=config.type_names[1],
                               compile=bool(config.dynamics.compile))
    tp.life = pat.life
    tp.divide_every = config.divide_every
    return tp


def _lobes(tissue: Tissue, patch: torch.Tensor, zc: torch.Tensor) -> torch.Tensor:
    """``[B]`` connected groups of patch cells (``patch [B, C]``) whose centroid height ``zc
    [B, C]`` is at least half the largest, on one side of the plane (labels spread across
    shared edges until they settle; end-of-run measure, not per step)."""
    B, C = patch.shape
    top = torch.where(patch, zc.abs(), 0.0).amax(1, keepdim=True)
    side = torch.sign(zc)
    raised = patch & (zc.abs() >= 0.5 * top) & (top > 0)
    faces = tissue.edge_faces.long()
    a, b = faces[..., 0].clamp_min(0), faces[..., 1].clamp_min(0)
    link = tissue.interior_edges & raised.gather(1, a) & raised.gather(1, b) & (side.gather(1, a) == side.gather(1, b))
    big = torch.full((B, C), C, dtype=torch.long, device=tissue.device)
    label = torch.where(raised, torch.arange(C, device=tissue.device).expand(B, C), big)
    for _ in range(C):
        la, lb = label.gather(1, a), label.gather(1, b)
        m = torch.where(link, torch.minimum(la, lb), C)
        new = label.scatter_reduce(1, a, m, "amin").scatter_reduce(1, b, m, "amin")
        if torch.equal(new, label):
            break
        label = new
    own = torch.arange(C, device=tissue.device).expand(B, C)
    return (raised & (label == own)).sum(1)


def shape_measures(tissue: Tissue, threshold: float) -> dict[str, np.ndarray]:
    """The final shape of each tissue's patch (cells of any type but ``outside``): ``[B]``
    arrays ``n_patch_end, patch_height, patch_radius_end, aspect, fold_sign, n_lobes``
    (module docstring; lengths in the model's unit); a patch lower than ``threshold`` (the
    onset threshold) is flat: ``fold_sign = n_lobes = 0``."""
    patch = (tissue.cell_type > 0) & tissue.cell_alive
    x = tissue.x.detach()
    geo = tissue_geometry(tissue, x)
    verts = tissue.vertices_of(patch)
    fixed = (~tissue.free[..., 2]).to(x.dtype)
    z_ref = (x[..., 2] * fixed).sum(1) / fixed.sum(1).clamp_min(1)
    dz = x[..., 2] - z_ref.unsqueeze(1)
    h = max_height(tissue, x, verts)
    k = torch.where(verts, dz.abs(), -1.0).argmax(1, keepdim=True)
    raised = h > threshold
    sign = torch.where(raised, torch.sign(dz.gather(1, k).squeeze(1)), 0.0)
    radius = torch.sqrt(torch.where(patch, geo.vector_area[..., 2].abs(), 0.0).sum(1) / math.pi)
    zc = geo.centroids(tissue.loop_mask)[..., 2] - z_ref.unsqueeze(1)
    return {"n_patch_end": patch.sum(1).cpu().numpy(), "patch_height": h.cpu().numpy(),
            "patch_radius_end": radius.cpu().numpy(),
            "aspect": (h / radius.clamp_min(torch.finfo(x.dtype).tiny)).cpu().numpy(),
            "fold_sign": sign.cpu().numpy().astype(np.int64),
            "n_lobes": torch.where(raised, _lobes(tissue, patch, zc), 0).cpu().numpy()}


def measures(config: Config, threshold: float, area_ratio: float) -> Any:
    """The study's result columns of finished tissues: :func:`shape_measures` (``threshold``
    the onset threshold), ``n_div`` and ``crowding``, the patch's area over the sum of its
    cells' ``A0``, relative to the same ratio ``area_ratio`` of the initial sheet (1 at the
    start; below 1 the patch is compressed against its targets)."""

    def measure(done: Finished) -> dict[str, np.ndarray]:
        t = done.tissue
        out = shape_measures(t, threshold)
        patch = (t.cell_type > 0) & t.cell_alive
        area = torch.where(patch, tissue_geometry(t, t.x.detach()).area, 0.0).sum(1)
        A0 = torch.where(patch, done.params.A0.expand_as(patch), 0.0).sum(1)
        out["crowding"] = (area / A0.clamp_min(torch.finfo(area.dtype).tiny) / area_ratio).cpu().numpy()
        out["n_div"] = t.n_div.cpu().numpy()
        return out

    return measure


#: The reference preferred area ``3√3/2`` (docs/physics.md §4).
A0_REFERENCE = 1.5 * math.sqrt(3)


def initial_area(config: Config) -> float:
    """The mean cell area ``Ā`` of the initial sheet (flat, before any noise)."""
    sheet = config.tissue.build([0], dtype=torch_dtype(config.dtype))
    flat = sheet.replace(x=torch.cat([sheet.x[..., :2], torch.zeros_like(sheet.x[..., 2:])], -1))
    return float(tissue_geometry(flat).area[0][flat.cell_alive[0]].mean())


def onset_threshold(config: Config) -> float:
    """The fold threshold: ``onset_height`` initial cell diameters ``2√(Ā/π)`` (model units)."""
    return config.onset_height * 2 * math.sqrt(initial_area(config) / math.pi)


def ensemble_of(config: Config) -> Ensemble:
    """The job as the runner takes it."""
    tissue, pat, table = build(config)
    table = table.assign(nx=config.tissue.nx, ny=config.tissue.ny, patch_radius=config.tissue.patch_radius,
                         n_patch=config.n_patch, capacity=config.divisions, onset_threshold=onset_threshold(config))
    meas = measures(config, onset_threshold(config), initial_area(config) / A0_REFERENCE)
    return Ensemble(tissue, pat, table, topology=topology_pass(config, pat), measures=meas)


def patch_counts(timeseries: pd.DataFrame, events: pd.DataFrame, n_patch: int) -> pd.Series:
    """The live patch cells at each time-series row: ``n_patch`` at the start, plus the
    divisions of patch cells, less the patch cells extruded (T2), logged up to that time
    (the runner's time series holds no cell count; the event log does, and resumes)."""
    change = np.zeros(len(timeseries), dtype=np.int64)
    if len(events):
        ev = events[(events["cell_type"] > 0) & events["kind"].isin(("division", "t2"))]
        for (tissue, kind), times in ev.groupby(["tissue", "kind"])["time"]:
            rows = (timeseries["tissue"] == tissue).to_numpy()
            k = np.searchsorted(np.sort(times.to_numpy()), timeseries.loc[rows, "t"].to_numpy(), side="right")
            change[rows] += k if kind == "division" else -k
    return pd.Series(n_patch + change, index=timeseries.index, name="n_patch")


def onsets(results: pd.DataFrame, timeseries: pd.DataFrame) -> pd.DataFrame:
    """``results`` with ``folded, onset_time, onset_n_patch``: the first time-series row of
    each tissue whose ``height`` exceeds its ``onset_threshold`` (needs ``n_patch`` in the
    time series, :func:`patch_counts`)."""
    ts = timeseries.merge(results[["tissue", "onset_threshold"]], on="tissue")
    over = ts[ts["height"] > ts["onset_threshold"]].sort_values(["tissue", "t"]).groupby("tissue").head(1)
    first = over.set_index("tissue")
    out = results.drop(columns=[c for c in ("folded", "onset_time", "onset_n_patch") if c in results])
    out = out.assign(folded=out["tissue"].isin(first.index),
                     onset_time=out["tissue"].map(first["t"]).astype(float),
                     onset_n_patch=out["tissue"].map(first["n_patch"]).astype(float))
    return out


def _t_interval(values: np.ndarray) -> tuple[float, float, float]:
    """Mean and its two-sided 95 % Student-t interval (NaN ends with fewer than 2 values)."""
    from scipy import stats as sps

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if not len(v):
        return math.nan, math.nan, math.nan
    m = float(v.mean())
    if len(v) < 2:
        return m, math.nan, math.nan
    half = float(sps.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v)))
    return m, m - half, m + half


def onset_table(results: pd.DataFrame) -> pd.DataFrame:
    """Per ``(dim, g, c)``: runs, the folded fraction with its 95 % Wilson interval, and the
    means of the onset time, the patch cells at onset and the final height, each with its
    95 % Student-t interval over the seeds (the onset over the seeds that folded: a run
    that never folded is counted in ``folded`` only), the mean aspect, ``n_lobes``, ``n_div``
    and ``crowding``."""
    from ..stats import wilson_interval

    rows = []
    for (dim, g, c), grp in results.groupby(["dim", "g", "c"], sort=True):
        k, n = int(grp["folded"].sum()), len(grp)
        lo, hi = wilson_interval(k, n)
        row = [dim, g, c, n, k / n, float(lo), float(hi)]
        for col in ("onset_time", "onset_n_patch", "height"):
            row += _t_interval(grp[col].to_numpy())
        row += [float(grp[col].mean()) for col in ("aspect", "n_lobes", "n_div", "crowding")]
        rows.append(row)
    table = pd.DataFrame(rows, columns=["dim", "g", "c", *ONSET_COLUMNS])
    return table.sort_values(["dim", "g", "c"], ascending=[False, True, True]).reset_index(drop=True)


def job_config(config: Config) -> Config:
    """The config whose hash names this study's job in its files (the app checks a run
    directory against it); nothing is decided at run time, so ``config`` itself."""
    return config


def run(config: Config = Config(), out_dir: Path | str | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the job of ``config`` through :func:`torchvertex.runner.run_ensemble`; write its
    files into ``out_dir`` (when given; module docstring).

    Returns ``{"results", "timeseries", "events", "onset", "tissue", "steps", "wall_time",
    "tissue_steps_per_second"}``: ``results`` with :data:`RESULT_COLUMNS`, ``timeseries``
    the runner's with ``n_patch``, ``onset`` the table of :func:`onset_table`.

    Raises:
        ForeignJobError: ``out_dir`` holds another job's files and ``config.overwrite`` is off.
        RunDirectoryBusyError: another live job holds ``out_dir``.
    """
    with locked(out_dir):
        return _run(config, out_dir, progress)


def _run(config: Config, out_dir: Path | str | None, progress: bool) -> dict[str, Any]:
    """:func:`run` with the run directory locked."""
    ens = ensemble_of(config)
    sol = run_ensemble(ens, config.dynamics, out_dir, compact_every=config.compact_every,
                       trajectory_every=config.trajectory_every, save_geometry=config.save_geometry, config=config,
                       progress=progress, batch_size=config.batch_size, checkpoint_every=config.checkpoint_every,
                       resume=out_dir is not None and config.resume, overwrite=config.overwrite, write_summary=False)
    ts = sol.timeseries.assign(n_patch=patch_counts(sol.timeseries, sol.events, config.n_patch))
    results = onsets(sol.results, ts)[RESULT_COLUMNS]
    onset = onset_table(results)
    summary = {**sol.summary, "tissues": len(results)}
    if out_dir is not None:
        out = Path(out_dir)
        for table, name in ((results, "results"), (ts, "timeseries")):  # keep the runner's job identity
            write_parquet(table, out / f"{name}.parquet", table_identity(out / f"{name}.parquet"))
        write_csv(onset, out / "onset.csv")
        write_text(json.dumps(dataclasses.asdict(config), indent=2), out / "growth_config.json")
        write_figure(plot_summary(results, ts), out / "summary.png", dpi=110)
        if config.trajectory_every:
            write_movie(config, results, out)
        write_job_files(out, summary=summary)
    return {"results": results, "timeseries": ts, "events": sol.events, "onset": onset, "tissue": sol.tissue,
            **summary}


def movie_tissue(config: Config, results: pd.DataFrame) -> int:
    """The ensemble id of the run the movie shows: 3D, ``movie_g`` (else the largest ``g``),
    the first ``c``, the first seed."""
    g = max(config.g) if config.movie_g is None else config.movie_g
    rows = results[(results["dim"] == 3) & (results["g"] == g) & (results["c"] == config.c[0])
                   & (results["seed"] == config.seed)]
    return int(rows["tissue"].iloc[0])


def write_movie(config: Config, results: pd.DataFrame, out: Path, n_strip: int = 5) -> list[Path]:
    """``movie.gif`` (side view of :func:`movie_tissue` at every trajectory frame,
    :func:`torchvertex.render.render_movie`) and ``frames.png`` (``n_strip`` side sections at
    evenly spaced frames, with the time, live patch cells and height of each)."""
    from matplotlib.figure import Figure

    from ..render import plot_side_section, render_movie
    from ..trajectory import Trajectory

    b = movie_tissue(config, results)
    path = out / "trajectory.h5"
    paths = [render_movie(path, out / "movie.gif", tissue=b, view="side", fps=6, dpi=80, figsize=(8, 3.5))]
    tr = Trajectory(path)
    picks = sorted({round(k * (tr.n_frames - 1) / max(n_strip - 1, 1)) for k in range(n_strip)})
    states = [tr.tissue(frame) for frame in picks]
    top = max(float(max_height(state)[b]) for state in states) + 0.3
    fig = Figure(figsize=(3.6 * len(picks), 2.6), layout="constrained")
    for k, state in enumerate(states):
        ax = fig.add_subplot(1, len(picks), k + 1)
        plot_side_section(state, b, source=tr.source(), ax=ax, colorbar=False)
        ax.set_aspect("auto")
        ax.set_ylim(-top, top)
        n = int(((state.cell_type[b] > 0) & state.cell_alive[b]).sum())
        ax.set_title(f"t = {float(state.t[b]):.1f}, {n} patch cells, h = {float(max_height(state)[b]):.2f}",
                     fontsize="small")
    row = results.loc[results["tissue"] == b].iloc[0]
    fig.suptitle(f"3D run: g = {row['g']:g}, c = {row['c']:g}, seed {row['seed']} (side section through the centre)")
    paths.append(write_figure(fig, out / "frames.png", dpi=100))
    return paths


def plot_summary(results: pd.DataFrame, timeseries: pd.DataFrame) -> Any:
    """Four panels: the fold onset time and the patch cells at onset against ``g`` per ``c``
    (3D; means with 95 % t intervals over the seeds that folded), the final height against
    ``g`` per ``c`` (3D solid, 2D dashed), and the height against the live patch cells of every
    3D run (the onset threshold dotted)."""
    from matplotlib.figure import Figure

    table = onset_table(results)
    fig = Figure(figsize=(13, 3.6), layout="constrained")
    axes = fig.subplots(1, 4)
    for k, c in enumerate(sorted(results["c"].unique())):
        colour = f"C{k}"
        for dim, style in ((3, "-o"), (2, "--s")):
            sub = table[(table["c"] == c) & (table["dim"] == dim)]
            if sub.empty:
                continue
            panels = ((0, "onset_time"), (1, "onset_n_patch"), (2, "height")) if dim == 3 else ((2, "height"),)
            for i, col in panels:
                err = np.abs(sub[[f"{col}_lo", f"{col}_hi"]].to_numpy().T - sub[col].to_numpy())
                axes[i].errorbar(sub["g"], sub[col], yerr=np.nan_to_num(err), fmt=style, color=colour, capsize=3,
                                 label=f"c = {c:g}" + ("" if i < 2 else f", {dim}D"))
        runs = results[(results["dim"] == 3) & (results["c"] == c) & (results["g"] > 0)]
        for tissue in runs["tissue"]:
            one = timeseries[timeseries["tissue"] == tissue]
            axes[3].plot(one["n_patch"], one["height"], color=colour, lw=0.7, alpha=0.6)
    if len(results):
        axes[3].axhline(float(results["onset_threshold"].iloc[0]), color="k", ls=":", lw=1)
    for ax, (xl, yl, title) in zip(axes, (("g", "onset time", "fold onset time (3D)"),
                                          ("g", "patch cells at onset", "patch cells at onset (3D)"),
                                          ("g", "final height", "final height"),
                                          ("live patch cells", "height", "height vs patch cells (3D, g > 0)")),
                                   strict=True):
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.set_title(title, fontsize="medium")
    for ax in axes[:3]:
        ax.legend(fontsize="x-small")
    return fig


def summarize(result: dict[str, Any]) -> str:
    """The short text the main job ends with: the onset table."""
    cols = ["dim", "g", "c", "runs", "folded", "onset_time", "onset_n_patch", "height", "n_div"]
    return (f"growth: {len(result['results'])} tissues, {result['steps']} steps, {result['wall_time']:.1f} s\n"
            f"fold onset per (dim, g, c) (means over seeds; 95 % intervals in onset.csv):\n"
            f"{result['onset'][cols].to_string(index=False, float_format=lambda v: f'{v:.3g}')}")


__all__ = ["Config", "DIRECTIONS", "ONSET_COLUMNS", "RESULT_COLUMNS", "TRIGGERS", "build", "ensemble", "ensemble_of",
           "growth_config", "job_config", "measures", "movie_tissue", "onset_table", "onset_threshold", "onsets",
           "patch_counts", "pattern", "plot_summary", "run", "shape_measures", "summarize", "topology_pass",
           "write_movie"]
