"""Budding (docs/physics.md §6.5): a stiff patch ringed by a noisy cable buckles, then may pinch off.

One job is one batch: every cable tension of ``Config.T`` times ``Config.n_seeds`` seeds,
each in 3D and (``compare_2d``) again confined to the plane, as ``B`` tissues in one tensor.

The pattern (docs/physics.md §4): patch cells keep the reference ``a = 1, b = 0.1``; outside cells
are softer, ``a = f, b = 0.1 f``, with ``σ = f`` between two outside cells and on the sheet's
outer boundary; ``σ = 1`` between patch cells; the cable (edges between patch and outside)
has tension ``T (1 + 0.15 u)``, ``u`` uniform in [−1, 1] per edge, redrawn when a T1 creates
the edge; bending ``c`` between every pair of adjacent cells. Scaling the outside energy by
``f`` leaves its equilibrium hexagon side unchanged, so the sheet is built at the reference
equilibrium side ℓ0 and its boundary fixed there (``tissue.stretch = 1``: equilibrium-size
domain). The free vertices start with a small uniform z-noise (3D) or flat (2D twin, the
same seed and cable noise, z held at 0).

Outcomes (``Tissue.status``, rules in :mod:`torchvertex.outcomes`): ``equilibrated`` (a
buckled or flat patch at rest), ``pinched`` (the ring closed around a bud: the bud would
detach), ``closed_flat`` (the ring closed without a bud), ``collapsed`` (the patch crushed
in the plane, or every patch cell extruded), ``max_time``, ``failed`` (``reason`` says why;
"cell area collapsed" is a cell crushed below ``dynamics.min_area`` that no T2 could remove),
and ``max_steps`` for a tissue still running when ``dynamics.max_steps`` ran out. Crushed
triangles are extruded (T2, ``topology.t2_area = 0.05``): a small crushed cell is an
event, never an outcome.

Study defaults (:class:`Config`): ``dt_max = 0.01``, ``max_step = 0.02``, the T1 threshold
floor ``topology.min_threshold = 0.05`` and loops 16 wide; ``conf/experiment/budding.yaml``
(the default main job, on the tiny sheet) sets ``dt_max = max_step = 0.03``. Why these
values: ``experiments/pinchoff_phase_diagram/README.md``. ``dynamics.compile`` compiles the
topology pass too (``topology.compile: null`` follows it; :mod:`torchvertex.topology.compiled`).

Files in ``out_dir``: the standard outputs of :func:`torchvertex.runner.run_ensemble`
(``results.parquet``, ``timeseries.parquet``, ``events.parquet``, ``final_geometry.npz``,
``config.json``, ``final.h5``, ``job_summary.json``; each finished tissue's row, time
series and events are on disk from the check at which it stopped), ``budding_config.json``
and ``summary.png`` (:func:`plot_summary`).
"""

from __future__ import annotations

import dataclasses
import itertools
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ..boundary import confine_to_plane
from ..dynamics import DynamicsConfig
from ..errors import ConfigError
from ..field_types import check_field_types
from ..outcomes import patch_measures
from ..patterning import Pattern
from ..results import write_figure, write_text
from ..rng import check_seed
from ..runner import Ensemble, Finished, compile_choice, locked, run_ensemble, write_job_files
from ..settings import SheetConfig, TopologyConfig, torch_dtype
from ..tissue import Tissue, available_memory, hex_sheet_sizes, state_bytes

log = logging.getLogger(__name__)

TYPES = ("outside", "patch")

RESULT_COLUMNS = ["tissue", "dim", "T", "seed", "c", "f", "noise", "nx", "ny", "patch_radius", "n_patch",
                  "outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "n_t2", "n_t2_patch",
                  "n_patch_left", "bud_height", "overhang", "neck_radius", "ring_edges", "wall_time"]


def _default_dynamics() -> DynamicsConfig:
    return DynamicsConfig(integrator="euler", dt_max=0.01, max_step=0.02, t_max=100.0, force_tol=1e-3, compile=None,
                          min_area=1e-4, record_every=50, check_every=100)


def _default_sheet() -> SheetConfig:
    return SheetConfig(max_sides=16)  # cable T1 storms give the ring's outer cells many sides


def _default_topology() -> TopologyConfig:
    return TopologyConfig(min_threshold=0.05, t2_area=0.05)


@dataclass(frozen=True)
class RefineConfig:
    """Adaptive onset refinement (``experiment.refine``): after the grid, cable tensions are
    added where each outer point's onset interval is widest, into the same job.

    Each round fits the onset of ``outcomes`` against ``T`` per ``(c, f, noise)``
    (:func:`torchvertex.sweep.onset_fit`, the posterior median and its 95 % interval); at
    every point whose interval is wider than ``width`` it adds ``n_seeds`` runs at one
    new tension: the posterior median, or, if that tension was run already, the middle of
    the widest gap between run tensions inside the interval. Rounds go on until every
    interval is narrower than ``width``, ``rounds`` rounds were made, or the next round
    would take the refinement past ``max_runs`` runs.

    Attributes:
        enabled: refine at all.
        outcomes: the event whose onset is refined (default: ring closure).
        width: target width of the 95 % interval (units of T).
        rounds: most rounds.
        max_runs: run budget of the whole refinement (runs, i.e. points times seeds).
        digits: new tensions are rounded to this many decimals.
    """

    enabled: bool = False
    outcomes: tuple[str, ...] = ("pinched", "closed_flat", "collapsed")
    width: float = 0.5
    rounds: int = 3
    max_runs: int = 200
    digits: int = 2


@dataclass(frozen=True)
class Config:
    """A budding ensemble: every run of the grid ``c × f × noise × T × seeds`` in one queued batch.

    Every per-run parameter (``T``, ``c``, ``f``, ``noise``, ``seed``) takes a value or a
    list; one job runs the product of the lists (``points``: an explicit table instead).
    The runs go through one work queue of ``batch_size`` slots
    (:func:`torchvertex.runner.run_ensemble`): a slot whose run stopped takes the next one.

    Attributes:
        T: cable tensions (a value or a list).
        n_seeds: seeds per point; seeds are ``seed, seed + 1, ...`` (when ``seed`` is a value).
        seed: first seed, or the list of seeds of every point (then ``n_seeds`` is ignored).
        c: bending stiffness between adjacent cells (a value or a list).
        f: stiffness factor of the outside cells (the patch is stiffer by 1/f; value or list).
        noise: amplitude of the uniform multiplicative cable-tension noise (0.15 = ±15 %;
            value or list).
        points: an explicit table of points instead of the product: a CSV or YAML file of
            rows with columns among ``c, f, T, noise, seed``, or a list of such mappings.
            A mapping's values may be lists (their product is taken within the mapping);
            a key a row lacks takes the config's value(s); without ``seed`` each point runs
            ``n_seeds`` seeds.
        shard, shards: run only the runs ``i`` with ``i % shards == shard`` (split a grid
            over jobs or machines; each shard is a full batch of its own).
        batch_size: slots of the work queue (None: every run at once).
        workers: processes the job's runs are split over (:mod:`torchvertex.workers`),
            each a shard of its own in ``<out_dir>/shard-<k>`` with the job's threads divided
            among them; None: one per torch thread for a compiled job on a CPU (where a
            second process gains more than a second thread), else 1.
        checkpoint_every: steps between checkpoints of the running runs (0: none); a job
            re-run in the same directory continues from the last one (``resume``).
        resume: continue the job in its output directory when it holds one of this
            ensemble (finished runs are skipped; the checkpoint's runs continue exactly).
        run_dir: the app's output directory (None: ``outputs/budding/<date>_<time>``);
            fixed, the same command resumes the job.
        overwrite: a run directory holding another job's files is cleared first instead of
            refused (:func:`torchvertex.runner.claim_run_dir`).
        refine: adaptive onset refinement after the grid (:class:`RefineConfig`).
        compare_2d: also run every tissue confined to the plane (``dim = 2`` rows).
        tissue: the sheet and its patch.
        dynamics: integrator, tolerances, ``t_max``; ``dynamics.compile = None`` (default)
            compiles when the job is long enough to pay for it
            (:func:`torchvertex.runner.compile_choice`).
        topology: T1 policy and threshold (:mod:`torchvertex.topology`).
        device, dtype: where and in which precision to run.
        save_geometry: write ``final_geometry.npz`` and ``final.h5``.
        trajectory_every: steps between frames of a resumable ``trajectory.h5`` (a multiple
            of ``dynamics.check_every``; 0: none).
        compact_every: steps per round; stopped tissues leave the batch between rounds
            (0: one round, the batch keeps its size).
    """

    T: float | tuple[float, ...] = (3.0, 4.5, 6.0)
    n_seeds: int = 2
    seed: int | tuple[int, ...] = 0
    c: float | tuple[float, ...] = 0.0
    f: float | tuple[float, ...] = 0.5
    noise: float | tuple[float, ...] = 0.15
    points: Any = None
    shard: int = 0
    shards: int = 1
    batch_size: int | None = None
    workers: int | None = None
    checkpoint_every: int = 0
    resume: bool = True
    run_dir: str | None = None
    overwrite: bool = False
    refine: RefineConfig = field(default_factory=RefineConfig)
    compare_2d: bool = True
    tissue: SheetConfig = field(default_factory=_default_sheet)
    dynamics: DynamicsConfig = field(default_factory=_default_dynamics)
    topology: TopologyConfig = field(default_factory=_default_topology)
    device: str = "cpu"
    dtype: str = "float64"
    save_geometry: bool = True
    compact_every: int = 200
    trajectory_every: int = 0

    def __post_init__(self) -> None:
        check_field_types(self, "experiment")
        for name in ("T", "c", "f", "noise"):
            object.__setattr__(self, name, _floats(getattr(self, name), f"experiment.{name}"))
        seed = self.seed
        seeds = (seed,) if isinstance(seed, int) and not isinstance(seed, bool) else tuple(seed)
        if not seeds:
            raise ConfigError("experiment.seed must be an integer or a non-empty list of integers, got []")
        for k, s in enumerate(seeds):
            check_seed(s, "experiment.seed" if isinstance(seed, int) else f"experiment.seed[{k}]")
        if not isinstance(seed, int):
            object.__setattr__(self, "seed", seeds)
        if self.compact_every < 0:
            raise ConfigError(f"experiment.compact_every must be >= 0, got {self.compact_every}")
        if self.compact_every % self.dynamics.check_every:
            raise ConfigError(f"experiment.compact_every = {self.compact_every} must be a multiple of "
                              f"experiment.dynamics.check_every = {self.dynamics.check_every}")
        if self.n_seeds < 1:
            raise ConfigError(f"experiment.n_seeds must be >= 1, got {self.n_seeds}")
        if isinstance(self.seed, int):
            check_seed(self.seed + self.n_seeds - 1, "experiment.seed + n_seeds - 1 (the last seed)")
        if not 0 <= self.shard < self.shards:
            raise ConfigError(f"experiment.shard must lie in [0, experiment.shards = {self.shards}), got {self.shard}")
        if self.workers is not None and self.workers < 1:
            raise ConfigError(f"experiment.workers must be >= 1 or null (automatic), got {self.workers}")
        if self.batch_size is not None and self.batch_size < 1:
            raise ConfigError(f"experiment.batch_size must be >= 1 or null (every run at once), got {self.batch_size}")
        if self.checkpoint_every < 0:
            raise ConfigError(f"experiment.checkpoint_every must be >= 0, got {self.checkpoint_every}")
        _check_point(dict(c=self.c, f=self.f, noise=self.noise), "experiment")
        torch_dtype(self.dtype)
        self._check_memory()

    def _check_memory(self) -> None:
        """Refuse a grid whose runs cannot be held, before any list of them is built: the
        host keeps :data:`RUN_BYTES` per run (the ensemble table as it is built) and, on a
        CPU, the batch's state (``batch_size`` tissues, or every run, of
        :func:`~torchvertex.tissue.state_bytes` each); a GPU batch is checked on the GPU
        when the tissues are built. An explicit ``points`` table is not estimated."""
        if self.points is not None:
            return
        per_point = len(self.seed) if isinstance(self.seed, tuple) else self.n_seeds
        runs = math.prod(len(getattr(self, k)) for k in POINT_KEYS) * per_point * (2 if self.compare_2d else 1)
        runs = -(-runs // self.shards)
        on_cpu = torch.device(self.device).type == "cpu"
        resident = min(runs, self.batch_size or runs) if on_cpu else 0
        per_tissue = state_bytes(*hex_sheet_sizes(self.tissue.nx, self.tissue.ny), self.tissue.max_sides,
                                 torch_dtype(self.dtype))
        need, free = runs * RUN_BYTES + resident * per_tissue, available_memory("cpu")
        if need > free:
            batch = f" and a batch of {resident} tissues of {per_tissue / 1e3:.3g} kB each" if resident else ""
            raise ConfigError(f"experiment: {runs} runs (n_seeds = {per_point} per point) need about "
                              f"{need / 1e9:.3g} GB of host memory ({RUN_BYTES} B per run for the ensemble "
                              f"table{batch}), more than the {free / 1e9:.3g} GB free; lower n_seeds or the grid, "
                              "set experiment.batch_size, or split the job over experiment.shards")

    @property
    def seeds(self) -> tuple[int, ...]:
        """The seeds of every point: ``seed, seed + 1, ...`` (``n_seeds`` of them), or the list ``seed``."""
        return tuple(range(self.seed, self.seed + self.n_seeds)) if isinstance(self.seed, int) else self.seed


#: Host bytes per run of a job, whatever its batch: its rows of the ensemble table as they are built.
RUN_BYTES = 256


def _floats(value: Any, where: str) -> tuple[float, ...]:
    """A value or a list of numbers as a non-empty tuple of floats."""
    items = value if isinstance(value, (list, tuple)) else (value,)
    if not items:
        raise ConfigError(f"{where} must be a number or a non-empty list of numbers")
    out = []
    for v in items:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ConfigError(f"{where} must hold finite numbers, got {v!r}")
        out.append(float(v))
    return tuple(out)


def _check_point(values: dict[str, Any], where: str) -> None:
    """Raise a ConfigError naming the first value of ``c``, ``f`` or ``noise`` out of range."""
    for name, ok, rule in (("f", lambda v: v > 0, "be positive"), ("c", lambda v: v >= 0, "be >= 0"),
                           ("noise", lambda v: 0 <= v <= 1, "lie in [0, 1]")):
        for v in _floats(values.get(name, 1.0 if name == "f" else 0.0), f"{where}.{name}"):
            if not ok(v):
                raise ConfigError(f"{where}.{name} must {rule}, got {v}")


#: The per-run parameters of a point, in table order.
POINT_KEYS = ("c", "f", "noise", "T")


def _point_rows(config: Config) -> list[dict[str, Any]]:
    """The points of the job, one mapping ``{c, f, noise, T, seeds}`` each, in order."""
    base = {k: getattr(config, k) for k in POINT_KEYS}
    blocks = [base] if config.points is None else [{**base, **row} for row in _read_points(config.points)]
    seeds = config.seeds
    rows = []
    for k, block in enumerate(blocks):
        where = "experiment" if config.points is None else f"experiment.points[{k}]"
        unknown = sorted(set(block) - {*POINT_KEYS, "seed"})
        if unknown:
            raise ConfigError(f"{where} has unknown key {unknown[0]!r}; a point takes {(*POINT_KEYS, 'seed')}")
        _check_point(block, where)
        lists = [_floats(block[k], f"{where}.{k}") for k in POINT_KEYS]
        block_seeds = seeds if "seed" not in block else tuple(int(s) for s in
                                                              (block["seed"] if isinstance(block["seed"], (list, tuple))
                                                               else (block["seed"],)))
        for values in itertools.product(*lists):
            rows.append({**dict(zip(POINT_KEYS, values, strict=True)), "seeds": block_seeds})
    return rows


def _read_points(points: Any) -> list[dict[str, Any]]:
    """The rows of ``experiment.points``: a list of mappings, or a CSV / YAML file of them."""
    if isinstance(points, (list, tuple)):
        rows = list(points)
    elif isinstance(points, str):
        path = Path(points)
        if not path.is_file():
            raise ConfigError(f"experiment.points: no such file {points!r}")
        if path.suffix.lower() == ".csv":
            rows = pd.read_csv(path).to_dict("records")
        elif path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            rows = yaml.safe_load(path.read_text())
        else:
            raise ConfigError(f"experiment.points: {points!r} is neither a .csv nor a .yaml file")
    else:
        raise ConfigError(f"experiment.points must be a list of mappings or a file name, got {points!r}")
    if not isinstance(rows, list) or not rows or not all(isinstance(r, dict) for r in rows):
        raise ConfigError(f"experiment.points must be a non-empty list of mappings, got {rows!r}")
    return [dict(r) for r in rows]


def ensemble(config: Config, extra: Sequence[Sequence[dict[str, Any]]] = ()) -> pd.DataFrame:
    """The job's runs, one row each (``tissue, dim, T, seed, c, f, noise``), in batch order:
    the grid's 3D runs point by point (seeds innermost), then their 2D twins, then each
    block of ``extra`` points (the refinement's rounds) the same way; only this shard's."""
    dims = (3, 2) if config.compare_2d else (3,)
    frames = []
    for block in (_point_rows(config), *extra):
        rows = [(d, p["T"], s, p["c"], p["f"], p["noise"]) for d in dims for p in block for s in p["seeds"]]
        frames.append(pd.DataFrame(rows, columns=["dim", "T", "seed", "c", "f", "noise"]))
    df = pd.concat(frames, ignore_index=True)
    df = df[np.arange(len(df)) % config.shards == config.shard].reset_index(drop=True)
    if df.duplicated().any():
        first = df[df.duplicated()].iloc[0].to_dict()
        raise ConfigError(f"experiment: the run {first} is listed twice (points, seeds or lists overlap)")
    df.insert(0, "tissue", np.arange(len(df)))
    return df


def pattern(config: Config, T: float, c: float | None = None, f: float | None = None,
            noise: float | None = None) -> Pattern:
    """The budding pattern of one tissue with cable tension ``T`` (batch 1); ``c``, ``f`` and
    ``noise`` default to the config's first value."""
    f = config.f[0] if f is None else f
    c = config.c[0] if c is None else c
    noise = config.noise[0] if noise is None else noise
    return Pattern.build(
        TYPES,
        cells={"outside": {"a": f, "b": 0.1 * f}, "patch": {"a": 1.0, "b": 0.1}},
        tension={("outside", "outside"): f, ("patch", "patch"): 1.0, ("outside", "patch"): T},
        boundary_tension={"outside": f, "patch": 1.0},
        default_bending=c,
        noise={("outside", "patch"): noise},
        dtype=torch_dtype(config.dtype), device=config.device,
    )


def build(config: Config) -> tuple[Tissue, Pattern, pd.DataFrame]:
    """The initial batch, its stacked pattern and the ensemble table (:func:`ensemble`)."""
    table = ensemble(config)
    return _build_rows(config, table)


def _build_rows(config: Config, table: pd.DataFrame) -> tuple[Tissue, Pattern, pd.DataFrame]:
    """The initial batch and stacked pattern of the runs ``table`` (3D rows before 2D rows)."""
    dtype = torch_dtype(config.dtype)
    parts = []
    for dim in (3, 2):
        seeds = table.loc[table["dim"] == dim, "seed"].tolist()
        if not seeds:
            continue
        sheet = config.tissue.build(seeds, dtype=dtype, device=config.device)
        if dim == 2:
            sheet = confine_to_plane(sheet.replace(x=torch.cat([sheet.x[..., :2], torch.zeros_like(sheet.x[..., 2:])],
                                                               -1)))
        parts.append(sheet)
    tissue = parts[0] if len(parts) == 1 else Tissue.stack(parts)
    n_patch = int((tissue.cell_type[0] == TYPES.index("patch")).sum())
    if n_patch == 0:
        raise ConfigError(f"tissue.patch_radius = {config.tissue.patch_radius} selects no patch cell")
    pat = build_pattern(config, table)
    tissue = pat.draw_noise(tissue)
    return tissue, pat, table


def build_pattern(config: Config, table: pd.DataFrame) -> Pattern:
    """The stacked pattern of the ensemble ``table`` (one row per tissue)."""
    return Pattern.stack([pattern(config, r.T, r.c, r.f, r.noise) for r in table.itertuples()])


def measures(config: Config) -> Callable[[Finished], dict[str, np.ndarray]]:
    """The study's result columns of finished tissues: T2 counts (``n_t2_patch`` from the
    event log) and the patch measures of :func:`torchvertex.outcomes.patch_measures`."""
    patch = TYPES.index("patch")

    def measure(done: Finished) -> dict[str, np.ndarray]:
        m = patch_measures(done.tissue, patch, done.params.A0)
        ev = done.events
        patch_t2 = ev[(ev["kind"] == "t2") & (ev["cell_type"] == patch)].groupby("tissue").size()
        return {"n_t2_patch": patch_t2.reindex(done.ids).fillna(0).to_numpy(np.int64),
                "n_patch_left": m["n_patch"].cpu().numpy(), "bud_height": m["bud_height"].cpu().numpy(),
                "overhang": m["overhang"].cpu().numpy(), "neck_radius": m["neck_radius"].cpu().numpy(),
                "ring_edges": m["ring_edges"].cpu().numpy()}

    return measure


def ensemble_of(config: Config, extra: Sequence[Sequence[dict[str, Any]]] = ()) -> Ensemble:
    """The job as the runner takes it: batch, pattern, metadata rows, T1 pass and measures
    (``extra``: the refinement's points, :func:`ensemble`)."""
    tissue, pat, table = _build_rows(config, ensemble(config, extra))
    n_patch = int((tissue.cell_type[0] == TYPES.index("patch")).sum())
    table = table.assign(nx=config.tissue.nx, ny=config.tissue.ny, patch_radius=config.tissue.patch_radius,
                         n_patch=n_patch)
    topo = config.topology.build(config.dynamics.mobility, pat, patch="patch", compile=bool(config.dynamics.compile))
    return Ensemble(tissue, pat, table, topology=topo, measures=measures(config))


def job_config(config: Config) -> Config:
    """The config whose hash names this study's job in its files (the identity of
    :mod:`torchvertex.results`): ``config`` with its compile choice decided
    (:func:`resolved`), as :func:`run` passes it to the runner; the app checks a run
    directory against it before the job starts."""
    return resolved(config)[0]


def resolved(config: Config) -> tuple[Config, str]:
    """``config`` with ``dynamics.compile`` decided (:func:`torchvertex.runner.compile_choice`
    where it is None) and why."""
    n_runs = len(ensemble(config))
    choice, why = compile_choice(config.dynamics.compile, n_runs, config.dynamics)
    return dataclasses.replace(config, dynamics=dataclasses.replace(config.dynamics, compile=choice)), why


def run(config: Config = Config(), out_dir: Path | str | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the job of ``config`` through :func:`torchvertex.runner.run_ensemble`; write its
    files into ``out_dir`` (when given).

    The runs go through one work queue (``batch_size`` slots; every ``compact_every``
    steps stopped runs leave the batch and pending ones take their slots); with
    ``checkpoint_every`` the running ones are checkpointed, and the same job re-run in
    the same ``out_dir`` (``resume``) skips the finished runs and continues the others.
    With ``refine.enabled`` the grid is followed by rounds of refinement points
    (:func:`refinement`) in the same job and files. ``dynamics.compile = None`` is decided
    by the job's size (the choice is logged and written to ``job_summary.json``).

    Returns ``{"results", "timeseries", "events"}`` DataFrames, the final ``tissue`` (the
    whole batch, in ensemble order) and the job's figures, also written to
    ``job_summary.json``: ``tissues``, ``steps``, ``tissue_steps`` (summed over tissues),
    ``wall_time``, ``steps_per_second``, ``tissue_steps_per_second``, ``threads``,
    ``batch_size``, ``resumed_runs``, ``compile`` and ``compile_reason``.
    """
    config, why = resolved(config)
    log.info("budding: compile %s (%s)", config.dynamics.compile, why)
    if config.refine.enabled and config.shards > 1:
        raise ConfigError("experiment.refine needs the whole grid in one job (experiment.shards = 1)")
    workers = worker_count(config, torch.get_num_threads()) if out_dir is not None else 1
    with locked(out_dir):
        if workers > 1:
            return _run_workers(config, why, Path(out_dir), workers)
        return _run(config, why, out_dir, progress)


def worker_count(config: Config, threads: int) -> int:
    """Processes for the job (``experiment.workers``; automatic: one per thread for a
    compiled job on a CPU without refinement, never more than its runs; else 1)."""
    if config.workers is not None:
        return config.workers
    if not config.dynamics.compile or not str(config.device).startswith("cpu") or config.refine.enabled:
        return 1
    return max(1, min(threads, len(ensemble(config))))


def _run_workers(config: Config, why: str, out: Path, workers: int) -> dict[str, Any]:
    """:func:`run` as ``workers`` processes, one shard each (:func:`torchvertex.workers.run_shards`)."""
    from ..workers import run_shards

    if config.refine.enabled:
        raise ConfigError("experiment.refine needs the job in one process (experiment.workers = 1)")
    threads = max(1, torch.get_num_threads() // workers)
    log.info("budding: %d worker processes of %d thread(s), shards in %s/shard-*", workers, threads, out)
    summary = {**run_shards(__name__, "run", config, out, workers, threads), "compile_reason": why}
    write_text(json.dumps(dataclasses.asdict(config), indent=2), out / "budding_config.json")
    parts = {name: [] for name in ("results", "timeseries", "events")}
    for shard in summary["shards"]:
        for name in parts:
            parts[name].append(pd.read_parquet(out / shard / f"{name}.parquet").assign(job=shard))
    tables = {name: pd.concat(p, ignore_index=True) for name, p in parts.items()}
    write_job_files(out, summary=summary)
    return {**tables, "results": tables["results"][[*RESULT_COLUMNS, "job"]], "tissue": None, **summary}


def _run(config: Config, why: str, out_dir: Path | str | None, progress: bool) -> dict[str, Any]:
    """:func:`run` with the compile choice made and the run directory locked."""
    extra: list[list[dict[str, Any]]] = []
    rounds = 1 + (config.refine.rounds if config.refine.enabled else 0)
    totals = {"tissue_steps": 0, "wall_time": 0.0}
    for k in range(rounds):
        ens = ensemble_of(config, extra)
        last = k == rounds - 1
        sol = run_ensemble(ens, config.dynamics, out_dir, compact_every=config.compact_every,
                           trajectory_every=config.trajectory_every, save_geometry=config.save_geometry,
                           config=config, progress=progress, batch_size=config.batch_size,
                           checkpoint_every=config.checkpoint_every,
                           resume=out_dir is not None and (config.resume or k > 0),
                           overwrite=config.overwrite and k == 0,
                           summary={"compile": config.dynamics.compile, "compile_reason": why}, write_summary=False)
        totals["tissue_steps"] += sol.summary["tissue_steps"]
        totals["wall_time"] += sol.summary["wall_time"]
        more = [] if last else refinement(config, sol.results, sum(len(b) for b in extra))
        if not more:
            break
        log.info("budding: refinement round %d adds %d point(s)", k + 1, len(more))
        extra.append(more)
    summary = {**sol.summary, **totals, "tissues": len(sol.results), "refinement_rounds": len(extra),
               "tissue_steps_per_second": totals["tissue_steps"] / max(totals["wall_time"], 1e-12)}
    results = sol.results[RESULT_COLUMNS]
    if out_dir is not None:
        write_text(json.dumps(dataclasses.asdict(config), indent=2), Path(out_dir) / "budding_config.json")
        write_figure(plot_summary(results, sol.tissue, ens.source, known=sol.known), Path(out_dir) / "summary.png")
        write_job_files(out_dir, summary=summary)
    return {"results": results, "timeseries": sol.timeseries, "events": sol.events, "tissue": sol.tissue,
            **summary}


def refinement(config: Config, results: pd.DataFrame, used: int = 0) -> list[dict[str, Any]]:
    """The next round of refinement points (:class:`RefineConfig`): one new cable tension at
    each ``(c, f, noise)`` of the 3D runs whose onset interval is wider than the target,
    ``n_seeds`` seeds each; empty when every interval is narrow enough or the budget
    (``refine.max_runs``, ``used`` points spent) would be passed."""
    from ..sweep import logistic_posterior

    ref = config.refine
    seeds = config.seeds
    done = results[results["dim"] == 3]
    points = []
    for (c, f, noise), group in done.groupby(["c", "f", "noise"], sort=True):
        fit = logistic_posterior(group["T"].to_numpy(), group["outcome"].isin(ref.outcomes).to_numpy())
        lo, hi = fit["lower"], fit["upper"]
        if not (math.isfinite(lo) and math.isfinite(hi)) or hi - lo <= ref.width:
            continue
        T = _new_tension(np.unique(group["T"].to_numpy()), fit["estimate"], lo, hi, ref.digits)
        if T is not None:
            points.append({"c": float(c), "f": float(f), "noise": float(noise), "T": T, "seeds": seeds})
    if (used + len(points)) * len(seeds) > ref.max_runs:
        return []
    return points


def _new_tension(run: np.ndarray, estimate: float, lo: float, hi: float, digits: int) -> float | None:
    """The posterior median, rounded, if not yet run; else the middle of the widest gap
    between run tensions (and the interval's ends) inside ``[lo, hi]``; None if none is new."""
    T = round(float(estimate), digits)
    if not np.isclose(run, T).any():
        return T
    edges = np.unique(np.concatenate([[lo, hi], run[(run > lo) & (run < hi)]]))
    gaps = np.diff(edges)
    k = int(np.argmax(gaps))
    T = round(float(edges[k] + gaps[k] / 2), digits)
    return None if np.isclose(run, T).any() else T


def outcome_table(results: pd.DataFrame) -> pd.DataFrame:
    """Tissues per outcome (columns) for each ``dim`` and cable tension ``T`` (rows)."""
    table = pd.crosstab([results["dim"], results["T"]], results["outcome"])
    return table.sort_index(ascending=[False, True])


def summarize(result: dict[str, Any]) -> str:
    """The short text the main job ends with: outcomes per cable tension."""
    table = outcome_table(result["results"])
    return (f"budding: {len(result['results'])} tissues, {result['steps']} steps, {result['wall_time']:.1f} s\n"
            f"tissues per outcome (rows: dim, cable tension T):\n{table.to_string()}")


def plot_summary(results: pd.DataFrame, tissue: Tissue, source: Pattern, per_row: int = 4,
                 known: np.ndarray | None = None) -> Any:
    """One figure of the job: the final 3D shape of the first seed at up to ``per_row``
    cable tensions (top; only tissues whose final state ``known [B]`` says this process
    holds, e.g. not those a resumed job found finished) and the outcome of every tissue
    per T (bottom, 3D and 2D)."""
    from matplotlib.figure import Figure

    from ..render import plot_tissue_3d
    from ..sweep import OUTCOME_COLOURS

    shown = results[results["dim"] == 3]
    if known is not None:
        shown = shown[known[shown["tissue"].to_numpy()]]
    shown = shown.drop_duplicates("T").head(per_row)
    fig = Figure(figsize=(3.6 * max(len(shown), 2), 7.0), layout="constrained")
    grid = fig.add_gridspec(2, max(len(shown), 1), height_ratios=(1.3, 1.0))
    for k, (_, row) in enumerate(shown.iterrows()):
        ax = fig.add_subplot(grid[0, k], projection="3d")
        plot_tissue_3d(tissue, int(row["tissue"]), source, color_by="type", edge_color=None, ax=ax, colorbar=False,
                       title=f"T = {row['T']:g}: {row['outcome']}")
    ax = fig.add_subplot(grid[1, :])
    table = outcome_table(results)
    labels = [f"{'3D' if d == 3 else '2D'} T={T:g}" for d, T in table.index]
    bottom = np.zeros(len(table))
    for name in table.columns:
        ax.bar(labels, table[name].to_numpy(), bottom=bottom, label=name, color=OUTCOME_COLOURS.get(name, "#999999"))
        bottom += table[name].to_numpy()
    ax.set_ylabel("tissues")
    ax.set_title("outcome per cable tension")
    ax.legend(fontsize="small", ncols=min(len(table.columns), 4))
    return fig


__all__ = ["Config", "RefineConfig", "TYPES", "build", "build_pattern", "ensemble", "ensemble_of", "job_config",
           "measures", "outcome_table", "pattern", "plot_summary", "refinement", "resolved", "run", "summarize",
           "worker_count"]
