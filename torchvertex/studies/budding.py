"""Budding (DESIGN.md §6.5): a stiff patch ringed by a noisy cable buckles, then may pinch off.

One job is one batch: every cable tension of ``Config.T`` times ``Config.n_seeds`` seeds,
each in 3D and (``compare_2d``) again confined to the plane, as ``B`` tissues in one tensor.

The pattern (DESIGN.md §4): patch cells keep the reference ``a = 1, b = 0.1``; outside cells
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
import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ..boundary import confine_to_plane
from ..dynamics import DynamicsConfig
from ..errors import ConfigError
from ..outcomes import patch_measures
from ..patterning import Pattern
from ..runner import Ensemble, Finished, run_ensemble
from ..settings import SheetConfig, TopologyConfig, torch_dtype
from ..tissue import Tissue

TYPES = ("outside", "patch")

RESULT_COLUMNS = ["tissue", "dim", "T", "seed", "c", "f", "noise", "nx", "ny", "patch_radius", "n_patch",
                  "outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "n_t2", "n_t2_patch",
                  "n_patch_left", "bud_height", "overhang", "neck_radius", "ring_edges", "wall_time"]


def _default_dynamics() -> DynamicsConfig:
    return DynamicsConfig(integrator="euler", dt_max=0.01, max_step=0.02, t_max=100.0, force_tol=1e-3,
                          min_area=1e-4, record_every=50, check_every=100)


def _default_sheet() -> SheetConfig:
    return SheetConfig(max_sides=16)  # cable T1 storms give the ring's outer cells many sides


def _default_topology() -> TopologyConfig:
    return TopologyConfig(min_threshold=0.05, t2_area=0.05)


@dataclass(frozen=True)
class Config:
    """A budding ensemble: the batched grid ``T × seeds`` at one outer point ``(c, f)``.

    Attributes:
        T: cable tensions (batched).
        n_seeds: seeds per tension (batched); seeds are ``seed, seed + 1, ...``.
        seed: first seed.
        c: bending stiffness between adjacent cells (outer, one value per job).
        f: stiffness factor of the outside cells (outer; the patch is stiffer by 1/f).
        noise: amplitude of the uniform multiplicative cable-tension noise (0.15 = ±15 %).
        compare_2d: also run every tissue confined to the plane (``dim = 2`` rows).
        tissue: the sheet and its patch.
        dynamics: integrator, tolerances, ``t_max``.
        topology: T1 policy and threshold (:mod:`torchvertex.topology`).
        device, dtype: where and in which precision to run.
        save_geometry: write ``final_geometry.npz`` and ``final.h5``.
        trajectory_every: steps between frames of a resumable ``trajectory.h5`` (a multiple
            of ``dynamics.check_every``; 0: none).
        compact_every: steps per round; stopped tissues leave the batch between rounds
            (0: one round, the batch keeps its size).
    """

    T: tuple[float, ...] = (3.0, 4.5, 6.0)
    n_seeds: int = 2
    seed: int = 0
    c: float = 0.0
    f: float = 0.5
    noise: float = 0.15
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
        if not self.T:
            raise ConfigError("experiment.T must list at least one cable tension")
        if self.compact_every < 0:
            raise ConfigError(f"experiment.compact_every must be >= 0, got {self.compact_every}")
        if self.compact_every % self.dynamics.check_every:
            raise ConfigError(f"experiment.compact_every = {self.compact_every} must be a multiple of "
                              f"experiment.dynamics.check_every = {self.dynamics.check_every}")
        if self.n_seeds < 1:
            raise ConfigError(f"experiment.n_seeds must be >= 1, got {self.n_seeds}")
        if not 0 < self.f:
            raise ConfigError(f"experiment.f must be positive, got {self.f}")
        if self.c < 0:
            raise ConfigError(f"experiment.c must be >= 0, got {self.c}")
        if not 0 <= self.noise <= 1:
            raise ConfigError(f"experiment.noise must lie in [0, 1], got {self.noise}")
        torch_dtype(self.dtype)


def ensemble(config: Config) -> pd.DataFrame:
    """The batch's tissues, one row each (``tissue, dim, T, seed``), in batch order."""
    dims = (3, 2) if config.compare_2d else (3,)
    rows = [(d, float(T), config.seed + k) for d in dims for T in config.T for k in range(config.n_seeds)]
    df = pd.DataFrame(rows, columns=["dim", "T", "seed"])
    df.insert(0, "tissue", np.arange(len(df)))
    return df


def pattern(config: Config, T: float) -> Pattern:
    """The budding pattern of one tissue with cable tension ``T`` (batch 1)."""
    f = config.f
    return Pattern.build(
        TYPES,
        cells={"outside": {"a": f, "b": 0.1 * f}, "patch": {"a": 1.0, "b": 0.1}},
        tension={("outside", "outside"): f, ("patch", "patch"): 1.0, ("outside", "patch"): T},
        boundary_tension={"outside": f, "patch": 1.0},
        default_bending=config.c,
        noise={("outside", "patch"): config.noise},
        dtype=torch_dtype(config.dtype), device=config.device,
    )


def build(config: Config) -> tuple[Tissue, Pattern, pd.DataFrame]:
    """The initial batch, its stacked pattern and the ensemble table (:func:`ensemble`)."""
    table = ensemble(config)
    three = table[table["dim"] == 3]
    tissue = config.tissue.build(three["seed"].tolist(), dtype=torch_dtype(config.dtype), device=config.device)
    if config.compare_2d:
        flat = confine_to_plane(tissue.replace(x=torch.cat([tissue.x[..., :2], torch.zeros_like(tissue.x[..., 2:])],
                                                           -1)))
        tissue = Tissue.stack([tissue, flat])
    n_patch = int((tissue.cell_type[0] == TYPES.index("patch")).sum())
    if n_patch == 0:
        raise ConfigError(f"tissue.patch_radius = {config.tissue.patch_radius} selects no patch cell")
    pat = build_pattern(config, table)
    tissue = pat.draw_noise(tissue)
    return tissue, pat, table


def build_pattern(config: Config, table: pd.DataFrame) -> Pattern:
    """The stacked pattern of the ensemble ``table`` (one row per tissue)."""
    return Pattern.stack([pattern(config, T) for T in table["T"]])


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


def ensemble_of(config: Config) -> Ensemble:
    """The job as the runner takes it: batch, pattern, metadata rows, T1 pass and measures."""
    tissue, pat, table = build(config)
    n_patch = int((tissue.cell_type[0] == TYPES.index("patch")).sum())
    table = table.assign(c=config.c, f=config.f, noise=config.noise, nx=config.tissue.nx, ny=config.tissue.ny,
                         patch_radius=config.tissue.patch_radius, n_patch=n_patch)
    topo = config.topology.build(config.dynamics.mobility, pat, patch="patch", compile=config.dynamics.compile)
    return Ensemble(tissue, pat, table, topology=topo, measures=measures(config))


def run(config: Config = Config(), out_dir: Path | str | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the ensemble of ``config`` through :func:`torchvertex.runner.run_ensemble`;
    write its files into ``out_dir`` (when given).

    Every ``compact_every`` steps the stopped tissues leave the batch (the run state, step
    controller included, is carried over: the result equals an uncompacted run).
    Returns ``{"results", "timeseries", "events"}`` DataFrames, the final ``tissue`` (the
    whole batch, in ensemble order) and the job's figures, also written to
    ``job_summary.json``: ``tissues``, ``steps``, ``tissue_steps`` (summed over tissues),
    ``wall_time``, ``steps_per_second``, ``tissue_steps_per_second`` and ``threads``.
    """
    ens = ensemble_of(config)
    if out_dir is not None:
        Path(out_dir).mkdir(parents=True, exist_ok=True)
        (Path(out_dir) / "budding_config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    sol = run_ensemble(ens, config.dynamics, out_dir, compact_every=config.compact_every,
                       trajectory_every=config.trajectory_every, save_geometry=config.save_geometry, config=config,
                       progress=progress)
    results = sol.results[RESULT_COLUMNS]
    if out_dir is not None:
        plot_summary(results, sol.tissue, ens.source).savefig(Path(out_dir) / "summary.png", dpi=100)
    return {"results": results, "timeseries": sol.timeseries, "events": sol.events, "tissue": sol.tissue,
            **sol.summary}


def outcome_table(results: pd.DataFrame) -> pd.DataFrame:
    """Tissues per outcome (columns) for each ``dim`` and cable tension ``T`` (rows)."""
    table = pd.crosstab([results["dim"], results["T"]], results["outcome"])
    return table.sort_index(ascending=[False, True])


def summarize(result: dict[str, Any]) -> str:
    """The short text the main job ends with: outcomes per cable tension."""
    table = outcome_table(result["results"])
    return (f"budding: {len(result['results'])} tissues, {result['steps']} steps, {result['wall_time']:.1f} s\n"
            f"tissues per outcome (rows: dim, cable tension T):\n{table.to_string()}")


def plot_summary(results: pd.DataFrame, tissue: Tissue, source: Pattern, per_row: int = 4) -> Any:
    """One figure of the job: the final 3D shape of the first seed at up to ``per_row``
    cable tensions (top) and the outcome of every tissue per T (bottom, 3D and 2D)."""
    from matplotlib.figure import Figure

    from ..render import plot_tissue_3d
    from ..sweep import OUTCOME_COLOURS

    shown = results[results["dim"] == 3].drop_duplicates("T").head(per_row)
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


__all__ = ["Config", "TYPES", "build", "build_pattern", "ensemble", "ensemble_of", "measures", "outcome_table",
           "pattern", "plot_summary", "run", "summarize"]
