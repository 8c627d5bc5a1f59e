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

Outcomes (``Tissue.status``): ``equilibrated`` (a buckled or flat patch at rest),
``pinched`` (the ring closed: the bud detached), ``collapsed`` (the patch crushed in the
plane), ``max_time``, ``failed``.

Files in ``out_dir`` (each rewritten atomically as tissues finish, so a killed job keeps
every finished tissue): ``results.parquet`` (one row per tissue), ``timeseries.parquet``
(per tissue ``t, energy, force_norm, height, n_t1``; sampled every ``check_every`` steps
while running, replaced by the full record at ``record_every`` when the job ends),
``events.parquet`` (the T1 log), ``final_geometry.npz`` (positions and loops of finished
tissues) and, at the end, ``final.h5`` (the final batch, :mod:`torchvertex.trajectory`).
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ..boundary import confine_to_plane
from ..config import SheetConfig, TopologyConfig, torch_dtype
from ..dynamics import DynamicsConfig, SimResult, simulate, velocity
from ..errors import ConfigError
from ..geometry import max_height
from ..patterning import Pattern
from ..results import TableFile, write_npz
from ..tissue import REASON_NAMES, RUNNING, STATUS_NAMES, Tissue

TYPES = ("outside", "patch")

RESULT_COLUMNS = ["tissue", "dim", "T", "seed", "c", "f", "noise", "nx", "ny", "patch_radius", "n_patch",
                  "outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "wall_time"]
TIMESERIES_COLUMNS = ["tissue", "step", "t", "energy", "force_norm", "height", "n_t1"]


def _default_dynamics() -> DynamicsConfig:
    return DynamicsConfig(integrator="euler", dt_max=0.02, max_step=0.02, t_max=100.0, force_tol=1e-3,
                          min_area=1e-4, record_every=50, check_every=100)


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
    """

    T: tuple[float, ...] = (3.0, 4.5, 6.0)
    n_seeds: int = 2
    seed: int = 0
    c: float = 0.0
    f: float = 0.5
    noise: float = 0.15
    compare_2d: bool = True
    tissue: SheetConfig = field(default_factory=SheetConfig)
    dynamics: DynamicsConfig = field(default_factory=_default_dynamics)
    topology: TopologyConfig = field(default_factory=TopologyConfig)
    device: str = "cpu"
    dtype: str = "float64"
    save_geometry: bool = True

    def __post_init__(self) -> None:
        if not self.T:
            raise ConfigError("experiment.T must list at least one cable tension")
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
    pat = Pattern.stack([pattern(config, T) for T in table["T"]])
    tissue = pat.draw_noise(tissue)
    return tissue, pat, table


class _JobWriter:
    """``on_check`` hook of :func:`simulate`: writes each tissue's row as soon as it stops."""

    def __init__(self, out_dir: Path | None, config: Config, table: pd.DataFrame, pat: Pattern,
                 topo: Any, n_patch: int) -> None:
        self.out = out_dir
        self.config, self.pattern, self.topo = config, pat, topo
        meta = table.assign(c=config.c, f=config.f, noise=config.noise, nx=config.tissue.nx, ny=config.tissue.ny,
                            patch_radius=config.tissue.patch_radius, n_patch=n_patch)
        self.meta = meta
        self.written = np.zeros(len(table), dtype=bool)
        self.samples: list[pd.DataFrame] = []
        self.start = time.perf_counter()
        self.geometry: dict[str, np.ndarray] | None = None
        if out_dir is not None:
            self.results = TableFile(out_dir / "results.parquet", RESULT_COLUMNS)
            self.timeseries = TableFile(out_dir / "timeseries.parquet", TIMESERIES_COLUMNS)
            self.events = TableFile(out_dir / "events.parquet")
            for t in (self.results, self.timeseries, self.events):
                t.touch()
        else:
            self.results = self.timeseries = self.events = None
        self.rows: list[pd.DataFrame] = []

    def _state(self, tissue: Tissue) -> tuple[torch.Tensor, torch.Tensor]:
        """Energy ``[B]`` and force norm ``[B]`` of the batch now."""
        params = self.pattern.resolve(tissue)
        e, f, _ = velocity(tissue, params, self.config.dynamics)
        return e, torch.linalg.vector_norm(f.flatten(1), dim=1)

    def __call__(self, tissue: Tissue, step: int) -> None:
        e, fnorm = self._state(tissue)
        h = max_height(tissue).cpu().numpy()
        sample = pd.DataFrame({"tissue": np.arange(tissue.batch_size), "step": step, "t": tissue.t.cpu().numpy(),
                               "energy": e.cpu().numpy(), "force_norm": fnorm.cpu().numpy(),
                               "height": h, "n_t1": tissue.n_t1.cpu().numpy()})
        self.samples.append(sample[~self.written])
        new = (tissue.status != RUNNING).cpu().numpy() & ~self.written
        if new.any():
            self._write(tissue, np.flatnonzero(new), step, e.cpu().numpy(), h)

    def _write(self, tissue: Tissue, idx: np.ndarray, step: int, e: np.ndarray, h: np.ndarray) -> None:
        """Record the tissues ``idx`` as finished and rewrite the job's files."""
        rows = self.meta.iloc[idx].copy()
        rows["outcome"] = [STATUS_NAMES[int(s)] for s in tissue.status.cpu().numpy()[idx]]
        rows["reason"] = [REASON_NAMES[int(r)] for r in tissue.reason.cpu().numpy()[idx]]
        rows["t_end"] = tissue.t.cpu().numpy()[idx]
        rows["step_end"] = step
        rows["energy"] = e[idx]
        rows["height"] = h[idx]
        rows["n_t1"] = tissue.n_t1.cpu().numpy()[idx]
        rows["wall_time"] = time.perf_counter() - self.start
        rows = rows[RESULT_COLUMNS]
        self.rows.append(rows)
        self.written[idx] = True
        if self.out is None:
            return
        self.results.append(rows)
        samples = pd.concat(self.samples, ignore_index=True)
        self.timeseries.append(samples[samples["tissue"].isin(idx)][TIMESERIES_COLUMNS])
        self.events.append(self._events(idx))
        if self.config.save_geometry:
            self._save_geometry(tissue, idx)

    def _events(self, idx: np.ndarray) -> pd.DataFrame:
        log = self.topo.events()
        if len(log) == 0 or "tissue" not in log:
            return log
        return log[log["tissue"].isin(idx)]

    def _save_geometry(self, tissue: Tissue, idx: np.ndarray) -> None:
        if self.geometry is None:
            B, V, K = tissue.batch_size, tissue.n_vertices, tissue.max_sides
            self.geometry = {
                "x": np.full((B, V, 3), np.nan), "loops": np.zeros((B, tissue.n_cells, K), dtype=np.int64),
                "loop_mask": np.zeros((B, tissue.n_cells, K), dtype=bool),
                "cell_type": tissue.cell_type.cpu().numpy(), "vertex_alive": np.zeros((B, V), dtype=bool),
                "finished": np.zeros(B, dtype=bool), "type_names": np.array(tissue.type_names),
            }
        g = self.geometry
        g["x"][idx] = tissue.x[idx].detach().cpu().numpy()
        g["loops"][idx] = tissue.loops[idx].cpu().numpy()
        g["loop_mask"][idx] = tissue.loop_mask[idx].cpu().numpy()
        g["vertex_alive"][idx] = tissue.vertex_alive[idx].cpu().numpy()
        g["cell_type"][idx] = tissue.cell_type[idx].cpu().numpy()
        g["finished"][idx] = True
        write_npz(g, self.out / "final_geometry.npz")

    def finish(self, result: SimResult) -> dict[str, pd.DataFrame]:
        """Write the tissues still running (``max_steps`` reached), the full time series and
        the event log; return the job's tables."""
        left = np.flatnonzero(~self.written)
        if left.size:
            e, _ = self._state(result.tissue)
            self._write(result.tissue, left, result.steps, e.cpu().numpy(), max_height(result.tissue).cpu().numpy())
        results = pd.concat(self.rows, ignore_index=True).sort_values("tissue").reset_index(drop=True)
        ts = result.timeseries.drop(columns=["dt"], errors="ignore")
        ts = ts[TIMESERIES_COLUMNS] if len(ts) else pd.DataFrame(columns=TIMESERIES_COLUMNS)
        events = self.topo.events()
        if self.out is not None:
            self.results.replace(results)
            self.timeseries.replace(ts)
            self.events.replace(events)
        return {"results": results, "timeseries": ts, "events": events}


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value):
        return {k: _plain(v) for k, v in dataclasses.asdict(value).items()}
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value


def run(config: Config = Config(), out_dir: Path | str | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the ensemble of ``config``; write its files into ``out_dir`` (when given).

    Returns ``{"results", "timeseries", "events"}`` DataFrames, the final ``tissue`` and
    ``steps``, ``wall_time`` and ``steps_per_second`` of the batch.
    """
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "budding_config.json").write_text(json.dumps(_plain(config), indent=2))
    tissue, pat, table = build(config)
    topo = config.topology.build(config.dynamics.mobility, pat, patch="patch")
    n_patch = int((tissue.cell_type[0] == TYPES.index("patch")).sum())
    writer = _JobWriter(out, config, table, pat, topo, n_patch)
    result = simulate(tissue, pat, config.dynamics, topology=topo, on_check=writer, progress=progress)
    tables = writer.finish(result)
    if out is not None and config.save_geometry:
        try:
            from ..trajectory import write_tissue
        except ImportError:
            write_tissue = None
        if write_tissue is not None:
            write_tissue(out / "final.h5", result.tissue, pat, run="final", step=result.steps)
    return {**tables, "tissue": result.tissue, "steps": result.steps, "wall_time": result.wall_time,
            "steps_per_second": result.steps / max(result.wall_time, 1e-12)}


__all__ = ["Config", "TYPES", "build", "ensemble", "pattern", "run"]
