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
from .geometry import edge_lengths, geometry, tissue_geometry
from .params import Params
from .patterning import Pattern
from .tissue import COLLAPSED, FAILED, PINCHED, REASON_OVERFLOW, RUNNING, Tissue, build_loops

POLICIES = ("intercalate", "merge", "stochastic")
INTERCALATE, MERGE, STOCHASTIC = 0, 1, 2
#: Event kinds of the log: a T1, a stochastic attempt that kept the neighbours, a merge.
KINDS = ("t1", "kept", "merge")
KIND_T1, KIND_KEPT, KIND_MERGE = 0, 1, 2

_LOG_COLUMNS = ("tissue", "time", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "policy", "kind", "attempt")


class ThresholdError(ConfigError):
    """A T1 threshold (or a factor of it) is not a positive number."""


class UnknownPolicyError(ConfigError):
    """A topology policy name is not one of :data:`POLICIES`."""


class NoPatchError(ConfigError):
    """A pinch-off criterion was given for a tissue that has no patch cells."""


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


@dataclass(frozen=True)
class PinchCriterion:
    """When a patch bounded by a ring of edges pinches off, or collapses in the plane.

    The *ring* is the set of live interior edges between a cell of type ``patch`` and a
    cell of another type; ``L_ring`` its total length; ``A_patch`` the total (3D) area of
    the patch cells.

    * **pinched**: ``L_ring ≤ neck_fraction · 2 √(π A_patch)``. ``2 √(π A)`` is the
      perimeter of a flat disc of area ``A``; by the isoperimetric inequality a flat patch
      always has ``L_ring ≥ 2 √(π A_patch)``, so the criterion only fires once the patch has
      left the plane and its neck (the ring) has closed to a small fraction of the patch's
      size: the patch would detach from the sheet.
    * **collapsed** (in-plane, DESIGN.md §8): the mean patch cell area is below
      ``collapse_fraction`` times the mean preferred area ``A0`` of the patch cells while
      the patch is flat (every patch vertex within ``flat_height`` of the mean height of the
      fixed vertices). ``collapse_fraction = 0`` disables it.

    Either stops the tissue with status ``PINCHED`` / ``COLLAPSED``. The test runs every
    ``every`` calls of the pass (it needs the cell areas).
    """

    patch: str = "patch"
    neck_fraction: float = 0.1
    collapse_fraction: float = 0.1
    flat_height: float = 0.05
    every: int = 10

    def __post_init__(self) -> None:
        if not 0 < self.neck_fraction < 1:
            raise ConfigError(f"neck_fraction must lie in (0, 1), got {self.neck_fraction}")
        if not 0 <= self.collapse_fraction < 1:
            raise ConfigError(f"collapse_fraction must lie in [0, 1), got {self.collapse_fraction}")
        if self.flat_height < 0:
            raise ConfigError(f"flat_height must be >= 0, got {self.flat_height}")
        if self.every < 1:
            raise ConfigError(f"every must be >= 1, got {self.every}")

    def validate(self, tissue: Tissue) -> None:
        """Raise :class:`NoPatchError` unless every tissue has a cell of type ``patch``."""
        if self.patch not in tissue.type_names:
            raise NoPatchError(f"pinch criterion needs cells of type {self.patch!r}, but the tissue's types are "
                               f"{tissue.type_names}; build the sheet with a patch (hex_sheet(patch_radius=...)) "
                               "or drop the criterion")
        k = tissue.type_names.index(self.patch)
        has = (tissue.cell_type == k).any(1)
        if not bool(has.all()):
            bad = torch.nonzero(~has).flatten().tolist()
            raise NoPatchError(f"tissues {bad} have no cell of type {self.patch!r} for the pinch criterion; "
                               "give them a patch (e.g. a larger patch_radius) or drop the criterion")

    def measure(self, tissue: Tissue, A0: float | torch.Tensor) -> dict[str, torch.Tensor]:
        """Ring length, patch area, mean patch area / A0 and patch height, each ``[B]``."""
        k = tissue.type_names.index(self.patch)
        g = tissue_geometry(tissue)
        patch = tissue.cell_type == k
        pf = patch.to(tissue.dtype)
        area = (g.area * pf).sum(1)
        n_patch = pf.sum(1).clamp_min(1)
        A0 = torch.as_tensor(A0, dtype=tissue.dtype, device=tissue.device).expand_as(g.area)
        rel_area = area / (A0 * pf).sum(1).clamp_min(torch.finfo(tissue.dtype).tiny)
        faces = tissue.edge_faces.long()
        is_patch = patch.gather(1, faces.clamp_min(0).flatten(1)).view_as(faces) & (faces >= 0)
        ring = (is_patch[..., 0] ^ is_patch[..., 1]) & (faces >= 0).all(-1) & tissue.edge_alive
        ring_length = (edge_lengths(tissue) * ring).sum(1)
        fixed = (~tissue.free[..., 2]).to(tissue.dtype)
        z_ref = (tissue.x[..., 2] * fixed).sum(1) / fixed.sum(1).clamp_min(1)
        z = (g.first.unsqueeze(2) + g.loop_x)[..., 2]
        height = ((z - z_ref.view(-1, 1, 1)).abs() * pf.unsqueeze(-1)).flatten(1).amax(1)
        return {"ring_length": ring_length, "ring_edges": ring.sum(1), "patch_area": area,
                "relative_area": rel_area, "height": height, "n_patch": n_patch}

    def apply(self, tissue: Tissue, A0: float | torch.Tensor) -> Tissue:
        """Mark running tissues that pinched off or collapsed (tensor ops only)."""
        m = self.measure(tissue, A0)
        run = tissue.status == RUNNING
        disc = 2.0 * torch.sqrt(math.pi * m["patch_area"])
        pinched = run & (m["ring_edges"] > 0) & (m["ring_length"] <= self.neck_fraction * disc)
        collapsed = run & ~pinched & (m["relative_area"] < self.collapse_fraction) & (m["height"] <= self.flat_height)
        status = torch.where(pinched, PINCHED, torch.where(collapsed, COLLAPSED, tissue.status))
        return tissue.replace(status=status)


# -------------------------------------------------------------- small helpers
def _g(a: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather ``a[b, idx[b, ...]]`` for ``a`` ``[B, N]`` and any ``idx`` ``[B, ...]`` (``-1`` -> 0)."""
    shape = idx.shape
    return a.gather(1, idx.clamp_min(0).reshape(shape[0], -1)).view(shape)


def _scatter(a: torch.Tensor, idx: torch.Tensor, val: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """A copy of ``a`` ``[B, N, *tail]`` with ``a[b, idx] = val`` where ``valid``.

    ``idx`` and ``valid`` have one shape ``[B, ...]``, ``val`` is ``[B, ..., *tail]``.
    Invalid entries go to a dump slot ``N`` that is dropped afterwards, so they never race
    with a valid write to the same slot.
    """
    B, N = a.shape[:2]
    tail = a.shape[2:]
    ext = torch.cat([a, a[:, :1]], 1)
    where = torch.where(valid, idx, N).reshape(B, -1)
    p = where.shape[1]
    if tail:
        where = where.view(B, p, *([1] * len(tail))).expand(B, p, *tail)
    ext.scatter_(1, where, val.reshape(B, p, *tail).to(a.dtype))
    return ext[:, :N].contiguous()


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)


def _rotate(d: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues rotation of vectors ``d`` ``[..., 3]`` about unit ``axis`` by ``angle`` (rad)."""
    c, s = torch.cos(angle).unsqueeze(-1), torch.sin(angle).unsqueeze(-1)
    return d * c + torch.linalg.cross(axis, d) * s + axis * (axis * d).sum(-1, keepdim=True) * (1 - c)


def _walk_vertex(nxt: torch.Tensor, face: torch.Tensor, h: torch.Tensor, steps: int
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Rotate around the origin of half-edges ``h`` ``[B, M]``: ``h, next[h^1], ...``.

    Returns the outgoing half-edges ``[B, M, steps]`` (``-1`` after the loop closed), their
    faces (``-1`` there too), whether the loop closed within ``steps`` and whether every
    face around the vertex is a cell (the vertex is interior).
    """
    out, faces = [], []
    x = h
    closed = torch.zeros_like(h, dtype=torch.bool)
    interior = torch.ones_like(h, dtype=torch.bool)
    for _ in range(steps):
        out.append(torch.where(closed, -1, x))
        f = _g(face, x)
        faces.append(torch.where(closed, -1, f))
        interior = interior & (closed | (f >= 0))
        x = _g(nxt, x ^ 1)
        closed = closed | (x == h)
    return torch.stack(out, -1), torch.stack(faces, -1), closed, interior


def _prev(nxt: torch.Tensor, h: torch.Tensor, steps: int) -> torch.Tensor:
    """The half-edge before ``h`` around its face, found within ``steps`` hops."""
    x, p = h, h
    for _ in range(steps):
        nx = _g(nxt, x)
        p = torch.where(nx == h, x, p)
        x = nx
    return p


def _sides(tissue: Tissue, cells: torch.Tensor) -> torch.Tensor:
    """Number of sides of ``cells`` ``[B, ...]`` (from the padded loops)."""
    B, K = tissue.batch_size, tissue.max_sides
    idx = cells.clamp_min(0).reshape(B, -1, 1).expand(-1, -1, K)
    return (tissue.loop_he.gather(1, idx) >= 0).sum(-1).view(cells.shape)


def _sub_geometry(tissue: Tissue, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centroids and vector areas ``[B, ..., 3]`` of ``cells`` ``[B, ...]`` only."""
    B, K = tissue.batch_size, tissue.max_sides
    idx = cells.clamp_min(0).reshape(B, -1, 1).expand(-1, -1, K)
    loops, mask = tissue.loops.gather(1, idx), tissue.loop_he.gather(1, idx) >= 0
    g = geometry(tissue.x, loops, mask)
    return g.centroids(mask).view(*cells.shape, 3), g.vector_area.view(*cells.shape, 3)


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
        short = (length < self.thresholds(tissue, params)) & eligible_edges(tissue)
        short = short & (tissue.status == RUNNING).unsqueeze(1)
        skip = tissue.device.type == "cpu" if self.skip_idle is None else self.skip_idle
        if not (skip and not bool(short.any())):
            tissue, log = _resolve(tissue, short, length, self.policy_codes(tissue), self.new_length_factor,
                                   self.stochastic, self.max_events, self.rounds, self.max_valence)
            self._log(log)
        self._calls += 1
        if self.pinch is not None and self._calls % self.pinch.every == 0:
            tissue = self.pinch.apply(tissue, params.A0)
        if self.debug:
            check_topology(tissue, euler=self._euler)
        if self._calls % self.flush_every == 0:
            self.flush()
        return tissue

    # ------------------------------------------------------------ event log
    def _log(self, rows: torch.Tensor) -> None:
        """Append event rows ``[B * M, 11]`` (last column: valid) to the device buffer."""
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
        one), ``policy`` (name), ``kind`` (``"t1"``, ``"kept"`` or ``"merge"``) and
        ``attempt`` (the junction's attempt number, its ``edge_t1_count`` after the event).
        """
        self.flush()
        data = np.concatenate(self._chunks) if self._chunks else np.zeros((0, len(_LOG_COLUMNS)))
        df = pd.DataFrame(data, columns=list(_LOG_COLUMNS))
        for c in ("tissue", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "attempt"):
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


def _candidates(short: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Compact the first ``m`` true entries of ``short`` ``[B, E]`` into ``[B, m]`` edge ids."""
    B, E = short.shape
    pos = torch.cumsum(short, 1) - 1
    slot = torch.where(short & (pos < m), pos, m)
    ids = torch.full((B, m + 1), -1, dtype=torch.int64, device=short.device)
    ids.scatter_(1, slot, torch.arange(E, device=short.device).expand(B, E))
    ids = ids[:, :m]
    return ids, ids >= 0


def _select(cells: torch.Tensor, valid: torch.Tensor, key: torch.Tensor, n_cells: int, rounds: int) -> torch.Tensor:
    """Greedy non-conflicting subset: no two chosen candidates share a cell.

    Args:
        cells: ``[B, M, S]`` cells each candidate touches (``-1`` padding).
        valid: ``[B, M]`` candidates. key: ``[B, M]`` distinct priorities (low first).
    Returns ``[B, M]`` bool, the winners.
    """
    B, M, S = cells.shape
    big = torch.iinfo(torch.int64).max
    idx = torch.where(cells >= 0, cells, n_cells).view(B, M * S)
    pad = cells < 0
    win = torch.zeros_like(valid)
    open_ = valid
    for _ in range(rounds):
        k = torch.where(open_, key, big).unsqueeze(-1).expand(B, M, S).reshape(B, M * S)
        claim = torch.full((B, n_cells + 1), big, dtype=torch.int64, device=cells.device)
        claim.scatter_reduce_(1, idx, k, "amin")
        held = (claim.gather(1, idx).view(B, M, S) == key.unsqueeze(-1)) | pad
        new = open_ & held.all(-1)
        win = win | new
        blocked = torch.zeros((B, n_cells + 1), dtype=torch.int64, device=cells.device)
        blocked.scatter_add_(1, idx, new.unsqueeze(-1).expand(B, M, S).reshape(B, M * S).long())
        open_ = open_ & ~win & ~((blocked.gather(1, idx).view(B, M, S) > 0) & ~pad).any(-1)
    return win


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

    ``policy`` ``[B]`` holds each tissue's policy code. Returns the new tissue and the
    event-log rows ``[B * M, 11]`` (the last column flags the real events).
    """
    B, E, C, K = tissue.batch_size, tissue.n_edges, tissue.n_cells, tissue.max_sides
    dev, dt_ = tissue.device, tissue.dtype
    nxt, org, face = tissue.next.long(), tissue.origin.long(), tissue.face.long()
    M = min(max_events, E)
    e, cand = _candidates(short, M)
    h = 2 * e.clamp_min(0)
    t = h + 1
    hn, tn = _g(nxt, h), _g(nxt, t)
    hp, tp = _prev(nxt, h, K + 1), _prev(nxt, t, K + 1)
    i, j = _g(org, h), _g(org, t)
    A, Bc = _g(face, h), _g(face, t)
    Cc, D = _g(face, tn ^ 1), _g(face, hn ^ 1)
    out_i, faces_i, closed_i, inner_i = _walk_vertex(nxt, face, h, max_valence)
    out_j, faces_j, closed_j, inner_j = _walk_vertex(nxt, face, t, max_valence)
    three_i = closed_i & (out_i[..., 3:] < 0).all(-1) & (out_i[..., 2] >= 0)
    three_j = closed_j & (out_j[..., 3:] < 0).all(-1) & (out_j[..., 2] >= 0)
    free = tissue.free.any(-1)
    movable = _g(free, i) & _g(free, j) & closed_i & closed_j & inner_i & inner_j
    four = torch.stack([A, Bc, Cc, D], -1)
    sides = _sides(tissue, four)
    distinct = (A != Bc) & (A != Cc) & (A != D) & (Bc != Cc) & (Bc != D) & (Cc != D)
    pol = policy.unsqueeze(1).expand(B, M)
    now = tissue.t.unsqueeze(1)
    window = torch.clamp_min(stoch.window_steps * tissue.dt, stoch.window_time).unsqueeze(1)
    recent = (pol == STOCHASTIC) & (now - _g(tissue.edge_t1_time, e) <= window)
    is_merge = pol == MERGE
    if stoch.merge_after is not None:
        is_merge = is_merge | (recent & (_g(tissue.edge_t1_count, e) >= stoch.merge_after))
    ok_t1 = three_i & three_j & distinct & (sides[..., 2] < K) & (sides[..., 3] < K)
    ok = cand & movable & (sides[..., 0] >= 4) & (sides[..., 1] >= 4) & (A != Bc) & (is_merge | ok_t1)

    # conflicts: a candidate touches every cell around its two vertices
    cells = torch.cat([faces_i, faces_j], -1)
    length = _g(lengths, e)
    order = torch.argsort(torch.where(ok, length, math.inf), dim=1, stable=True)
    key = torch.empty_like(order).scatter_(1, order, torch.arange(M, device=dev).expand(B, M))
    ev = _select(cells, ok, key, C, rounds)

    # stochastic resolution of stubborn junctions
    stubborn = ev & recent & ~is_merge
    u = rng.uniform(tissue.seed, tissue.rng_counter, (M, 4), dt_)
    flip = ~stubborn | (u[..., 0] < stoch.flip_probability)
    t1 = ev & ~is_merge & flip
    kept = ev & ~is_merge & ~flip
    merge = ev & is_merge
    moved = t1 | kept

    # new positions of the two vertices
    x = tissue.x
    xi, xj = x.gather(1, i.unsqueeze(-1).expand(B, M, 3)), x.gather(1, j.unsqueeze(-1).expand(B, M, 3))
    mid = 0.5 * (xi + xj)
    cen, varea = _sub_geometry(tissue, four)
    d_t1 = _normalize(cen[..., 0, :] - cen[..., 1, :])
    d_kept = _normalize(cen[..., 2, :] - cen[..., 3, :])
    d = torch.where(t1.unsqueeze(-1), d_t1, d_kept)
    axis = _normalize(varea.sum(-2))
    angle = torch.where(stubborn, math.radians(stoch.max_angle) * (2 * u[..., 1] - 1), 0.0)
    d = _normalize(_rotate(d, axis, angle))
    factor = length_factor * torch.where(stubborn, 1 + stoch.length_spread * u[..., 2], 1.0)
    half = (0.5 * factor * length).unsqueeze(-1) * d
    pi = torch.where(moved.unsqueeze(-1), mid + half, mid)
    pj = torch.where(moved.unsqueeze(-1), mid - half, mid)
    fr_i = tissue.free.gather(1, i.unsqueeze(-1).expand(B, M, 3))
    fr_j = tissue.free.gather(1, j.unsqueeze(-1).expand(B, M, 3))
    pi, pj = torch.where(fr_i, pi, xi), torch.where(fr_j, pj, xj)
    x_new = _scatter(x, torch.stack([i, j], -1), torch.stack([pi, pj], -2), ev.unsqueeze(-1).expand(B, M, 2))

    # rewiring: T1 and merge slots, one batch of scatters each array
    m1, mm = t1.unsqueeze(-1), merge.unsqueeze(-1)
    next_idx = torch.stack([hp, tp, hn ^ 1, h, tn ^ 1, t], -1)
    next_val_t1 = torch.stack([hn, tn, h, tp ^ 1, t, hp ^ 1], -1)
    next_val_mg = torch.stack([hn, tn, hn ^ 1, h, tn ^ 1, t], -1)
    slot = torch.arange(6, device=dev)
    keep_mg = (slot != 2) & (slot != 4)  # a merge writes next[hp], next[tp], next[h], next[t]
    next_val = torch.where(m1, next_val_t1, next_val_mg)
    # merged edges point to themselves (dead): next[h] = h, next[t] = t
    next_val = torch.where(mm & (slot == 3), h.unsqueeze(-1), next_val)
    next_val = torch.where(mm & (slot == 5), t.unsqueeze(-1), next_val)
    next_ok = m1.expand(B, M, 6) | (mm & keep_mg)
    nxt_new = _scatter(nxt, next_idx, next_val, next_ok)

    # origins: T1 moves hn to i and tn to j; a merge moves every half-edge leaving j to i
    org_idx = torch.cat([torch.stack([hn, tn], -1), out_j], -1)
    org_val = torch.cat([torch.stack([i, j], -1), i.unsqueeze(-1).expand_as(out_j)], -1)
    org_ok = torch.cat([m1.expand(B, M, 2), mm & (out_j >= 0)], -1)
    org_new = _scatter(org, org_idx, org_val, org_ok)

    face_new = _scatter(face, torch.stack([h, t], -1), torch.stack([D, Cc], -1), m1.expand(B, M, 2))
    fs = tissue.face_start.long()
    fs_a = torch.where(_g(fs, A) == h, hn, _g(fs, A))
    fs_b = torch.where(_g(fs, Bc) == t, tn, _g(fs, Bc))
    fs_new = _scatter(fs, torch.stack([A, Bc], -1), torch.stack([fs_a, fs_b], -1),
                      (t1 | merge).unsqueeze(-1).expand(B, M, 2))

    # loops of the touched cells only
    changed = (t1 | merge).unsqueeze(-1) & (cells >= 0)
    touched = torch.where(changed, cells, 0).view(B, -1)
    loops, loop_he, overflow = build_loops(org_new, nxt_new, _g(fs_new, touched), K)
    loops_new = _scatter(tissue.loops, touched, loops, changed.view(B, -1))
    loop_he_new = _scatter(tissue.loop_he, touched, loop_he, changed.view(B, -1))
    overflow = overflow & (tissue.status == RUNNING)

    # bookkeeping
    count = _g(tissue.edge_t1_count.long(), e) + 1
    edge_count = _scatter(tissue.edge_t1_count, e, count, ev)
    edge_time = _scatter(tissue.edge_t1_time, e, now.expand(B, M), ev)
    edge_noise = _scatter(tissue.edge_noise, e, 2 * u[..., 3] - 1, t1)
    edge_alive = _scatter(tissue.edge_alive, e, torch.zeros_like(merge), merge)
    vertex_alive = _scatter(tissue.vertex_alive, j, torch.zeros_like(merge), merge)
    drew = ev.any(1)
    new = tissue.replace(
        x=x_new, origin=org_new.to(torch.int32), next=nxt_new.to(torch.int32), face=face_new.to(torch.int32),
        face_start=fs_new.to(torch.int32), loops=loops_new, loop_he=loop_he_new,
        vertex_alive=vertex_alive, edge_alive=edge_alive, edge_noise=edge_noise,
        edge_t1_count=edge_count, edge_t1_time=edge_time, n_t1=tissue.n_t1 + t1.sum(1),
        rng_counter=tissue.rng_counter + drew,
        status=torch.where(overflow, FAILED, tissue.status),
        reason=torch.where(overflow, REASON_OVERFLOW, tissue.reason),
    )

    kind = torch.where(t1, KIND_T1, torch.where(kept, KIND_KEPT, KIND_MERGE))
    none = torch.full_like(A, -1)
    cols = [
        torch.arange(B, device=dev).unsqueeze(1).expand(B, M), now.expand(B, M), e,
        torch.where(t1 | merge, A, none), torch.where(t1 | merge, Bc, none),
        torch.where(t1, Cc, none), torch.where(t1, D, none), pol, kind, count, ev,
    ]
    rows = torch.stack([c.to(torch.float64) for c in cols], -1).view(B * M, len(cols))
    return new, rows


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
    new, rows = _resolve(tissue, short, edge_lengths(tissue), code, new_length_factor, StochasticResolution(),
                         max(1, ids.shape[1]), 3, max_valence)
    log = T1Pass(policy)
    log._log(rows)
    return new, log.events()


# --------------------------------------------------------------- invariants
def euler_characteristic(tissue: Tissue) -> torch.Tensor:
    """``[B]`` ``V − E + F`` over live vertices, live edges and cells (1 for a disc)."""
    return tissue.vertex_alive.sum(1) - tissue.edge_alive.sum(1) + tissue.n_cells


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

    report(live & ~_g(live, nxt), "next leads to a dead half-edge")
    hits = torch.zeros(B, H, dtype=torch.long, device=tissue.device).scatter_add_(1, nxt, live.long())
    report(live & (hits != 1), "half-edge is not the next of exactly one half-edge")
    head = org.gather(1, twin.expand(B, H))
    report(live & (_g(org, nxt) != head), "origin of next[h] is not the head of h")
    report(live & (_g(face, nxt) != face), "next[h] lies in another face")
    report(tissue.edge_alive & (tissue.edge_faces[..., 0] == tissue.edge_faces[..., 1]),
           "edge has the same face on both sides")
    report(live & ~_g(tissue.vertex_alive, org), "live half-edge starts at a dead vertex")
    report(live & (org == head), "edge joins a vertex to itself")
    loops, loop_he, overflow = build_loops(tissue.origin, tissue.next, tissue.face_start, tissue.max_sides)
    report(overflow.unsqueeze(1), "a cell loop does not close within max_sides")
    report((loops != tissue.loops).any(-1) | (loop_he != tissue.loop_he).any(-1), "padded loop is out of date")
    sides = (loop_he >= 0).sum(-1)
    report(sides < 3, "cell has fewer than 3 sides")
    report(_g(face, tissue.face_start.long()) != torch.arange(C, device=tissue.device), "face_start not in its cell")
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
