"""The T1 kernel: which edges may change and the batched resolution of the short ones.

:func:`resolve` runs steps 2–5 of the pass (see :mod:`torchvertex.topology`) on all
tissues at once: candidates, the non-conflicting set, the new positions and the rewiring,
with the event-log rows. It holds no state; :class:`~torchvertex.topology.T1Pass` calls it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .. import rng
from ..errors import ConfigError
from ..extrusion import crushed_triangles
from ..flipcheck import raises_energy
from ..geometry import edge_lengths
from ..halfedge import (
    compact,
    gather_at,
    normalize,
    prev_half_edges,
    rotate,
    scatter_at,
    select_disjoint,
    sides_of,
    sub_geometry,
    walk_vertex,
)
from ..params import Value
from ..patterning import Pattern
from ..tissue import FAILED, REASON_OVERFLOW, RUNNING, Tissue, build_loops

POLICIES = ("intercalate", "merge", "stochastic", "resolve")
INTERCALATE, MERGE, STOCHASTIC, RESOLVE = 0, 1, 2, 3
#: Event kinds of the log: a T1, a stochastic attempt that kept the neighbours, a merge,
#: a T2 extrusion, the split of a many-fold vertex (:mod:`.junctions`).
KINDS = ("t1", "kept", "merge", "t2", "split")
KIND_T1, KIND_KEPT, KIND_MERGE, KIND_T2, KIND_SPLIT = 0, 1, 2, 3, 4
#: Columns of an event-log row, in order (the kernel's rows carry a last "valid" flag).
LOG_COLUMNS = ("tissue", "time", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "policy", "kind", "attempt",
               "cell", "cell_type", "nb_a", "nb_b", "nb_c", "vertex", "valence_before", "valence_after")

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


# --------------------------------------------------------------- the kernel
def eligible_edges(tissue: Tissue, free_boundary: bool = False) -> torch.Tensor:
    """``[B, E]`` bool, live edges that may take part in a T1 or a merge at all.

    Both cells of the edge have at least 4 sides and both vertices are free and interior.
    With ``free_boundary`` a vertex may lie on the sheet's free edge (a free vertex with an
    outside half-edge) and one side of the edge may be the outside: a boundary T1
    (docs/physics.md §3.1). Short edges are filtered by this before they compete for the
    ``max_events`` candidate slots, so a short edge that can never be resolved (a side of a
    triangle, an edge at the fixed boundary) does not hold a slot for ever and block the others.
    """
    B = tissue.batch_size
    face, origin = tissue.face.long(), tissue.origin.long()
    movable = tissue.free.any(-1)
    ok_v = movable if free_boundary else movable & ~tissue.boundary_vertex
    roomy = tissue.sides.gather(1, face.clamp_min(0)) >= 4
    ok_c = (roomy & (face >= 0)) | ((face < 0) & free_boundary)
    ok_h = (ok_c & ok_v.gather(1, origin)).view(B, -1, 2)
    return tissue.edge_alive & ok_h.all(-1) & (face.view(B, -1, 2) >= 0).any(-1)


def t1_thresholds(tissue: Tissue, sigma: torch.Tensor, threshold: float | None, factor: float,
                  min_threshold: float) -> torch.Tensor:
    """``[B, E]`` T1 length of every edge: ``threshold``, or ``factor · |σ| · Δt`` (``sigma``
    broadcast to ``[B, E]``, ``factor = threshold_factor · mobility``) not below ``min_threshold``."""
    B, E = tissue.batch_size, tissue.n_edges
    if threshold is not None:
        return torch.full((B, E), float(threshold), dtype=tissue.dtype, device=tissue.device)
    sigma = sigma.to(dtype=tissue.dtype, device=tissue.device).abs().expand(B, E)
    return (factor * sigma * tissue.dt.unsqueeze(1)).clamp_min(min_threshold)


def detect(tissue: Tissue, sigma: torch.Tensor, threshold: float | None, factor: float, min_threshold: float,
           free_boundary: bool = False) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Edge lengths, thresholds (:func:`t1_thresholds`) and the short eligible edges of the
    running tissues, all ``[B, E]``: step 1 of the pass and the filter of step 2."""
    length = edge_lengths(tissue)
    limit = t1_thresholds(tissue, sigma, threshold, factor, min_threshold)
    short = (length < limit) & (tissue.status == RUNNING).unsqueeze(1) & eligible_edges(tissue, free_boundary)
    return length, limit, short


def t2_candidates(tissue: Tissue, threshold: torch.Tensor, length: torch.Tensor | None, A0: Value, t2_area: float,
                  free_boundary: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The crushed triangles due for extrusion and the blocked ones, ``[B, C]`` bool
    (:func:`~torchvertex.extrusion.crushed_triangles`), from the T1 thresholds ``[B, E]`` and
    the edge lengths ``[B, E]`` (``None``: measured here, a T1 moved vertices since)."""
    short = (edge_lengths(tissue) if length is None else length) < threshold
    return crushed_triangles(tissue, short, A0, t2_area, free_boundary)


def resolve(
    tissue: Tissue,
    short: torch.Tensor,
    lengths: torch.Tensor,
    policy: torch.Tensor,
    length_factor: float,
    stoch: StochasticResolution,
    max_events: int,
    rounds: int,
    max_valence: int,
    energy_rule: Pattern | None = None,
    free_boundary: bool = False,
) -> tuple[Tissue, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Resolve the short edges ``short`` ``[B, E]`` (lengths ``[B, E]``) of every tissue.

    ``policy`` ``[B]`` holds each tissue's policy code. Returns the new tissue, the
    event-log rows ``[B * M, 19]`` (the last column flags the real events) and ``[B]`` the
    T1s refused because a cell would exceed ``max_sides`` (that tissue stops: failed,
    reason "loop overflow"), and ``[B]`` the T1s the energy rule turned into kept events.
    With ``energy_rule`` (the run's pattern) a T1 that would raise the energy is kept
    instead (:mod:`torchvertex.flipcheck`; a boundary T1 is not checked). With
    ``free_boundary`` a vertex of a T1 may lie on the sheet's free edge and one of the four
    cells may be the outside (docs/physics.md §3.1); such an edge is never merged.
    """
    j = _junctions(tissue, short, policy, stoch, max_events, max_valence, free_boundary)
    _choose(tissue, j, lengths, stoch, rounds)
    if energy_rule is not None:
        _apply_energy_rule(tissue, j, length_factor, stoch, energy_rule)
    x_new = _new_positions(tissue, j, length_factor, stoch)
    new = _rewire(tissue, j, x_new)
    rejected = j.get("energy_rejected", torch.zeros_like(j["t1"])).sum(1)
    return new, _event_rows(tissue, j), j["no_room"].sum(1), rejected


def _junctions(tissue: Tissue, short: torch.Tensor, policy: torch.Tensor, stoch: StochasticResolution,
               max_events: int, max_valence: int, free_boundary: bool = False) -> dict[str, torch.Tensor]:
    """The first ``max_events`` short edges of each tissue ``[B, M]`` and their
    neighbourhoods: half-edges, vertices, the four cells, which may change and how."""
    B, E, K = tissue.batch_size, tissue.n_edges, tissue.max_sides
    nxt, org, face = tissue.next.long(), tissue.origin.long(), tissue.face.long()
    M = min(max_events, E)
    e, cand = compact(short, M)
    h = 2 * e.clamp_min(0)
    t = h + 1
    ht = torch.cat([h, t], 1)  # [B, 2M]: both half-edges of every candidate, looked up together
    hn, tn = gather_at(nxt, ht).split(M, 1)
    hp, tp = gather_at(prev_half_edges(nxt), ht).split(M, 1)
    i, j = gather_at(org, ht).split(M, 1)
    A, Bc = gather_at(face, ht).split(M, 1)
    Cc, D = gather_at(face, torch.cat([tn, hn], 1) ^ 1).split(M, 1)
    out, faces, closed, inner = walk_vertex(nxt, face, ht, max_valence)
    (out_i, out_j), (faces_i, faces_j) = out.split(M, 1), faces.split(M, 1)
    (closed_i, closed_j), (inner_i, inner_j) = closed.split(M, 1), inner.split(M, 1)
    val_i, val_j = (out_i >= 0).sum(-1), (out_j >= 0).sum(-1)
    three_i, three_j = closed_i & (val_i == 3), closed_j & (val_j == 3)
    free = tissue.free.any(-1)
    inner = inner_i & inner_j
    movable = gather_at(free, i) & gather_at(free, j) & closed_i & closed_j & (inner | free_boundary)
    four = torch.stack([A, Bc, Cc, D], -1)
    outside = four < 0  # only with free_boundary: the outside takes part as a cell without sides
    sides = torch.where(outside, 4, sides_of(tissue, four))
    distinct = (A != Bc) & (A != Cc) & (A != D) & (Bc != Cc) & (Bc != D) & (Cc != D)
    pol = policy.unsqueeze(1).expand(B, M)
    now = tissue.t.unsqueeze(1)
    window = torch.clamp_min(stoch.window_steps * tissue.dt, stoch.window_time).unsqueeze(1)
    recent = (pol == STOCHASTIC) & (now - gather_at(tissue.edge_t1_time, e) <= window)
    # an edge at a many-fold vertex merges into it (a T1 needs two 3-fold ends); "intercalate"
    # makes T1s only (it never makes a many-fold vertex; transition() keeps its word)
    is_merge = (pol == MERGE) | (pol == RESOLVE) | ((pol == STOCHASTIC) & ((val_i > 3) | (val_j > 3)))
    if stoch.merge_after is not None:
        is_merge = is_merge | (recent & (gather_at(tissue.edge_t1_count, e) >= stoch.merge_after))
    roomy = ((sides[..., 2] < K) | outside[..., 2]) & ((sides[..., 3] < K) | outside[..., 3])
    basic = cand & movable & (sides[..., 0] >= 4) & (sides[..., 1] >= 4) & (A != Bc)
    # a merge joins the cells of both vertices at one: they may share only A and B (else a
    # cell would visit the new vertex twice), and the new valence must fit the walks
    shared = ((faces_i.unsqueeze(-1) == faces_j.unsqueeze(-2)) & (faces_i >= 0).unsqueeze(-1)).sum((-1, -2))
    mergeable = (shared == 2) & (val_i + val_j - 2 <= max_valence)
    ok = basic & torch.where(is_merge, mergeable & inner, three_i & three_j & distinct & roomy)
    no_room = basic & ~is_merge & three_i & three_j & distinct & ~roomy
    return dict(e=e, h=h, t=t, hn=hn, tn=tn, hp=hp, tp=tp, i=i, j=j, A=A, Bc=Bc, Cc=Cc, D=D, out_j=out_j,
                cells=torch.cat([faces_i, faces_j], -1), four=four, pol=pol, now=now, recent=recent,
                is_merge=is_merge, ok=ok, no_room=no_room, nxt=nxt, org=org, face=face, val_i=val_i, val_j=val_j)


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


def _apply_energy_rule(tissue: Tissue, j: dict[str, torch.Tensor], length_factor: float,
                       stoch: StochasticResolution, pattern: Pattern) -> None:
    """Turn the T1s of ``j`` whose flipped configuration has a higher energy than the kept
    one (same midpoint and new length, old pair of cells) into kept events."""
    cand = j["t1"] & (j["four"] >= 0).all(-1)
    if tissue.device.type == "cpu" and not bool(cand.any()):
        return
    none = torch.zeros_like(cand)
    as_flip = dict(j, t1=cand, kept=none, merge=none, ev=cand)
    flipped = _rewire(tissue, as_flip, _new_positions(tissue, as_flip, length_factor, stoch))
    as_kept = dict(j, t1=none, kept=cand, merge=none, ev=cand)
    kept = tissue.replace(x=_new_positions(tissue, as_kept, length_factor, stoch))
    reject = raises_energy(flipped, pattern.resolve(flipped), kept, pattern.resolve(kept), j["four"], cand)
    j.update(t1=j["t1"] & ~reject, kept=j["kept"] | reject, energy_rejected=reject)


def _new_positions(tissue: Tissue, j: dict[str, torch.Tensor], length_factor: float,
                   stoch: StochasticResolution) -> torch.Tensor:
    """``[B, V, 3]`` positions after the events: the new edge keeps the old midpoint, points
    along ``centroid(A) − centroid(B)`` (T1) or ``centroid(C) − centroid(D)`` (kept), possibly
    rotated and stretched (stochastic); a merge puts both vertices at the midpoint. The
    outside's centre is the mirror image, through the midpoint, of the cell across the
    junction from it (so the new edge points away from the outside along the old one's normal)."""
    x, i, jj, t1, stubborn, u = tissue.x, j["i"], j["j"], j["t1"], j["stubborn"], j["u"]
    B, M = i.shape
    moved = t1 | j["kept"]
    xi, xj = x.gather(1, i.unsqueeze(-1).expand(B, M, 3)), x.gather(1, jj.unsqueeze(-1).expand(B, M, 3))
    mid = 0.5 * (xi + xj)
    cen, varea = sub_geometry(tissue, j["four"])
    outside = (j["four"] < 0).unsqueeze(-1)
    across = torch.stack([cen[..., 1, :], cen[..., 0, :], cen[..., 3, :], cen[..., 2, :]], -2)  # (no host index)
    mirror = 2 * mid.unsqueeze(-2) - across
    cen, varea = torch.where(outside, mirror, cen), torch.where(outside, 0.0, varea)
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
                        (t1 | merge).unsqueeze(-1) & (torch.stack([A, Bc], -1) >= 0))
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
    """``[B * M, 19]`` event-log rows of the pass (:data:`LOG_COLUMNS`; the last column flags
    real events). ``vertex`` is the surviving vertex ``i``; its valence before the event and
    after (3 and 3 for a T1 or a kept re-extension, ``k_i`` and ``k_i + k_j − 2`` for a merge)."""
    t1, kept, merge, A, Bc = j["t1"], j["kept"], j["merge"], j["A"], j["Bc"]
    B, M = t1.shape
    kind = torch.where(t1, KIND_T1, torch.where(kept, KIND_KEPT, KIND_MERGE))
    none = torch.full_like(A, -1)
    after = torch.where(merge, j["val_i"] + j["val_j"] - 2, j["val_i"])
    cols = [
        torch.arange(B, device=tissue.device).unsqueeze(1).expand(B, M), j["now"].expand(B, M), j["e"],
        torch.where(t1 | merge, A, none), torch.where(t1 | merge, Bc, none),
        torch.where(t1, j["Cc"], none), torch.where(t1, j["D"], none), j["pol"], kind, j["count"], none, none, none,
        none, none, j["i"], j["val_i"], after, j["ev"],
    ]
    return torch.stack([c.to(torch.float64) for c in cols], -1).view(B * M, len(cols))
