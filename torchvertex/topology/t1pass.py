"""The T1 pass: the per-step callable of :func:`torchvertex.simulate` (detection, the
kernel, T2 extrusion, pinch-off detection, the on-device event log) and forced changes."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Sequence

import numpy as np
import pandas as pd
import torch

from ..errors import ConfigError, MeshError
from ..extrusion import extrude
from ..geometry import edge_lengths
from ..growth import LifeCycle
from ..halfedge import compact, gather_at
from ..kernels import any_true
from ..outcomes import NoPatchError, PinchCriterion
from ..params import Params
from ..patterning import Pattern
from ..tissue import RUNNING, Tissue, rows_first
from .compiled import detect_compiled, pinch_compiled, resolve_compiled, t2_candidates_compiled
from .division import DEFERRED, DIVIDED, Divisions, divide
from .invariants import check_topology, euler_characteristic
from .junctions import manyfold, restoring, split_manyfold, valences
from .kernel import (
    KIND_T2,
    KINDS,
    LOG_COLUMNS,
    POLICIES,
    RESOLVE,
    StochasticResolution,
    eligible_edges,
    resolve,
    t1_thresholds,
    t2_candidates,
)

#: Kinds of events of the pass: the kernel's, then a division and an apoptotic cell's removal
#: (the T2 that extrudes it, logged as well with kind ``"t2"``), from a life cycle (``life``).
EVENT_KINDS = (*KINDS, "division", "apoptosis")
KIND_DIVISION, KIND_APOPTOSIS = len(KINDS), len(KINDS) + 1
#: Columns a pass with a life cycle adds to the event log: a division's second daughter and
#: the unit direction of its cut (``-1`` and 0 for other events).
LIFE_COLUMNS = ("daughter", "dx", "dy", "dz")
_LOG_COLUMNS = (*LOG_COLUMNS, *LIFE_COLUMNS)


class ThresholdError(ConfigError):
    """A T1 threshold (or a factor of it) is not a positive number."""


class UnknownPolicyError(ConfigError):
    """A topology policy name is not one of :data:`POLICIES`."""



# ------------------------------------------------------------------- the pass
def _has_triangle(tissue: Tissue) -> torch.Tensor:
    """``[]`` bool, whether any live cell of the batch has three sides (its third loop slot
    real, its fourth padding: two ``[B, C]`` slices instead of counting every slot)."""
    he = tissue.loop_he
    if he.shape[-1] < 4:
        return any_true(he[..., 2] >= 0)
    return any_true((he[..., 2] >= 0) & (he[..., 3] < 0))


def _policy_codes(policy: str | Sequence[str]) -> tuple[str, ...]:
    names = (policy,) if isinstance(policy, str) else tuple(policy)
    if not names:
        raise UnknownPolicyError("policy must be a name or a non-empty sequence of names")
    for p in names:
        if p not in POLICIES:
            raise UnknownPolicyError(f"unknown topology policy {p!r}; choose one of {POLICIES}")
    return names


class T1Pass:
    """Batched T1 transitions / merges and pinch-off detection, run after every step.

    Use it as ``simulate(tissue, pattern, cfg, topology=T1Pass(...))``; afterwards
    :meth:`events` gives the event log.

    Args:
        policy: ``"intercalate"``, ``"merge"``, ``"stochastic"`` or ``"resolve"`` (every short
            edge merges; many-fold vertices split by force, :mod:`.junctions`), or one name
            per tissue.
        threshold: a fixed T1 length; ``None`` (default) uses
            ``threshold_factor · |σ_ij| · mobility · Δt`` per edge and tissue.
        mobility: ``η`` of the dynamics (for the default threshold).
        threshold_factor: the 2 of ``2 σ η Δt``.
        min_threshold: a floor under the default threshold (0: none). ``2 σ η Δt`` shrinks
            with the step, and so do the new edges (2.2 × an edge shorter than it); the
            stiffness of an edge under tension grows like ``σ / length``, which shrinks the
            step further: a floor breaks that loop (a T1 storm at ever smaller lengths).
        new_length_factor: length of the new edge over the old one (2.2).
        stochastic: settings of the ``"stochastic"`` policy (default
            :class:`StochasticResolution()`).
        pattern: the run's pattern: used to check, at construction, that the pinch
            criterion's patch type exists, by the energy rule and for the tension of the
            edge a split of a many-fold vertex makes (``"resolve"``; without it, see
            :func:`.junctions.pair_tension`).
        energy_rule: keep a T1 only if it does not raise the energy against the unflipped
            edge rescaled to the same length (VertAX's rule, :mod:`torchvertex.flipcheck`);
            a rejected T1 is logged as ``"kept"`` and counted in
            ``refusals["t1_energy"]``. Needs ``pattern``.
        leave_restoring: with ``"resolve"``, leave a short edge as it is when the vertex its
            merge would make splits straight back (:func:`.junctions.restoring`). Off by
            default: on the Fig. 6 case such edges settle far below the threshold, their
            stiffness ``σ / l`` drives the step down and 7 of 8 runs stalled
            (experiments/junction_policy); merged and re-extended they do not.
        pinch: a :class:`PinchCriterion`, or None for no pinch-off / collapse detection.
        t2_area: extrude crushed triangles (:mod:`torchvertex.extrusion`): a three-sided
            cell whose area is below ``t2_area · A0`` or whose three edges are all below
            their T1 threshold; ``None`` (default) makes no T2s.
        max_events: candidate slots per tissue and step (more short edges wait a step).
        rounds: rounds of the conflict resolution.
        max_valence: largest vertex valence followed around a vertex (rosettes).
        debug: check every invariant (:func:`check_topology`) after every call (host syncs).
        skip_idle: return at once when no edge is short. Deciding that converts a tensor
            to a Python bool, which on CPU costs nothing (CPU tensors are synchronous) but
            on an accelerator would stall its queue; the default (None) skips on CPU only,
            so on a GPU the pass runs its fixed-shape kernel every step without a sync.
            Where it skips, the T1 kernel also runs on the tissues with a short edge
            only (the same result, bit for bit).
        log_capacity: rows of the on-device event buffer between flushes.
        flush_every: calls between flushes of the event buffer to the host (the pass's only
            host sync; overflowing rows are counted and reported with a warning).
        life: a :class:`~torchvertex.growth.LifeCycle` (``pattern.life`` of a pattern made
            :meth:`~torchvertex.Pattern.with_life`): after the T1s and T2s of each call, the
            cells that are due divide (:func:`.division.divide`, in one batched call; the
            tissue needs spare slots, :meth:`~torchvertex.Tissue.with_capacity`) and their
            daughters get their living state; the log gains ``"division"`` and
            ``"apoptosis"`` rows and the columns :data:`LIFE_COLUMNS`, and an apoptotic
            triangle is judged by T2 against its ``A0`` before the apoptotic decay. At most
            ``max_events`` cells divide per tissue and call (the geometry is measured for
            those only). With ``skip_idle`` (CPU) the division step runs only when a cell is due.
        divide_every: run the division step only at the steps that are multiples of this
            (the run's step count, :meth:`sync`; it joins the runner's refill period): a
            cell due between two checks divides at the next one, at most
            ``divide_every · dt`` late, and its daughters' clocks start then. 1 (default):
            every step, as before. Larger values save the fixed cost of the batched
            :func:`.division.divide` call (about 40 small kernels) on the steps between.
        free_boundary: T1s and T2s at the sheet's free edge too (docs/physics.md §3.1,
            §3.4): an edge with a vertex on it, or on it itself, may make a T1 (the outside
            takes part as a cell), and a crushed triangle with one edge on it may be extruded.
            Off by default (the committed studies' runs were made without it); without it a
            short edge at the free edge can only shrink, which a growing sheet's free edge
            makes often enough to end its run (step size underflow). Not with ``compile``.
        compile: run the detection (edge lengths, thresholds, eligibility), the T1 kernel,
            the T2 candidates and the pinch measures ``torch.compile``-d
            (:mod:`torchvertex.topology.compiled`; the kernel stays eager with the energy
            rule): the same topology, event log and statuses, positions to rounding.
            The first call compiles (about a minute on a CPU; seconds once inductor's
            on-disk cache holds the code), then the budding job's pass is several times faster.
    Raises:
        ThresholdError, UnknownPolicyError, NoPatchError, ConfigError: bad settings.
    """

    def __init__(
        self,
        policy: str | Sequence[str] = "intercalate",
        threshold: float | None = None,
        *,
        mobility: float = 1.0,
        threshold_factor: float = 2.0,
        min_threshold: float = 0.0,
        new_length_factor: float = 2.2,
        stochastic: StochasticResolution | None = None,
        pattern: Pattern | None = None,
        pinch: PinchCriterion | None = None,
        t2_area: float | None = None,
        energy_rule: bool = False,
        leave_restoring: bool = False,
        max_events: int = 16,
        rounds: int = 3,
        max_valence: int = 8,
        debug: bool = False,
        skip_idle: bool | None = None,
        log_capacity: int = 1 << 16,
        flush_every: int = 100,
        compile: bool = False,
        life: LifeCycle | None = None,
        divide_every: int = 1,
        free_boundary: bool = False,
    ) -> None:
        self.policies = _policy_codes(policy)
        for name, v in (("threshold_factor", threshold_factor), ("mobility", mobility),
                        ("new_length_factor", new_length_factor)):
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ThresholdError(f"{name} must be a positive number, got {v!r}")
        if threshold is not None and not (isinstance(threshold, int | float) and math.isfinite(threshold)
                                          and threshold > 0):
            raise ThresholdError(f"T1 threshold must be a positive length, got {threshold!r}; "
                                 "use None for the default 2·σ·η·Δt")
        if not (isinstance(min_threshold, int | float) and math.isfinite(min_threshold) and min_threshold >= 0):
            raise ThresholdError(f"min_threshold must be a length >= 0, got {min_threshold!r}")
        if t2_area is not None and not (isinstance(t2_area, int | float) and math.isfinite(t2_area)
                                        and 0 < t2_area < 1):
            raise ConfigError(f"t2_area must lie in (0, 1) (a fraction of A0) or be None, got {t2_area!r}")
        if max_events < 1 or rounds < 1 or max_valence < 3 or log_capacity < 1 or flush_every < 1:
            raise ConfigError("max_events, rounds, log_capacity and flush_every must be >= 1, max_valence >= 3")
        if pinch is not None and pattern is not None and pinch.patch not in pattern.type_names:
            raise NoPatchError(f"pinch criterion needs cells of type {pinch.patch!r}, but the pattern's types are "
                               f"{pattern.type_names}")
        if energy_rule and pattern is None:
            raise ConfigError("energy_rule needs the run's pattern: T1Pass(..., pattern=pattern)")
        self.energy_rule = pattern if energy_rule else None
        self.leave_restoring = bool(leave_restoring)
        #: the pattern the splits of ``"resolve"`` read the new edge's tension from (per row)
        self.split_pattern = pattern if "resolve" in self.policies else None
        self.threshold = threshold
        self.mobility = float(mobility)
        self.threshold_factor = float(threshold_factor)
        self.min_threshold = float(min_threshold)
        self.new_length_factor = float(new_length_factor)
        self.stochastic = stochastic if stochastic is not None else StochasticResolution()
        self.pinch = pinch
        self.t2_area = None if t2_area is None else float(t2_area)
        self.max_events = max_events
        self.rounds = rounds
        self.max_valence = max_valence
        self.debug = debug
        self.skip_idle = skip_idle
        self.log_capacity = log_capacity
        self.flush_every = flush_every
        if life is not None and not isinstance(life, LifeCycle):
            raise ConfigError(f"life must be a LifeCycle (pattern.with_life(config).life), got {type(life).__name__}")
        self.life = life
        if isinstance(divide_every, bool) or not isinstance(divide_every, int) or divide_every < 1:
            raise ConfigError(f"divide_every must be an integer >= 1 (steps between division checks), got "
                              f"{divide_every!r}")
        self.divide_every = divide_every
        self.compile = bool(compile)
        if free_boundary and self.compile:
            raise ConfigError("free_boundary is not available with compile: the compiled detection, T1 kernel and "
                              "T2 candidates leave the free edge alone; use compile=False")
        self.free_boundary = bool(free_boundary)
        self.reset()

    def reset(self) -> None:
        """Forget the event log and the call counter (to reuse the pass for a new run)."""
        self._calls = 0
        self._buffer: torch.Tensor | None = None
        self._count: torch.Tensor | None = None
        self._chunks: list[np.ndarray] = []
        self._dropped = 0
        self._validated: tuple | None = None
        self._euler: torch.Tensor | None = None
        self._codes: torch.Tensor | None = None
        self._refused: dict[str, torch.Tensor] = {}

    # ------------------------------------------------------------ run state
    def sync(self, step: int) -> None:
        """Set the call counter to the run's ``step``: the pass runs once per step, so its
        ``pinch.every`` schedule follows the run's steps, also after a resume or compaction."""
        self._calls = int(step)

    def take_events(self) -> pd.DataFrame:
        """The event log so far (:meth:`events`; ``tissue`` is the row in the current batch),
        which the pass then forgets."""
        events = self.events()
        self._chunks = []
        return events

    def select(self, index: Sequence[int]) -> None:
        """Follow a compaction of the batch to the rows ``index``: log the pending events
        first (:meth:`take_events`), keep the per-tissue policies (and the energy rule's
        pattern) of those rows."""
        if len(self.policies) > 1:
            self.policies = tuple(self.policies[int(i)] for i in index)
        if self.energy_rule is not None:
            self.energy_rule = self.energy_rule.select(index)
        if self.split_pattern is not None:
            self.split_pattern = self.split_pattern.select(index)
        if self.life is not None and self.life.A0.shape[0] > 1:
            self.life = dataclasses.replace(self.life, A0=self.life.A0[torch.as_tensor(index, dtype=torch.long)])
        self._codes = None

    # ---------------------------------------------------------------- public
    def policy_codes(self, tissue: Tissue) -> torch.Tensor:
        """``[B]`` int64 policy index of each tissue."""
        codes = [POLICIES.index(p) for p in self.policies]
        if len(codes) not in (1, tissue.batch_size):
            raise ConfigError(f"{len(codes)} policies given for a batch of {tissue.batch_size} tissues")
        cached = self._codes
        if cached is None or cached.device != tissue.device or cached.shape[0] != tissue.batch_size:
            self._codes = torch.tensor(codes, device=tissue.device).expand(tissue.batch_size)
        return self._codes

    def validate(self, tissue: Tissue) -> None:
        """Check the pass against a tissue (policies per tissue, patch for the criterion)."""
        self.policy_codes(tissue)
        if self.pinch is not None:
            self.pinch.validate(tissue)
        if self.life is not None:
            _validate_life(self.life, tissue)

    def thresholds(self, tissue: Tissue, params: Params) -> torch.Tensor:
        """``[B, E]`` T1 length threshold of every edge."""
        sigma = torch.as_tensor(params.sigma, dtype=tissue.dtype, device=tissue.device)
        return t1_thresholds(tissue, sigma, self.threshold, self.threshold_factor * self.mobility, self.min_threshold)

    def __call__(self, tissue: Tissue, params: Params) -> Tissue:
        """Detect and resolve the topology changes of every tissue; returns the new batch."""
        signature = (tissue.batch_size, tissue.n_edges, tissue.type_names, str(tissue.device))
        if self._validated != signature:
            self.validate(tissue)
            self._validated = signature
            if self.debug:
                self._euler = euler_characteristic(tissue)
        skip = tissue.device.type == "cpu" if self.skip_idle is None else self.skip_idle
        if self.compile:
            sigma = torch.as_tensor(params.sigma, dtype=tissue.dtype, device=tissue.device)
            length, threshold, short = detect_compiled(tissue, sigma, self.threshold,
                                                       self.threshold_factor * self.mobility, self.min_threshold)
        else:
            length = edge_lengths(tissue)
            threshold = self.thresholds(tissue, params)
            short = (length < threshold) & (tissue.status == RUNNING).unsqueeze(1)
            if not (skip and not bool(any_true(short))):  # (no short edge at all: eligibility need not be known)
                short = short & eligible_edges(tissue, self.free_boundary)
        if not (skip and not bool(any_true(short))):
            if self.leave_restoring and "resolve" in self.policies:
                short = self._leave_restoring(tissue, params, short, skip)
            tissue, log, capacity, rejected = self._resolve(tissue, short, length, skip)
            self._log(log)
            self._count_refusals("t1_capacity", capacity)
            if self.energy_rule is not None:
                self._count_refusals("t1_energy", rejected)
            length = None  # the T1s moved vertices
        if "resolve" in self.policies:
            tissue = self._split(tissue, params, skip)
        if self.t2_area is not None:
            tissue = self._extrude(tissue, params, threshold, length, skip)
        if self.life is not None and (self._calls + 1) % self.divide_every == 0:
            tissue = self._divide(tissue, skip)
        self._calls += 1
        if self.pinch is not None and self._calls % self.pinch.every == 0:
            tissue = pinch_compiled(self.pinch, tissue, params.A0) if self.compile else self.pinch.apply(tissue,
                                                                                                           params.A0)
        if self.debug:
            check_topology(tissue, euler=self._euler)
        if self._calls % self.flush_every == 0:
            self.flush()
        return tissue

    def _resolve(self, tissue: Tissue, short: torch.Tensor, length: torch.Tensor, skip: bool
                 ) -> tuple[Tissue, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The T1 kernel on the tissues with a short edge: with ``skip`` (CPU, where finding
        them costs no sync) and without the energy rule, on the sub-batch of those rows
        only, at least two (dynamo would compile a batch of one again), then written back:
        a row without a short edge leaves the kernel unchanged, and a row's result does not
        depend on its batch. Returns what :func:`.kernel.resolve` returns, for the whole batch."""
        codes = self.policy_codes(tissue)
        rows = None
        if skip and self.energy_rule is None and tissue.batch_size > 2:
            active = any_true(short, 1)
            n = int(active.sum())
            if n < tissue.batch_size:
                rows = rows_first(active, n)
        sub = tissue if rows is None else tissue.select(rows)
        if rows is not None:
            short, length = short[rows], length[rows]
            codes = codes[:1].expand(len(rows)) if codes.stride(0) == 0 else codes[rows]  # strides: no recompile
        args = (sub, short, length, codes, self.new_length_factor, self.stochastic, self.max_events, self.rounds,
                self.max_valence)
        new, log, capacity, rejected = resolve_compiled(*args) if self.compile and self.energy_rule is None \
            else resolve(*args, self.energy_rule, self.free_boundary)
        if rows is None:
            return new, log, capacity, rejected
        log = torch.cat([rows.to(log.dtype)[log[:, 0].long()].unsqueeze(1), log[:, 1:]], 1)
        whole = torch.zeros_like(tissue.n_t1)
        return (tissue.put(rows, sub, new), log, whole.index_copy(0, rows, capacity.to(whole.dtype)),
                whole.index_copy(0, rows, rejected.to(whole.dtype)))

    def _leave_restoring(self, tissue: Tissue, params: Params, short: torch.Tensor, skip: bool) -> torch.Tensor:
        """``short`` without the edges of ``"resolve"`` tissues whose merge would split straight
        back (:func:`.junctions.restoring`; counted in ``refusals["merge_restoring"]``). With
        ``skip`` (CPU) the candidates and the star width are cut to the batch's own (syncs)."""
        cand = short & (self.policy_codes(tissue) == RESOLVE).unsqueeze(1)
        M, W = self.max_events, self.max_valence
        if skip:
            M = min(M, int(cand.sum(1).amax()))
            if M == 0:
                return short
            ends = gather_at(valences(tissue), tissue.edge_vertices.long().flatten(1)).view(*short.shape, 2)
            W = min(W, max(int(torch.where(cand, ends.sum(-1) - 2, 0).amax()), 4))
        back = restoring(tissue, params, self.split_pattern, cand, M, W)
        self._count_refusals("merge_restoring", back.sum(1))
        return short & ~back

    def _split(self, tissue: Tissue, params: Params, skip: bool) -> Tissue:
        """The many-fold vertices of the ``"resolve"`` tissues that separate, split
        (:func:`.junctions.split_manyfold`). With ``skip`` (CPU) only when there is one, the
        candidates and the star width cut to the batch's own (syncs)."""
        active = self.policy_codes(tissue) == RESOLVE
        M, W = self.max_events, self.max_valence
        if skip:
            cand = manyfold(tissue) & active.unsqueeze(1)
            M = min(M, int(cand.sum(1).amax()))
            if M == 0:
                return tissue
            W = min(W, int(torch.where(cand, valences(tissue), 0).amax()))
        tissue, rows, refused = split_manyfold(
            tissue, params, self.split_pattern, active, threshold=self.threshold,
            factor=self.threshold_factor * self.mobility, min_threshold=self.min_threshold,
            new_length_factor=self.new_length_factor, max_vertices=M, rounds=self.rounds, max_valence=W)
        self._log(rows)
        self._count_refusals("split_refused", refused)
        return tissue

    def _extrude(self, tissue: Tissue, params: Params, threshold: torch.Tensor, length: torch.Tensor | None,
                 skip: bool) -> Tissue:
        """The T2 part of the pass: extrude the crushed triangles of every tissue (``length``:
        the edge lengths ``[B, E]`` if no T1 moved a vertex since they were measured)."""
        if skip and not bool(_has_triangle(tissue)):  # no triangle anywhere: nothing to check
            return tissue
        if self.life is not None:  # an apoptotic cell is small against the cell it was
            params = Params.resolved(params.a, params.b, params.sigma, self.life.reference_A0(tissue), params.c)
        if self.compile:  # the lengths always measured inside the graph (fused, cheaper than an eager
            # edge_lengths after a T1): one graph, not one with and one without them
            crushed, blocked = t2_candidates_compiled(tissue, threshold, None, params.A0, self.t2_area)
        else:
            crushed, blocked = t2_candidates(tissue, threshold, length, params.A0, self.t2_area, self.free_boundary)
        self._count_refusals("t2_blocked", blocked.sum(1))
        if skip and not bool(any_true(crushed)):
            return tissue
        before = tissue
        tissue, rows, refused = extrude(tissue, crushed, self.max_events, self.rounds, self.max_valence,
                                        self.free_boundary)
        self._count_refusals("t2_refused", refused)
        if self.life is not None:
            tissue = self._log_apoptoses(before, tissue, rows)
        n = rows.shape[0]
        minus = torch.full((n,), -1.0, dtype=rows.dtype, device=rows.device)
        kind = torch.full_like(minus, KIND_T2)
        cols = [rows[:, 0], rows[:, 1], minus, minus, minus, minus, minus, minus, kind, torch.zeros_like(minus),
                rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5], rows[:, 6], rows[:, 7], rows[:, 8], rows[:, 9],
                rows[:, 10]]
        self._log(torch.stack(cols, -1))
        return tissue

    def _log_apoptoses(self, before: Tissue, after: Tissue, rows: torch.Tensor) -> Tissue:
        """Log the T2 rows ``[N, 11]`` of :func:`~torchvertex.extrusion.extrude` whose cell was
        apoptotic (``t >= cell_apoptosis`` in ``before``) again as ``"apoptosis"`` rows, and
        count them in ``n_apoptosis`` of ``after``."""
        B, C = before.batch_size, before.n_cells
        b, cell = rows[:, 0].long().clamp(0, B - 1), rows[:, 2].long().clamp(0, C - 1)
        dying = (before.t.unsqueeze(1) >= before.cell_apoptosis).flatten()[b * C + cell]
        hit = (rows[:, -1] > 0) & dying
        n = rows.shape[0]
        minus = torch.full((n,), -1.0, dtype=rows.dtype, device=rows.device)
        cols = [rows[:, 0], rows[:, 1], minus, minus, minus, minus, minus, minus,
                torch.full_like(minus, KIND_APOPTOSIS), torch.zeros_like(minus), *rows[:, 2:10].unbind(1),
                minus, *torch.zeros(3, n, dtype=rows.dtype, device=rows.device), hit.to(rows.dtype)]
        self._log(torch.stack(cols, -1))
        count = torch.zeros_like(after.n_apoptosis).index_add_(0, b, hit.long())
        return after.replace(n_apoptosis=after.n_apoptosis + count)

    def _divide(self, tissue: Tissue, skip: bool) -> Tissue:
        """The division step of the pass: the cells the life cycle finds due divide in one
        :func:`.division.divide` call, the daughters get their living state
        (:meth:`~torchvertex.growth.LifeCycle.born`) and the divisions are logged. With
        ``skip`` (CPU) nothing runs when no cell is due, the cells cut are cut to the most
        due in a tissue, and the call runs on the sub-batch of the tissues with a cell due
        (at least two; syncs, as the T1 kernel's, :meth:`_resolve`), then written back: a
        tissue without a due cell leaves the call unchanged and a tissue's result does not
        depend on its batch, so the result is the same, bit for bit. At most ``max_events``
        per tissue and call, the others wait for the next call (``DEFERRED``)."""
        life = self.life
        due = life.due(tissue)
        M = self.max_events
        rows = None
        if skip:
            M = min(M, int(due.sum(1).amax()))
            if M == 0:
                return tissue
            active = due.any(1)
            n = int(active.sum())
            if n < tissue.batch_size - 1:
                rows = rows_first(active, n)
        sub, sub_due = (tissue, due) if rows is None else (tissue.select(rows), due[rows])
        new, div = divide(sub, sub_due, life.direction(sub), min_fraction=life.config.min_fraction,
                          rounds=self.rounds, min_sides=min(life.config.min_sides, sub.max_sides), max_cells=M)
        refused = sub_due & (div.outcome != DEFERRED) & (div.outcome != DIVIDED)
        new = life.born(sub, new, div.divided, div.daughter, sub_due, refused, slots=M)
        index = torch.arange(tissue.batch_size, device=tissue.device) if rows is None else rows
        self._log(self._division_rows(sub, div, M, index, self.policy_codes(tissue)[index]))
        return new if rows is None else tissue.put(rows, sub, new)

    def _division_rows(self, tissue: Tissue, div: Divisions, slots: int, index: torch.Tensor, policy: torch.Tensor
                       ) -> torch.Tensor:
        """``[B * M, 23]`` event rows of a :class:`~.division.Divisions` (:data:`_LOG_COLUMNS`
        and a valid flag; ``M = slots``, at least the most divisions of a tissue in the call):
        the new edge, the daughters as the cells that gained it, the mother as ``cell``, the
        cells across the two crossed edges as ``nb_a, nb_b`` (they gained a side), ``p`` as
        ``vertex``, the second daughter and the cut's direction. ``index, policy [B]``: each
        row's tissue in the pass's batch and its policy code."""
        B = tissue.batch_size
        mother, valid = compact(div.divided, min(slots, tissue.n_cells))  # [B, M]
        M = mother.shape[1]
        at = lambda v: gather_at(v, mother)  # noqa: E731
        crossed = torch.stack([at(div.crossed[..., 0]), at(div.crossed[..., 1])], -1).clamp_min(0)
        face = tissue.face.long()
        left, right = gather_at(face, 2 * crossed), gather_at(face, 2 * crossed + 1)
        nb = torch.where(left == mother.unsqueeze(-1), right, left)
        minus = torch.full((B, M), -1, dtype=torch.long, device=tissue.device)
        policy = policy.unsqueeze(1).expand(B, M)
        daughter = at(div.daughter)
        direction = [at(c) for c in div.direction.unbind(-1)]
        cols = [index.unsqueeze(1).expand(B, M), div.time.unsqueeze(1).expand(B, M),
                at(div.edge), minus, minus, mother, daughter, policy, torch.full_like(minus, KIND_DIVISION),
                torch.zeros_like(minus), mother, at(div.cell_type), nb[..., 0], nb[..., 1], minus,
                at(div.vertices[..., 0]), minus, minus, daughter, *direction, valid]
        return torch.stack([c.to(torch.float64) for c in cols], -1).view(B * M, len(cols))

    def _count_refusals(self, name: str, per_tissue: torch.Tensor) -> None:
        total = per_tissue.sum()
        self._refused[name] = self._refused[name] + total if name in self._refused else total

    @property
    def refusals(self) -> dict[str, int]:
        """Changes the pass wanted but could not make, summed over calls (candidate-steps):
        ``t1_capacity`` (a T1 that would give a cell more than ``max_sides`` sides; the
        tissue stops with reason "loop overflow"), ``t2_blocked`` (a crushed triangle next to
        a cell of fewer than 4 sides or the outside) and ``t2_refused`` (a crushed triangle
        whose vertices are not interior or alike, or whose merged vertex would exceed
        ``max_valence``), with the energy rule ``t1_energy`` (a T1 that would have raised
        the energy, kept instead) and with ``"resolve"`` ``split_refused`` (a many-fold
        vertex that separates but has no dead edge or vertex slot, or whose new edge would
        give a cell more than ``max_sides`` sides) and ``merge_restoring`` (a short edge left
        as it is because its merge would split straight back)."""
        return {k: int(v) for k, v in self._refused.items()}

    # ------------------------------------------------------------ event log
    def _log(self, rows: torch.Tensor) -> None:
        """Append event rows ``[B * M, 19]`` (:data:`LOG_COLUMNS`, then a valid flag) to the device buffer."""
        if rows.shape[1] == len(LOG_COLUMNS) + 1:  # a kernel's row: no daughter, no direction
            pad = torch.zeros(rows.shape[0], len(LIFE_COLUMNS), dtype=rows.dtype, device=rows.device)
            pad[:, 0] = -1.0
            rows = torch.cat([rows[:, :-1], pad, rows[:, -1:]], 1)
        if self._buffer is None or self._buffer.device != rows.device:
            self._buffer = torch.zeros(self.log_capacity + 1, len(_LOG_COLUMNS), dtype=torch.float64,
                                       device=rows.device)
            self._count = torch.zeros((), dtype=torch.int64, device=rows.device)
        valid = rows[:, -1] > 0
        pos = self._count + torch.cumsum(valid, 0) - 1
        slot = torch.where(valid & (pos < self.log_capacity), pos, self.log_capacity)
        self._buffer.index_copy_(0, slot, rows[:, :-1])
        self._count = self._count + valid.sum()

    def flush(self) -> None:
        """Move the buffered events to the host (one sync)."""
        if self._count is None:
            return
        n = int(self._count)
        kept = min(n, self.log_capacity)
        if kept:
            self._chunks.append(self._buffer[:kept].cpu().numpy().copy())
        if n > kept:
            self._dropped += n - kept
            warnings.warn(f"T1 event buffer overflowed: {n - kept} events were not logged; raise log_capacity "
                          "or lower flush_every", RuntimeWarning, stacklevel=2)
        self._count.zero_()

    @property
    def dropped_events(self) -> int:
        """Number of events lost to buffer overflow so far."""
        return self._dropped

    def events(self) -> pd.DataFrame:
        """The event log: one row per topology change or attempt.

        Columns: ``tissue, time, edge`` (permanent edge id), ``lost_a, lost_b`` (cells that
        lost their shared edge, ``-1`` when none), ``gained_a, gained_b`` (cells that gained
        one), ``policy`` (name), ``kind`` (``"t1"``, ``"kept"``, ``"merge"``, ``"t2"`` or
        ``"split"``),
        ``attempt`` (the junction's attempt number, its ``edge_t1_count`` after the event),
        and for a T2 (``-1`` otherwise) ``cell`` (the extruded cell), ``cell_type`` (its
        type index into ``tissue.type_names``) and ``nb_a, nb_b, nb_c`` (its three
        neighbours, which lost a side each); ``vertex`` (the surviving vertex: ``i`` of the
        edge, the T2's ``v_0``, the split vertex), ``valence_before`` and ``valence_after``
        (its live edges before and after; a split's new vertex has
        ``valence_before − valence_after + 2``). For a split, ``gained_a, gained_b`` are the
        cells that now share the new edge and ``lost_a, lost_b`` the pair that lost contact
        at the junction's last merge, when the split exchanges neighbours (a T1, counted in
        ``n_t1``), ``-1`` when it restores them.
        """
        self.flush()
        data = np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(_LOG_COLUMNS)))
        df = pd.DataFrame(data, columns=list(_LOG_COLUMNS))
        for c in ("tissue", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "attempt", "cell", "cell_type", "nb_a",
                  "nb_b", "nb_c", "vertex", "valence_before", "valence_after"):
            df[c] = df[c].astype(np.int64)
        df["policy"] = pd.Categorical.from_codes(df["policy"].astype(np.int64), categories=list(POLICIES))
        df["kind"] = pd.Categorical.from_codes(df["kind"].astype(np.int64), categories=list(EVENT_KINDS))
        if self.life is None:
            df = df.drop(columns=list(LIFE_COLUMNS))
            df["kind"] = df["kind"].cat.remove_categories(["division", "apoptosis"])
        else:
            df["daughter"] = df["daughter"].astype(np.int64)
        return df.sort_values(["tissue", "time", "edge"], kind="stable").reset_index(drop=True)


def _validate_life(life: LifeCycle, tissue: Tissue) -> None:
    """Refuse a life cycle of other cell types, or one whose clocks were never started."""
    if life.type_names != tissue.type_names:
        raise ConfigError(f"life cycle types {life.type_names} differ from tissue types {tissue.type_names}")
    if life.config.trigger in ("clock", "rate"):
        dividing = torch.isfinite(life.cycle_mean.to(tissue.device))[tissue.cell_type] & tissue.cell_alive
        if bool(dividing.any()) and not bool((dividing & torch.isfinite(tissue.cell_division)).any()):
            raise ConfigError("no cell of the batch has a division clock; draw them first with "
                              "tissue = pattern.life.start(tissue)")


# ----------------------------------------------------------- forced changes
def transition(tissue: Tissue, edges: torch.Tensor | Sequence[int], policy: str = "intercalate",
               new_length_factor: float = 2.2, max_valence: int = 8, free_boundary: bool = False
               ) -> tuple[Tissue, pd.DataFrame]:
    """Carry out a T1 (or a merge) on given edges now, whatever their length.

    Args:
        edges: ``[B]`` or ``[B, n]`` edge ids per tissue (``-1``: none). Edges that fail the
            conditions of the policy (see the module docstring) or conflict with an
            earlier-listed shorter one are skipped.
        policy: ``"intercalate"`` or ``"merge"``.
        free_boundary: allow boundary T1s (:class:`T1Pass`'s ``free_boundary``).
    Returns:
        The new batch and the log of the changes made (columns of :meth:`T1Pass.events`).
    """
    if policy not in ("intercalate", "merge"):
        raise UnknownPolicyError(f"transition policy must be 'intercalate' or 'merge', got {policy!r}")
    ids = torch.as_tensor(edges, dtype=torch.long, device=tissue.device)
    ids = ids.view(tissue.batch_size, -1)
    if ids.numel() and int(ids.max()) >= tissue.n_edges:
        raise MeshError(f"edge id {int(ids.max())} out of range 0..{tissue.n_edges - 1}")
    short = torch.zeros(tissue.batch_size, tissue.n_edges + 1, dtype=torch.bool, device=tissue.device)
    short.scatter_(1, torch.where(ids >= 0, ids, tissue.n_edges), True)
    short = short[:, :-1] & tissue.edge_alive
    code = torch.full((tissue.batch_size,), POLICIES.index(policy), device=tissue.device)
    new, rows, _, _ = resolve(tissue, short, edge_lengths(tissue), code, new_length_factor, StochasticResolution(),
                         max(1, ids.shape[1]), 3, max_valence, free_boundary=free_boundary)
    log = T1Pass(policy)
    log._log(rows)
    return new, log.events()
