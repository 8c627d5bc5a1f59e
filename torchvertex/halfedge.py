"""Batched half-edge primitives shared by the topology changes (T1, merge, T2).

Every function works on all tissues of a batch at once: index tensors are ``[B, ...]``
and ``-1`` marks "none". Nothing here loops over tissues, cells or events.
"""

from __future__ import annotations

import torch

from .geometry import geometry
from .tissue import Tissue


def gather_at(a: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Gather ``a[b, idx[b, ...]]`` for ``a`` ``[B, N]`` and any ``idx`` ``[B, ...]`` (``-1`` -> 0)."""
    shape = idx.shape
    return a.gather(1, idx.clamp_min(0).reshape(shape[0], -1)).view(shape)


def scatter_at(a: torch.Tensor, idx: torch.Tensor, val: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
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


def normalize(v: torch.Tensor) -> torch.Tensor:
    return v / torch.linalg.vector_norm(v, dim=-1, keepdim=True).clamp_min(1e-300)


def rotate(d: torch.Tensor, axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues rotation of vectors ``d`` ``[..., 3]`` about unit ``axis`` by ``angle`` (rad)."""
    c, s = torch.cos(angle).unsqueeze(-1), torch.sin(angle).unsqueeze(-1)
    return d * c + torch.linalg.cross(axis, d) * s + axis * (axis * d).sum(-1, keepdim=True) * (1 - c)


def walk_vertex(nxt: torch.Tensor, face: torch.Tensor, h: torch.Tensor, steps: int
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
        f = gather_at(face, x)
        faces.append(torch.where(closed, -1, f))
        interior = interior & (closed | (f >= 0))
        x = gather_at(nxt, x ^ 1)
        closed = closed | (x == h)
    return torch.stack(out, -1), torch.stack(faces, -1), closed, interior


def prev_half_edge(nxt: torch.Tensor, h: torch.Tensor, steps: int) -> torch.Tensor:
    """The half-edge before ``h`` around its face, found within ``steps`` hops."""
    x, p = h, h
    for _ in range(steps):
        nx = gather_at(nxt, x)
        p = torch.where(nx == h, x, p)
        x = nx
    return p


def prev_half_edges(nxt: torch.Tensor) -> torch.Tensor:
    """``[B, H]`` the half-edge before each one around its face: the inverse permutation of
    ``next`` (dead half-edges are their own ``next``, so their own ``prev``)."""
    B, H = nxt.shape
    return torch.empty_like(nxt).scatter_(1, nxt, torch.arange(H, device=nxt.device).expand(B, H))


def sides_of(tissue: Tissue, cells: torch.Tensor) -> torch.Tensor:
    """Number of sides of ``cells`` ``[B, ...]`` (from the padded loops)."""
    B, K = tissue.batch_size, tissue.max_sides
    idx = cells.clamp_min(0).reshape(B, -1, 1).expand(-1, -1, K)
    return (tissue.loop_he.gather(1, idx) >= 0).sum(-1).view(cells.shape)


def sub_geometry(tissue: Tissue, cells: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Centroids and vector areas ``[B, ..., 3]`` of ``cells`` ``[B, ...]`` only."""
    B, K = tissue.batch_size, tissue.max_sides
    idx = cells.clamp_min(0).reshape(B, -1, 1).expand(-1, -1, K)
    loops, mask = tissue.loops.gather(1, idx), tissue.loop_he.gather(1, idx) >= 0
    g = geometry(tissue.x, loops, mask)
    return g.centroids(mask).view(*cells.shape, 3), g.vector_area.view(*cells.shape, 3)



def compact(short: torch.Tensor, m: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Compact the first ``m`` true entries of ``short`` ``[B, E]`` into ``[B, m]`` edge ids."""
    B, E = short.shape
    pos = torch.cumsum(short, 1) - 1
    slot = torch.where(short & (pos < m), pos, m)
    ids = torch.full((B, m + 1), -1, dtype=torch.int64, device=short.device)
    ids.scatter_(1, slot, torch.arange(E, device=short.device).expand(B, E))
    ids = ids[:, :m]
    return ids, ids >= 0


def select_disjoint(cells: torch.Tensor, valid: torch.Tensor, key: torch.Tensor, n_cells: int, rounds: int
                    ) -> torch.Tensor:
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
