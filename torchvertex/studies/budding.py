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

Step and T1 threshold: ``dt ≤ 0.01`` (the default T1 threshold ``2 σ η Δt`` grows with
the step, and at ``T ≳ 6`` with ``Δt = 0.02`` it fires cable T1s before the patch can
buckle) and a threshold floor ``topology.min_threshold = 0.05``: without it a T1 storm
drives the step, the threshold and the new edges down together until the step underflows.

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
from ..outcomes import patch_measures
from ..patterning import Pattern
from ..results import TableFile, write_npz
from ..tissue import REASON_NAMES, RUNNING, STATUS_NAMES, Tissue

TYPES = ("outside", "patch")

RESULT_COLUMNS = ["tissue", "dim", "T", "seed", "c", "f", "noise", "nx", "ny", "patch_radius", "n_patch",
                  "outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "n_t2", "n_t2_patch",
                  "n_patch_left", "bud_height", "overhang", "neck_radius", "ring_edges", "wall_time"]
TIMESERIES_COLUMNS = ["tissue", "step", "t", "energy", "force_norm", "height", "n_t1", "n_t2"]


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

    def __post_init__(self) -> None:
        if not self.T:
            raise ConfigError("experiment.T must list at least one cable tension")
        if self.compact_every < 0:
            raise ConfigError(f"experiment.compact_every must be >= 0, got {self.compact_every}")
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


def _select_pattern(pat: Pattern, index: np.ndarray) -> Pattern:
    """The sub-batch ``index`` of a stacked pattern (tables, ramps and profiles)."""
    idx = torch.as_tensor(index, dtype=torch.long, device=pat.a.device)

    def sub(obj: Any) -> Any:
        return dataclasses.replace(obj, **{f.name: getattr(obj, f.name)[idx] for f in dataclasses.fields(obj)
                                           if isinstance(getattr(obj, f.name), torch.Tensor)})

    return dataclasses.replace(sub(pat), ramps=tuple(sub(r) for r in pat.ramps),
                               profiles=tuple(sub(p) for p in pat.profiles))


class _JobWriter:
    """``on_check`` hook of :func:`simulate`: writes each tissue's row as soon as it stops.

    The batch it sees may be a sub-batch of the job (finished tissues are dropped between
    rounds, see :func:`run`): :meth:`bind` tells it which tissues (``ids``), with which
    pattern and topology pass, and the steps already done.
    """

    def __init__(self, out_dir: Path | None, config: Config, table: pd.DataFrame, n_patch: int,
                 progress: bool = False) -> None:
        self.out = out_dir
        self.config = config
        self.meta = table.assign(c=config.c, f=config.f, noise=config.noise, nx=config.tissue.nx,
                                 ny=config.tissue.ny, patch_radius=config.tissue.patch_radius, n_patch=n_patch)
        self.written = np.zeros(len(table), dtype=bool)
        self.n_t1 = np.zeros(len(table), dtype=np.int64)
        self.final: list[Tissue | None] = [None] * len(table)
        self.rows: list[pd.DataFrame] = []
        self.samples: list[pd.DataFrame] = []
        self.records: list[pd.DataFrame] = []
        self.past_events: list[pd.DataFrame] = []
        self.start = time.perf_counter()
        self.geometry: dict[str, np.ndarray] | None = None
        self.bar = None
        if progress:
            from tqdm.auto import tqdm

            self.bar = tqdm(total=len(table), desc="tissues", unit="tissue", leave=False)
        if out_dir is not None:
            self.results = TableFile(out_dir / "results.parquet", RESULT_COLUMNS)
            self.timeseries = TableFile(out_dir / "timeseries.parquet", TIMESERIES_COLUMNS)
            self.events = TableFile(out_dir / "events.parquet")
            for t in (self.results, self.timeseries, self.events):
                t.touch()

    def bind(self, ids: np.ndarray, pat: Pattern, topo: Any, step_offset: int) -> None:
        """Start a round on the tissues ``ids`` of the job."""
        self.ids, self.pattern, self.topo, self.offset = ids, pat, topo, step_offset

    def _state(self, tissue: Tissue) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Energy, force norm and height ``[B]`` of the (sub-)batch now."""
        e, f, _ = velocity(tissue, self.pattern.resolve(tissue), self.config.dynamics)
        fnorm = torch.linalg.vector_norm(f.flatten(1), dim=1)
        return e.cpu().numpy(), fnorm.cpu().numpy(), max_height(tissue).cpu().numpy()

    def __call__(self, tissue: Tissue, step: int) -> None:
        e, fnorm, h = self._state(tissue)
        step += self.offset
        open_ = ~self.written[self.ids]
        sample = pd.DataFrame({"tissue": self.ids, "step": step, "t": tissue.t.cpu().numpy(), "energy": e,
                               "force_norm": fnorm, "height": h, "n_t1": tissue.n_t1.cpu().numpy(),
                               "n_t2": tissue.n_t2.cpu().numpy()})
        self.samples.append(sample[open_])
        self.n_t1[self.ids] = sample["n_t1"].to_numpy()
        new = (tissue.status != RUNNING).cpu().numpy() & open_
        if new.any():
            self._write(tissue, np.flatnonzero(new), step, e, h)
        if self.bar is not None:
            self.bar.n = int(self.written.sum())
            self.bar.set_postfix(t=f"{float(tissue.t.max()):.3g}", t1=int(self.n_t1.sum()), batch=len(self.ids))
            self.bar.refresh()

    def _write(self, tissue: Tissue, local: np.ndarray, step: int, e: np.ndarray, h: np.ndarray) -> None:
        """Record the tissues at rows ``local`` of the sub-batch as finished and rewrite the files."""
        ids = self.ids[local]
        rows = self.meta.iloc[ids].copy()
        status = tissue.status.cpu().numpy()[local]
        rows["outcome"] = [STATUS_NAMES[int(s)] if s != RUNNING else "max_steps" for s in status]
        rows["reason"] = [REASON_NAMES[int(r)] for r in tissue.reason.cpu().numpy()[local]]
        rows["t_end"] = tissue.t.cpu().numpy()[local]
        rows["step_end"] = step
        rows["energy"] = e[local]
        rows["height"] = h[local]
        rows["n_t1"] = tissue.n_t1.cpu().numpy()[local]
        for k, v in self._outcome_measures(tissue, local).items():
            rows[k] = v
        rows["wall_time"] = time.perf_counter() - self.start
        rows = rows[RESULT_COLUMNS]
        self.rows.append(rows)
        self.written[ids] = True
        if self.out is None:
            return
        self.results.append(rows)
        samples = pd.concat(self.samples, ignore_index=True)
        self.timeseries.append(samples[samples["tissue"].isin(ids)][TIMESERIES_COLUMNS])
        events = self._round_events()
        self.events.append(events[events["tissue"].isin(ids)])
        if self.config.save_geometry:
            self._save_geometry(tissue, local)

    def _outcome_measures(self, tissue: Tissue, local: np.ndarray) -> dict[str, np.ndarray]:
        """T2 counts and the patch measures (:func:`torchvertex.outcomes.patch_measures`) of
        the tissues at rows ``local``, as they stand now (a stopped tissue is frozen at its
        outcome)."""
        A0 = self.pattern.resolve(tissue).A0
        A0 = A0[torch.as_tensor(local)] if isinstance(A0, torch.Tensor) and A0.dim() == 2 else A0
        sub = tissue.select(local.tolist())
        m = patch_measures(sub, TYPES.index("patch"), A0)
        ev = pd.concat([*self.past_events, self._round_events()], ignore_index=True)
        patch_t2 = ev[(ev["kind"] == "t2") & (ev["cell_type"] == TYPES.index("patch"))].groupby("tissue").size()
        return {"n_t2": sub.n_t2.cpu().numpy(),
                "n_t2_patch": patch_t2.reindex(self.ids[local]).fillna(0).to_numpy(np.int64),
                "n_patch_left": m["n_patch"].cpu().numpy(), "bud_height": m["bud_height"].cpu().numpy(),
                "overhang": m["overhang"].cpu().numpy(),
                "neck_radius": m["neck_radius"].cpu().numpy(), "ring_edges": m["ring_edges"].cpu().numpy()}

    def _round_events(self) -> pd.DataFrame:
        """This round's event log with the job's tissue ids."""
        events = self.topo.events()
        return events.assign(tissue=self.ids[events["tissue"].to_numpy()])

    def _save_geometry(self, tissue: Tissue, local: np.ndarray) -> None:
        ids = self.ids[local]
        if self.geometry is None:
            B, V, C, K = len(self.written), tissue.n_vertices, tissue.n_cells, tissue.max_sides
            self.geometry = {
                "x": np.full((B, V, 3), np.nan), "loops": np.zeros((B, C, K), dtype=np.int64),
                "loop_mask": np.zeros((B, C, K), dtype=bool), "cell_type": np.zeros((B, C), dtype=np.int64),
                "vertex_alive": np.zeros((B, V), dtype=bool), "finished": np.zeros(B, dtype=bool),
                "type_names": np.array(tissue.type_names),
            }
        g = self.geometry
        g["x"][ids] = tissue.x[local].detach().cpu().numpy()
        g["loops"][ids] = tissue.loops[local].cpu().numpy()
        g["loop_mask"][ids] = tissue.loop_mask[local].cpu().numpy()
        g["vertex_alive"][ids] = tissue.vertex_alive[local].cpu().numpy()
        g["cell_type"][ids] = tissue.cell_type[local].cpu().numpy()
        g["finished"][ids] = True
        write_npz(g, self.out / "final_geometry.npz")

    def end_round(self, result: SimResult) -> None:
        """Keep the round's full time series, event log and final states."""
        ts = result.timeseries
        if len(ts):
            self.records.append(ts.assign(tissue=self.ids[ts["tissue"].to_numpy()], step=ts["step"] + self.offset))
        self.past_events.append(self._round_events())
        for k, i in enumerate(self.ids):
            self.final[i] = result.tissue.select([k])

    def finish(self, tissue: Tissue, step: int) -> dict[str, pd.DataFrame]:
        """Write the tissues still running (``max_steps`` reached), the full time series and
        the event log; return the job's tables."""
        left = np.flatnonzero(~self.written[self.ids])
        if left.size:
            e, _, h = self._state(tissue)
            self._write(tissue, left, step, e, h)
        if self.bar is not None:
            self.bar.close()
        results = pd.concat(self.rows, ignore_index=True).sort_values("tissue").reset_index(drop=True)
        ts = pd.concat(self.records, ignore_index=True) if self.records else pd.DataFrame(columns=TIMESERIES_COLUMNS)
        ts = ts[TIMESERIES_COLUMNS].sort_values(["tissue", "step"]).reset_index(drop=True)
        events = pd.concat(self.past_events, ignore_index=True)
        events = events.sort_values(["tissue", "time", "edge"], kind="stable").reset_index(drop=True)
        if self.out is not None:
            self.results.replace(results)
            self.timeseries.replace(ts)
            self.events.replace(events)
        return {"results": results, "timeseries": ts, "events": events}


def run(config: Config = Config(), out_dir: Path | str | None = None, progress: bool = False) -> dict[str, Any]:
    """Run the ensemble of ``config``; write its files into ``out_dir`` (when given).

    The batch runs in rounds of ``compact_every`` steps; after a round the tissues that
    stopped are dropped from the batch, so the last, slowest tissues do not drag the whole
    batch along (a stopped tissue still costs a full evaluation per step inside
    :func:`simulate`). Tissue states, clocks, T1 counters and random streams carry over;
    the step controller and the topology pass restart each round.

    Returns ``{"results", "timeseries", "events"}`` DataFrames, the final ``tissue`` (the
    whole batch, in ensemble order) and the job's figures, also written to
    ``job_summary.json``: ``tissues``, ``steps`` (of the longest-running tissue),
    ``tissue_steps`` (summed over tissues), ``wall_time``, ``steps_per_second``,
    ``tissue_steps_per_second`` and ``threads``.
    """
    out = Path(out_dir) if out_dir is not None else None
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "budding_config.json").write_text(json.dumps(dataclasses.asdict(config), indent=2))
    start = time.perf_counter()
    tissue, pat, table = build(config)
    n_patch = int((tissue.cell_type[0] == TYPES.index("patch")).sum())
    writer = _JobWriter(out, config, table, n_patch, progress=progress)
    dyn = config.dynamics
    full_pattern, ids = pat, np.arange(tissue.batch_size)
    steps = tissue_steps = 0
    while True:
        topo = config.topology.build(dyn.mobility, pat, patch="patch")
        writer.bind(ids, pat, topo, steps)
        budget = dyn.max_steps - steps
        round_cfg = dataclasses.replace(dyn, max_steps=min(budget, config.compact_every or budget))
        result = simulate(tissue, pat, round_cfg, topology=topo, on_check=writer)
        writer.end_round(result)
        steps += result.steps
        tissue_steps += result.steps * len(ids)
        tissue = result.tissue
        running = (tissue.status == RUNNING).cpu().numpy()
        if not running.any() or steps >= dyn.max_steps:
            break
        if not running.all():
            keep = np.flatnonzero(running)
            tissue, pat, ids = tissue.select(keep), _select_pattern(pat, keep), ids[keep]
    tables = writer.finish(tissue, steps)
    final = Tissue.stack(writer.final)
    if out is not None and config.save_geometry:
        from ..trajectory import write_tissue

        write_tissue(out / "final.h5", final, full_pattern, run="final", step=steps)
    wall = time.perf_counter() - start
    summary = {"tissues": final.batch_size, "steps": steps, "tissue_steps": tissue_steps, "wall_time": wall,
               "steps_per_second": steps / max(wall, 1e-12), "tissue_steps_per_second": tissue_steps / max(wall, 1e-12),
               "threads": torch.get_num_threads()}
    if out is not None:
        (out / "job_summary.json").write_text(json.dumps(summary, indent=2))
    return {**tables, "tissue": final, **summary}


__all__ = ["Config", "TYPES", "build", "build_pattern", "ensemble", "pattern", "run"]
