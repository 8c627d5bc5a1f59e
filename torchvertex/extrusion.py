"""T2 transitions: extrusion of crushed three-sided cells (docs/physics.md §3).

A triangle cannot take part in a T1 (it would be left with two sides), so once T1s carve
one out of a cell it can only shrink. A live three-sided cell is *crushed* when its area
is below ``t2_area`` times its preferred area ``A0``, or when all three of its edges are
shorter than their T1 thresholds (tyssue's rule). A crushed triangle ``T`` with
half-edges ``h_k`` (``v_k → v_{k+1}``), twins ``t_k = h_k ^ 1`` in the neighbours ``N_k``
and spokes ``s_k = next[t_k]`` (the third edge at ``v_k``) is extruded when

* its three vertices are interior, 3-fold (``next[s_k ^ 1] == t_{k−1}``), movable and
  constrained alike (``free`` equal on the three),
* its three neighbours are distinct cells with at least 4 sides each (a neighbour that is
  itself a triangle would be left with two sides: the triangle is *blocked*, left as it is
  and counted, unless it is one of three crushed triangles round a vertex, below; Chaste
  throws here. If it goes on shrinking, its tissue stops at
  ``DynamicsConfig.min_area`` with reason "cell area collapsed"),
* and no other extrusion of the same pass touches ``T`` or a neighbour (smallest first).

Extrusion: ``v_1, v_2`` merge into ``v_0``, placed at the triangle's centroid (on its free
axes); the spokes ``s_1, s_2`` now leave ``v_0``; ``next[s_{k+1} ^ 1] = s_k`` drops ``t_k``
from ``N_k`` (each neighbour loses one side); ``T`` (``face_start = −1``), its three edges
and ``v_1, v_2`` become dead slots (nothing is renumbered; dead half-edges are their own
``next`` and start at ``v_0``). The Euler characteristic is unchanged (−2 V, −3 E, −1 F).
The energy loses the removed cell's own terms and ``O(σ l)`` of its short edges.

**Three crushed triangles round a vertex** (``A, B, C`` pairwise adjacent, round a 3-fold
interior vertex ``v``: together the triangle ``p_0 p_1 p_2`` cut in three by the spokes
``v p_k``) are extruded together. Alone, none can be (each neighbour is a triangle, left
with two sides by one T2); they shrink together, as they would when a patch is crushed to
its last three cells. Extruded as one, the cluster is a triangle whose sides are the outer
edges ``h_k = p_k → p_{k+1}`` (in ``A``, ``B``, ``C``) and whose neighbours are the three
cells outside it: the same rule as above with the cluster for ``T`` (every ``p_k`` and
``v`` alike; a corner's valence counts its spoke, which goes with the cluster). ``v, p_1,
p_2`` merge into ``p_0`` at the centroid of ``p_0 p_1 p_2``; ``A, B, C``, their six edges and
``v, p_1, p_2`` become dead slots (−3 V, −6 E, −3 F: the Euler characteristic is
unchanged): the end three successive T2s would reach, which the data structure cannot hold
(a two-sided cell) and the dynamics cannot wait for (the triangles shrink below
``DynamicsConfig.min_area`` within a few steps). A crushed triangle with one triangular neighbour,
or three, or two of which one is not crushed, is blocked.
"""

from __future__ import annotations

import torch

from .geometry import gather_loops
from .halfedge import compact, gather_at, prev_half_edges, scatter_at, select_disjoint, sides_of, walk_vertex
from .params import Value
from .tissue import RUNNING, Tissue, build_loops


def crushed_triangles(tissue: Tissue, short: torch.Tensor, A0: Value, t2_area: float, free_boundary: bool = False
                      ) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, C]`` bool, live three-sided cells of running tissues due for extrusion, and
    ``[B, C]`` bool those of them that are blocked (a neighbour with fewer than 4 sides, or
    the outside), which are left out of the first. The triangular neighbours of one of three
    crushed triangles round a vertex (:func:`_in_triple`) do not block it: the three are
    extruded together (module docstring).

    Args:
        short: ``[B, E]`` edges below their T1 threshold.
        A0: preferred areas (a number, or broadcasting against ``[B, C]``).
        t2_area: the area threshold in units of each cell's ``A0``.
        free_boundary: the outside across one (not more) of the three edges does not block.
    """
    sides = tissue.sides
    tri = sides == 3
    xl = gather_loops(tissue.x, tissue.loops[..., :3])
    d1, d2 = xl[..., 1, :] - xl[..., 0, :], xl[..., 2, :] - xl[..., 0, :]
    area = 0.5 * torch.linalg.vector_norm(torch.cross(d1, d2, dim=-1), dim=-1)
    edges = tissue.loop_he[..., :3].clamp_min(0).long() >> 1
    all_short = short.gather(1, edges.flatten(1)).view_as(edges).all(-1)
    small = area < t2_area * torch.as_tensor(A0, dtype=area.dtype, device=area.device)
    crushed = tri & (small | all_short) & (tissue.status == RUNNING).unsqueeze(1)
    nb = tissue.face.long().gather(1, (tissue.loop_he[..., :3].clamp_min(0).long() ^ 1).flatten(1)).view_as(edges)
    crushed_nb = (nb >= 0) & crushed.gather(1, nb.clamp_min(0).flatten(1)).view_as(nb)
    in_triple = crushed & _in_triple(nb, crushed_nb)
    room = (nb < 0) | (sides.gather(1, nb.clamp_min(0).flatten(1)).view_as(nb) >= 4)
    roomy = (room | (in_triple.unsqueeze(-1) & crushed_nb)).all(-1)
    roomy = roomy & ((nb < 0).sum(-1) <= (1 if free_boundary else 0))
    return crushed & roomy, crushed & ~roomy


def _in_triple(nb: torch.Tensor, crushed_nb: torch.Tensor) -> torch.Tensor:
    """``[B, C]`` bool: exactly two of a triangle's neighbours ``nb`` ``[B, C, 3]`` (across
    its first three edges; ``-1`` outside) are crushed triangles (``crushed_nb`` ``[B, C, 3]``)
    and they are neighbours of each other: three pairwise adjacent triangles, which round a
    common 3-fold vertex (:func:`extrude` checks the half-edges)."""
    B, C, _ = nb.shape
    nbnb = nb.gather(1, nb.clamp_min(0).flatten(1).unsqueeze(-1).expand(B, 3 * C, 3)).view(B, C, 3, 3)
    adjacent = (nbnb.unsqueeze(-1) == nb.view(B, C, 1, 1, 3)).any(-2)  # [k, l]: nb_l is a neighbour of nb_k
    pair = adjacent & crushed_nb.unsqueeze(-1) & crushed_nb.unsqueeze(-2)
    return (crushed_nb.sum(-1) == 2) & pair.flatten(2).any(-1)


def _clusters(tissue: Tissue, h: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The cluster each candidate triangle with half-edges ``h`` ``[B, M, 3]`` extrudes: itself,
    or the three crushed triangles round a vertex it is one of (module docstring).

    Returns the cluster's boundary half-edges ``b`` ``[B, M, 3]`` (``p_k → p_{k+1}``, ``h``
    itself for a lone triangle), ``[B, M]`` bool whether it is a triple (the half-edges close
    round a 3-fold vertex ``v`` with two triangles beside the candidate), and its spokes
    ``[B, M, 3]`` (half-edges leaving ``v``; meaningless unless a triple).
    """
    nxt, face = tissue.next.long(), tissue.face.long()
    nb = gather_at(face, h ^ 1)
    tri = (nb >= 0) & (sides_of(tissue, nb) == 3)
    centre = tri & tri.roll(1, -1)  # corner k (between h_{k-1} and h_k) has triangles on both sides
    j = centre.to(torch.int8).argmax(-1, keepdim=True)
    hj, hj1, hj2 = (h.gather(-1, (j + o) % 3).squeeze(-1) for o in range(3))  # v→p_0, p_0→p_1, p_1→v
    into = hj2 ^ 1  # v → p_1 in the next triangle round v
    b1 = gather_at(nxt, into)
    back = gather_at(nxt, b1)  # p_2 → v
    b2 = gather_at(nxt, back ^ 1)
    closes = ((gather_at(nxt, back) == into) & (gather_at(nxt, b2) == (hj ^ 1))
              & (gather_at(nxt, hj ^ 1) == (back ^ 1)))
    triple = (tri.sum(-1) == 2) & centre.any(-1) & closes
    b = torch.where(triple.unsqueeze(-1), torch.stack([hj1, b1, b2], -1), h)
    return b, triple, torch.stack([hj, into, back ^ 1], -1)


def extrude(tissue: Tissue, crushed: torch.Tensor, max_events: int = 8, rounds: int = 3, max_valence: int = 8,
            free_boundary: bool = False) -> tuple[Tissue, torch.Tensor, torch.Tensor]:
    """Extrude the crushed triangles ``crushed`` ``[B, C]`` that can be, alone or three round a
    vertex (module docstring; with ``free_boundary`` also a lone triangle with one edge on the
    sheet's free edge).

    Returns the new batch, the event rows ``[3 B M, 11]`` (tissue, time, cell, cell type,
    the three neighbours, the surviving vertex ``v_0``, its valence before and after, valid
    flag; one row per extruded cell: the second and third of a triple after the ``B M``
    first) and ``[B]`` the number of candidates refused (their vertices are not interior,
    alike, or their merged valence would exceed ``max_valence``).
    """
    B, C = tissue.batch_size, tissue.n_cells
    dev = tissue.device
    nxt, org, face, fs = tissue.next.long(), tissue.origin.long(), tissue.face.long(), tissue.face_start.long()
    M = min(max_events, C)
    cell, cand = compact(crushed, M)
    T = cell.clamp_min(0)
    h0 = gather_at(fs, T)
    h1 = gather_at(nxt, h0)
    h, triple, spokes = _clusters(tissue, torch.stack([h0, h1, gather_at(nxt, h1)], -1))  # [B, M, 3]
    t, inside = h ^ 1, gather_at(face, h)  # inside: the cluster's cells (T three times for a lone one)
    v, N, s = gather_at(org, h), gather_at(face, t), gather_at(nxt, t)
    vc = gather_at(org, spokes[..., 0])  # the vertex inside a triple
    out, around, closed, inner = (w.view(B, M, 3, *w.shape[2:]) for w in
                                  walk_vertex(nxt, face, h.view(B, 3 * M), max_valence))
    valence = (out >= 0).sum(-1)  # [B, M, 3]
    pairs = [(0, 1), (1, 2), (2, 0)]  # the cells round two corners: the cluster's cell and the neighbour between
    seen = out >= 0  # the outside (face -1) counts as a cell here, the padding after a closed walk does not
    only = torch.stack([((around[:, :, a].unsqueeze(-1) == around[:, :, b].unsqueeze(-2))
                         & seen[:, :, a].unsqueeze(-1) & seen[:, :, b].unsqueeze(-2)).sum((-1, -2)) == 2
                        for a, b in pairs], -1).all(-1)
    merged = (valence - 2).sum(-1) - 3 * triple  # a triple's spokes go with it
    fits = merged <= max_valence
    free = tissue.free.gather(1, torch.cat([v, vc.unsqueeze(-1)], -1).flatten(1).unsqueeze(-1).expand(B, 4 * M, 3))
    free = free.view(B, M, 4, 3)
    alike = ((free[:, :, :3] == free[:, :, :1]).all(-1).all(-1) & free[:, :, 0].any(-1)
             & (~triple | (free[:, :, 3] == free[:, :, 0]).all(-1)))
    distinct = (N[..., 0] != N[..., 1]) & (N[..., 1] != N[..., 2]) & (N[..., 0] != N[..., 2])
    n_out = (N < 0).sum(-1)
    edge_ok = (n_out <= 1) & (inner.all(-1) | (n_out == 1)) if free_boundary else (n_out == 0) & inner.all(-1)
    ok = (cand & edge_ok & (~triple | (n_out == 0)) & distinct & closed.all(-1) & only & fits & alike
          & ((N < 0) | (sides_of(tissue, N) >= 4)).all(-1))
    cells = torch.cat([T.unsqueeze(-1), around.flatten(2)], -1)  # T and every cell round its corners
    xl = tissue.x.gather(1, v.flatten(1).unsqueeze(-1).expand(B, 3 * M, 3)).view(B, M, 3, 3)
    d1, d2 = xl[:, :, 1] - xl[:, :, 0], xl[:, :, 2] - xl[:, :, 0]
    area = torch.linalg.vector_norm(torch.cross(d1, d2, dim=-1), dim=-1)
    order = torch.argsort(torch.where(ok, area, torch.inf), dim=1, stable=True)
    key = torch.empty_like(order).scatter_(1, order, torch.arange(M, device=dev).expand(B, M))
    win = select_disjoint(cells, ok, key, C, rounds)
    new = _rewire(tissue, win, triple, h, spokes, inside, N, s, out, cells, torch.where(free[:, :, 0],
                                                                                      xl.mean(2), xl[:, :, 0]))
    n_cells = torch.where(triple, 3, 1) * win
    new = new.replace(n_t2=tissue.n_t2 + n_cells.sum(1))
    rows = []
    for c, valid in [(cell, win), (inside[..., 1], win & triple), (inside[..., 2], win & triple)]:
        cols = [torch.arange(B, device=dev).unsqueeze(1).expand(B, M), tissue.t.unsqueeze(1).expand(B, M), c,
                gather_at(tissue.cell_type, c), N[..., 0], N[..., 1], N[..., 2], v[..., 0], valence[..., 0], merged,
                valid]  # one row per cell: a triple's second and third cells (k = 1, 2) after the first
        rows.append(torch.stack([x.to(torch.float64) for x in cols], -1).view(B * M, len(cols)))
    return new, torch.cat(rows), (cand & ~ok).sum(1)


def _rewire(tissue: Tissue, win: torch.Tensor, triple: torch.Tensor, h: torch.Tensor, spokes: torch.Tensor,
            inside: torch.Tensor, N: torch.Tensor, s: torch.Tensor, out: torch.Tensor, cells: torch.Tensor,
            centre: torch.Tensor) -> Tissue:
    """The winning extrusions ``win`` ``[B, M]`` made: the clusters with boundary half-edges
    ``h`` ``[B, M, 3]`` (and, where ``triple``, their ``spokes`` ``[B, M, 3]``), cells
    ``inside`` and neighbours ``N`` ``[B, M, 3]``, each neighbour's half-edge ``s`` after the
    one it loses, the half-edges ``out`` ``[B, M, 3, W]`` leaving each corner, every cell
    ``cells`` ``[B, M, S]`` whose loop changes, and ``centre`` ``[B, M, 3]`` where ``v_0`` goes."""
    B, M = win.shape
    nxt, org, fs = tissue.next.long(), tissue.origin.long(), tissue.face_start.long()
    t = h ^ 1
    w3 = win.unsqueeze(-1).expand(B, M, 3)
    wt = (win & triple).unsqueeze(-1).expand(B, M, 3)
    v0 = gather_at(org, h[..., 0])
    sp = torch.cat([spokes, spokes ^ 1], -1)  # dead like h and t: their own next, starting at v_0
    p = gather_at(prev_half_edges(nxt), t)  # arrives at v_{k+1} in N_k (s_{k+1} ^ 1 at a 3-fold corner)
    nxt_new = scatter_at(nxt, torch.cat([p, h, t, sp], -1), torch.cat([s, h, t, sp], -1),
                         torch.cat([w3, w3, w3, wt, wt], -1))
    leaving = torch.cat([out[:, :, 1:].flatten(2), h, t, sp], -1)  # every half-edge leaving v_1, v_2, and the dead
    moved = torch.cat([w3.new_ones(B, M, leaving.shape[-1] - 6), wt, wt], -1) & win.unsqueeze(-1) & (leaving >= 0)
    org_new = scatter_at(org, leaving, v0.unsqueeze(-1).expand_as(leaving), moved)
    fs_n = gather_at(fs, N)
    tnp = torch.cat([inside, N], -1)
    fs_new = scatter_at(fs, tnp, torch.cat([torch.full_like(inside, -1), torch.where(fs_n == t, s, fs_n)], -1),
                        win.unsqueeze(-1) & (tnp >= 0))
    x_new = scatter_at(tissue.x, v0, centre, win)
    changed = win.unsqueeze(-1) & (cells >= 0)
    touched = torch.where(changed, cells, 0).view(B, -1)
    loops, loop_he, _ = build_loops(org_new, nxt_new, gather_at(fs_new, touched), tissue.max_sides)
    changed = changed.view(B, -1)
    dead_v = torch.cat([gather_at(org, h[..., 1:]), gather_at(org, spokes[..., :1])], -1)
    dead_e = torch.cat([h >> 1, spokes >> 1], -1)
    return tissue.replace(
        x=x_new, origin=org_new.to(torch.int32), next=nxt_new.to(torch.int32), face_start=fs_new.to(torch.int32),
        loops=scatter_at(tissue.loops, touched, loops, changed),
        loop_he=scatter_at(tissue.loop_he, touched, loop_he, changed),
        vertex_alive=scatter_at(tissue.vertex_alive, dead_v, torch.zeros_like(dead_v, dtype=torch.bool),
                                torch.cat([w3[..., 1:], wt[..., :1]], -1)),
        edge_alive=scatter_at(tissue.edge_alive, dead_e, torch.zeros_like(dead_e, dtype=torch.bool),
                              torch.cat([w3, wt], -1)),
    )


__all__ = ["crushed_triangles", "extrude"]
