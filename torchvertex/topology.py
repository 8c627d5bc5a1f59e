"""Topology changes between accepted steps: T1 transitions, merges, pinch-off (DESIGN.md §3).

One :class:`T1Pass` object is the ``topology`` callable of :func:`torchvertex.simulate`.
After every step it handles all tissues of the batch at once, without a Python loop over
tissues or events and without a host sync (the event log goes to a device buffer that is
flushed every ``flush_every`` calls; on CPU, where it costs nothing, one tensor-to-bool
test skips steps with no short edge, see ``skip_idle``):

1. **Detection.** An edge is *short* when its length is below the threshold: a fixed
   length, or by default ``l_T1 = 2 |σ_ij| η Δt`` with the resolved per-edge tension of
   the step just taken, the mobility ``η`` and each tissue's current step ``Δt``
   (optionally never below ``min_threshold``).
2. **Candidates.** Short edges that can take part at all (:func:`eligible_edges`: both
   cells ≥ 4 sides, both vertices free and interior) compete; the first ``max_events`` of
   them (by edge id) in each tissue are compacted into ``[B, M]`` slots and checked: for
   a T1 both vertices are free (not fully fixed), interior and 3-fold, the two cells A, B
   that share the edge have ≥ 4 sides and the two cells C, D at its ends have fewer than
   ``max_sides``; for a merge both vertices are free and interior (any valence up to
   ``max_valence``) and A, B have ≥ 4 sides.
3. **Non-conflicting set.** Every candidate claims the cells around its two vertices;
   shortest first, a candidate wins when it holds the claim of all its cells; winners block
   their cells and ``rounds`` such rounds run. No two events of a step share a cell, so the
   rewirings are independent and are all written by a handful of batched scatters.
4. **Rewiring** of edge ``h`` (``i → j``, cell A on its left), twin ``t = h ^ 1``
   (``j → i``, cell B), ``hn = next[h]``, ``hp = prev[h]``, ``tn = next[t]``,
   ``tp = prev[t]``; C is the third cell at ``i`` (left of ``twin(tn)``), D the third cell
   at ``j`` (left of ``twin(hn)``).

   * T1: ``origin[hn] = i``, ``origin[tn] = j``, ``face[h] = D``, ``face[t] = C``,
     ``next[hp] = hn``, ``next[tp] = tn``, ``next[twin(hn)] = h``, ``next[h] = twin(tp)``,
     ``next[twin(tn)] = t``, ``next[t] = twin(hp)``. A and B lose a side and their
     contact, C and D gain a side and a shared edge. The new edge keeps the old midpoint,
     points along ``centroid(A) − centroid(B)`` (``i`` on A's side) and is
     ``new_length_factor`` (2.2) times the old length.
   * Merge: ``next[hp] = hn``, ``next[tp] = tn``, every half-edge leaving ``j`` now leaves
     ``i``, ``i`` moves to the midpoint, ``j`` and the edge are marked dead
     (``vertex_alive``, ``edge_alive``; their slots are kept, nothing is renumbered: the
     dead half-edges start at ``i``, are their own ``next`` and keep their stale faces). The
     four (or more, a rosette) cells meet at one vertex; since the edge is shorter than the
     threshold, the energy changes by ``O(σ l_T1)`` only.
5. **Bookkeeping.** ``edge_t1_count`` counts attempts per junction (edge id, which is
   permanent), ``edge_t1_time`` holds the time of the last one, ``n_t1`` counts T1s
   (neighbour exchanges; merges and rejected attempts are not T1s). The per-edge tension
   noise of an edge that changed its pair of cells is redrawn from the tissue's own stream;
   the tension itself follows from the :class:`~torchvertex.Pattern` at the next resolve,
   since it depends on the pair of cell types of the edge.

Policies (per run, or one per tissue) are ``"intercalate"``, ``"merge"`` and
``"stochastic"`` (see :class:`StochasticResolution` for what the noise does).
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
import torch

from . import rng
from .errors import ConfigError, MeshError
from .extrusion import crushed_triangles, extrude
from .geometry import edge_lengths
from .halfedge import (
    compact,
    gather_at,
    normalize,
    prev_half_edge,
    rotate,
    scatter_at,
    select_disjoint,
    sides_of,
    sub_geometry,
    walk_vertex,
)
from .outcomes import NoPatchError, PinchCriterion
from .params import Params
from .patterning import Pattern
from .tissue import FAILED, REASON_OVERFLOW, RUNNING, Tissue, build_loops

POLICIES = ("intercalate", "merge", "stochastic")
INTERCALATE, MERGE, STOCHASTIC = 0, 1, 2
#: Event kinds of the log: a T1, a stochastic attempt that kept the neighbours, a merge,
#: a T2 extrusion.
KINDS = ("t1", "kept", "merge", "t2")
KIND_T1, KIND_KEPT, KIND_MERGE, KIND_T2 = 0, 1, 2, 3

_LOG_COLUMNS = ("tissue", "time", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "policy", "kind", "attempt",
                "cell", "cell_type", "nb_a", "nb_b", "nb_c")


class ThresholdError(ConfigError):
    """A T1 threshold (or a factor of it) is not a positive number."""


class UnknownPolicyError(ConfigError):
    """A topology policy name is not one of :data:`POLICIES`."""


class TopologyError(MeshError):
    """The half-edge mesh violates an invariant (raised by :func:`check_topology`)."""


# ---------------------------------------------------------------------- options
@dataclass(frozen=True)
class StochasticResolution:
    """Noisy resolution of stubborn junctions (policy ``"stochastic"``).

    A junction (an edge id) is *stubborn* when it is short again within a window of its own
    last topology change: ``t − edge_t1_time ≤ max(window_time, window_steps · Δt)``.
    Such a junction is resolved with four uniform numbers ``u0..u3`` in [0, 1) drawn from
    the tissue's own counter-based stream (:mod:`torchvertex.rng`):

    * ``u0 < flip_probability``: the T1 is carried out (the neighbours are exchanged);
      otherwise the current neighbours are kept and the edge is re-extended across the same
      pair of cells (logged as kind ``"kept"``);
    * the new edge's direction (the deterministic one: ``centroid(A) − centroid(B)`` for a
      T1, ``centroid(C) − centroid(D)`` when kept) is rotated about the junction's normal
      (the unit sum of the vector areas of A, B, C, D) by the angle
      ``max_angle · (2 u1 − 1)`` degrees;
    * its length is ``new_length_factor · (1 + length_spread · u2)`` times the old length;
    * ``u3`` is the edge's new tension noise (``edge_noise = 2 u3 − 1``) after a T1 (the
      same draw serves every T1, stubborn or not).

    Every stubborn resolution counts as one attempt of the junction (``edge_t1_count``).
    A junction that is not stubborn is resolved deterministically, as ``"intercalate"``.
    When both configurations of a junction shrink (a stable 4-fold vertex, e.g. all four
    cells under high tension) no resolution ends its cycle; with ``merge_after = n`` a
    stubborn junction that has made ``n`` attempts is merged instead (kept as a 4-fold
    vertex, as the ``"merge"`` policy does), which ends it.
    """

    window_time: float = 0.0
    window_steps: float = 20.0
    flip_probability: float = 0.5
    max_angle: float = 30.0
    length_spread: float = 1.0
    merge_after: int | None = None

    def __post_init__(self) -> None:
        if self.window_time < 0 or self.window_steps < 0:
            raise ConfigError("stochastic windows must be >= 0")
        if not 0.0 <= self.flip_probability <= 1.0:
            raise ConfigError(f"flip_probability must lie in [0, 1], got {self.flip_probability}")
        if not 0.0 <= self.max_angle <= 180.0:
            raise ConfigError(f"max_angle must lie in [0, 180] degrees, got {self.max_angle}")
        if self.length_spread < 0:
            raise ConfigError(f"length_spread must be >= 0, got {self.length_spread}")
        if self.merge_after is not None and self.merge_after < 1:
            raise ConfigError(f"merge_after must be >= 1 or None, got {self.merge_after}")


# ------------------------------------------------------------------- the pass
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
        policy: ``"intercalate"``, ``"merge"`` or ``"stochastic"``, or one name per tissue.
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
        pattern: the run's pattern; only used to check, at construction, that the pinch
            criterion's patch type exists.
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
        log_capacity: rows of the on-device event buffer between flushes.
        flush_every: calls between flushes of the event buffer to the host (the pass's only
            host sync; overflowing rows are counted and reported with a warning).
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
        max_events: int = 16,
        rounds: int = 3,
        max_valence: int = 8,
        debug: bool = False,
        skip_idle: bool | None = None,
        log_capacity: int = 1 << 16,
        flush_every: int = 100,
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
        first (:meth:`take_events`), keep the per-tissue policies of those rows."""
        if len(self.policies) > 1:
            self.policies = tuple(self.policies[int(i)] for i in index)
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

    def thresholds(self, tissue: Tissue, params: Params) -> torch.Tensor:
        """``[B, E]`` T1 length threshold of every edge."""
        B, E = tissue.batch_size, tissue.n_edges
        if self.threshold is not None:
            return torch.full((B, E), float(self.threshold), dtype=tissue.dtype, device=tissue.device)
        sigma = torch.as_tensor(params.sigma, dtype=tissue.dtype, device=tissue.device).abs().expand(B, E)
        return (self.threshold_factor * self.mobility * sigma * tissue.dt.unsqueeze(1)).clamp_min(self.min_threshold)

    def __call__(self, tissue: Tissue, params: Params) -> Tissue:
        """Detect and resolve the topology changes of every tissue; returns the new batch."""
        signature = (tissue.batch_size, tissue.n_edges, tissue.type_names, str(tissue.device))
        if self._validated != signature:
            self.validate(tissue)
            self._validated = signature
            if self.debug:
                self._euler = euler_characteristic(tissue)
        length = edge_lengths(tissue)
        threshold = self.thresholds(tissue, params)
        short = (length < threshold) & eligible_edges(tissue)
        short = short & (tissue.status == RUNNING).unsqueeze(1)
        skip = tissue.device.type == "cpu" if self.skip_idle is None else self.skip_idle
        if not (skip and not bool(short.any())):
            tissue, log, capacity = _resolve(tissue, short, length, self.policy_codes(tissue), self.new_length_factor,
                                             self.stochastic, self.max_events, self.rounds, self.max_valence)
            self._log(log)
            self._count_refusals("t1_capacity", capacity)
            length = None  # the T1s moved vertices
        if self.t2_area is not None:
            tissue = self._extrude(tissue, params, threshold, length, skip)
        self._calls += 1
        if self.pinch is not None and self._calls % self.pinch.every == 0:
            tissue = self.pinch.apply(tissue, params.A0)
        if self.debug:
            check_topology(tissue, euler=self._euler)
        if self._calls % self.flush_every == 0:
            self.flush()
        return tissue

    def _extrude(self, tissue: Tissue, params: Params, threshold: torch.Tensor, length: torch.Tensor | None,
                 skip: bool) -> Tissue:
        """The T2 part of the pass: extrude the crushed triangles of every tissue (``length``:
        the edge lengths ``[B, E]`` if no T1 moved a vertex since they were measured)."""
        if skip and not bool((tissue.sides == 3).any()):  # no triangle anywhere: nothing to check
            return tissue
        short = (edge_lengths(tissue) if length is None else length) < threshold
        crushed, blocked = crushed_triangles(tissue, short, params.A0, self.t2_area)
        self._count_refusals("t2_blocked", blocked.sum(1))
        if skip and not bool(crushed.any()):
            return tissue
        tissue, rows, refused = extrude(tissue, crushed, self.max_events, self.rounds)
        self._count_refusals("t2_refused", refused)
        n = rows.shape[0]
        minus = torch.full((n,), -1.0, dtype=rows.dtype, device=rows.device)
        kind = torch.full_like(minus, KIND_T2)
        cols = [rows[:, 0], rows[:, 1], minus, minus, minus, minus, minus, minus, kind, torch.zeros_like(minus),
                rows[:, 2], rows[:, 3], rows[:, 4], rows[:, 5], rows[:, 6], rows[:, 7]]
        self._log(torch.stack(cols, -1))
        return tissue

    def _count_refusals(self, name: str, per_tissue: torch.Tensor) -> None:
        total = per_tissue.sum()
        self._refused[name] = self._refused[name] + total if name in self._refused else total

    @property
    def refusals(self) -> dict[str, int]:
        """Changes the pass wanted but could not make, summed over calls (candidate-steps):
        ``t1_capacity`` (a T1 that would give a cell more than ``max_sides`` sides; the
        tissue stops with reason "loop overflow"), ``t2_blocked`` (a crushed triangle next to
        a cell of fewer than 4 sides or the outside) and ``t2_refused`` (a crushed triangle
        whose vertices are not interior, 3-fold or alike)."""
        return {k: int(v) for k, v in self._refused.items()}

    # ------------------------------------------------------------ event log
    def _log(self, rows: torch.Tensor) -> None:
        """Append event rows ``[B * M, 16]`` (last column: valid) to the device buffer."""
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
        one), ``policy`` (name), ``kind`` (``"t1"``, ``"kept"``, ``"merge"`` or ``"t2"``),
        ``attempt`` (the junction's attempt number, its ``edge_t1_count`` after the event),
        and for a T2 (``-1`` otherwise) ``cell`` (the extruded cell), ``cell_type`` (its
        type index into ``tissue.type_names``) and ``nb_a, nb_b, nb_c`` (its three
        neighbours, which lost a side each).
        """
        self.flush()
        data = np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(_LOG_COLUMNS)))
        df = pd.DataFrame(data, columns=list(_LOG_COLUMNS))
        for c in ("tissue", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "attempt", "cell", "cell_type", "nb_a",
                  "nb_b", "nb_c"):
            df[c] = df[c].astype(np.int64)
        df["policy"] = pd.Categorical.from_codes(df["policy"].astype(np.int64), categories=list(POLICIES))
        df["kind"] = pd.Categorical.from_codes(df["kind"].astype(np.int64), categories=list(KINDS))
        return df.sort_values(["tissue", "time", "edge"], kind="stable").reset_index(drop=True)


# --------------------------------------------------------------- the kernel
def eligible_edges(tissue: Tissue) -> torch.Tensor:
    """``[B, E]`` bool, live edges that may take part in a T1 or a merge at all.

    Both cells of the edge have at least 4 sides and both vertices are free and interior.
    Short edges are filtered by this before they compete for the ``max_events`` candidate
    slots, so a short edge that can never be resolved (a side of a triangle, an edge at
    the fixed boundary) does not hold a slot for ever and block the others.
    """
    B = tissue.batch_size
    face, origin = tissue.face.long(), tissue.origin.long()
    ok_v = tissue.free.any(-1) & ~tissue.boundary_vertex
    ok_h = (face >= 0) & (tissue.sides.gather(1, face.clamp_min(0)) >= 4) & ok_v.gather(1, origin)
    return tissue.edge_alive & ok_h.view(B, -1, 2).all(-1)


def _resolve(
    tissue: Tissue,
    short: torch.Tensor,
    lengths: torch.Tensor,
    policy: torch.Tensor,
    length_factor: float,
    stoch: StochasticResolution,
    max_events: int,
    rounds: int,
    max_valence: int,
) -> tuple[Tissue, torch.Tensor]:
    """Resolve the short edges ``short`` ``[B, E]`` (lengths ``[B, E]``) of every tissue.

    ``policy`` ``[B]`` holds each tissue's policy code. Returns the new tissue, the
    event-log rows ``[B * M, 16]`` (the last column flags the real events) and ``[B]`` the
    T1s refused because a cell would exceed ``max_sides`` (that tissue stops: failed,
    reason "loop overflow").
    """
    j = _junctions(tissue, short, policy, stoch, max_events, max_valence)
    _choose(tissue, j, lengths, stoch, rounds)
    x_new = _new_positions(tissue, j, length_factor, stoch)
    new = _rewire(tissue, j, x_new)
    return new, _event_rows(tissue, j), j["no_room"].sum(1)


def _junctions(tissue: Tissue, short: torch.Tensor, policy: torch.Tensor, stoch: StochasticResolution,
               max_events: int, max_valence: int) -> dict[str, torch.Tensor]:
    """The first ``max_events`` short edges of each tissue ``[B, M]`` and their
    neighbourhoods: half-edges, vertices, the four cells, which may change and how."""
    B, E, K = tissue.batch_size, tissue.n_edges, tissue.max_sides
    nxt, org, face = tissue.next.long(), tissue.origin.long(), tissue.face.long()
    M = min(max_events, E)
    e, cand = compact(short, M)
    h = 2 * e.clamp_min(0)
    t = h + 1
    hn, tn = gather_at(nxt, h), gather_at(nxt, t)
    hp, tp = prev_half_edge(nxt, h, K + 1), prev_half_edge(nxt, t, K + 1)
    i, j = gather_at(org, h), gather_at(org, t)
    A, Bc = gather_at(face, h), gather_at(face, t)
    Cc, D = gather_at(face, tn ^ 1), gather_at(face, hn ^ 1)
    out_i, faces_i, closed_i, inner_i = walk_vertex(nxt, face, h, max_valence)
    out_j, faces_j, closed_j, inner_j = walk_vertex(nxt, face, t, max_valence)
    three_i = closed_i & (out_i[..., 3:] < 0).all(-1) & (out_i[..., 2] >= 0)
    three_j = closed_j & (out_j[..., 3:] < 0).all(-1) & (out_j[..., 2] >= 0)
    free = tissue.free.any(-1)
    movable = gather_at(free, i) & gather_at(free, j) & closed_i & closed_j & inner_i & inner_j
    four = torch.stack([A, Bc, Cc, D], -1)
    sides = sides_of(tissue, four)
    distinct = (A != Bc) & (A != Cc) & (A != D) & (Bc != Cc) & (Bc != D) & (Cc != D)
    pol = policy.unsqueeze(1).expand(B, M)
    now = tissue.t.unsqueeze(1)
    window = torch.clamp_min(stoch.window_steps * tissue.dt, stoch.window_time).unsqueeze(1)
    recent = (pol == STOCHASTIC) & (now - gather_at(tissue.edge_t1_time, e) <= window)
    is_merge = pol == MERGE
    if stoch.merge_after is not None:
        is_merge = is_merge | (recent & (gather_at(tissue.edge_t1_count, e) >= stoch.merge_after))
    roomy = (sides[..., 2] < K) & (sides[..., 3] < K)
    basic = cand & movable & (sides[..., 0] >= 4) & (sides[..., 1] >= 4) & (A != Bc)
    ok = basic & (is_merge | (three_i & three_j & distinct & roomy))
    no_room = basic & ~is_merge & three_i & three_j & distinct & ~roomy
    return dict(e=e, h=h, t=t, hn=hn, tn=tn, hp=hp, tp=tp, i=i, j=j, A=A, Bc=Bc, Cc=Cc, D=D, out_j=out_j,
                cells=torch.cat([faces_i, faces_j], -1), four=four, pol=pol, now=now, recent=recent,
                is_merge=is_merge, ok=ok, no_room=no_room, nxt=nxt, org=org, face=face)


def _choose(tissue: Tissue, j: dict[str, torch.Tensor], lengths: torch.Tensor, stoch: StochasticResolution,
            rounds: int) -> None:
    """Add to ``j`` the events of this pass: a non-conflicting set (a candidate touches every
    cell around its two vertices; shortest first), split into T1s, kept and merges, with
    the stochastic resolution's draws ``u [B, M, 4]``."""
    B, M = j["e"].shape
    length = gather_at(lengths, j["e"])
    order = torch.argsort(torch.where(j["ok"], length, math.inf), dim=1, stable=True)
    key = torch.empty_like(order).scatter_(1, order, torch.arange(M, device=tissue.device).expand(B, M))
    ev = select_disjoint(j["cells"], j["ok"], key, tissue.n_cells, rounds)
    stubborn = ev & j["recent"] & ~j["is_merge"]
    u = rng.uniform(tissue.seed, tissue.rng_counter, (M, 4), tissue.dtype)
    flip = ~stubborn | (u[..., 0] < stoch.flip_probability)
    j.update(length=length, ev=ev, stubborn=stubborn, u=u, t1=ev & ~j["is_merge"] & flip,
             kept=ev & ~j["is_merge"] & ~flip, merge=ev & j["is_merge"])


def _new_positions(tissue: Tissue, j: dict[str, torch.Tensor], length_factor: float,
                   stoch: StochasticResolution) -> torch.Tensor:
    """``[B, V, 3]`` positions after the events: the new edge keeps the old midpoint, points
    along ``centroid(A) − centroid(B)`` (T1) or ``centroid(C) − centroid(D)`` (kept), possibly
    rotated and stretched (stochastic); a merge puts both vertices at the midpoint."""
    x, i, jj, t1, stubborn, u = tissue.x, j["i"], j["j"], j["t1"], j["stubborn"], j["u"]
    B, M = i.shape
    moved = t1 | j["kept"]
    xi, xj = x.gather(1, i.unsqueeze(-1).expand(B, M, 3)), x.gather(1, jj.unsqueeze(-1).expand(B, M, 3))
    mid = 0.5 * (xi + xj)
    cen, varea = sub_geometry(tissue, j["four"])
    d_t1 = normalize(cen[..., 0, :] - cen[..., 1, :])
    d_kept = normalize(cen[..., 2, :] - cen[..., 3, :])
    d = torch.where(t1.unsqueeze(-1), d_t1, d_kept)
    axis = normalize(varea.sum(-2))
    angle = torch.where(stubborn, math.radians(stoch.max_angle) * (2 * u[..., 1] - 1), 0.0)
    d = normalize(rotate(d, axis, angle))
    factor = length_factor * torch.where(stubborn, 1 + stoch.length_spread * u[..., 2], 1.0)
    half = (0.5 * factor * j["length"]).unsqueeze(-1) * d
    pi = torch.where(moved.unsqueeze(-1), mid + half, mid)
    pj = torch.where(moved.unsqueeze(-1), mid - half, mid)
    fr_i = tissue.free.gather(1, i.unsqueeze(-1).expand(B, M, 3))
    fr_j = tissue.free.gather(1, jj.unsqueeze(-1).expand(B, M, 3))
    pi, pj = torch.where(fr_i, pi, xi), torch.where(fr_j, pj, xj)
    return scatter_at(x, torch.stack([i, jj], -1), torch.stack([pi, pj], -2), j["ev"].unsqueeze(-1).expand(B, M, 2))


def _rewire(tissue: Tissue, j: dict[str, torch.Tensor], x_new: torch.Tensor) -> Tissue:
    """The new tissue: T1 and merge slots rewired (one batch of scatters per array), loops
    of the touched cells rebuilt, junction bookkeeping and counters updated."""
    h, t, hn, tn, hp, tp, i, A, Bc = (j[k] for k in ("h", "t", "hn", "tn", "hp", "tp", "i", "A", "Bc"))
    t1, merge, ev, e, u, cells = j["t1"], j["merge"], j["ev"], j["e"], j["u"], j["cells"]
    B, M = h.shape
    K = tissue.max_sides
    m1, mm = t1.unsqueeze(-1), merge.unsqueeze(-1)
    next_idx = torch.stack([hp, tp, hn ^ 1, h, tn ^ 1, t], -1)
    next_val_t1 = torch.stack([hn, tn, h, tp ^ 1, t, hp ^ 1], -1)
    next_val_mg = torch.stack([hn, tn, hn ^ 1, h, tn ^ 1, t], -1)
    slot = torch.arange(6, device=tissue.device)
    keep_mg = (slot != 2) & (slot != 4)  # a merge writes next[hp], next[tp], next[h], next[t]
    next_val = torch.where(m1, next_val_t1, next_val_mg)
    # merged edges point to themselves (dead): next[h] = h, next[t] = t
    next_val = torch.where(mm & (slot == 3), h.unsqueeze(-1), next_val)
    next_val = torch.where(mm & (slot == 5), t.unsqueeze(-1), next_val)
    next_ok = m1.expand(B, M, 6) | (mm & keep_mg)
    nxt_new = scatter_at(j["nxt"], next_idx, next_val, next_ok)
    # origins: T1 moves hn to i and tn to j; a merge moves every half-edge leaving j to i
    out_j = j["out_j"]
    org_idx = torch.cat([torch.stack([hn, tn], -1), out_j], -1)
    org_val = torch.cat([torch.stack([i, j["j"]], -1), i.unsqueeze(-1).expand_as(out_j)], -1)
    org_ok = torch.cat([m1.expand(B, M, 2), mm & (out_j >= 0)], -1)
    org_new = scatter_at(j["org"], org_idx, org_val, org_ok)
    face_new = scatter_at(j["face"], torch.stack([h, t], -1), torch.stack([j["D"], j["Cc"]], -1), m1.expand(B, M, 2))
    fs = tissue.face_start.long()
    fs_a = torch.where(gather_at(fs, A) == h, hn, gather_at(fs, A))
    fs_b = torch.where(gather_at(fs, Bc) == t, tn, gather_at(fs, Bc))
    fs_new = scatter_at(fs, torch.stack([A, Bc], -1), torch.stack([fs_a, fs_b], -1),
                        (t1 | merge).unsqueeze(-1).expand(B, M, 2))
    # loops of the touched cells only
    changed = (t1 | merge).unsqueeze(-1) & (cells >= 0)
    touched = torch.where(changed, cells, 0).view(B, -1)
    loops, loop_he, overflow = build_loops(org_new, nxt_new, gather_at(fs_new, touched), K)
    loops_new = scatter_at(tissue.loops, touched, loops, changed.view(B, -1))
    loop_he_new = scatter_at(tissue.loop_he, touched, loop_he, changed.view(B, -1))
    overflow = (overflow | j["no_room"].any(1)) & (tissue.status == RUNNING)
    # bookkeeping
    count = gather_at(tissue.edge_t1_count.long(), e) + 1
    j["count"] = count
    return tissue.replace(
        x=x_new, origin=org_new.to(torch.int32), next=nxt_new.to(torch.int32), face=face_new.to(torch.int32),
        face_start=fs_new.to(torch.int32), loops=loops_new, loop_he=loop_he_new,
        vertex_alive=scatter_at(tissue.vertex_alive, j["j"], torch.zeros_like(merge), merge),
        edge_alive=scatter_at(tissue.edge_alive, e, torch.zeros_like(merge), merge),
        edge_noise=scatter_at(tissue.edge_noise, e, 2 * u[..., 3] - 1, t1),
        edge_t1_count=scatter_at(tissue.edge_t1_count, e, count, ev),
        edge_t1_time=scatter_at(tissue.edge_t1_time, e, j["now"].expand(B, M), ev),
        n_t1=tissue.n_t1 + t1.sum(1), rng_counter=tissue.rng_counter + ev.any(1),
        status=torch.where(overflow, FAILED, tissue.status),
        reason=torch.where(overflow, REASON_OVERFLOW, tissue.reason),
    )


def _event_rows(tissue: Tissue, j: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[B * M, 16]`` event-log rows of the pass (the last column flags real events)."""
    t1, kept, merge, A, Bc = j["t1"], j["kept"], j["merge"], j["A"], j["Bc"]
    B, M = t1.shape
    kind = torch.where(t1, KIND_T1, torch.where(kept, KIND_KEPT, KIND_MERGE))
    none = torch.full_like(A, -1)
    cols = [
        torch.arange(B, device=tissue.device).unsqueeze(1).expand(B, M), j["now"].expand(B, M), j["e"],
        torch.where(t1 | merge, A, none), torch.where(t1 | merge, Bc, none),
        torch.where(t1, j["Cc"], none), torch.where(t1, j["D"], none), j["pol"], kind, j["count"], none, none, none,
        none, none, j["ev"],
    ]
    return torch.stack([c.to(torch.float64) for c in cols], -1).view(B * M, len(cols))


# ----------------------------------------------------------- forced changes
def transition(tissue: Tissue, edges: torch.Tensor | Sequence[int], policy: str = "intercalate",
               new_length_factor: float = 2.2, max_valence: int = 8) -> tuple[Tissue, pd.DataFrame]:
    """Carry out a T1 (or a merge) on given edges now, whatever their length.

    Args:
        edges: ``[B]`` or ``[B, n]`` edge ids per tissue (``-1``: none). Edges that fail the
            conditions of the policy (see the module docstring) or conflict with an
            earlier-listed shorter one are skipped.
        policy: ``"intercalate"`` or ``"merge"``.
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
    new, rows, _ = _resolve(tissue, short, edge_lengths(tissue), code, new_length_factor, StochasticResolution(),
                         max(1, ids.shape[1]), 3, max_valence)
    log = T1Pass(policy)
    log._log(rows)
    return new, log.events()


# --------------------------------------------------------------- invariants
def euler_characteristic(tissue: Tissue) -> torch.Tensor:
    """``[B]`` ``V − E + F`` over live vertices, live edges and live cells (1 for a disc)."""
    return tissue.vertex_alive.sum(1) - tissue.edge_alive.sum(1) + tissue.cell_alive.sum(1)


def topology_problems(tissue: Tissue, euler: torch.Tensor | None = None) -> list[str]:
    """Every violated mesh invariant, as messages naming the tissue and item (empty: valid).

    Checked over live half-edges: ``next`` is a permutation of them; the head of ``h`` is
    the origin of ``next[h]`` (so twins run in opposite directions: one orientation); a
    face's half-edges all lie on its one loop of ≥ 3 sides, which the padded loops match;
    every live edge separates two different cells or a cell and the outside; live edges
    use live vertices; the Euler characteristic equals ``euler`` (``[B]``) when given.
    """
    problems: list[str] = []
    B, H, C = tissue.batch_size, tissue.origin.shape[1], tissue.n_cells
    nxt, org, face = tissue.next.long(), tissue.origin.long(), tissue.face.long()
    live = tissue.edge_alive.repeat_interleave(2, dim=1)
    twin = torch.arange(H, device=tissue.device) ^ 1

    def report(bad: torch.Tensor, what: str) -> None:
        for b, k in torch.nonzero(bad)[:5].tolist():
            problems.append(f"tissue {b}: {what} (index {k})")

    report(live & ~gather_at(live, nxt), "next leads to a dead half-edge")
    hits = torch.zeros(B, H, dtype=torch.long, device=tissue.device).scatter_add_(1, nxt, live.long())
    report(live & (hits != 1), "half-edge is not the next of exactly one half-edge")
    head = org.gather(1, twin.expand(B, H))
    report(live & (gather_at(org, nxt) != head), "origin of next[h] is not the head of h")
    report(live & (gather_at(face, nxt) != face), "next[h] lies in another face")
    report(tissue.edge_alive & (tissue.edge_faces[..., 0] == tissue.edge_faces[..., 1]),
           "edge has the same face on both sides")
    report(live & ~gather_at(tissue.vertex_alive, org), "live half-edge starts at a dead vertex")
    report(live & (org == head), "edge joins a vertex to itself")
    loops, loop_he, overflow = build_loops(tissue.origin, tissue.next, tissue.face_start, tissue.max_sides)
    report(overflow.unsqueeze(1), "a cell loop does not close within max_sides")
    report((loops != tissue.loops).any(-1) | (loop_he != tissue.loop_he).any(-1), "padded loop is out of date")
    sides = (loop_he >= 0).sum(-1)
    alive = tissue.cell_alive
    report(alive & (sides < 3), "cell has fewer than 3 sides")
    report(~alive & (sides > 0), "dead cell has a loop")
    own = gather_at(face, tissue.face_start.long()) == torch.arange(C, device=tissue.device)
    report(alive & ~own, "face_start not in its cell")
    per_face = torch.zeros(B, C + 1, dtype=torch.long, device=tissue.device)
    per_face.scatter_add_(1, torch.where(live & (face >= 0), face, C), torch.ones_like(face))
    report(per_face[:, :C] != sides, "cell has half-edges off its loop")
    if euler is not None:
        chi = euler_characteristic(tissue)
        report((chi != euler.to(chi.device)).unsqueeze(1), f"Euler characteristic changed to {chi.tolist()}")
    return problems


def check_topology(tissue: Tissue, euler: torch.Tensor | None = None) -> None:
    """Raise :class:`TopologyError` listing the violated invariants (see :func:`topology_problems`)."""
    problems = topology_problems(tissue, euler)
    if problems:
        raise TopologyError("invalid mesh after a topology change: " + "; ".join(problems[:10]))


__all__ = [
    "KINDS", "POLICIES", "NoPatchError", "PinchCriterion", "StochasticResolution", "T1Pass", "ThresholdError",
    "TopologyError", "UnknownPolicyError", "check_topology", "euler_characteristic", "topology_problems",
    "transition",
]
