"""Overdamped dynamics ``dx/dt = η (f + f_ext)`` with a per-tissue adaptive step.

Every tissue of a batch has its own clock ``t``, step ``dt`` and ``status``; one batched
loop advances them all, and tissues that stopped (equilibrated, reached ``t_max``,
failed, pinched) are frozen with ``torch.where`` while the others go on.

Integrators (``DynamicsConfig.integrator``):

* ``"euler"`` — explicit Euler, displacement-limited: ``dt = min(dt_max, max_step /
  max_i |v_i|, stability / λ)`` (and at least ``dt_min``), so no vertex moves more than
  ``max_step`` per step. ``λ = |v_1 − v_0| / |x_1 − x_0|`` is the secant stiffness along
  the last step: explicit Euler (and Heun) are stable for ``dt < 2/λ_max``, and the cap
  keeps the step off that limit, where a stiff mode would otherwise oscillate forever
  without converging. A step after which the topology pass moved or rewired anything leaves
  the estimate as it was (the velocity jumps at a T1, which is no stiffness). With
  ``dt_min == dt_max`` it is fixed-step Euler (no cap). Every step is accepted.
* ``"heun"`` — embedded Heun–Euler pair (orders 2 and 1). The error estimate is the largest
  vertex displacement difference ``max_i |x_heun − x_euler|``; a step is accepted when it is
  below ``atol``, and the controller sets ``dt_next = dt · clip(0.9 (atol/err)^{1/2}, 0.2, 5)``
  within ``[dt_min, dt_max]`` and under the same stability cap, per tissue.

The integrator proposes ``(x1, err)``; :func:`control` decides ``accept[B]`` and
``dt_next[B]``. A topology pass (any callable ``tissue, params -> tissue``) may run
between accepted steps.

Stopping, per tissue: ``EQUILIBRATED`` when the largest free vertex force is below
``force_tol``; ``MAX_TIME`` at ``t >= t_max``; ``FAILED`` on a non-finite state, a cell
area below ``min_area`` (or ``COLLAPSED``, see ``DynamicsConfig.area_outcome``), or a step
that would have to be smaller than ``dt_min`` (euler: the displacement or stability limit
falls below it; heun: a rejected step at ``dt_min``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import pandas as pd
import torch

from .energy import energy_forces_min_area
from .errors import ConfigError
from .field_types import check_field_types
from .geometry import max_height, tissue_geometry
from .params import Params, resolve_params
from .tissue import (
    COLLAPSED,
    EQUILIBRATED,
    FAILED,
    MAX_STEPS,
    MAX_TIME,
    REASON_AREA,
    REASON_DT,
    REASON_NAN,
    RUNNING,
    STALLED,
    STATUS_NAMES,
    Tissue,
)

ParamSource = Callable[[Tissue], Params] | Params
ExternalForce = torch.Tensor | Callable[[Tissue], torch.Tensor] | None
TopologyPass = Callable[[Tissue, Params], Tissue]

INTEGRATORS = ("euler", "heun")
#: What a cell area below ``min_area`` makes of a tissue (``DynamicsConfig.area_outcome``).
AREA_OUTCOMES = ("failed", "collapsed")


@dataclass(frozen=True)
class DynamicsConfig:
    """Settings of :func:`simulate` (times in units of 1/η·energy/length²).

    ``dt0`` is the first step of the heun integrator; ``None`` keeps each tissue's own
    ``dt`` (constructors start at 1e-3), so a run resumed from a saved state continues
    exactly. ``compile`` (``None``: the study decides by the job's size,
    :func:`torchvertex.runner.compile_choice`; :func:`simulate` reads ``None`` as off),
    ``chunk_size`` and ``dynamic_widths`` are passed to
    :func:`~torchvertex.energy_and_forces`; ``compile`` also runs the Euler update and the
    end of each step (stiffness estimate, status checks) compiled, the same statuses as eager
    and positions to rounding, and a :class:`~torchvertex.Pattern`'s topology-dependent
    parameters compiled (the same values); ``dynamic_widths=None`` (default) takes dynamic
    widths in a run with a topology pass (one compiled graph for every loop width, forces
    independent of the batch) and a graph per width otherwise.
    ``area_outcome`` is the status of a tissue in which a cell's area fell below
    ``min_area``: ``"failed"``, or ``"collapsed"`` where a crushed cell is a result of the
    study (a patch crushed by its cable, docs/physics.md §8); the reason is "cell area collapsed"
    either way. The crawl guard is a per-tissue progress budget, on by default: a running
    tissue whose clock advanced by less than ``stall_threshold * progress_window`` over a
    window of ``progress_window`` steps (windows end at the global steps that are multiples
    of it; a run's first window, partial or whole, is not judged: a displacement-limited
    step starts small where the initial forces are large and grows) stops as ``STALLED``,
    so one tissue crawling with tiny steps (a collapsing step, e.g. a negative tension)
    cannot hold the batch to ``max_steps``. The threshold is
    ``min_progress`` (simulated time per step) when set, else ``stall_fraction · dt_max``;
    both ``None`` switch the guard off. The default, a mean step below 1 % of ``dt_max``
    over 50 steps, lies far below the steps of the committed studies' runs (their T1
    storms and pinch-offs included) and far above a collapsing tissue's (about 0.3 % of
    ``dt_max`` for a tension of −200); 50 divides the check and record periods of the
    committed jobs, so a queued job's refill period (:func:`torchvertex.runner.refill_period`)
    is what it was without the guard. The threshold is relative to ``dt_max``, the
    resolution the run asks for: a run whose ``dt_max`` lies far above every step the
    integrator can take sets ``min_progress`` instead.

    Attributes:
        integrator: ``"euler"`` (displacement-limited explicit Euler) or ``"heun"``
            (embedded Heun–Euler with error control); see the module docstring.
        mobility: η of ``dx/dt = η (f + f_ext)`` (sets the time scale).
        dt0: the first step of ``heun``; ``None`` keeps each tissue's ``dt``.
        dt_min: smallest step (time); a step that would have to be smaller fails the
            tissue with reason "step size underflow". ``dt_min == dt_max``: fixed step.
        dt_max: largest step (time).
        max_step: largest displacement of any vertex in one step (length).
        stability: the step is at most ``stability / λ``, λ the secant stiffness of the
            last step (explicit steps are stable below ``2 / λ_max``).
        atol: ``heun``'s error tolerance: the largest vertex displacement difference
            between the two orders (length).
        t_max: simulated time at which a running tissue stops as ``max_time``.
        force_tol: a tissue whose largest free vertex force (energy/length) is below this
            stops as ``equilibrated``.
        min_area: a cell area below this fails the tissue (or collapses it, see
            ``area_outcome``); 0 disables the check.
        area_outcome: ``"failed"`` or ``"collapsed"``, the status of that tissue.
        max_steps: steps of the batch after which the still running tissues stop as
            ``max_steps`` (:func:`simulate` and the runner alike).
        min_progress: simulated time per step below which a tissue stalls (``None``: from
            ``stall_fraction``).
        stall_fraction: without ``min_progress``, a tissue stalls when its mean step over a
            window is below this fraction of ``dt_max`` (``None`` with ``min_progress``
            ``None``: no crawl guard).
        progress_window: steps over which the mean step is measured.
        record_every: steps between rows of the time series.
        check_every: steps between host syncs: the stop test of the loop, the
            ``on_check`` hook (finished tissues written, trajectory frames), the progress bar.
        compile: run the energy, the step's own tensor code and the pattern's
            topology-dependent parameters ``torch.compile``-d (``None``: as the study decides).
        chunk_size: tissues per chunk of the compiled energy (``None``: sized to the cache).
        dynamic_widths: one compiled graph for every loop width (``None``: in runs with a
            topology pass).
    """

    integrator: str = "euler"
    mobility: float = 1.0
    dt0: float | None = None
    dt_min: float = 1e-7
    dt_max: float = 1e-2
    max_step: float = 0.01
    stability: float = 1.0
    atol: float = 1e-4
    t_max: float = 100.0
    force_tol: float = 1e-5
    min_area: float = 1e-3
    area_outcome: str = "failed"
    max_steps: int = 1_000_000
    min_progress: float | None = None
    stall_fraction: float | None = 0.01
    progress_window: int = 50
    record_every: int = 20
    check_every: int = 100
    compile: bool | None = False
    chunk_size: int | None = None
    dynamic_widths: bool | None = None

    def __post_init__(self) -> None:
        check_field_types(self, "dynamics")
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"unknown integrator {self.integrator!r}; choose one of {INTEGRATORS}")
        if self.area_outcome not in AREA_OUTCOMES:
            raise ConfigError(f"unknown dynamics.area_outcome {self.area_outcome!r}; choose one of {AREA_OUTCOMES}")
        if self.dt0 is not None and not self.dt0 > 0:
            raise ConfigError(f"dynamics.dt0 must be positive or None, got {self.dt0}")
        for name in ("mobility", "dt_min", "dt_max", "max_step", "stability", "atol", "t_max", "force_tol"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"dynamics.{name} must be positive, got {getattr(self, name)}")
        if self.dt_min > self.dt_max:
            raise ConfigError(f"dynamics.dt_min ({self.dt_min}) exceeds dt_max ({self.dt_max})")
        if not 0 <= self.min_area < math.inf:
            raise ConfigError(f"dynamics.min_area must be finite and >= 0 (a cell area), got {self.min_area}")
        if self.min_progress is not None and not 0 < self.min_progress < math.inf:
            raise ConfigError(f"dynamics.min_progress must be positive and finite or None, got {self.min_progress}")
        if self.stall_fraction is not None and not 0 < self.stall_fraction < 1:
            raise ConfigError(f"dynamics.stall_fraction must be in (0, 1) or None, got {self.stall_fraction}")
        for name in ("record_every", "check_every", "max_steps", "progress_window"):
            if getattr(self, name) < 1:
                raise ConfigError(f"dynamics.{name} must be >= 1, got {getattr(self, name)}")

    @property
    def stall_threshold(self) -> float | None:
        """Simulated time per step below which a tissue's mean step over a
        ``progress_window`` makes it ``stalled``: ``min_progress``, else
        ``stall_fraction · dt_max``; ``None``: the crawl guard is off."""
        if self.min_progress is not None:
            return self.min_progress
        return None if self.stall_fraction is None else self.stall_fraction * self.dt_max


def _external(ext: ExternalForce, tissue: Tissue) -> torch.Tensor | float:
    if ext is None:
        return 0.0
    return ext(tissue) if callable(ext) else ext


def evaluate(tissue: Tissue, params: Params, cfg: DynamicsConfig, ext: ExternalForce = None,
             x: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Energy ``[B]``, masked force and velocity ``η (f + f_ext)`` ``[B, V, 3]`` at ``x``,
    and the smallest cell area ``[B]`` (a by-product of the same evaluation)."""
    e, f, min_area = energy_forces_min_area(tissue, params, x, compile=cfg.compile, chunk_size=cfg.chunk_size,
                                            dynamic_widths=bool(cfg.dynamic_widths))
    if ext is not None:
        f = f + _external(ext, tissue)
    f = f.mul_(_free_factor(tissue))  # f is this evaluation's own tensor: masked in place
    return e, f, f if cfg.mobility == 1.0 else cfg.mobility * f, min_area


_FREE: dict[str, tuple] = {}


def _free_factor(tissue: Tissue) -> torch.Tensor:
    """``tissue.free`` ``[B, V, 3]`` as 0/1 in the tissue's dtype (a product with the bool mask
    converts it at every call, several times the time on CPU, ``benchmarks/bench_reductions.py``;
    the same bits), kept for the last mask seen."""
    free = tissue.free
    hit = _FREE.get("last")
    if hit is not None and hit[0] is free and hit[1] == free._version and hit[2].dtype == tissue.dtype:
        return hit[2]
    factor = free.to(tissue.dtype)
    _FREE["last"] = (free, free._version, factor)
    return factor


def velocity(tissue: Tissue, params: Params, cfg: DynamicsConfig, ext: ExternalForce = None,
             x: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Energy ``[B]``, masked force ``[B, V, 3]`` and velocity ``η (f + f_ext)`` at ``x``."""
    return evaluate(tissue, params, cfg, ext, x)[:3]


def _vmax(v: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(v, dim=-1).amax(-1)


def control(err: torch.Tensor, dt: torch.Tensor, cfg: DynamicsConfig) -> tuple[torch.Tensor, torch.Tensor]:
    """Heun controller: ``accept[B]`` and ``dt_next[B]`` from the error ``[B]`` (in units of atol)."""
    accept = err <= 1.0
    factor = (0.9 * err.clamp_min(1e-10).rsqrt()).clamp(0.2, 5.0)
    return accept, (dt * factor).clamp(cfg.dt_min, cfg.dt_max)


def stiffness_estimate(x0: torch.Tensor, v0: torch.Tensor, x1: torch.Tensor, v1: torch.Tensor) -> torch.Tensor:
    """``[B]`` secant stiffness ``|v1 − v0| / |x1 − x0|`` (0 where the tissue did not move)."""
    dx = torch.linalg.vector_norm((x1 - x0).flatten(1), dim=1)
    dv = torch.linalg.vector_norm((v1 - v0).flatten(1), dim=1)
    return torch.where(dx > 0, dv / dx.clamp_min(1e-300), torch.zeros_like(dx))


def _cap(dt: torch.Tensor, stiffness: torch.Tensor | None, dt_max: float, stability: float) -> torch.Tensor:
    """``[B]`` the stability cap ``min(dt_max, stability / stiffness)`` on the step."""
    if stiffness is None:
        return torch.full_like(dt, dt_max)
    return (stability / stiffness.clamp_min(1e-300)).clamp_max(dt_max)


def euler_update(x: torch.Tensor, t: torch.Tensor, dt: torch.Tensor, status: torch.Tensor, reason: torch.Tensor,
                 v: torch.Tensor, stiffness: torch.Tensor | None, dt_min: float, dt_max: float, max_step: float,
                 stability: float) -> tuple[torch.Tensor, ...]:
    """One displacement-limited Euler step of the running tissues, on tensors alone (the
    body of :func:`step`, compiled by :func:`simulate` with ``compile``).

    ``x, v [B, V, 3]``; ``t, dt, status, reason, stiffness [B]``. Returns the new ``x, t,
    dt, status, reason`` and ``accept [B]`` (the tissues that moved).
    """
    run = status == RUNNING
    wanted = torch.minimum(max_step / _vmax(v).clamp_min(1e-300), _cap(dt, stiffness, dt_max, stability))
    step_dt = wanted.clamp(dt_min, dt_max)
    if dt_min < dt_max:  # adaptive: a step forced below dt_min would be unsafe
        stuck = run & (wanted < dt_min)
        status, reason = torch.where(stuck, FAILED, status), torch.where(stuck, REASON_DT, reason)
        run = run & ~stuck
    x = torch.where(run.view(-1, 1, 1), x + step_dt.view(-1, 1, 1) * v, x)
    return x, torch.where(run, t + step_dt, t), torch.where(run, step_dt, dt), status, reason, run


def step(tissue: Tissue, source: ParamSource, cfg: DynamicsConfig, ext: ExternalForce = None,
         state: tuple[Params, torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
         stiffness: torch.Tensor | None = None) -> tuple[Tissue, torch.Tensor, Params]:
    """Advance every running tissue by one (proposed) step.

    Args:
        state: ``(params, energy, force, velocity)`` at the current positions, if known.
        stiffness: ``[B]`` secant stiffness of the last step (see :func:`stiffness_estimate`)
            for the stability cap ``dt <= cfg.stability / stiffness``.
    Returns the new tissue, ``accept[B]`` and the parameters the step used.
    """
    if state is None:
        params = resolve_params(source, tissue, cfg.compile)
        e0, f0, v0 = velocity(tissue, params, cfg, ext)
    else:
        params, e0, f0, v0 = state
    if cfg.integrator == "euler":
        x, t, dt, status, reason, accept = euler_update(tissue.x, tissue.t, tissue.dt, tissue.status, tissue.reason,
                                                        v0, stiffness, cfg.dt_min, cfg.dt_max, cfg.max_step,
                                                        cfg.stability)
        return tissue.replace(x=x, t=t, dt=dt, status=status, reason=reason), accept, params
    run = tissue.status == RUNNING
    cap = _cap(tissue.dt, stiffness, cfg.dt_max, cfg.stability)
    dt = torch.minimum(tissue.dt, cap).clamp(cfg.dt_min, cfg.dt_max)
    xe = tissue.x + dt.view(-1, 1, 1) * v0
    ahead = tissue.replace(x=xe, t=tissue.t + dt)
    _, _, v1 = velocity(ahead, resolve_params(source, ahead), cfg, ext)
    x1 = tissue.x + (0.5 * dt).view(-1, 1, 1) * (v0 + v1)
    err = _vmax(x1 - xe) / cfg.atol
    err = torch.where(torch.isfinite(err), err, torch.full_like(err, math.inf))
    accept, dt_next = control(err, dt, cfg)
    stuck = ~accept & (dt <= cfg.dt_min * (1 + 1e-12)) & run
    status = torch.where(stuck, FAILED, tissue.status)
    tissue = tissue.replace(status=status, reason=torch.where(stuck, REASON_DT, tissue.reason))
    accept = accept & run
    x = torch.where(accept.view(-1, 1, 1), x1, tissue.x)
    t = torch.where(accept, tissue.t + dt, tissue.t)
    new = tissue.replace(x=x, t=t, dt=torch.where(run, dt_next, tissue.dt))
    return new, accept, params


def check_status(tissue: Tissue, energy: torch.Tensor, force: torch.Tensor, cfg: DynamicsConfig,
                 min_area: torch.Tensor | None = None, quiet_after: torch.Tensor | None = None) -> Tissue:
    """Mark running tissues that equilibrated, ran out of time or failed (all tensor ops).

    Args:
        min_area: ``[B]`` smallest cell area (computed here when not given).
        quiet_after: ``[B]`` time after which the parameters stop changing (ramps); a
            tissue is not declared equilibrated before it.
    """
    if min_area is None:
        min_area = tissue_geometry(tissue).area.amin(1)
    status, reason = status_update(tissue.status, tissue.reason, tissue.x, tissue.t, energy, force, min_area,
                                   quiet_after, cfg.min_area, cfg.force_tol, cfg.t_max,
                                   FAILED if cfg.area_outcome == "failed" else COLLAPSED)
    return tissue.replace(status=status, reason=reason)


def status_update(status: torch.Tensor, reason: torch.Tensor, x: torch.Tensor, t: torch.Tensor, energy: torch.Tensor,
                  force: torch.Tensor, min_area: torch.Tensor, quiet_after: torch.Tensor | None, area_tol: float,
                  force_tol: float, t_max: float, crushed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`check_status` on tensors alone: the new ``status, reason [B]`` from the
    positions and force ``[B, V, 3]``, clocks, energy and smallest area ``[B]``; ``crushed``
    is the status of a tissue with a cell below ``area_tol``."""
    run = status == RUNNING
    fmax = _vmax(force)
    finite = torch.isfinite(x).flatten(1).all(1) & torch.isfinite(energy) & torch.isfinite(fmax)
    fail_nan, fail_area = run & ~finite, run & finite & (min_area < area_tol)
    status = torch.where(fail_nan, FAILED, torch.where(fail_area, crushed, status))
    reason = torch.where(fail_nan, REASON_NAN, torch.where(fail_area, REASON_AREA, reason))
    still = fmax < force_tol
    if quiet_after is not None:
        still = still & (t >= quiet_after)
    status = torch.where((status == RUNNING) & still, EQUILIBRATED, status)
    return torch.where((status == RUNNING) & (t >= t_max * (1 - 1e-12)), MAX_TIME, status), reason


@dataclass
class SimResult:
    """Outcome of :func:`simulate`: the final batch, its time series and timings."""

    tissue: Tissue
    timeseries: pd.DataFrame
    steps: int
    wall_time: float
    extra: dict = field(default_factory=dict)

    @property
    def outcomes(self) -> list[str]:
        """Status name of each tissue."""
        return [STATUS_NAMES[int(s)] for s in self.tissue.status.cpu()]


@dataclass(frozen=True)
class RunState:
    """Everything the loop of :func:`integrate` carries from one step to the next.

    The tissue and, beside it, the step controller's state (diffrax's ``controller_state``):
    a run continued from a ``RunState`` (compacted with :meth:`select`, or read back from a
    trajectory frame) takes exactly the steps the uninterrupted run takes.

    Attributes:
        tissue: the batch.
        stiffness: ``[B]`` secant stiffness of the last smooth step (the euler/heun
            stability cap, :func:`stiffness_estimate`); NaN before the first step.
        t_mark: ``[B]`` each tissue's clock at the start of the current progress window
            (``-inf`` in a run's first window, which the crawl guard does not judge).
        stop_step: ``[B]`` int64 last step each tissue was running at (its stop step).
        step: steps taken by the batch (a global counter: the record, check and progress
            windows and the topology pass's call count follow it).
        cache: the evaluation ``(params, energy, force, velocity)`` at ``tissue``, kept by
            :func:`integrate` so that the next call need not repeat it (not saved; any
            new tissue drops it).
    """

    tissue: Tissue
    stiffness: torch.Tensor
    t_mark: torch.Tensor
    stop_step: torch.Tensor
    step: int = 0
    cache: tuple | None = field(default=None, repr=False, compare=False)

    @staticmethod
    def start(tissue: Tissue, cfg: DynamicsConfig = DynamicsConfig()) -> RunState:
        """The state before the first step (``cfg.dt0``, when set, replaces running tissues' ``dt``)."""
        if cfg.dt0 is not None:
            dt = torch.full_like(tissue.dt, cfg.dt0).where(tissue.status == RUNNING, tissue.dt)
            tissue = tissue.replace(dt=dt)
        return RunState(tissue, torch.full_like(tissue.t, math.nan), torch.full_like(tissue.t, -math.inf),
                        torch.zeros_like(tissue.status))

    @property
    def controller(self) -> dict[str, torch.Tensor]:
        """The controller state as named ``[B]`` tensors (what a trajectory frame stores)."""
        return {"stiffness": self.stiffness, "t_mark": self.t_mark, "stop_step": self.stop_step}

    @staticmethod
    def restore(tissue: Tissue, step: int, controller: dict[str, torch.Tensor] | None = None) -> RunState:
        """The state of a frame: ``tissue`` at ``step`` with the saved ``controller`` tensors
        (:attr:`controller`; None or NaN entries: unknown, as at the start of a run)."""
        if controller is None:
            return dataclasses.replace(RunState.start(tissue), step=int(step))
        t_mark = controller["t_mark"].to(tissue.t)
        t_mark = torch.where(torch.isnan(t_mark), -math.inf, t_mark)
        stiffness = controller["stiffness"].to(tissue.t)
        return RunState(tissue, stiffness, t_mark, controller["stop_step"].to(tissue.status).clamp_min(0), int(step))

    def select(self, index: torch.Tensor | Sequence[int]) -> RunState:
        """The sub-batch ``index`` (compaction): the controller state goes along."""
        idx = torch.as_tensor(index, dtype=torch.long, device=self.stiffness.device)
        return RunState(self.tissue.select(idx), self.stiffness[idx], self.t_mark[idx], self.stop_step[idx], self.step)

    def replace(self, **changes: object) -> RunState:
        """A copy with some fields replaced (``dataclasses.replace``; a new tissue drops the cache)."""
        if "tissue" in changes:
            changes.setdefault("cache", None)
        return dataclasses.replace(self, **changes)


def _sync_pass(topology: TopologyPass | None, step: int) -> None:
    """Set a topology pass's call counter to the run's step (passes that keep one)."""
    sync = getattr(topology, "sync", None)
    if sync is not None:
        sync(step)


def integrate(state: RunState, source: ParamSource, cfg: DynamicsConfig = DynamicsConfig(),
              ext: ExternalForce = None, topology: TopologyPass | None = None, until: int | None = None,
              records: list[torch.Tensor] | None = None) -> RunState:
    """Advance ``state`` step by step up to the global step ``until`` (default ``cfg.max_steps``).

    No host sync: the caller checks, between calls, whether any tissue is still running.
    Every ``cfg.record_every`` steps a ``[B, 9]`` time-series row per tissue (see
    :func:`record_row`) is appended to ``records`` when given. Returns the new state.
    """
    return _advance(state, source, cfg, ext, topology, until, records)[0]


def _advance(state: RunState, source: ParamSource, cfg: DynamicsConfig, ext: ExternalForce,
             topology: TopologyPass | None, until: int | None, records: list[torch.Tensor] | None
             ) -> tuple[RunState, torch.Tensor, torch.Tensor]:
    """:func:`integrate`, also returning the energy ``[B]`` and force ``[B, V, 3]`` at the end."""
    tissue, stiffness, t_mark, stop_step = state.tissue, state.stiffness, state.t_mark, state.stop_step
    quiet = getattr(source, "quiet_after", None)
    if cfg.dynamic_widths is None:
        cfg = dataclasses.replace(cfg, dynamic_widths=topology is not None)
    if state.cache is not None and state.cache[0] is source:
        params, e, f, v = state.cache[1:]
    else:
        params = resolve_params(source, tissue, cfg.compile)
        e, f, v, amin = evaluate(tissue, params, cfg, ext)
        tissue = check_status(tissue, e, f, cfg, amin, quiet)
    _sync_pass(topology, state.step)
    fused = cfg.compile and cfg.integrator == "euler"
    limits = (cfg.min_area, cfg.force_tol, cfg.t_max, FAILED if cfg.area_outcome == "failed" else COLLAPSED)
    stall = cfg.stall_threshold
    n = state.step
    for n in range(state.step + 1, min(cfg.max_steps if until is None else until, cfg.max_steps) + 1):
        before = tissue.status == RUNNING
        x_old, v_old = tissue.x, v
        if fused:
            x, t, dt, status, reason, accept = _fused(_euler_step, tissue.x, tissue.t, tissue.dt, tissue.status,
                                                      tissue.reason, v, stiffness, cfg.dt_min, cfg.dt_max,
                                                      cfg.max_step, cfg.stability)
            tissue = tissue.replace(x=x, t=t, dt=dt, status=status, reason=reason)
        else:
            tissue, accept, params = step(tissue, source, cfg, ext, state=(params, e, f, v),
                                          stiffness=torch.nan_to_num(stiffness, nan=0.0))
        stepped = tissue
        if topology is not None:
            tissue = topology(tissue, params)
        params = resolve_params(source, tissue, cfg.compile)
        e, f, v, amin = evaluate(tissue, params, cfg, ext)
        if fused:  # the topology-change test fused into the settle code
            stiffness, status, reason = _fused(_settle, x_old, v_old, tissue.x, v, accept, stiffness, tissue.status,
                                               tissue.reason, tissue.t, e, f, amin, quiet, stepped.x, stepped.next,
                                               tissue.next, *limits)
            tissue = tissue.replace(status=status, reason=reason)
        else:
            smooth = accept if stepped is tissue else accept & ~_topology_changed(stepped, tissue)
            lam = stiffness_estimate(x_old, v_old, tissue.x, v)
            stiffness = torch.where(smooth | torch.isnan(stiffness), lam, stiffness)
            tissue = check_status(tissue, e, f, cfg, amin, quiet)
        if stall is not None and n % cfg.progress_window == 0:
            tissue, t_mark = _check_progress(tissue, t_mark, cfg)
        stop_step = torch.where(before, n, stop_step)
        if records is not None and n % cfg.record_every == 0:
            records.append(record_row(tissue, e, f, before, stop_step))
    return RunState(tissue, stiffness, t_mark, stop_step, n, (source, params, e, f, v)), e, f


def simulate(
    tissue: Tissue,
    source: ParamSource,
    cfg: DynamicsConfig = DynamicsConfig(),
    ext: ExternalForce = None,
    topology: TopologyPass | None = None,
    on_check: Callable[[Tissue, int], None] | None = None,
    progress: bool = False,
    state: RunState | None = None,
) -> SimResult:
    """Run the batch until every tissue stopped (or ``cfg.max_steps``, after which the
    tissues still running stop as ``max_steps``, as in :func:`torchvertex.runner.run_ensemble`).

    Args:
        tissue: the batch; its ``t`` is the start time and ``status`` must be running to move.
        source: :class:`Params`, a :class:`~torchvertex.Pattern`, or a callable giving Params.
        cfg: integrator, tolerances, limits and recording interval.
        ext: external forces ``[B, V, 3]`` or a callable of the tissue.
        topology: a pass applied after every step (e.g. T1 transitions).
        on_check: called every ``cfg.check_every`` steps (the only host syncs of the loop)
            with the current tissue and step, e.g. to write finished tissues to disk (hooks
            with a true ``takes_controller`` attribute also get ``controller=``, see
            :attr:`RunState.controller`).
        progress: show a tqdm progress bar of finished tissues.
        state: continue this :class:`RunState` (e.g. read from a trajectory frame) instead
            of starting ``tissue`` afresh (``tissue`` is then ignored).
    Returns:
        :class:`SimResult`; ``timeseries`` has one row per tissue and record with columns
        ``tissue, step, t, dt, energy, force_norm, height, n_t1, n_t2, n_div, n_apoptosis,
        n_cells``; ``extra["state"]``
        is the final :class:`RunState`.
    """
    t_start = time.perf_counter()
    run = RunState.start(tissue, cfg) if state is None else state
    records: list[torch.Tensor] = []
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=run.tissue.batch_size, desc="tissues", unit="tissue", leave=False)
    while True:
        until = (run.step // cfg.check_every + 1) * cfg.check_every
        run, e, f = _advance(run, source, cfg, ext, topology, until, records)
        if run.step >= cfg.max_steps:  # the runner's word for a run whose step budget ran out
            spent = run.tissue.status == RUNNING
            run = run.replace(tissue=run.tissue.replace(status=torch.where(spent, MAX_STEPS, run.tissue.status)))
        at_check = run.step % cfg.check_every == 0
        if at_check and on_check is not None:
            _call_hook(on_check, run)
        n_done = int((run.tissue.status != RUNNING).sum())
        if bar is not None:
            bar.n = n_done
            bar.set_postfix(t=f"{float(run.tissue.t.max()):.3g}", t1=int(run.tissue.n_t1.sum()))
            bar.refresh()
        if n_done == run.tissue.batch_size or run.step >= cfg.max_steps or not at_check:
            break
    done = torch.ones_like(run.tissue.status, dtype=torch.bool)
    records.append(record_row(run.tissue, e, f, done, run.stop_step))
    if bar is not None:
        bar.close()
    if on_check is not None:
        _call_hook(on_check, run)
    return SimResult(tissue=run.tissue, timeseries=timeseries_table(records), steps=run.step,
                     wall_time=time.perf_counter() - t_start, extra={"state": run})


def _call_hook(hook: Callable[..., None], run: RunState) -> None:
    """``hook(tissue, step)``; hooks with a true ``takes_controller`` attribute (a
    :class:`~torchvertex.trajectory.TrajectoryWriter`) also get ``controller=`` the
    controller state, so their frames resume exactly."""
    if getattr(hook, "takes_controller", False):
        hook(run.tissue, run.step, controller=run.controller)
    else:
        hook(run.tissue, run.step)


def _check_progress(tissue: Tissue, t_mark: torch.Tensor, cfg: DynamicsConfig) -> tuple[Tissue, torch.Tensor]:
    """Mark ``STALLED`` the running tissues whose clock advanced less than
    ``cfg.stall_threshold * cfg.progress_window`` since ``t_mark`` ``[B]`` (the clocks one window
    ago); returns the tissue and the new marks (tensor ops only)."""
    slow = (tissue.status == RUNNING) & (tissue.t - t_mark < cfg.stall_threshold * cfg.progress_window)
    return tissue.replace(status=torch.where(slow, STALLED, tissue.status)), tissue.t


def _euler_step(x: torch.Tensor, t: torch.Tensor, dt: torch.Tensor, status: torch.Tensor, reason: torch.Tensor,
                v: torch.Tensor, stiffness: torch.Tensor, *limits: float) -> tuple[torch.Tensor, ...]:
    """:func:`euler_update` under the stiffness estimate of :func:`_advance` (``nan``: none yet)."""
    return euler_update(x, t, dt, status, reason, v, torch.nan_to_num(stiffness, nan=0.0), *limits)


def _settle(x_old: torch.Tensor, v_old: torch.Tensor, x: torch.Tensor, v: torch.Tensor, accept: torch.Tensor,
            stiffness: torch.Tensor, status: torch.Tensor, reason: torch.Tensor, t: torch.Tensor,
            energy: torch.Tensor, force: torch.Tensor, min_area: torch.Tensor, quiet_after: torch.Tensor | None,
            x_stepped: torch.Tensor, next_stepped: torch.Tensor, next_now: torch.Tensor,
            *limits: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The end of a step of :func:`_advance`: the new stiffness estimate (kept where the
    step was not ``accept``-ed or the topology pass changed something: ``x`` against the
    stepped positions ``x_stepped``, ``next_now`` against ``next_stepped``, as
    :func:`_topology_changed`) and :func:`status_update`. Returns ``stiffness, status,
    reason [B]``."""
    smooth = accept & ~_rewired(x_stepped, next_stepped, x, next_now)
    lam = stiffness_estimate(x_old, v_old, x, v)
    stiffness = torch.where(smooth | torch.isnan(stiffness), lam, stiffness)
    return stiffness, *status_update(status, reason, x, t, energy, force, min_area, quiet_after, *limits)


#: The step's own tensor code compiled (``DynamicsConfig.compile``): ``function -> compiled``.
_FUSED: dict[Callable, Callable] = {}


def _fused(fn: Callable, *args: object) -> tuple[torch.Tensor, ...]:
    """``fn(*args)`` through ``torch.compile``, the batch dimension of every tensor argument
    marked dynamic (a compacted batch reuses the compiled code). Many small ops on ``[B]``
    and ``[B, V, 3]`` fused into a few loops: same results to rounding (the norms)."""
    if fn not in _FUSED:
        _FUSED[fn] = torch.compile(fn, dynamic=None)
    for a in args:
        if isinstance(a, torch.Tensor) and a.dim():
            torch._dynamo.maybe_mark_dynamic(a, 0)
    return _FUSED[fn](*args)


def _topology_changed(before: Tissue, after: Tissue) -> torch.Tensor:
    """``[B]`` whether a topology pass moved a vertex or rewired a half-edge of each tissue
    (a T1, a rejected stochastic attempt, a merge)."""
    if after.x is before.x and after.next is before.next:
        return torch.zeros_like(after.status, dtype=torch.bool)
    return _rewired(before.x, before.next, after.x, after.next)


def _rewired(x_before: torch.Tensor, next_before: torch.Tensor, x: torch.Tensor, next_now: torch.Tensor
             ) -> torch.Tensor:
    """``[B]`` whether ``x [B, V, 3]`` or ``next_now [B, H]`` differ from the ``*_before`` ones."""
    return (x != x_before).flatten(1).any(1) | (next_now != next_before).any(1)


def record_row(tissue: Tissue, e: torch.Tensor, f: torch.Tensor, active: torch.Tensor, step: torch.Tensor
            ) -> torch.Tensor:
    """``[B, 12]`` one time-series row per tissue (:data:`RECORD_COLUMNS`, then a column that
    flags rows to keep)."""
    fnorm = torch.linalg.vector_norm(f.flatten(1), dim=1)
    cols = [step, tissue.t, tissue.dt, e, fnorm, max_height(tissue), tissue.n_t1, tissue.n_t2, tissue.n_div,
            tissue.n_apoptosis, tissue.cell_alive.sum(1), active]
    return torch.stack([c.detach().to(torch.float64) for c in cols], 1)


#: Columns of :func:`timeseries_table` after ``tissue``: the counters of divisions
#: (``n_div``), of apoptotic cells removed (``n_apoptosis``) and the live cells (``n_cells``)
#: follow the original ones.
RECORD_COLUMNS = ("step", "t", "dt", "energy", "force_norm", "height", "n_t1", "n_t2", "n_div", "n_apoptosis",
                  "n_cells")


def timeseries_table(records: list[torch.Tensor]) -> pd.DataFrame:
    """Time-series table ``tissue`` and :data:`RECORD_COLUMNS` from :func:`record_row` rows
    ``[R] x [B, 12]`` (only flagged rows, one per tissue and step)."""
    cols = list(RECORD_COLUMNS)
    if not records:
        return pd.DataFrame(columns=["tissue", *cols])
    data = torch.stack(records).cpu()  # [R, B, 12]
    n_rec, batch, width = data.shape
    df = pd.DataFrame(data[..., :width - 1].reshape(-1, width - 1).numpy(), columns=cols)
    df.insert(0, "tissue", torch.arange(batch).repeat(n_rec).numpy())
    df = df[data[..., width - 1].reshape(-1).numpy() > 0]
    counts = {c: int for c in ("step", "n_t1", "n_t2", "n_div", "n_apoptosis", "n_cells")}
    df = df.astype(counts).drop_duplicates(subset=["tissue", "step"], keep="first")
    return df.sort_values(["tissue", "step"]).reset_index(drop=True)


# ------------------------------------------------------------------- relaxer
@dataclass(frozen=True)
class FireConfig:
    """Settings of the batched FIRE minimiser (Bitzek et al. 2006) of :func:`relax`.

    Attributes:
        dt0: first step (time). dt_max: largest step.
        n_min: steps with a positive power before the step grows and the mixing shrinks.
        f_inc, f_dec: factors by which the step grows (positive power) or shrinks (uphill).
        alpha0: initial velocity mixing; f_alpha: its factor after ``n_min`` good steps.
        max_step: largest displacement of any vertex in one step (length).
        force_tol: a tissue whose largest free vertex force is below this stops as
            ``equilibrated`` (energy/length).
        max_steps: steps after which the still running tissues stop as ``max_steps``.
        check_every: steps between convergence checks, where the batch is compacted to the
            tissues still running.
    """

    dt0: float = 0.01
    dt_max: float = 0.1
    n_min: int = 5
    f_inc: float = 1.1
    f_dec: float = 0.5
    alpha0: float = 0.1
    f_alpha: float = 0.99
    max_step: float = 0.05
    force_tol: float = 1e-8
    max_steps: int = 100_000
    check_every: int = 100


def relax(tissue: Tissue, source: ParamSource, cfg: FireConfig = FireConfig(), ext: ExternalForce = None) -> Tissue:
    """Minimise the energy of every tissue with batched FIRE (constant parameters).

    Each tissue has its own FIRE step, mixing factor and counter (Bitzek et al. 2006), and
    no vertex moves more than ``cfg.max_step`` per step. A tissue stops, with status
    ``EQUILIBRATED``, when its largest free vertex force is below ``cfg.force_tol``.
    Every ``cfg.check_every`` steps the batch is compacted to the tissues still running,
    so converged ones cost nothing (near a buckling transition a few tissues need ten
    times more steps than the rest); the FIRE state is kept across compactions.

    Tissues that are not running on entry are left as they are (reset their ``status``
    to relax them again); the others end ``EQUILIBRATED``, ``FAILED`` with reason
    "non-finite state" (their positions or forces became NaN or infinite, checked every
    ``cfg.check_every`` steps; the others go on unaffected) or, after ``cfg.max_steps``,
    ``MAX_STEPS`` (as :func:`simulate` marks a run whose step budget ran out). Returns the
    relaxed batch.
    """
    dyn = DynamicsConfig()
    params = resolve_params(source, tissue)
    B = tissue.batch_size
    x_out, status, reason = tissue.x.clone(), tissue.status.clone(), tissue.reason.clone()
    idx = torch.nonzero(status == RUNNING).flatten()
    if not idx.numel():
        return tissue
    sub, p = tissue.select(idx), params.select(idx, B)
    ext_sub = ext[idx] if isinstance(ext, torch.Tensor) else ext
    x = sub.x.clone()
    vel = torch.zeros_like(x)
    n = idx.numel()
    dt = torch.full((n,), cfg.dt0, dtype=x.dtype, device=x.device)
    alpha = torch.full_like(dt, cfg.alpha0)
    n_pos = torch.zeros(n, dtype=torch.int64, device=x.device)
    shape = (-1, 1, 1)
    for step_no in range(1, cfg.max_steps + 1):
        _, f, _ = velocity(sub.replace(x=x), p, dyn, ext_sub)
        if step_no % cfg.check_every == 0 or step_no == cfg.max_steps:
            fmax = _vmax(f)
            finite = torch.isfinite(fmax) & torch.isfinite(x).flatten(1).all(1)
            done = (fmax < cfg.force_tol) | ~finite
            if bool(done.any()):
                x_out[idx] = x
                status[idx[done & finite]] = EQUILIBRATED
                status[idx[~finite]] = FAILED
                reason[idx[~finite]] = REASON_NAN
                keep = ~done
                idx = idx[keep]
                if not idx.numel():
                    break
                sub, p = sub.select(torch.nonzero(keep).flatten()), p.select(keep, keep.numel())
                ext_sub = ext_sub[keep] if isinstance(ext_sub, torch.Tensor) else ext_sub
                x, vel, f = x[keep], vel[keep], f[keep]
                dt, alpha, n_pos = dt[keep], alpha[keep], n_pos[keep]
        power = (f * vel).flatten(1).sum(1)
        vnorm = torch.linalg.vector_norm(vel.flatten(1), dim=1)
        fnorm = torch.linalg.vector_norm(f.flatten(1), dim=1).clamp_min(1e-300)
        vel = (1 - alpha).view(shape) * vel + (alpha * vnorm / fnorm).view(shape) * f
        up = power > 0
        n_pos = torch.where(up, n_pos + 1, 0)
        grow = up & (n_pos > cfg.n_min)
        dt = torch.where(grow, (dt * cfg.f_inc).clamp_max(cfg.dt_max), torch.where(up, dt, dt * cfg.f_dec))
        alpha = torch.where(grow, alpha * cfg.f_alpha, torch.where(up, alpha, cfg.alpha0))
        vel = torch.where(up.view(shape), vel, 0.0) + dt.view(shape) * f
        dx = dt.view(shape) * vel
        scale = (cfg.max_step / _vmax(dx).clamp_min(1e-300)).clamp_max(1.0)
        x = x + scale.view(shape) * dx
    if idx.numel():
        x_out[idx] = x
        status[idx] = MAX_STEPS
    return tissue.replace(x=x_out, status=status, reason=reason)
