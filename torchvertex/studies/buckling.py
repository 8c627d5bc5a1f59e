"""Buckling of a patch by a cable (scan T) or by soft surroundings (scan f), docs/physics.md §6.1-6.2.

Both studies live in this module: :class:`CableConfig` + :func:`run_cable` and
:class:`StiffnessConfig` + :func:`run_stiffness` (the study contract of
:mod:`torchvertex.studies`: a frozen config dataclass and
``run(config, out_dir=None, progress=False)``; ``run_cable``/``run_stiffness`` are those
``run`` functions).

A sheet of ``nx × ny`` hexagons with a roughly circular ``patch`` (cell centres within
``patch_radius`` spacings of the centre) in ``outside`` cells, boundary vertices fixed.
Four cases: the boundary at the equilibrium size (stretch 1) or stretched ×1.04, bending
c = 0 or 0.03 between every pair of adjacent cells.

* Cable: edges between patch and outside cells have tension ``T``; all else reference
  (a = 1, b = 0.1, σ = 1, A0 = 3√3/2).
* Stiffness: outside cells have ``a = f·a``, ``b = f·b`` and edges between two outside
  cells ``σ = f·σ``; patch cells and the patch-boundary edges keep the reference values
  (``cable_tension`` on the boundary, default σ = 1). Scaling all outside parameters by
  ``f`` leaves the equilibrium side unchanged, so "equilibrium size" is the same sheet.

All grid values × cases of one scan are one batch. Per tissue:

1. the flat equilibrium (z held at 0; :func:`torchvertex.stability.flat_equilibrium`)
   and λ_m, the leading eigenvalue of ``J = −η H`` there (out-of-plane block, see
   :mod:`torchvertex.stability`);
2. the 3D equilibrium from the flat one plus uniform z noise of amplitude ``z_noise``
   (batched FIRE that drops converged tissues), and ``h``, the largest ``|z|`` of a
   patch vertex above the plane of the fixed boundary.

Critical values per case: ``crit_lambda`` where λ_m crosses 0 (linear interpolation on
the grid) and ``crit_h`` from the onset of ``h > h_tol``: the first grid point (from the
stable side) above the tolerance, refined by ``n_bisect`` bisections of the bracket (all
cases bisected together in one batch); the midpoint of the final bracket is reported.
They *agree* when they differ by at most the grid spacing of the bracket. Either is
``nan`` when the grid holds no transition (λ_m or h never crosses from the stable side),
and ``crit_h`` also when the first grid point is already buckled. ``device`` and
``dtype`` (the app's ``device`` group) say where and in which precision the scan runs; in
float32 (``device=cpu32``) the FIRE force tolerances are raised to
:data:`FLOAT32_FORCE_TOL`, since the float64 ones lie below float32's resolution.

Outputs (``out_dir``), each written atomically (:mod:`torchvertex.results`): the job's
standard files ``config.json`` (first), ``results.parquet`` (one row per tissue in the
runner's layout, :attr:`BucklingResult.results`) and ``job_summary.json`` (last: tissues,
timings, threads); the study's ``{name}_tissues.csv`` (the same rows, the study's columns),
``{name}_critical.{parquet,csv}`` (one row per case), ``{name}_height.png``,
``{name}_lambda.png`` and ``{name}_render.png`` (a buckled patch in 3D), with ``name``
``cable`` or ``stiffness``.

The run directory belongs to the job (:func:`torchvertex.runner.claim_run_dir`): it is
locked while the scan runs, and before anything is written a directory holding another
job's files is refused (:class:`~torchvertex.errors.ForeignJobError`) unless
``overwrite`` clears them; the same scan again is a re-run (its old files are cleared: a
scan has no resume). ``results.parquet``, ``{name}_critical.parquet`` and
``job_summary.json`` carry the job's identity (:class:`~torchvertex.results.JobIdentity`
of the scan's points, one run per tissue).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ..dynamics import FireConfig
from ..energy import energy
from ..errors import ConfigError
from ..field_types import check_field_types
from ..geometry import max_height
from ..patterning import Pattern
from ..results import JobIdentity, job_identity, write_csv, write_figure, write_parquet
from ..rng import check_seed
from ..runner import claim_run_dir, locked, write_job_files
from ..settings import torch_dtype
from ..stability import (
    StabilityConfig,
    add_z_noise,
    bisect_crossing,
    crossing,
    flat_equilibrium,
    grid_bracket,
    leading_eigenvalue,
    relax_batch,
)
from ..tissue import EQUILIBRATED, REASON_NAMES, RUNNING, STATUS_NAMES, Tissue, hex_sheet

TYPES = ("outside", "patch")
#: Columns of :attr:`BucklingResult.tissues` (the scan parameter ``T`` or ``f`` after ``c``).
TISSUE_COLUMNS = ["case", "stretch", "c", "h", "h_sheet", "lambda_m", "flat_converged", "buckled_converged", "seed"]
#: Smallest FIRE force tolerance of a float32 scan (``device=cpu32``).
FLOAT32_FORCE_TOL = 1e-5
CASE_STYLES = (("tab:blue", "-", "o"), ("tab:orange", "--", "s"), ("tab:green", "-.", "^"), ("tab:red", ":", "D"))


def _grid(lo: float, hi: float, n: int) -> tuple[float, ...]:
    return tuple(float(v) for v in np.round(np.linspace(lo, hi, n), 10))


@dataclass(frozen=True)
class _Common:
    """Fields shared by both studies (see the subclasses)."""

    nx: int = 16
    ny: int = 19
    patch_radius: float = 2.1
    stretches: tuple[float, ...] = (1.0, 1.04)
    bendings: tuple[float, ...] = (0.0, 0.03)
    z_noise: float = 1e-2
    h_tol: float = 0.05
    n_bisect: int = 4
    lambda_rtol: float = 1e-3
    seed: int = 0
    flat_force_tol: float = 1e-6
    force_tol: float = 1e-7
    max_steps: int = 30_000
    relax_chunk: int = 50
    fire_dt_max: float = 0.2
    eig_method: str = "auto"
    render: bool = True
    device: str = "cpu"
    dtype: str = "float64"
    overwrite: bool = False

    def _coerce(self, *names: str) -> None:
        # Hydra/OmegaConf hand sequences over as lists; store them as tuples (hashable, frozen)
        for name in ("stretches", "bendings", *names):
            object.__setattr__(self, name, tuple(float(v) for v in getattr(self, name)))

    def _check(self, values: tuple[float, ...], name: str) -> None:
        if len(values) < 2 or any(b <= a for a, b in zip(values, values[1:])):
            raise ConfigError(f"{name} must be at least two increasing values, got {values}")
        if self.nx < 3 or self.ny < 3:
            raise ConfigError(f"the sheet needs nx, ny >= 3, got {self.nx} x {self.ny}")
        if not self.stretches or not self.bendings:
            raise ConfigError("stretches and bendings must be non-empty")
        if not (self.z_noise > 0 and self.h_tol > self.z_noise):
            raise ConfigError(f"need 0 < z_noise < h_tol, got z_noise={self.z_noise}, h_tol={self.h_tol}")
        if not 0 <= self.lambda_rtol < 1:
            raise ConfigError(f"lambda_rtol must lie in [0, 1), got {self.lambda_rtol}")
        if self.n_bisect < 0 or self.max_steps < 1 or self.relax_chunk < 1:
            raise ConfigError("n_bisect must be >= 0, max_steps and relax_chunk >= 1")
        check_seed(self.seed, "experiment.seed")
        torch_dtype(self.dtype)

    @property
    def tensors(self) -> dict[str, Any]:
        """``dtype`` and ``device`` of the scan's tensors, as keyword arguments."""
        return {"dtype": torch_dtype(self.dtype), "device": self.device}

    def tolerances(self) -> tuple[float, float]:
        """FIRE force tolerances ``(flat, 3D)``: the configured ones, in float32 at least
        :data:`FLOAT32_FORCE_TOL` (the configured 10⁻⁶ / 10⁻⁷ lie below float32's resolution
        of these forces)."""
        floor = FLOAT32_FORCE_TOL if torch_dtype(self.dtype) == torch.float32 else 0.0
        return max(self.flat_force_tol, floor), max(self.force_tol, floor)


@dataclass(frozen=True)
class CableConfig(_Common):
    """Cable buckling (docs/physics.md §6.1): scan the tension ``T`` of the patch-boundary edges.

    Attributes:
        T_values: increasing grid of cable tensions.
        nx, ny, patch_radius: sheet of ``nx × ny`` hexagons, patch radius in cell spacings.
        stretches, bendings: the cases are all (stretch, c) pairs.
        z_noise: amplitude of the uniform z seed of the 3D relaxation.
        h_tol: patch height above which a tissue counts as buckled (must exceed z_noise).
        n_bisect: bisection steps refining the onset of h.
        lambda_rtol: the λ_m crossing is bisected (all cases in one batch) until its bracket
            is narrower than this fraction of its value (``crit_lambda_bisect``); 0: no bisection.
        seed: base seed; tissue ``i`` of the batch uses ``seed + i``.
        flat_force_tol, force_tol: FIRE force tolerances of the flat and 3D relaxations.
        max_steps: FIRE step cap per relaxation. relax_chunk: steps between compactions.
        fire_dt_max: largest FIRE step (``FireConfig.dt_max``; 0.2 is stable for these sheets).
        eig_method: ``auto``, ``dense`` or ``lanczos`` (:class:`~torchvertex.stability.StabilityConfig`).
        render: draw a 3D picture of one buckled patch (the tissue of largest h).
        overwrite: a run directory holding another job's files is cleared first instead of
            refused (:func:`torchvertex.runner.claim_run_dir`).
    """

    T_values: tuple[float, ...] = field(default_factory=lambda: _grid(1.0, 3.5, 24))

    def __post_init__(self) -> None:
        check_field_types(self, "experiment")
        self._coerce("T_values")
        self._check(self.T_values, "T_values")


@dataclass(frozen=True)
class StiffnessConfig(_Common):
    """Stiffness buckling (docs/physics.md §6.2): scan the softening factor ``f`` of outside cells.

    Attributes:
        f_values: increasing grid of factors in (0, ∞).
        cable_tension: tension of the patch-boundary edges (σ = 1: no cable).
        (other fields as :class:`CableConfig`)
    """

    f_values: tuple[float, ...] = field(default_factory=lambda: _grid(0.05, 1.0, 24))
    cable_tension: float = 1.0

    def __post_init__(self) -> None:
        check_field_types(self, "experiment")
        self._coerce("f_values")
        self._check(self.f_values, "f_values")
        if min(self.f_values) <= 0:
            raise ConfigError(f"f_values must be positive, got {self.f_values}")


@dataclass
class BucklingResult:
    """What a buckling study returns.

    Attributes:
        tissues: one row per tissue: ``case, stretch, c, <T|f>, h, h_sheet, lambda_m,
            flat_converged, buckled_converged, seed``.
        critical: one row per case: ``case, stretch, c, crit_lambda, crit_h, crit_h_lo,
            crit_h_hi, spacing, agree``.
        timings: seconds: ``flat_relax, eigensolver, relax_3d, bisection, total``.
        flat, buckled: the flat and 3D equilibria of the scan batch (same order as ``tissues``).
        results: the job's ``results.parquet``, the rows of ``tissues`` in the runner's layout:
            ``tissue, case, stretch, c, <T|f>, seed``, the 3D relaxation's ``outcome``,
            ``reason``, ``energy``, ``height``, then ``h, h_sheet, lambda_m`` and the flags.
        files: paths written to ``out_dir``.
    """

    tissues: pd.DataFrame
    critical: pd.DataFrame
    timings: dict[str, float]
    flat: Tissue
    buckled: Tissue
    results: pd.DataFrame
    files: list[Path] = field(default_factory=list)


# ------------------------------------------------------------------ building
def cable_pattern(T: float, c: float, dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> Pattern:
    """Batch-1 pattern: reference cells, cable tension ``T`` on patch/outside edges, bending ``c``."""
    return Pattern.build(TYPES, tension={("outside", "patch"): T}, default_bending=c, dtype=dtype, device=device)


def stiffness_pattern(f: float, c: float, cable_tension: float = 1.0, dtype: torch.dtype = torch.float64,
                      device: torch.device | str | None = None) -> Pattern:
    """Batch-1 pattern: outside cells softened by ``f`` (a, b and outside/outside σ), bending ``c``."""
    return Pattern.build(TYPES, cells={"outside": {"a": f, "b": 0.1 * f}},
                         tension={("outside", "outside"): f, ("outside", "patch"): cable_tension},
                         default_bending=c, dtype=dtype, device=device)


def case_label(stretch: float, c: float) -> str:
    """Human-readable case name, e.g. ``"stretch 1.04, c 0.03"``."""
    return f"stretch {stretch:g}, c {c:g}"


def patch_height(tissue: Tissue, cell_type: int = 1) -> torch.Tensor:
    """``[B]`` largest ``|z|`` of a vertex of a ``cell_type`` cell above the mean plane of the
    fixed boundary vertices (:func:`~torchvertex.geometry.max_height`)."""
    return max_height(tissue, vertices=tissue.vertices_of(tissue.cell_type == cell_type))


def _sheets(cfg: _Common, cases: list[tuple[float, float]], n_per_case: int, seed0: int) -> Tissue:
    sheets = [hex_sheet(cfg.nx, cfg.ny, patch_radius=cfg.patch_radius, stretch=s, batch_size=n_per_case,
                        seed=[seed0 + i * n_per_case + k for k in range(n_per_case)], **cfg.tensors)
              for i, (s, _) in enumerate(cases)]
    return Tissue.stack(sheets)


@dataclass(frozen=True)
class _Equilibria:
    flat: Tissue
    buckled: Tissue
    lam: torch.Tensor
    h: torch.Tensor
    t_flat: float
    t_eig: float
    t_3d: float


def _equilibria(cfg: _Common, tissue: Tissue, pattern: Pattern, with_lambda: bool = True) -> _Equilibria:
    """Flat equilibrium, λ_m there, and the 3D equilibrium from a z seed, for a whole batch."""
    t0 = time.perf_counter()
    flat_tol, tol = cfg.tolerances()
    fire_flat = FireConfig(force_tol=flat_tol, max_steps=cfg.max_steps, dt_max=cfg.fire_dt_max)
    flat = flat_equilibrium(tissue, pattern, fire_flat, cfg.relax_chunk)
    t1 = time.perf_counter()
    if with_lambda:
        stab = leading_eigenvalue(flat, pattern, cfg.eig_method, "auto", config=StabilityConfig())
        lam = stab.lambda_max
    else:
        lam = torch.full((tissue.batch_size,), math.nan, dtype=tissue.dtype, device=tissue.device)
    t2 = time.perf_counter()
    seeded = add_z_noise(flat.replace(status=torch.full_like(flat.status, RUNNING)), cfg.z_noise)
    fire_3d = FireConfig(force_tol=tol, max_steps=cfg.max_steps, dt_max=cfg.fire_dt_max)
    buckled = relax_batch(seeded, pattern, fire_3d, cfg.relax_chunk)
    t3 = time.perf_counter()
    return _Equilibria(flat, buckled, lam, patch_height(buckled), t1 - t0, t2 - t1, t3 - t2)


def _run(cfg: _Common, name: str, values: tuple[float, ...], make_pattern, unstable_above: bool,
         out_dir: str | Path | None, progress: bool) -> BucklingResult:
    """The scan with its run directory locked (:func:`~torchvertex.runner.locked`) and claimed."""
    with locked(out_dir):
        return _scan(cfg, name, values, make_pattern, unstable_above, out_dir, progress)


def _scan(cfg: _Common, name: str, values: tuple[float, ...], make_pattern, unstable_above: bool,
          out_dir: str | Path | None, progress: bool) -> BucklingResult:
    t_start = time.perf_counter()
    column = "T" if name == "cable" else "f"
    cases = [(s, c) for s in cfg.stretches for c in cfg.bendings]
    n = len(values)
    points = _points(cfg, cases, values, column)
    identity = job_identity(points, cfg)
    if out_dir is not None:
        claim_run_dir(out_dir, identity, resume=False, overwrite=cfg.overwrite)
        write_job_files(out_dir, config=cfg)

    def say(msg: str) -> None:
        if progress:
            print(f"[{name} {time.perf_counter() - t_start:7.1f}s] {msg}", flush=True)

    tissue = _sheets(cfg, cases, n, cfg.seed)
    pattern = Pattern.stack([make_pattern(v, c) for _, c in cases for v in values])
    say(f"scan: {len(cases)} cases x {n} values = {tissue.batch_size} tissues, {tissue.n_cells} cells each")
    eq = _equilibria(cfg, tissue, pattern)
    say(f"flat {eq.t_flat:.1f}s, eigensolver {eq.t_eig:.1f}s, 3D relaxation {eq.t_3d:.1f}s")
    h = eq.h.view(len(cases), n).cpu().numpy()
    lam = eq.lam.view(len(cases), n).cpu().numpy()
    vals = np.asarray(values)
    t0 = time.perf_counter()
    lo, hi, spacing = _bisect_height(cfg, cases, vals, h, make_pattern, unstable_above, say)
    t_bisect = time.perf_counter() - t0
    t0 = time.perf_counter()
    lam_lo, lam_hi, n_lam = _bisect_lambda(cfg, cases, vals, lam, make_pattern, unstable_above)
    if n_lam:
        say(f"λ_m bisection: {n_lam} batched evaluations, brackets {np.round(np.c_[lam_lo, lam_hi], 5).tolist()}")
    t_lam = time.perf_counter() - t0
    results = _results(points, eq, pattern)
    critical = _critical(cases, vals, lam, (lo, hi, spacing), (lam_lo, lam_hi), unstable_above)
    timings = dict(flat_relax=eq.t_flat, eigensolver=eq.t_eig, relax_3d=eq.t_3d, bisection=t_bisect,
                   lambda_bisection=t_lam)
    result = BucklingResult(results[TISSUE_COLUMNS[:3] + [column] + TISSUE_COLUMNS[3:]], critical, timings,
                            eq.flat, eq.buckled, results)
    if out_dir is not None:
        result.files = _write(result, name, column, cfg, Path(out_dir), identity)
    timings["total"] = time.perf_counter() - t_start
    if out_dir is not None:
        write_job_files(out_dir, summary={"tissues": len(results), "wall_time": timings["total"], **timings,
                                          "threads": torch.get_num_threads(), **identity.metadata()})
    say(f"done in {timings['total']:.1f}s")
    return result


def _bisect_height(cfg: _Common, cases: list[tuple[float, float]], vals: np.ndarray, h: np.ndarray, make_pattern,
                   unstable_above: bool, say) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bracket ``(lo, hi)`` of the onset of ``h > h_tol`` per case, from the grid refined
    by ``cfg.n_bisect`` bisections (all cases in one batch per step), and the grid spacing
    of the unrefined bracket."""
    lo, hi = _height_brackets(cfg, vals, h, unstable_above)
    spacing = hi - lo
    live = np.flatnonzero(np.isfinite(lo))
    for step in range(cfg.n_bisect if live.size else 0):
        mid = 0.5 * (lo[live] + hi[live])
        sub_cases = [cases[i] for i in live]
        t_sub = Tissue.stack([_sheets(cfg, [cs], 1, cfg.seed + 10_000 * (step + 1) + i)
                              for i, cs in zip(live, sub_cases)])
        p_sub = Pattern.stack([make_pattern(float(m), cs[1]) for m, cs in zip(mid, sub_cases)])
        hb = _equilibria(cfg, t_sub, p_sub, with_lambda=False).h.cpu().numpy()
        buckled_mid = hb > cfg.h_tol
        if unstable_above:
            hi[live] = np.where(buckled_mid, mid, hi[live])
            lo[live] = np.where(buckled_mid, lo[live], mid)
        else:
            lo[live] = np.where(buckled_mid, mid, lo[live])
            hi[live] = np.where(buckled_mid, hi[live], mid)
        say(f"bisection {step + 1}/{cfg.n_bisect}: brackets {np.round(np.c_[lo[live], hi[live]], 4).tolist()}")
    return lo, hi, spacing


def _points(cfg: _Common, cases: list[tuple[float, float]], values: tuple[float, ...], column: str) -> pd.DataFrame:
    """The scan's points, one row per tissue of the batch (the job's ensemble table):
    ``tissue, case, stretch, c, <T|f>, seed``."""
    B = len(cases) * len(values)
    return pd.DataFrame({"tissue": np.arange(B), "case": [case_label(s, c) for s, c in cases for _ in values],
                         "stretch": [s for s, _ in cases for _ in values], "c": [c for _, c in cases for _ in values],
                         column: [v for _ in cases for v in values], "seed": cfg.seed + np.arange(B)})


def _results(points: pd.DataFrame, eq: _Equilibria, pattern: Pattern) -> pd.DataFrame:
    """One row per tissue in the runner's layout: the scan point, the 3D relaxation's
    outcome and reason, its energy and height, then the study's measures."""
    height = max_height(eq.buckled).cpu().double().numpy()
    return points.assign(
        outcome=[STATUS_NAMES[int(k)] for k in eq.buckled.status.cpu()],
        reason=[REASON_NAMES[int(k)] for k in eq.buckled.reason.cpu()],
        energy=energy(eq.buckled, pattern).detach().cpu().double().numpy(),
        height=height, h=eq.h.cpu().double().numpy(), h_sheet=height, lambda_m=eq.lam.cpu().double().numpy(),
        flat_converged=(eq.flat.status == EQUILIBRATED).cpu().numpy(),
        buckled_converged=(eq.buckled.status == EQUILIBRATED).cpu().numpy())


def _critical(cases: list[tuple[float, float]], vals: np.ndarray, lam: np.ndarray,
              h_bracket: tuple[np.ndarray, np.ndarray, np.ndarray], lam_bracket: tuple[np.ndarray, np.ndarray],
              unstable_above: bool) -> pd.DataFrame:
    """One row per case: the λ_m crossing (interpolated and bisected) and the onset of h."""
    (lo, hi, spacing), (lam_lo, lam_hi) = h_bracket, lam_bracket
    rows = []
    for i, (s, c) in enumerate(cases):
        cl = crossing(vals, lam[i], unstable_above)
        ch = 0.5 * (lo[i] + hi[i])
        rows.append(dict(case=case_label(s, c), stretch=s, c=c, crit_lambda=cl, crit_h=ch, crit_h_lo=lo[i],
                         crit_h_hi=hi[i], spacing=spacing[i],
                         agree=bool(np.isfinite(cl) and np.isfinite(ch) and abs(cl - ch) <= spacing[i]),
                         crit_lambda_bisect=0.5 * (lam_lo[i] + lam_hi[i]), crit_lambda_lo=lam_lo[i],
                         crit_lambda_hi=lam_hi[i]))
    return pd.DataFrame(rows)


def _height_brackets(cfg: _Common, vals: np.ndarray, h: np.ndarray, unstable_above: bool
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Per case (rows of ``h``), the grid interval of the onset of ``h > h_tol``: the first
    grid point from the stable side above the tolerance and its predecessor (nan: none)."""
    n = len(vals)
    order = np.arange(n) if unstable_above else np.arange(n)[::-1]
    lo = np.full(h.shape[0], math.nan)
    hi = np.full(h.shape[0], math.nan)
    for i in range(h.shape[0]):  # per case bookkeeping on a few numbers, not a hot loop
        above = [k for k in order if h[i, k] > cfg.h_tol]
        if above and above[0] != order[0]:
            k = above[0]
            prev = order[list(order).index(k) - 1]
            lo[i], hi[i] = sorted((vals[prev], vals[k]))
    return lo, hi


def _bisect_lambda(cfg: _Common, cases: list[tuple[float, float]], vals: np.ndarray, lam: np.ndarray, make_pattern,
                   unstable_above: bool) -> tuple[np.ndarray, np.ndarray, int]:
    """Brackets ``[n_cases]`` of the λ_m crossing of every case, from the scan's grid bracket
    bisected to ``cfg.lambda_rtol`` (:func:`~torchvertex.stability.bisect_crossing`)."""
    brackets = np.array([grid_bracket(vals, lam[i], unstable_above) for i in range(len(cases))])
    if cfg.lambda_rtol <= 0:
        return brackets[:, 0], brackets[:, 1], 0

    def lam_at(mid: np.ndarray, which: np.ndarray) -> np.ndarray:
        t = Tissue.stack([_sheets(cfg, [cases[i]], 1, cfg.seed) for i in which])
        p = Pattern.stack([make_pattern(float(m), cases[i][1]) for m, i in zip(mid, which)])
        fire = FireConfig(force_tol=cfg.tolerances()[0], max_steps=cfg.max_steps, dt_max=cfg.fire_dt_max)
        flat = flat_equilibrium(t, p, fire, cfg.relax_chunk)
        return leading_eigenvalue(flat, p, cfg.eig_method, "auto", config=StabilityConfig()).lambda_max.cpu().numpy()

    return bisect_crossing(lam_at, brackets[:, 0], brackets[:, 1], unstable_above, cfg.lambda_rtol)


def run_cable(config: CableConfig = CableConfig(), out_dir: str | Path | None = None,
              progress: bool = False) -> BucklingResult:
    """Run the cable-buckling scan (docs/physics.md §6.1); see the module docstring for outputs."""
    def make(T: float, c: float) -> Pattern:
        return cable_pattern(T, c, **config.tensors)

    return _run(config, "cable", config.T_values, make, True, out_dir, progress)


def run_stiffness(config: StiffnessConfig = StiffnessConfig(), out_dir: str | Path | None = None,
                  progress: bool = False) -> BucklingResult:
    """Run the stiffness-buckling scan (docs/physics.md §6.2); see the module docstring for outputs."""
    def make(f: float, c: float) -> Pattern:
        return stiffness_pattern(f, c, config.cable_tension, **config.tensors)

    return _run(config, "stiffness", config.f_values, make, False, out_dir, progress)


# ------------------------------------------------------------------- output
def _write(result: BucklingResult, name: str, column: str, cfg: _Common, out: Path,
           identity: JobIdentity) -> list[Path]:
    from matplotlib.figure import Figure

    out.mkdir(parents=True, exist_ok=True)
    files = [write_parquet(result.results, out / "results.parquet", identity.metadata("results")),
             write_csv(result.tissues, out / f"{name}_tissues.csv"),
             write_parquet(result.critical, out / f"{name}_critical.parquet", identity.metadata("critical")),
             write_csv(result.critical, out / f"{name}_critical.csv")]
    label = {"T": "cable tension T", "f": "stiffness factor f"}[column]
    for quantity, ylabel, fname in (("h", "patch height h", "height"), ("lambda_m", "λ_m of J = −ηH", "lambda")):
        fig = Figure(figsize=(6, 4.2), dpi=110)
        ax = fig.subplots()
        for (case, df), (colour, ls, marker) in zip(result.tissues.groupby("case", sort=False), CASE_STYLES):
            ax.plot(df[column], df[quantity], color=colour, ls=ls, marker=marker, ms=4, label=case)
            crit = result.critical.set_index("case").loc[case]
            x_c = crit["crit_lambda"] if quantity == "lambda_m" else crit["crit_h"]
            if np.isfinite(x_c):
                ax.axvline(x_c, color=colour, ls=ls, lw=0.8, alpha=0.6)
        if quantity == "lambda_m":
            ax.axhline(0.0, color="k", lw=0.8)
        else:
            ax.axhline(cfg.h_tol, color="grey", lw=0.8, ls=(0, (1, 3)), label=f"h_tol = {cfg.h_tol:g}")
        ax.set_xlabel(label)
        ax.set_ylabel(ylabel)
        ax.set_title(f"{name} buckling: {ylabel} vs {column}")
        ax.legend(fontsize=8)
        fig.tight_layout()
        p = out / f"{name}_{fname}.png"
        write_figure(fig, p)
        files.append(p)
    if cfg.render:
        hs = result.tissues["h"].to_numpy()
        b = int(np.argmax(hs))
        row = result.tissues.iloc[b]
        p = out / f"{name}_render.png"
        render_patch(result.buckled, b, p, title=f"{row['case']}, {column} = {row[column]:g}, h = {row['h']:.3f}")
        files.append(p)
    return files


def render_patch(tissue: Tissue, b: int, path: str | Path, title: str = "") -> Path:
    """Draw tissue ``b`` in 3D (cells coloured by type) to a PNG with :mod:`torchvertex.render`.

    The energy is even in z, so a patch that buckled downwards is mirrored to point up
    (the title says so); axes have equal scale.
    """
    from ..render import plot_tissue_3d

    one = tissue.select([b])
    z = one.x[..., 2]
    mirrored = bool((z.sum() < 0).item()) and bool((z.amin() < -z.amax()).item())
    if mirrored:
        x = one.x.clone()
        x[..., 2] = -x[..., 2]
        one = one.replace(x=x)
    ax = plot_tissue_3d(one, 0, color_by="type", edge_color="black", elev=22.0, azim=-60.0,
                        title=title + (" (mirrored in z)" if mirrored else ""))
    fig = ax.figure
    fig.set_size_inches(7, 5.5)
    write_figure(fig, path, dpi=110, bbox_inches="tight")
    return Path(path)


__all__ = ["BucklingResult", "CableConfig", "StiffnessConfig", "cable_pattern", "case_label", "patch_height",
           "render_patch", "run_cable", "run_stiffness", "stiffness_pattern"]
