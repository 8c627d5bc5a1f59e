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
  and counted; Chaste throws here. If it goes on shrinking, its tissue stops at
  ``DynamicsConfig.min_area`` with reason "cell area collapsed"),
* and no other extrusion of the same pass touches ``T`` or a neighbour (smallest first).

Extrusion: ``v_1, v_2`` merge into ``v_0``, placed at the triangle's centroid (on its free
axes); the spokes ``s_1, s_2`` now leave ``v_0``; ``next[s_{k+1} ^ 1] = s_k`` drops ``t_k``
from ``N_k`` (each neighbour loses one side); ``T`` (``face_start = −1``), its three edges
and ``v_1, v_2`` become dead slots (nothing is renumbered; dead half-edges are their own
``next`` and start at ``v_0``). The Euler characteristic is unchanged (−2 V, −3 E, −1 F).
The energy loses the removed cell's own terms and ``O(σ l)`` of its short edges.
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
    the outside), which are left out of the first.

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
    roomy = ((nb < 0) | (sides.gather(1, nb.clamp_min(0).flatten(1)).view_as(nb) >= 4)).all(-1)
    roomy = roomy & ((nb < 0).sum(-1) <= (1 if free_boundary else 0))
    return crushed & roomy, crushed & ~roomy


def extrude(tissue: Tissue, crushed: torch.Tensor, max_events: int = 8, rounds: int = 3, max_valence: int = 8,
            free_boundary: bool = False) -> tuple[Tissue, torch.Tensor, torch.Tensor]:
    """Extrude the crushed triangles ``crushed`` ``[B, C]`` that can be (module docstring;
    with ``free_boundary`` also a triangle with one edge on the sheet's free edge).

    Returns the new batch, the event rows ``[B * M, 11]`` (tissue, time, cell, cell type,
    the three neighbours, the surviving vertex ``v_0``, its valence before and after, valid
    flag) and ``[B]`` the number of candidates refused (their vertices are not interior,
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
    h = torch.stack([h0, h1, gather_at(nxt, h1)], -1)  # [B, M, 3]
    t = h ^ 1
    v, N, s = gather_at(org, h), gather_at(face, t), gather_at(nxt, t)
    out, around, closed, inner = (w.view(B, M, 3, *w.shape[2:]) for w in
                                  walk_vertex(nxt, face, h.view(B, 3 * M), max_valence))
    valence = (out >= 0).sum(-1)  # [B, M, 3]
    pairs = [(0, 1), (1, 2), (2, 0)]  # the cells round two corners: T and the neighbour between them only
    seen = out >= 0  # the outside (face -1) counts as a cell here, the padding after a closed walk does not
    only = torch.stack([((around[:, :, a].unsqueeze(-1) == around[:, :, b].unsqueeze(-2))
                         & seen[:, :, a].unsqueeze(-1) & seen[:, :, b].unsqueeze(-2)).sum((-1, -2)) == 2
                        for a, b in pairs], -1).all(-1)
    fits = (valence - 2).sum(-1) <= max_valence
    free = tissue.free.gather(1, v.flatten(1).unsqueeze(-1).expand(B, 3 * M, 3)).view(B, M, 3, 3)
    alike = (free == free[:, :, :1]).all(-1).all(-1) & free[:, :, 0].any(-1)
    distinct = (N[..., 0] != N[..., 1]) & (N[..., 1] != N[..., 2]) & (N[..., 0] != N[..., 2])
    n_out = (N < 0).sum(-1)
    edge_ok = (n_out <= 1) & (inner.all(-1) | (n_out == 1)) if free_boundary else (n_out == 0) & inner.all(-1)
    ok = (cand & edge_ok & distinct & closed.all(-1) & only & fits & alike
          & ((N < 0) | (sides_of(tissue, N) >= 4)).all(-1))
    cells = torch.cat([T.unsqueeze(-1), around.flatten(2)], -1)  # T and every cell round its corners
    xl = tissue.x.gather(1, v.flatten(1).unsqueeze(-1).expand(B, 3 * M, 3)).view(B, M, 3, 3)
    d1, d2 = xl[:, :, 1] - xl[:, :, 0], xl[:, :, 2] - xl[:, :, 0]
    area = torch.linalg.vector_norm(torch.cross(d1, d2, dim=-1), dim=-1)
    order = torch.argsort(torch.where(ok, area, torch.inf), dim=1, stable=True)
    key = torch.empty_like(order).scatter_(1, order, torch.arange(M, device=dev).expand(B, M))
    win = select_disjoint(cells, ok, key, C, rounds)

    w3 = win.unsqueeze(-1).expand(B, M, 3)
    v0 = v[..., 0]
    p = gather_at(prev_half_edges(nxt), t)  # arrives at v_{k+1} in N_k (s_{k+1} ^ 1 at a 3-fold corner)
    nxt_new = scatter_at(nxt, torch.cat([p, h, t], -1), torch.cat([s, h, t], -1), torch.cat([w3, w3, w3], -1))
    leaving = torch.cat([out[:, :, 1:].flatten(2), h, t], -1)  # every half-edge leaving v_1, v_2, and T's
    org_new = scatter_at(org, leaving, v0.unsqueeze(-1).expand_as(leaving), win.unsqueeze(-1) & (leaving >= 0))
    fs_n = gather_at(fs, N)
    tnp = torch.cat([T.unsqueeze(-1), N], -1)
    fs_new = scatter_at(fs, tnp, torch.cat([torch.full_like(T, -1).unsqueeze(-1), torch.where(fs_n == t, s, fs_n)],
                                           -1), win.unsqueeze(-1) & (tnp >= 0))
    centre = torch.where(free[:, :, 0], xl.mean(2), xl[:, :, 0])
    x_new = scatter_at(tissue.x, v0, centre, win)
    changed = win.unsqueeze(-1) & (cells >= 0)
    touched = torch.where(changed, cells, 0).view(B, -1)
    loops, loop_he, _ = build_loops(org_new, nxt_new, gather_at(fs_new, touched), tissue.max_sides)
    changed = changed.view(B, -1)
    new = tissue.replace(
        x=x_new, origin=org_new.to(torch.int32), next=nxt_new.to(torch.int32), face_start=fs_new.to(torch.int32),
        loops=scatter_at(tissue.loops, touched, loops, changed),
        loop_he=scatter_at(tissue.loop_he, touched, loop_he, changed),
        vertex_alive=scatter_at(tissue.vertex_alive, v[..., 1:], torch.zeros_like(w3[..., 1:]), w3[..., 1:]),
        edge_alive=scatter_at(tissue.edge_alive, h >> 1, torch.zeros_like(w3), w3),
        n_t2=tissue.n_t2 + win.sum(1),
    )
    cols = [torch.arange(B, device=dev).unsqueeze(1).expand(B, M), tissue.t.unsqueeze(1).expand(B, M), cell,
            gather_at(tissue.cell_type, T), N[..., 0], N[..., 1], N[..., 2], v0, valence[..., 0],
            (valence - 2).sum(-1), win]
    rows = torch.stack([c.to(torch.float64) for c in cols], -1).view(B * M, len(cols))
    return new, rows, (cand & ~ok).sum(1)


__all__ = ["crushed_triangles", "extrude"]
