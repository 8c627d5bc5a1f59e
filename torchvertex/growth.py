"""Living tissues: growth, cycle clocks, division triggers and apoptosis (docs/physics.md,
"Growth, division and apoptosis").

A :class:`GrowthConfig` (typed, checked) says how cells grow, when they divide and when
they die; :meth:`LifeCycle.build` turns it into per-type tables for a :class:`Pattern`'s
types. The life cycle then acts in two places:

* as a **parameter modifier** of the pattern, the way ramps are (:meth:`Pattern.with_life`,
  :meth:`LifeCycle.modify`): each cell's preferred area is
  ``A0 = A0_type · s · G(t − t_birth)`` with ``s`` its factor at birth
  (``Tissue.cell_growth``) and ``G(τ) = exp(g τ)`` (``growth_law="exponential"``) or
  ``1 + g τ`` (``"linear"``), ``g`` its type's rate; an apoptotic cell's ``A0`` falls
  linearly to 0 over ``apoptosis_time`` from its value at the onset, while its perimeter
  stiffness ``b`` rises to ``apoptosis_contractility · b``;
* in the **topology pass** (:class:`~torchvertex.topology.T1Pass` ``(life=...)``, after the
  T1s and T2s of the same call): the cells that are due divide (:meth:`LifeCycle.due`,
  :func:`~torchvertex.topology.division.divide`), their daughters start from half the
  mother's current ``A0`` and draw new clocks (:meth:`LifeCycle.born`).

The per-cell living state (``cell_birth``, ``cell_growth``, ``cell_division``,
``cell_apoptosis``) and the counters ``n_div``, ``n_apoptosis`` are fields of
:class:`~torchvertex.Tissue`: they follow every compaction, trajectory frame and resume
as the positions do, with no companion object to keep in step.

Triggers (``trigger``): ``"clock"``, a cycle duration drawn at birth from
``cycle_distribution`` (``"gamma"`` with an integer shape, ``"lognormal"``, ``"exponential"``
or ``"fixed"``, mean ``cycle_mean`` per type); ``"rate"``, a Poisson process of rate
``division_rate`` per type (an exponential waiting time drawn at birth: the same process,
memoryless); ``"area"``, a cell divides once its area reaches ``division_area`` of its type.
Apoptosis starts at an exponential waiting time of rate ``apoptosis_rate`` per type, or
where :func:`start_apoptosis` sets it. Every draw comes from the tissue's counter-based
stream (:mod:`torchvertex.rng`), so a tissue's run does not depend on its batch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import torch

from . import rng
from .errors import ConfigError
from .geometry import geometry
from .halfedge import compact, gather_at, scatter_at
from .tissue import RUNNING, Tissue

TRIGGERS = ("none", "clock", "rate", "area")
DISTRIBUTIONS = ("gamma", "lognormal", "exponential", "fixed")
GROWTH_LAWS = ("exponential", "linear")
DIRECTIONS = ("long", "short", "random", "axis")
#: Largest integer shape of the gamma (Erlang) cycle: one uniform draw per unit of shape.
MAX_GAMMA_SHAPE = 32


def _check_table(cfg: GrowthConfig, name: str, positive: bool) -> None:
    values = getattr(cfg, name)
    if not isinstance(values, Mapping):
        raise ConfigError(f"growth.{name} must map cell types to numbers, got {values!r}")
    for key, v in values.items():
        ok = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and (v > 0 if positive
                                                                                            else v >= 0)
        if not (isinstance(key, str) and ok):
            raise ConfigError(f"growth.{name}[{key!r}] = {v!r}; it must be a finite number "
                              f"{'> 0' if positive else '>= 0'} for a cell type name")


@dataclass(frozen=True)
class GrowthConfig:
    """How cells grow, divide and die (module docstring; times in the model's time unit).

    Attributes:
        growth_rate: ``{type: g}`` growth rate of ``A0`` per type (1/time; others 0).
        growth_law: ``"exponential"`` (``A0 = A0_birth e^{g τ}``) or ``"linear"``
            (``A0 = A0_birth (1 + g τ)``), ``τ`` the cell's age.
        trigger: ``"none"``, ``"clock"``, ``"rate"`` or ``"area"``.
        cycle_mean: ``{type: mean}`` mean cycle duration (``"clock"``; types not named never divide).
        cycle_distribution: ``"gamma"``, ``"lognormal"``, ``"exponential"`` or ``"fixed"``.
        cycle_shape: the gamma's shape ``k`` (an integer ``1..MAX_GAMMA_SHAPE``: coefficient
            of variation ``1/√k``), or the lognormal's standard deviation of ``log`` duration.
        division_rate: ``{type: rate}`` divisions per cell and unit time (``"rate"``).
        division_area: ``{type: area}`` area at which a cell divides (``"area"``).
        direction: ``"long"`` (Hertwig: the cut crosses the long axis), ``"short"``,
            ``"random"`` (uniform in the cell's plane) or ``"axis"`` (along ``axis``).
        axis: the fixed direction of ``"axis"`` (3 numbers, not all 0).
        min_fraction: the new vertices stay this fraction of a crossed edge from its ends.
        min_sides: a division that would leave a daughter with fewer sides waits (4 by
            default: a triangle cut off a cell on the sheet's edge cannot be extruded, T2
            leaves the outside alone, and is crushed there).
        retry_time: a clock-due division refused by the mesh (a loop full, too few sides,
            no clean cut; not one deferred by a conflict) is asked again after this time,
            not at every step.
        apoptosis_rate: ``{type: rate}`` apoptoses per cell and unit time (others none).
        apoptosis_time: ``τ``, the time over which an apoptotic cell's ``A0`` falls to 0.
        apoptosis_contractility: factor on ``b`` reached at the end of ``τ`` (``>= 1``; 20 by
            default: at 4 an apoptotic hexagon of the reference sheet with ``σ = 0.2``,
            ``b = 0.05`` settled at 3 % of its area without a T1, tests/test_growth.py).
    """

    growth_rate: dict[str, float] = field(default_factory=dict)
    growth_law: str = "exponential"
    trigger: str = "none"
    cycle_mean: dict[str, float] = field(default_factory=dict)
    cycle_distribution: str = "gamma"
    cycle_shape: float = 8.0
    division_rate: dict[str, float] = field(default_factory=dict)
    division_area: dict[str, float] = field(default_factory=dict)
    direction: str = "long"
    axis: tuple[float, float, float] = (1.0, 0.0, 0.0)
    min_fraction: float = 0.1
    min_sides: int = 4
    retry_time: float = 0.1
    apoptosis_rate: dict[str, float] = field(default_factory=dict)
    apoptosis_time: float = 1.0
    apoptosis_contractility: float = 20.0

    def __post_init__(self) -> None:
        for name, options in (("growth_law", GROWTH_LAWS), ("trigger", TRIGGERS),
                              ("cycle_distribution", DISTRIBUTIONS), ("direction", DIRECTIONS)):
            if getattr(self, name) not in options:
                raise ConfigError(f"growth.{name} = {getattr(self, name)!r}; choose one of {options}")
        _check_table(self, "growth_rate", False)
        _check_table(self, "apoptosis_rate", False)
        for name in ("cycle_mean", "division_rate", "division_area"):
            _check_table(self, name, True)
        need = {"clock": "cycle_mean", "rate": "division_rate", "area": "division_area"}.get(self.trigger)
        if need is not None and not getattr(self, need):
            raise ConfigError(f"growth.trigger = {self.trigger!r} needs growth.{need} for at least one cell type")
        k = self.cycle_shape
        if not (isinstance(k, int | float) and math.isfinite(k) and k > 0):
            raise ConfigError(f"growth.cycle_shape must be a positive number, got {k!r}")
        if self.cycle_distribution == "gamma" and not (float(k).is_integer() and k <= MAX_GAMMA_SHAPE):
            raise ConfigError(f"growth.cycle_shape = {k!r}: the gamma cycle takes an integer shape 1..{MAX_GAMMA_SHAPE}"
                              " (drawn as a sum of exponentials from the counter-based stream)")
        axis = tuple(self.axis)
        if len(axis) != 3 or not all(math.isfinite(float(a)) for a in axis) or not any(float(a) for a in axis):
            raise ConfigError(f"growth.axis must be 3 finite numbers, not all 0, got {self.axis!r}")
        if isinstance(self.min_sides, bool) or not isinstance(self.min_sides, int) or self.min_sides < 3:
            raise ConfigError(f"growth.min_sides must be an integer >= 3, got {self.min_sides!r}")
        if not 0 < self.min_fraction < 0.5:
            raise ConfigError(f"growth.min_fraction must lie in (0, 0.5), got {self.min_fraction!r}")
        if not (math.isfinite(self.retry_time) and self.retry_time > 0):
            raise ConfigError(f"growth.retry_time must be a positive time, got {self.retry_time!r}")
        if not (math.isfinite(self.apoptosis_time) and self.apoptosis_time > 0):
            raise ConfigError(f"growth.apoptosis_time must be a positive time, got {self.apoptosis_time!r}")
        if not (math.isfinite(self.apoptosis_contractility) and self.apoptosis_contractility >= 1):
            raise ConfigError(f"growth.apoptosis_contractility must be a finite factor >= 1, got "
                              f"{self.apoptosis_contractility!r}")

    @property
    def draws(self) -> int:
        """Uniform draws per cycle duration (the gamma's shape, else 1)."""
        return int(self.cycle_shape) if self.cycle_distribution == "gamma" else 1


@dataclass(frozen=True)
class LifeCycle:
    """A :class:`GrowthConfig` resolved against a pattern's cell types (``T`` types).

    Attributes:
        config: the settings.
        type_names: the cell types.
        A0: ``[B or 1, T]`` the types' preferred areas (the pattern's table).
        rate: ``[T]`` growth rate ``g`` per type (1/time).
        cycle_mean: ``[T]`` mean time between divisions (``inf``: the type does not divide
            by a clock); the ``"rate"`` trigger holds ``1 / rate`` with an exponential law.
        area: ``[T]`` division area (``inf``: never; the ``"area"`` trigger).
        apoptosis_rate: ``[T]`` apoptoses per cell and unit time.
    """

    config: GrowthConfig
    type_names: tuple[str, ...]
    A0: torch.Tensor
    rate: torch.Tensor
    cycle_mean: torch.Tensor
    area: torch.Tensor
    apoptosis_rate: torch.Tensor

    @staticmethod
    def build(config: GrowthConfig, type_names: tuple[str, ...], A0: torch.Tensor) -> LifeCycle:
        """The tables of ``config`` for the cell types ``type_names`` (``A0 [B or 1, T]`` their
        preferred areas; its dtype and device are the tables').

        Raises:
            ConfigError: a table names a cell type that is not one of ``type_names``.
        """
        opts = dict(dtype=A0.dtype, device=A0.device)

        def table(name: str, default: float, fn=lambda v: v) -> torch.Tensor:
            values = getattr(config, name)
            for key in values:
                if key not in type_names:
                    raise ConfigError(f"growth.{name} names cell type {key!r}; the types are {tuple(type_names)}")
            return torch.tensor([fn(float(values[n])) if n in values else default for n in type_names], **opts)

        mean = table("cycle_mean", math.inf) if config.trigger == "clock" else \
            table("division_rate", math.inf, lambda r: 1.0 / r) if config.trigger == "rate" else \
            torch.full((len(type_names),), math.inf, **opts)
        area = table("division_area", math.inf) if config.trigger == "area" else torch.full_like(mean, math.inf)
        return LifeCycle(config, tuple(type_names), A0, table("growth_rate", 0.0), mean, area,
                         table("apoptosis_rate", 0.0))

    # ------------------------------------------------------------ modifier
    def growth_factor(self, tissue: Tissue) -> torch.Tensor:
        """``[B, C]`` ``s · G(age)``: each cell's ``A0`` over its type's, apoptosis aside (its
        age stops at the onset of apoptosis). Dimensionless."""
        g = self.rate.to(tissue.dtype)[tissue.cell_type]
        age = (torch.minimum(tissue.t.unsqueeze(1), tissue.cell_apoptosis) - tissue.cell_birth).clamp_min(0)
        grow = torch.exp(g * age) if self.config.growth_law == "exponential" else 1 + g * age
        return tissue.cell_growth * grow

    def apoptosis_progress(self, tissue: Tissue) -> torch.Tensor:
        """``[B, C]`` ``(t − t_onset) / τ`` clamped to ``[0, 1]`` (0: not apoptotic)."""
        return ((tissue.t.unsqueeze(1) - tissue.cell_apoptosis) / self.config.apoptosis_time).clamp(0, 1)

    def modify(self, tissue: Tissue, A0: torch.Tensor, b: torch.Tensor | float) -> tuple[torch.Tensor, torch.Tensor]:
        """The growing and dying cells' ``A0`` and ``b`` ``[B, C]`` from the pattern's ``A0, b``
        (``[B, C]``): ``A0 · s · G(age) · (1 − p)`` and ``b · (1 + (κ − 1) p)``, ``p`` the
        apoptosis progress, ``κ`` the contractility factor (an active modifier: evaluated
        on the clocks, no force from its derivative)."""
        p = self.apoptosis_progress(tissue)
        b = torch.as_tensor(b, dtype=tissue.dtype, device=tissue.device)
        return A0 * self.growth_factor(tissue) * (1 - p), b * (1 + (self.config.apoptosis_contractility - 1) * p)

    def reference_A0(self, tissue: Tissue) -> torch.Tensor:
        """``[B, C]`` each cell's ``A0`` without the apoptotic decay (the size a crushed cell is
        judged against by T2: an apoptotic triangle is extruded when small against the cell
        it was, not against its shrinking target)."""
        B, T = tissue.batch_size, self.A0.shape[-1]
        return self.A0.to(tissue.dtype).expand(B, T).gather(1, tissue.cell_type) * self.growth_factor(tissue)

    # -------------------------------------------------------------- clocks
    def durations(self, cell_type: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[B, C]`` cycle durations of cells of types ``cell_type [B, C]`` from uniforms
        ``u [B, C, draws]`` in ``[0, 1)`` (``inf`` for a type that does not divide by a clock)."""
        mean = self.cycle_mean.to(u.dtype)[cell_type]
        cfg = self.config
        tiny = torch.finfo(u.dtype).tiny
        law = "exponential" if cfg.trigger == "rate" else cfg.cycle_distribution
        if law == "fixed":
            return mean.clone()
        if law == "lognormal":
            s = float(cfg.cycle_shape)
            z = torch.special.ndtri(u[..., 0].clamp(tiny, 1 - 1e-16))
            return mean * torch.exp(s * z - 0.5 * s * s)
        k = 1 if law == "exponential" else int(cfg.cycle_shape)
        return -(mean / k) * torch.log1p(-u[..., :k]).sum(-1)

    def _apoptosis_times(self, t: torch.Tensor, cell_type: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """``[B, C]`` onset of apoptosis ``t + Exp(rate)`` (``inf`` where the type's rate is 0)."""
        rate = self.apoptosis_rate.to(u.dtype)[cell_type]
        wait = -torch.log1p(-u) / rate.clamp_min(torch.finfo(u.dtype).tiny)
        return torch.where(rate > 0, t.unsqueeze(1) + wait, math.inf)

    def start(self, tissue: Tissue) -> Tissue:
        """The batch with every live cell's first clocks drawn (call once, before the run).

        A cell's first division is at ``t + u · T`` (``T`` a cycle duration, ``u`` uniform:
        the sheet starts at uniformly spread phases of its cycles, not all at once; with the
        memoryless ``"rate"`` and ``"exponential"`` laws, ``t + T``), its apoptosis at an
        exponential waiting time. One draw of the tissue's stream (``rng_counter + 1``).
        """
        C, k = tissue.n_cells, self.config.draws
        u = rng.uniform(tissue.seed, tissue.rng_counter, (C, k + 2), tissue.dtype)
        T = self.durations(tissue.cell_type, u[..., :k])
        memoryless = self.config.trigger == "rate" or self.config.cycle_distribution == "exponential"
        first = tissue.t.unsqueeze(1) + (T if memoryless else u[..., k] * T)
        alive = tissue.cell_alive
        return tissue.replace(
            cell_birth=torch.where(alive, tissue.t.unsqueeze(1), tissue.cell_birth),
            cell_division=torch.where(alive, first, math.inf),
            cell_apoptosis=torch.where(alive, torch.minimum(tissue.cell_apoptosis, self._apoptosis_times(
                tissue.t, tissue.cell_type, u[..., k + 1])), math.inf),
            rng_counter=tissue.rng_counter + 1)

    def due(self, tissue: Tissue) -> torch.Tensor:
        """``[B, C]`` bool: the live, non-apoptotic cells of running tissues that divide now
        (their clock ran out, or their area reached the type's division area)."""
        ok = tissue.cell_alive & (tissue.status == RUNNING).unsqueeze(1)
        ok = ok & (tissue.t.unsqueeze(1) < tissue.cell_apoptosis)
        if self.config.trigger == "area":
            area = geometry(tissue.x.detach(), tissue.loops, tissue.loop_mask).area
            return ok & (area >= self.area.to(tissue.dtype)[tissue.cell_type])
        return ok & (tissue.t.unsqueeze(1) >= tissue.cell_division)

    def born(self, before: Tissue, after: Tissue, divided: torch.Tensor, daughter: torch.Tensor,
             asked: torch.Tensor, refused: torch.Tensor | None = None, slots: int | None = None) -> Tissue:
        """``after`` (the batch :func:`~torchvertex.topology.division.divide` made of ``before``)
        with the daughters' living state: both born now at half the mother's current ``A0``
        factor, each with new clocks; ``n_div`` counted. ``divided, asked [B, C]`` the mothers
        that divided and those that were due, ``daughter [B, C]`` the second daughters' slots,
        ``refused [B, C]`` the due cells whose division the mesh refused (their clock moves
        on by ``retry_time``), ``slots`` at least the most divisions of a tissue in the call
        (``None``: the cell slots ``C``).

        The stream: the ``m``-th division of a tissue in the call (by mother id) draws the
        ``m``-th row of the clocks' draw, at ``rng_counter + 1``, whatever ``slots`` is; a
        tissue with a cell due advances its ``rng_counter`` by 2 (the division's draws at
        ``c``, the clocks' at ``c + 1``), the others not at all, so a tissue's draws do not
        depend on the other tissues of its batch."""
        B, C, k = before.batch_size, before.n_cells, self.config.draws
        M = C if slots is None else min(int(slots), C)
        mothers, valid = compact(divided, M)  # [B, M]
        u = rng.uniform(before.seed, before.rng_counter + 1, (M, 2 * k + 2), before.dtype)
        types = gather_at(before.cell_type, mothers)
        t = after.t.unsqueeze(1).expand(B, M)
        s = gather_at(self.growth_factor(before), mothers) / 2
        slots2 = torch.stack([mothers, gather_at(daughter, mothers)], -1)  # [B, M, 2]: mother, second daughter
        valid2 = valid.unsqueeze(-1).expand(B, M, 2)
        fields = {}
        for name, one, two in (
                ("cell_birth", t, t), ("cell_growth", s, s),
                ("cell_division", t + self.durations(types, u[..., :k]), t + self.durations(types, u[..., k:2 * k])),
                ("cell_apoptosis", self._apoptosis_times(after.t, types, u[..., 2 * k]),
                 self._apoptosis_times(after.t, types, u[..., 2 * k + 1]))):
            fields[name] = scatter_at(getattr(before, name), slots2, torch.stack([one, two], -1), valid2)
        if refused is not None:
            now = after.t.unsqueeze(1)
            fields["cell_division"] = torch.where(refused & ~divided, torch.maximum(
                fields["cell_division"], now + self.config.retry_time), fields["cell_division"])
        wanted = asked.any(1) & (before.status == RUNNING)
        return after.replace(**fields, n_div=after.n_div + divided.sum(1),
                             rng_counter=torch.where(wanted, before.rng_counter + 2, before.rng_counter))

    def direction(self, tissue: Tissue) -> str | torch.Tensor:
        """The direction rule of :func:`~torchvertex.topology.division.divide` (``"axis"``:
        the fixed axis as a tensor of the tissue's dtype and device)."""
        if self.config.direction == "axis":
            return torch.tensor([float(a) for a in self.config.axis], dtype=tissue.dtype, device=tissue.device)
        return self.config.direction


def start_apoptosis(tissue: Tissue, cells: torch.Tensor, time: torch.Tensor | None = None) -> Tissue:
    """The batch with the live cells ``cells [B, C]`` (bool) apoptotic from ``time`` ``[B]``
    (default now; a cell already apoptotic keeps its earlier onset).

    Raises:
        ConfigError: ``cells`` is not a ``[B, C]`` bool mask.
    """
    if tuple(cells.shape) != (tissue.batch_size, tissue.n_cells) or cells.dtype != torch.bool:
        raise ConfigError(f"cells must be a [B, C] = [{tissue.batch_size}, {tissue.n_cells}] bool mask, got "
                          f"{cells.dtype} {tuple(cells.shape)}")
    t = (tissue.t if time is None else torch.as_tensor(time, dtype=tissue.dtype, device=tissue.device)
         .expand(tissue.batch_size)).unsqueeze(1)
    onset = torch.where(cells.to(tissue.device) & tissue.cell_alive, torch.minimum(tissue.cell_apoptosis, t),
                        tissue.cell_apoptosis)
    return tissue.replace(cell_apoptosis=onset)


__all__ = ["DIRECTIONS", "DISTRIBUTIONS", "GROWTH_LAWS", "GrowthConfig", "LifeCycle", "MAX_GAMMA_SHAPE",
           "TRIGGERS", "start_apoptosis"]
