"""Many-fold vertices and their resolution by force (docs/physics.md §3, "Many-fold vertices").

A merge leaves a *k-fold* vertex (``k ≥ 4`` live edges). Every pass of the ``"resolve"``
policy tests each of them (:func:`split_manyfold`): for each way of splitting its star of
edges into two contiguous groups of at least two edges (``k (k − 3) / 2`` ways; the two T1
orientations of a four-fold vertex), the vertex would become two vertices joined by a new
short edge. With the forces of the existing energy in the limit of a vanishing new edge
(Spencer, Jabeen & Lubensky, Eur. Phys. J. E 40:2, 2017), the two new vertices separate at
the relative speed (mobility ``η``)

    ``w = η (|P (F_1 − F_2)| − 2 Λ_new)``,

where ``F_g`` is the force the energy puts on the vertex through the edges of group ``g``
(:func:`corner_forces`: autograd with one position per loop corner, so each edge's share of
the area, perimeter, tension and bending forces is exact), ``P`` projects onto the plane of
the vertex, and ``Λ_new = σ_new + 2 b_α L_α + 2 b_β L_β`` is the pull of the new edge (its
line tension from the pattern's rule for the pair ``α, β`` of cells it would separate, plus
the perimeter stiffness of both). The split direction is ``d = P (F_1 − F_2) / |…|``; a split
whose ``d`` would cross the edges (``d`` outside the sector of group 1 and its two boundary
cells, or ``−d`` outside group 2's) is not a split. The vertex splits along the split with
the largest ``w`` when it is positive and the split *holds* (:func:`_holds`: made at its T1
threshold length, the new edge lengthens under the exact forces of the split sheet; one
that shrinks there would fall below its threshold and merge again, a flip-flop), with the
new edge ``new_length_factor`` times its T1 threshold long, centred on the old vertex;
otherwise it stays. The candidates are taken in cyclic order from an offset drawn at every
pass (:func:`_rotated_compact`), so that every many-fold vertex is tested when a tissue has
more than ``max_vertices``.

The new vertex and edge take dead slots: the edge is one the vertex absorbed (a dead edge
whose half-edges start at it, as a merge or a T2 leaves them), so a junction that merges and
splits again keeps its edge id and its attempt count (a merge is an attempt of the junction,
the split that follows resolves it and is no attempt of its own); the vertex is the next
free dead slot of the tissue. A vertex without a dead edge of its own (its own went to an
earlier split, or a merge into another vertex left its dead edges with a dead origin) takes
one that no many-fold vertex owns. A split is a neighbour exchange (a T1, counted in
``n_t1``) unless its new edge restores a contact that a merge removed (:func:`restores`: a
dead edge still names its two cells), whichever slot it takes. A tissue without free slots
waits.
"""

from __future__ import annotations

import math

import torch

from .. import rng
from ..energy import area_elasticity_energy, line_tension_energy, perimeter_elasticity_energy
from ..engine import has_bending
from ..geometry import gather_loops, loop_geometry
from ..halfedge import compact, gather_at, normalize, scatter_at, select_disjoint, sub_geometry, walk_vertex
from ..params import Params, Value, half_edge_weights
from ..patterning import Pattern
from ..tissue import RUNNING, Tissue, build_loops
from .kernel import KIND_SPLIT, RESOLVE


def valences(tissue: Tissue) -> torch.Tensor:
    """``[B, V]`` int64 number of live edges at each vertex."""
    org = torch.where(tissue.edge_alive.repeat_interleave(2, dim=1), tissue.origin.long(), tissue.n_vertices)
    count = torch.zeros(tissue.batch_size, tissue.n_vertices + 1, dtype=torch.long, device=tissue.device)
    return count.scatter_add_(1, org, torch.ones_like(org))[:, :-1]


def manyfold(tissue: Tissue) -> torch.Tensor:
    """``[B, V]`` bool, live, free, interior vertices of four or more edges of running tissues."""
    ok = tissue.vertex_alive & tissue.free.any(-1) & ~tissue.boundary_vertex
    return ok & (valences(tissue) >= 4) & (tissue.status == RUNNING).unsqueeze(1)


def _per(value: Value, idx: torch.Tensor, n: int, like: torch.Tensor) -> torch.Tensor:
    """A parameter (number or tensor broadcasting against ``[B, n]``) at ``idx [B, ...]``."""
    if not isinstance(value, torch.Tensor):  # a fill, not a copy of host data to the device
        return torch.full(idx.shape, float(value), dtype=like.dtype, device=like.device)
    v = value.to(dtype=like.dtype, device=like.device)
    return v.expand(like.shape[0], n).gather(1, idx.clamp_min(0).flatten(1)).view(idx.shape)


def corner_forces(tissue: Tissue, params: Params, cells: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Forces on the corners of ``cells`` ``[B, N]`` split by the edge they come through.

    Each loop corner of each cell gets two positions of its own: the end of the incoming
    edge and the start of the outgoing one (a zero-length edge between them, left out of
    the perimeter, as is an edge of zero length, whose tension has no direction). The
    cells' energies (area, perimeter, their share of the line tension, and the bending of
    each edge with the neighbour's normal held fixed) are differentiated with respect to
    them by one autograd call. Returns ``f_out, f_in`` ``[B, N, K, 3]``: the force at slot
    ``k`` through the outgoing half-edge ``loop_he[k]`` and through the incoming one
    ``loop_he[k − 1]`` (energy over length); their sum over the corners of a vertex is the
    vertex's force. Also the perimeters ``[B, N]``.
    """
    B, N = cells.shape
    K, C, E = tissue.max_sides, tissue.n_cells, tissue.n_edges
    idx = cells.clamp_min(0).unsqueeze(-1).expand(B, N, K)
    he = tissue.loop_he.long().gather(1, idx)
    mask = he >= 0
    xl = gather_loops(tissue.x.detach(), tissue.loops.gather(1, idx))
    x_in, x_out = xl.clone().requires_grad_(True), xl.clone().requires_grad_(True)
    edge = he.clamp_min(0) >> 1
    wsig = half_edge_weights(he, tissue.face, tissue.dtype) * _per(params.sigma, edge, E, xl)
    with torch.enable_grad():
        real = mask & ((torch.roll(xl, -1, dims=2) - xl) ** 2).sum(-1).gt(0)  # a zero-length edge has no direction
        g = loop_geometry(torch.stack([x_in, x_out], 3).flatten(2, 3),
                          torch.stack([torch.zeros_like(mask), real], -1).flatten(2))
        alive = mask[..., 0]
        e = (area_elasticity_energy(g.area, _per(params.a, cells, C, xl[..., 0, 0]),
                                    _per(params.A0, cells, C, xl[..., 0, 0]))
             + perimeter_elasticity_energy(g.perimeter, _per(params.b, cells, C, xl[..., 0, 0]))) * alive
        e = e + line_tension_energy(g.edge_length, torch.stack([torch.zeros_like(wsig), wsig], -1).flatten(2))
        if has_bending(params.c):
            other = gather_at(tissue.face.long(), he.clamp_min(0) ^ 1)
            _, varea = sub_geometry(tissue, other)
            pair = mask & (other >= 0) & gather_at(tissue.edge_alive, edge)
            dot = (g.normal.unsqueeze(2) * normalize(varea.detach())).sum(-1)
            e = e + (_per(params.c, edge, E, xl[..., 0]) * (1.0 - dot) * pair).sum(-1)
        g_in, g_out = torch.autograd.grad(e.sum(), [x_in, x_out])
    f_in, f_out = -g_in, -g_out
    pad = (~mask).unsqueeze(-1)  # padding repeats the first vertex: its share is slot 0's incoming one
    f_in[:, :, 0] += ((f_in + f_out) * pad).sum(2)
    return f_out * ~pad, f_in * ~pad, g.perimeter.detach()


def _stars(tissue: Tissue, candidates: torch.Tensor, max_vertices: int, max_valence: int) -> dict[str, torch.Tensor]:
    """The first ``max_vertices`` candidate vertices of each tissue ``[B, M]`` and their stars:
    outgoing half-edges in rotation order ``out`` ``[B, M, W]`` (``W = max_valence``, ``-1``
    after the last), ``faces[m]`` the cell between ``out[m − 1]`` and ``out[m]``, valence ``k``."""
    B, H = tissue.batch_size, 2 * tissue.n_edges
    v, ok = _rotated_compact(tissue, candidates, min(max_vertices, tissue.n_vertices))
    live = tissue.edge_alive.repeat_interleave(2, dim=1)
    org = torch.where(live, tissue.origin.long(), tissue.n_vertices)
    first = torch.full((B, tissue.n_vertices + 1), H, dtype=torch.long, device=tissue.device)
    first.scatter_reduce_(1, org, torch.arange(H, device=tissue.device).expand(B, H), "amin")
    o0 = gather_at(first, v).clamp_max(H - 1)
    out, faces, closed, inner = walk_vertex(tissue.next.long(), tissue.face.long(), o0, max_valence)
    k = (out >= 0).sum(-1)
    xv = gather_at(tissue.x.flatten(1), 3 * v.unsqueeze(-1) + torch.arange(3, device=v.device)).view(*v.shape, 3)
    own = gather_at(_own_dead_edges(tissue), v)
    key = torch.where(own >= 0, own, tissue.n_edges + v)
    count = torch.where(own >= 0, gather_at(tissue.edge_t1_count.long(), own), 0)
    return dict(v=v, ok=ok & closed & inner & (k >= 4), out=out, faces=faces, k=k, xv=xv, key=key, count_key=count)


def _rotated_compact(tissue: Tissue, candidates: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``m`` candidate vertices ``[B, V]`` of each tissue in cyclic order from an
    offset drawn anew at every pass (from the tissue's seed and its time ``t``), as
    :func:`~torchvertex.halfedge.compact` gives them from vertex 0: ``[B, m]`` ids (``-1``
    padding) and a valid mask. With more than ``m`` many-fold vertices the same first ``m``
    would otherwise be tested at every pass and the others never; each is now tested at a
    pass with probability at least ``m / count``, whatever its slot."""
    B, V = candidates.shape
    tick = torch.floor(tissue.t.double() * 2.0 ** 24).long()  # changes at every step (dt >= 2^-24)
    offset = (rng.uniform(tissue.seed, tick ^ 0x6A09E667, (1,), torch.float64).squeeze(-1) * V).long()
    order = torch.remainder(torch.arange(V, device=candidates.device) + offset.unsqueeze(1), V)
    slots, ok = compact(candidates.gather(1, order), m)
    return torch.where(ok, order.gather(1, slots.clamp_min(0)), -1), ok


def junction_draw(tissue: Tissue, key: torch.Tensor, count: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` uniform numbers in [0, 1) from each tissue's seed, keyed on a junction
    (``key``: its edge id, or ``E`` + the vertex id for a vertex without one) and its attempt
    ``count`` ``[B, M]``: the new edge's tension noise of a split. Keyed on the junction, not
    on the draw counter or the candidate slot, the number is the same when a short edge is
    judged before its merge (:func:`restoring`) and when the merged vertex is split."""
    B, M = key.shape
    seed = tissue.seed.unsqueeze(1).expand(B, M).reshape(-1)
    counter = key.long() * 1_000_003 + count.long() * 7_919 + 0x51ED270B
    return rng.uniform(seed, counter.reshape(-1), (1,), tissue.dtype).view(B, M)


def _options(W: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Every split of a star of up to ``W`` edges: group 1 starts at slot ``a`` and has ``p``
    edges, ``[S]`` each (``S = W (W − 3)``; a split and its mirror both appear)."""
    a, p = torch.meshgrid(torch.arange(W, device=device), torch.arange(2, max(W - 1, 2), device=device), indexing="ij")
    return a.flatten(), p.flatten()


def _angle(u: torch.Tensor, w: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Angle in [0, 2π) from ``u`` to ``w`` about the axis ``n`` (all ``[..., 3]``)."""
    return torch.remainder(torch.atan2((torch.linalg.cross(u, w) * n).sum(-1), (u * w).sum(-1)), 2 * math.pi)


def pair_tension(pattern: Pattern | None, params: Params, tissue: Tissue, alpha: torch.Tensor, beta: torch.Tensor,
                 at: torch.Tensor, noise: torch.Tensor, star_edges: torch.Tensor) -> torch.Tensor:
    """``[B, M, S]`` line tension of a new interior edge between cells ``beta`` (left of its
    even half-edge) and ``alpha`` ``[B, M, S]`` at positions ``at`` ``[B, M, 3]`` with
    ``edge_noise`` ``noise`` ``[B, M]``: the pattern's rule (its pair table, ramps, profiles and
    noise, as :meth:`Pattern.resolve` gives it once the edge exists). Without a pattern: a
    number ``params.sigma``, or the mean tension of the star's live edges ``star_edges [B, M, W]``."""
    if pattern is None:
        if not isinstance(params.sigma, torch.Tensor):
            return torch.full(alpha.shape, float(params.sigma), dtype=tissue.dtype, device=tissue.device)
        sig = _per(params.sigma, star_edges, tissue.n_edges, tissue.x[..., 0])
        real = (star_edges >= 0).to(sig.dtype)
        return ((sig * real).sum(-1) / real.sum(-1).clamp_min(1)).unsqueeze(-1).expand(alpha.shape)
    B, T = tissue.batch_size, len(pattern.type_names)
    t0, t1 = gather_at(tissue.cell_type, beta), gather_at(tissue.cell_type, alpha)
    flat = (t0 * T + t1).flatten(1)
    sig = pattern.sigma.to(tissue.dtype).expand(B, T, T).reshape(B, T * T).gather(1, flat).view(alpha.shape)
    lo, hi = torch.minimum(t0, t1), torch.maximum(t0, t1)
    for ramp in pattern.ramps:
        i, j = sorted(ramp.pair)
        sig = torch.where((lo == i) & (hi == j), ramp.value(tissue.t).view(-1, 1, 1).expand_as(sig), sig)
    for prof in pattern.profiles:
        i, j = sorted(prof.pair)
        sig = torch.where((lo == i) & (hi == j), prof.value(at).unsqueeze(-1).expand_as(sig), sig)
    amp = pattern.noise.to(tissue.dtype).expand(B, T, T).reshape(B, T * T).gather(1, flat).view(alpha.shape)
    return sig * (1 + amp * noise.unsqueeze(-1))


def _edge_forces(tissue: Tissue, params: Params, out: torch.Tensor, faces: torch.Tensor, real: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, M, W, 3]`` force on a star's vertex through each of its edges ``out`` (the
    outgoing part at the corner of ``face[o]`` plus the incoming part of ``o ^ 1`` at the
    corner of ``face[o ^ 1]``, :func:`corner_forces`) and ``[B, M, W]`` the perimeters of
    the cells ``faces``. For a short edge's would-be merged star the two parts of the edges
    next to the short edge come from the corners at its two ends, as the merge joins them."""
    B, M, W = out.shape
    K = tissue.max_sides
    o = out.clamp_min(0)
    twin_cells = gather_at(tissue.face.long(), o ^ 1)
    cells = torch.cat([faces, twin_cells], -1).flatten(1)
    fo, fi, perim = corner_forces(tissue, params, cells)
    he = tissue.loop_he.long().gather(1, cells.clamp_min(0).unsqueeze(-1).expand(B, 2 * M * W, K)).view(B, M, 2 * W, K)
    slot_o = (he[:, :, :W] == o.unsqueeze(-1)).long().argmax(-1)
    sides = (he[:, :, W:] >= 0).sum(-1).clamp_min(1)
    slot_t = torch.remainder((he[:, :, W:] == (o ^ 1).unsqueeze(-1)).long().argmax(-1) + 1, sides)
    fo, fi = fo.view(B, M, 2 * W, K, 3), fi.view(B, M, 2 * W, K, 3)
    f_o = fo[:, :, :W].gather(3, slot_o.view(B, M, W, 1, 1).expand(B, M, W, 1, 3)).squeeze(3)
    f_i = fi[:, :, W:].gather(3, slot_t.view(B, M, W, 1, 1).expand(B, M, W, 1, 3)).squeeze(3)
    return (f_o + f_i) * real.unsqueeze(-1), perim.view(B, M, 2 * W)[:, :, :W]


def split_rates(tissue: Tissue, params: Params, pattern: Pattern | None, s: dict[str, torch.Tensor]) -> None:
    """Add to the stars ``s`` the separation rate of every split (``w`` ``[B, M, S]``, force
    units: the relative speed over the mobility; ``-inf`` for no split), its direction
    ``d`` ``[B, M, S, 3]``, the boundary cells ``alpha, beta`` and the new edge's tension ``sigma``."""
    out, faces, k = s["out"], s["faces"], s["k"]
    B, M, W = out.shape
    x = tissue.x
    m = torch.arange(W, device=x.device)
    real = m < k.unsqueeze(-1)
    nxt_slot = torch.remainder(m + 1, k.unsqueeze(-1).clamp_min(1))
    f_edge, perim = _edge_forces(tissue, params, out, faces, real)
    xv = s["xv"]
    head = gather_at(tissue.origin.long(), out.clamp_min(0) ^ 1)
    xh = x.gather(1, head.flatten(1).unsqueeze(-1).expand(B, M * W, 3)).view(B, M, W, 3)
    u = normalize(xh - xv.unsqueeze(2)) * real.unsqueeze(-1)
    n = normalize(torch.linalg.cross(u, u.gather(2, nxt_slot.unsqueeze(-1).expand(B, M, W, 3))).sum(2))
    a, p = _options(W, x.device)
    S = a.shape[0]
    kk = k.view(B, M, 1)
    valid = s["ok"].unsqueeze(-1) & (a < kk) & (p <= kk - 2)
    g1 = real.unsqueeze(2) & (torch.remainder(m.view(1, 1, 1, W) - a.view(1, 1, S, 1), kk.unsqueeze(-1))
                              < p.view(1, 1, S, 1))
    F1 = (g1.unsqueeze(-1) * f_edge.unsqueeze(2)).sum(3)
    dF = 2 * F1 - f_edge.sum(2, keepdim=True)
    dF = dF - (dF * n.unsqueeze(2)).sum(-1, keepdim=True) * n.unsqueeze(2)
    d = normalize(dF)

    def pick(t: torch.Tensor, i: torch.Tensor) -> torch.Tensor:  # [B, M, W, ...] at slots i [B, M, S] (mod k)
        j = torch.remainder(i, kk.clamp_min(1))
        if t.dim() == 3:
            return t.gather(2, j)
        return t.gather(2, j.unsqueeze(-1).expand(B, M, S, 3))

    a3 = a.view(1, 1, S).expand(B, M, S)
    alpha, beta = pick(faces, a3), pick(faces, a3 + p.view(1, 1, S))
    nn = n.unsqueeze(2)
    u_prev, u_first, u_last, u_next = pick(u, a3 - 1), pick(u, a3), pick(u, a3 + p - 1), pick(u, a3 + p)
    inside = (_angle(u_prev, d, nn) < _angle(u_prev, u_next, nn)) & (_angle(u_last, -d, nn)
                                                                      < _angle(u_last, u_first, nn))
    draw = junction_draw(tissue, s["key"], s["count_key"])
    sigma = pair_tension(pattern, params, tissue, alpha, beta, xv, 2 * draw - 1, out >> 1)
    b_a, b_b = _per(params.b, alpha, tissue.n_cells, x[..., 0]), _per(params.b, beta, tissue.n_cells, x[..., 0])
    per = perim.view(B, M, W)
    pull = sigma + 2 * b_a * pick(per, a3) + 2 * b_b * pick(per, a3 + p.view(1, 1, S))
    rate = torch.linalg.vector_norm(dF, dim=-1) - 2 * pull
    s.update(w=torch.where(valid & inside, rate, -math.inf), d=d, alpha=alpha, beta=beta, sigma=sigma, a=a3,
             p=p.view(1, 1, S).expand(B, M, S), draw=draw)


def merged_stars(tissue: Tissue, short: torch.Tensor, max_events: int = 8, max_valence: int = 8
                 ) -> dict[str, torch.Tensor]:
    """The stars of the vertices the first ``max_events`` short edges ``short`` ``[B, E]`` of
    each tissue would merge into, as :func:`_stars` gives them after the merge: the edges of
    both ends but the short one, in the merged order (those after ``2e`` round its origin,
    then those after ``2e + 1`` round its head), the vertex at the edge's midpoint. Also
    ``e`` ``[B, M]`` the edges and ``ki, kj`` the valences of their two ends."""
    B, E = short.shape
    W = max_valence
    e, cand = compact(short, min(max_events, E))
    M = e.shape[1]
    nxt, face = tissue.next.long(), tissue.face.long()
    h = 2 * e.clamp_min(0)
    out_h, _, closed_h, inner_h = walk_vertex(nxt, face, h, W)
    out_t, _, closed_t, inner_t = walk_vertex(nxt, face, h + 1, W)
    ki, kj = (out_h >= 0).sum(-1, keepdim=True), (out_t >= 0).sum(-1, keepdim=True)
    m = torch.arange(1, W, device=e.device)
    to_j = ki - 2 + m
    dest = torch.cat([torch.where(m < ki, m - 1, W), torch.where((m < kj) & (to_j < W), to_j, W)], -1)
    star = torch.full((B, M, W + 1), -1, dtype=torch.long, device=e.device)
    star.scatter_(2, dest, torch.cat([out_h[..., 1:], out_t[..., 1:]], -1))
    out = star[..., :W]
    k = (ki + kj - 2).squeeze(-1)
    fits = k <= W
    k = k.clamp_max(W)  # (a star too wide for the walks is no candidate; its indices stay in range)
    ends = gather_at(tissue.origin.long(), torch.stack([h, h + 1], -1))
    xv = tissue.x.gather(1, ends.flatten(1).unsqueeze(-1).expand(B, 2 * M, 3)).view(B, M, 2, 3).mean(2)
    return dict(v=ends[..., 0], ok=cand & closed_h & closed_t & inner_h & inner_t & (k >= 4) & fits, out=out,
                faces=torch.where(out >= 0, gather_at(face, out.clamp_min(0)), -1), k=k, xv=xv, e=e,
                key=e.clamp_min(0), count_key=gather_at(tissue.edge_t1_count.long(), e) + 1, ends=ends,
                ki=ki.squeeze(-1), kj=kj.squeeze(-1))


def restoring(tissue: Tissue, params: Params, pattern: Pattern | None, short: torch.Tensor, max_events: int = 8,
              max_valence: int = 8) -> torch.Tensor:
    """``[B, E]`` bool, the short edges ``short`` ``[B, E]`` whose merge would split straight
    back: the fastest split of the vertex the merge would make (:func:`merged_stars`, with
    both ends of the edge at its midpoint, where the merge puts the vertex: the merged
    vertex's forces, the zero-length edge's own none) restores the edge, and it separates.
    Such an edge is not shrinking to a point; under ``"resolve"`` it is left as it is (else
    it would merge and split again at every pass). Only the first ``max_events`` short edges
    of each tissue are tested, the ones the kernel takes."""
    s = merged_stars(tissue, short, max_events, max_valence)
    B, M = s["e"].shape
    ends = s["ends"]  # both ends at the midpoint, where the merge puts its vertex: the rates are the merged vertex's
    at = tissue.replace(x=scatter_at(tissue.x, ends, s["xv"].unsqueeze(-2).expand(B, M, 2, 3),
                                     s["ok"].unsqueeze(-1).expand(B, M, 2)))
    split_rates(at, params, pattern, s)
    best, opt = s["w"].max(-1)
    a, p = s["a"].gather(2, opt.unsqueeze(-1)).squeeze(-1), s["p"].gather(2, opt.unsqueeze(-1)).squeeze(-1)
    ki, kj = s["ki"], s["kj"]
    back = ((a == 0) & (p == ki - 1)) | ((a == ki - 1) & (p == kj - 1))
    hit = s["ok"] & (best > 0) & back
    return scatter_at(torch.zeros_like(short), s["e"], hit, hit)


def split_manyfold(tissue: Tissue, params: Params, pattern: Pattern | None, active: torch.Tensor, *,
                   threshold: float | None, factor: float, min_threshold: float, new_length_factor: float,
                   max_vertices: int = 8, rounds: int = 3, max_valence: int = 8, force: torch.Tensor | None = None,
                   hold: bool = True) -> tuple[Tissue, torch.Tensor, torch.Tensor]:
    """Split the many-fold vertices of the tissues ``active`` ``[B]`` that separate (module docstring).

    Args:
        params: the tissue's resolved parameters (for the forces).
        pattern: the run's pattern (the new edge's tension), or None (:func:`pair_tension`).
        threshold, factor, min_threshold: the T1 threshold of the new edge (a fixed length,
            or ``factor · |σ_new| · Δt`` not below ``min_threshold``); it is made
            ``new_length_factor`` times that long.
        max_vertices: candidate vertices per tissue and pass (more wait a pass).
        force: ``[B, V]`` bool, vertices to split along their fastest split even if it
            does not separate (tests; only ``k``-fold ones with a valid split).
        hold: keep only the splits whose new edge lengthens at its threshold length
            (:func:`_holds`); False: every split that separates in the limit of a
            vanishing edge (the rule before, for comparison). Ignored with ``force``.
    Returns:
        The new batch, the event rows ``[B * M, 19]`` and ``[B]`` the separating splits
        refused for want of a dead edge or vertex slot or of loop capacity.
    """
    want = manyfold(tissue) & active.unsqueeze(1)
    s = _stars(tissue, want if force is None else want & force, max_vertices, max_valence)
    split_rates(tissue, params, pattern, s)
    best, opt = s["w"].max(-1)
    B, M = best.shape
    chosen = {k: s[k].gather(2, opt.unsqueeze(-1)).squeeze(-1) for k in ("alpha", "beta", "sigma", "a", "p")}
    d = s["d"].gather(2, opt.view(B, M, 1, 1).expand(B, M, 1, 3)).squeeze(2)
    go = (best > 0) if force is None else torch.isfinite(best)
    go = go & s["ok"]
    e_own = gather_at(_own_dead_edges(tissue), s["v"])
    room = (gather_at(tissue.sides, chosen["alpha"]) < tissue.max_sides) & (
        gather_at(tissue.sides, chosen["beta"]) < tissue.max_sides)
    fit = go & room
    order = torch.argsort(torch.where(fit, -best, math.inf), dim=1, stable=True)
    key = torch.empty_like(order).scatter_(1, order, torch.arange(M, device=tissue.device).expand(B, M))
    sel = select_disjoint(s["faces"], fit, key, tissue.n_cells, rounds)
    # slots: the vertex's own dead edge, else one no many-fold vertex owns; a dead vertex
    owner = tissue.origin.long()[:, 0::2]
    held = gather_at(tissue.vertex_alive, owner) & (gather_at(valences(tissue), owner) >= 4)
    orphans, _ = compact(~tissue.edge_alive & ~held, M)
    need = sel & (e_own < 0)
    e = torch.where(need, orphans.gather(1, (torch.cumsum(need, 1) - 1).clamp_min(0)), e_own)
    pool, _ = compact(~tissue.vertex_alive, M)
    w = pool.gather(1, (torch.cumsum(sel, 1) - 1).clamp_min(0))
    win = sel & (w >= 0) & (e >= 0)
    refused = ((go & ~fit) | (sel & ~win)).sum(1)
    s["own_edge"] = e_own >= 0
    lim = torch.full_like(chosen["sigma"], float(threshold)) if threshold is not None else (
        factor * chosen["sigma"].abs() * tissue.dt.unsqueeze(1)).clamp_min(min_threshold)
    s.update(chosen, d=d, e=e, w_vertex=w, win=win, length=lim)
    if hold and force is None:
        s["win"] = win & _holds(tissue, params, pattern, s)
    s["length"] = new_length_factor * lim
    return _split_rewire(tissue, s), _split_rows(tissue, s), refused


def _holds(tissue: Tissue, params: Params, pattern: Pattern | None, s: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[B, M]`` bool, the splits ``s["win"]`` whose new edge, made at its T1 threshold
    length ``s["length"]``, lengthens: with the exact forces of the split sheet (:func:`corner_forces`
    summed over the corners at ``w`` and at ``v``), ``(F_w − F_v)·d > 0``. The new edge's
    parameters: its tension ``s["sigma"]`` (:func:`pair_tension`) and the pattern's bending
    of the pair α, β; the rest are the sheet's own. A split whose edge shrinks there would
    fall below its threshold and merge again (a flip-flop): the vanishing edge separates,
    but the edge has a stable length under its threshold, which the model, resolving no
    edge that short, keeps as the many-fold vertex."""
    trial = _split_rewire(tissue, dict(s))
    B, M, W = s["faces"].shape
    E, win = tissue.n_edges, s["win"]

    def on_new_edge(value: Value, new: torch.Tensor) -> torch.Tensor:  # [B, E] with the new edges' values
        v = value if isinstance(value, torch.Tensor) else torch.tensor(float(value), dtype=tissue.dtype)
        v = v.to(dtype=tissue.dtype, device=tissue.device).expand(B, E).clone()
        return scatter_at(v, s["e"], new.to(tissue.dtype), win)

    c = params.c
    if pattern is not None and pattern.has_bending:
        T = len(pattern.type_names)
        pair = gather_at(tissue.cell_type, s["beta"]) * T + gather_at(tissue.cell_type, s["alpha"])
        c = on_new_edge(params.c, pattern.c.to(tissue.dtype).expand(B, T, T).reshape(B, T * T).gather(1, pair))
    tp = Params.resolved(params.a, params.b, on_new_edge(params.sigma, s["sigma"]), params.A0, c)  # (no sync)
    cells = s["faces"].flatten(1)
    f_out, f_in, _ = corner_forces(trial, tp, cells)
    corner = trial.loops.gather(1, cells.clamp_min(0).unsqueeze(-1).expand(B, M * W, trial.max_sides)).long()
    real = (trial.loop_he.gather(1, cells.clamp_min(0).unsqueeze(-1).expand_as(corner)) >= 0) & (
        cells >= 0).unsqueeze(-1)
    f = ((f_out + f_in) * real.unsqueeze(-1)).view(B, M, W, trial.max_sides, 3)
    corner = corner.view(B, M, W, trial.max_sides)
    at_w = (corner == s["w_vertex"].view(B, M, 1, 1)).unsqueeze(-1)
    at_v = (corner == s["v"].view(B, M, 1, 1)).unsqueeze(-1)
    rel = ((f * at_w).sum((2, 3)) - (f * at_v).sum((2, 3))) * s["d"]
    return rel.sum(-1) > 0


def _own_dead_edges(tissue: Tissue) -> torch.Tensor:
    """``[B, V + 1]`` the largest dead edge id whose even half-edge starts at each vertex
    (what a merge into it or a T2 at it left), ``-1`` for none."""
    B, E, V = tissue.batch_size, tissue.n_edges, tissue.n_vertices
    org = tissue.origin.long()[:, 0::2]
    key = torch.where(tissue.edge_alive, V, org)
    own = torch.full((B, V + 1), -1, dtype=torch.long, device=tissue.device)
    return own.scatter_reduce_(1, key, torch.arange(E, device=tissue.device).expand(B, E), "amax")


def _split_rewire(tissue: Tissue, s: dict[str, torch.Tensor]) -> Tissue:
    """The batch after the winning splits ``s["win"]`` (vertex ``v`` keeps group 2, the dead
    slot ``w`` takes group 1; the dead edge ``e``: ``2e`` runs ``w → v`` in ``beta``,
    ``2e + 1`` runs ``v → w`` in ``alpha``)."""
    out, k, win, v, w, e = s["out"], s["k"], s["win"], s["v"], s["w_vertex"], s["e"]
    B, M, W = out.shape
    kk = k.clamp_min(1).unsqueeze(-1)
    a, p = s["a"].unsqueeze(-1), s["p"].unsqueeze(-1)

    def at(i: torch.Tensor) -> torch.Tensor:
        return out.gather(2, torch.remainder(i, kk)).squeeze(-1)

    o_prev, o_first, o_last, o_next = at(a - 1), at(a), at(a + p - 1), at(a + p)
    n0, n1 = 2 * e.clamp_min(0), 2 * e.clamp_min(0) + 1
    w2 = win.unsqueeze(-1)
    nxt = scatter_at(tissue.next.long(), torch.stack([o_prev ^ 1, n1, o_last ^ 1, n0], -1),
                     torch.stack([n1, o_first, n0, o_next], -1), w2.expand(B, M, 4))
    m = torch.arange(W, device=out.device)
    g1 = (m < kk) & (torch.remainder(m - a, kk) < p)
    org = scatter_at(tissue.origin.long(), torch.cat([out, torch.stack([n0, n1], -1)], -1),
                     torch.cat([w.unsqueeze(-1).expand(B, M, W + 1), v.unsqueeze(-1)], -1),
                     torch.cat([g1 & w2, w2.expand(B, M, 2)], -1))
    face = scatter_at(tissue.face.long(), torch.stack([n0, n1], -1), torch.stack([s["beta"], s["alpha"]], -1),
                      w2.expand(B, M, 2))
    half = (0.5 * s["length"]).unsqueeze(-1) * s["d"]
    fr = tissue.free.gather(1, v.clamp_min(0).unsqueeze(-1).expand(B, M, 3))
    xv = s["xv"]
    x = scatter_at(tissue.x, torch.stack([v, w], -1),
                   torch.stack([torch.where(fr, xv - half, xv), torch.where(fr, xv + half, xv)], -2),
                   w2.expand(B, M, 2))
    cells = s["faces"]
    changed = w2 & (cells >= 0)
    touched = torch.where(changed, cells, 0).view(B, -1)
    loops, loop_he, _ = build_loops(org, nxt, gather_at(tissue.face_start.long(), touched), tissue.max_sides)
    s["exchange"] = win & ~restores(tissue, s["alpha"], s["beta"])
    s["count"] = gather_at(tissue.edge_t1_count.long(), e)  # the attempt was the merge; the split resolves it
    return tissue.replace(
        x=x, origin=org.to(torch.int32), next=nxt.to(torch.int32), face=face.to(torch.int32),
        loops=scatter_at(tissue.loops, touched, loops, changed.view(B, -1)),
        loop_he=scatter_at(tissue.loop_he, touched, loop_he, changed.view(B, -1)),
        free=scatter_at(tissue.free, w, fr, win),
        vertex_alive=scatter_at(tissue.vertex_alive, w, torch.ones_like(win), win),
        edge_alive=scatter_at(tissue.edge_alive, e, torch.ones_like(win), win),
        edge_noise=scatter_at(tissue.edge_noise, e, (2 * s["draw"] - 1).to(tissue.edge_noise.dtype), win),
        n_t1=tissue.n_t1 + s["exchange"].sum(1), rng_counter=tissue.rng_counter + win.any(1),
    )


def restores(tissue: Tissue, alpha: torch.Tensor, beta: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` bool, whether a new edge between cells ``alpha`` and ``beta`` ``[B, M]``
    restores a contact that a merge removed: a dead edge of the tissue still names the two as
    its cells (a merge leaves its edge's cells in place; a split that reuses the slot, or a
    T2, whose extruded cell is dead, names others). Otherwise the split makes a pair of
    neighbours that were not: a neighbour exchange, whichever dead slot its edge takes."""
    f0, f1 = tissue.face[:, 0::2].long().unsqueeze(1), tissue.face[:, 1::2].long().unsqueeze(1)
    a, b = alpha.unsqueeze(-1), beta.unsqueeze(-1)
    same = ((f0 == a) & (f1 == b)) | ((f0 == b) & (f1 == a))
    return (same & ~tissue.edge_alive.unsqueeze(1)).any(-1)


def _split_rows(tissue: Tissue, s: dict[str, torch.Tensor]) -> torch.Tensor:
    """``[B * M, 19]`` event-log rows of the splits (:data:`~.kernel.LOG_COLUMNS`, a valid
    flag last): when the split exchanges neighbours, the cells that lost contact at the
    junction's last merge (its own dead edge's cells; with an edge another junction left,
    the cells next to the new edge's two ends, which it keeps apart), ``-1`` when it restores
    a contact (:func:`restores`); the two that gain the new edge, the vertex, its valence
    before and after."""
    win, e = s["win"], s["e"]
    B, M = win.shape
    none = torch.full_like(e, -1)
    stale = gather_at(tissue.face.long(), torch.stack([2 * e.clamp_min(0), 2 * e.clamp_min(0) + 1], -1))
    kk = s["k"].clamp_min(1).unsqueeze(-1)
    ends = s["faces"].gather(2, torch.remainder(torch.stack([s["a"] + 1, s["a"] + s["p"] + 1], -1), kk))
    stale = torch.where(s["own_edge"].unsqueeze(-1), stale, ends)
    ex = s["exchange"]
    cols = [torch.arange(B, device=tissue.device).unsqueeze(1).expand(B, M), tissue.t.unsqueeze(1).expand(B, M), e,
            torch.where(ex, stale[..., 0], none), torch.where(ex, stale[..., 1], none), s["alpha"], s["beta"],
            torch.full_like(e, RESOLVE), torch.full_like(e, KIND_SPLIT), s["count"], none, none, none, none, none,
            s["v"], s["k"], s["k"] - s["p"] + 1, win]
    return torch.stack([c.to(torch.float64) for c in cols], -1).view(B * M, len(cols))
