"""Cell division as a batched topology change (docs/physics.md, "Cell division (operation)").

A dividing cell ``M`` (a loop of ``n`` half-edges ``h_0 … h_{n−1}``, ``h_k: x_k → x_{k+1}``)
is cut by the plane that contains its unit normal ``n̂`` and a direction ``d``, through its
centroid ``c`` (the vertex average, :meth:`~torchvertex.geometry.Geometry.centroids`): with
``m̂ = n̂ × d`` (normalised) and ``s_k = (x_k − c)·m̂``, the edge ``k`` is crossed where
``s_k ≥ 0`` and ``s_{k+1} ≥ 0`` differ. A cell is cut when exactly two edges ``i < j`` are
crossed (always, for a convex cell; a non-convex cell crossed four times is refused). The new
vertices ``p`` on ``h_i`` and ``q`` on ``h_j`` sit where the plane crosses them, at the
fraction ``s_k / (s_k − s_{k+1})``, kept within ``[min_fraction, 1 − min_fraction]`` of the
edge (no edge shorter than that fraction of the one it splits). Writing ``a = h_i``,
``b = h_j``, new edges ``a₂`` (``p → x_{i+1}``), ``b₂`` (``q → x_{j+1}``) and ``d``
(``p → q``), each with its twin (``t = h ^ 1``):

* ``M`` keeps ``a (x_i → p) → d → b₂ → h_{j+1} … h_{i−1}``; the daughter ``D`` (a new cell
  slot) takes ``a₂ → h_{i+1} … h_{j−1} → b (x_j → q) → d^1``;
* across each crossed edge the neighbour (or the outside) gains a side: ``prev(t_a) → a₂^1
  (x_{i+1} → p) → t_a (p → x_i)``, and the same for ``b``.

Daughter 1 keeps the mother's slot (its id, parameters and ``face_start``); daughter 2 gets a
new slot with the mother's ``cell_type``. Per-cell parameters held outside the tissue
(``[B, C]`` tensors) follow with :meth:`Divisions.inherit`. Positions of the old vertices do
not change, and the new ones lie on the old edges, so the daughters' vector areas sum to the
mother's exactly (their areas too, for a planar cell). The Euler characteristic is unchanged
(+2 V, +3 E, +1 F). Split edges keep their tension noise on both halves; the new edge draws
its own from the tissue's stream (one draw per call, :mod:`torchvertex.rng`), and all three
start with no T1 history.

**Slots.** A division takes one cell slot, two vertex slots and three edge slots, the dead
ones of lowest id first: cells removed by T2, vertices and edges removed by merges or T2
(except the dead edge a many-fold vertex keeps for its split, :mod:`.junctions`), then the spare
slots of :meth:`~torchvertex.Tissue.with_capacity`. A tissue whose divisions of one call do
not fit its dead slots stops (status ``FAILED``, reason ``"division capacity exhausted"``) in
the state before the call: the batch's shapes never change inside a run (a re-allocation
would recompile every kernel and re-shape every tissue of the batch for one), and a stop is a
value, without a host sync. Size the capacity for the growth you expect.

**Conflicts.** A division claims the mother and the cells across its two crossed edges; no
two divisions of one call share a claimed cell. Among divisions that compete, the mother of
lowest id wins (``rounds`` greedy rounds, :func:`~torchvertex.halfedge.select_disjoint`);
the others are *deferred* (outcome ``DEFERRED``) and may be asked again in a later call. A
division that would leave a daughter or a neighbour with more than ``K`` sides is refused
(``LOOP_FULL``) and the mesh is left as it is.

No Python loop over tissues, cells or events, and no host sync (checked on the stand-in
accelerator of tests/test_host_sync.py): a fixed axis given as Python numbers is one copy
from the host (give a device tensor to avoid it), and a callable direction rule may make
syncs of its own.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from .. import rng
from ..geometry import Geometry, gather_loops, loop_geometry
from ..halfedge import compact, gather_at, prev_half_edges, scatter_at, select_disjoint
from ..tissue import FAILED, REASON_CAPACITY, RUNNING, Tissue

#: Outcome codes of :attr:`Divisions.outcome`, per cell.
NOT_ASKED, DIVIDED, DEFERRED, LOOP_FULL, NO_CUT, NO_CAPACITY, NOT_ALIVE, TOO_FEW_SIDES = range(8)
OUTCOME_NAMES = ("not asked", "divided", "deferred (conflict with another division of the call)",
                 "a loop would exceed max_sides", "the plane does not cross exactly two edges",
                 "the tissue's spare slots ran out (it stopped)", "dead cell or stopped tissue",
                 "a daughter would have fewer than min_sides sides")
#: Named direction rules of :func:`divide`.
RULES = ("long", "short", "random")
#: Columns of :meth:`Divisions.rows`.
ROW_COLUMNS = ("tissue", "time", "mother", "daughter", "dx", "dy", "dz", "cell_type", "valid")

Direction = str | Sequence[float] | torch.Tensor | Callable[[Tissue], torch.Tensor]


@dataclass(frozen=True)
class Divisions:
    """What one :func:`divide` call did, per mother slot (``[B, C]``, ``C`` the cell slots).

    Attributes:
        divided: ``[B, C]`` bool, the cells that divided.
        outcome: ``[B, C]`` int64 outcome code (``DIVIDED``, ``DEFERRED``, …; :data:`OUTCOME_NAMES`).
        daughter: ``[B, C]`` int64 slot of the second daughter (the first keeps the mother's
            slot), ``-1`` where no division.
        direction: ``[B, C, 3]`` the unit direction of the cut (in the cell's plane; the cut
            line runs along it), 0 where no division.
        vertices: ``[B, C, 2]`` int64 the new vertices ``p, q`` (``-1``: none).
        edge: ``[B, C]`` int64 the new edge ``p → q`` between the daughters (``-1``: none).
        crossed: ``[B, C, 2]`` int64 the two crossed edges (they keep their first halves).
        halves: ``[B, C, 2]`` int64 the new edges that hold the crossed edges' second halves.
        cell_type: ``[B, C]`` int64 the mother's type.
        time: ``[B]`` time of the call.
    """

    divided: torch.Tensor
    outcome: torch.Tensor
    daughter: torch.Tensor
    direction: torch.Tensor
    vertices: torch.Tensor
    edge: torch.Tensor
    crossed: torch.Tensor
    halves: torch.Tensor
    cell_type: torch.Tensor
    time: torch.Tensor

    def rows(self) -> torch.Tensor:
        """``[B * C, 9]`` float64 event rows (:data:`ROW_COLUMNS`: tissue, time, mother,
        daughter, the direction, the type, valid flag); no host sync: filter on ``valid``."""
        B, C = self.divided.shape
        dev = self.divided.device
        cols = [torch.arange(B, device=dev).unsqueeze(1).expand(B, C), self.time.unsqueeze(1).expand(B, C),
                torch.arange(C, device=dev).expand(B, C), self.daughter, *self.direction.unbind(-1),
                self.cell_type, self.divided]
        return torch.stack([c.to(torch.float64) for c in cols], -1).view(B * C, len(cols))

    def inherit(self, values: torch.Tensor) -> torch.Tensor:
        """Per-cell ``values`` (``[B, C, ...]``, ``[C]`` or ``[B, 1]``: a parameter ``A0``, a clock)
        as ``[B, C, ...]``, each new daughter's slot given its mother's value."""
        B, C = self.divided.shape
        values = values.expand(B, C, *values.shape[2:])
        return scatter_at(values, self.daughter, values, self.divided)  # event c is mother c

    def inherit_edges(self, values: torch.Tensor, new_edge: float | torch.Tensor) -> torch.Tensor:
        """Per-edge ``values`` ``[B, E, ...]`` or ``[E]`` (a tension ``σ``, a bending ``c``) as
        ``[B, E, ...]`` after the call: each crossed edge's second half takes the crossed
        edge's value, the new edge between the daughters ``new_edge`` (a number, or
        ``[B, C, ...]`` per mother)."""
        B, C = self.divided.shape
        values = values.unsqueeze(0) if values.dim() == 1 else values
        values = values.expand(B, *values.shape[1:])
        w = self.divided.unsqueeze(-1).expand(B, C, 2)
        out = scatter_at(values, self.halves, _gather_rows(values, self.crossed.clamp_min(0).view(B, 2 * C))
                         .view(B, C, 2, *values.shape[2:]), w)
        fill = torch.as_tensor(new_edge, dtype=values.dtype, device=values.device).expand(B, C, *values.shape[2:])
        return scatter_at(out, self.edge, fill, self.divided)


def _gather_rows(values: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``values[b, idx[b, k], ...]`` for ``values`` ``[B, N, ...]`` and ``idx`` ``[B, M]``."""
    tail = values.shape[2:]
    return values.gather(1, idx.view(*idx.shape, *([1] * len(tail))).expand(*idx.shape, *tail))


def plane_basis(normal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit vectors ``u, v`` ``[..., 3]`` spanning the plane normal to ``normal`` ``[..., 3]``
    (``u, v, n̂`` right-handed; elementwise, so the same for a cell alone or in a batch)."""
    axis = torch.nn.functional.one_hot(normal.abs().argmin(-1), 3).to(normal.dtype)
    u = torch.linalg.cross(normal, axis)
    u = u / torch.linalg.vector_norm(u, dim=-1, keepdim=True).clamp_min(torch.finfo(u.dtype).tiny)
    return u, torch.linalg.cross(normal, u)


#: Elements the vectorised CPU loops of ATen take per iteration divide this (twice the SIMD
#: width in float64: 4 with NEON, 8 with AVX2, 16 with AVX-512).
_VECTOR_BLOCK = 64


def batch_invariant_atan2(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``atan2(y, x)`` (same shapes), each element the same bits wherever it lies in its
    tensor. ATen's CPU loop runs the last ``n mod 2·width`` elements of a tensor through the
    scalar ``atan2``, which differs from the vectorised one in the last bit for about 1.5 %
    of inputs, so a cell's angle would depend on where its row falls in the batch (a
    division step run on a sub-batch of tissues, or a tissue alone, would move it). The
    flattened inputs are padded to a multiple of :data:`_VECTOR_BLOCK` elements, so every
    element takes the vectorised code. Elsewhere than on CPU, ``torch.atan2``."""
    if y.device.type != "cpu":
        return torch.atan2(y, x)
    n = y.numel()
    pad = -n % _VECTOR_BLOCK
    flat = [torch.nn.functional.pad(v.reshape(-1), (0, pad), value=1.0) for v in (y, x)]
    return torch.atan2(*flat)[:n].view(y.shape)


def _subset(tissue: Tissue, cells: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """The loops and loop mask ``[B, M, K]`` of the cells ``cells [B, M]`` (``-1``: none, no
    real slot), or of every cell (``cells`` None)."""
    if cells is None:
        return tissue.loops, tissue.loop_mask
    idx = cells.clamp_min(0)
    return _gather_rows(tissue.loops, idx), _gather_rows(tissue.loop_mask, idx) & (cells >= 0).unsqueeze(-1)


@dataclass(frozen=True)
class _Loops:
    """The loops of some cells and their geometry, measured once for a call (the direction
    rule and the cut read the same values): ``mask [B, M, K]``, positions ``xl [B, M, K, 3]``,
    the :class:`~torchvertex.geometry.Geometry` ``g`` and the centroids ``c [B, M, 3]``."""

    mask: torch.Tensor
    xl: torch.Tensor
    g: Geometry
    c: torch.Tensor

    @staticmethod
    def of(tissue: Tissue, cells: torch.Tensor | None) -> _Loops:
        """The loops of the cells ``cells [B, M]`` (``-1``: none), or of every cell (None)."""
        loops, mask = _subset(tissue, cells)
        xl = gather_loops(tissue.x, loops)
        g = loop_geometry(xl, mask)
        return _Loops(mask, xl, g, g.centroids(mask))


def shape_axes(tissue: Tissue, cells: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit long and short axes ``[B, C, 3]`` of every cell's shape tensor, in its plane
    (``[B, M, 3]`` of the cells ``cells [B, M]`` only, when given: the same values).

    The shape tensor is the second moment of the cell's area about its centroid ``c``,
    ``S = ∫ (r − c)(r − c)ᵀ dA``, summed over the triangles ``(c, x_k, x_{k+1})`` (each
    ``(A_t / 6)(a aᵀ + b bᵀ + (a bᵀ + b aᵀ)/2)``, ``a, b`` its corners from ``c``) and
    taken in the plane of :func:`plane_basis`; the long axis is at angle
    ``½ atan2(2 S_uv, S_uu − S_vv)`` from ``u``. Units: the axes are unit vectors.
    """
    return _shape_axes(_Loops.of(tissue, cells))


def _shape_axes(lo: _Loops) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`shape_axes` of the measured loops ``lo``: long and short axes ``[B, M, 3]``."""
    u, v = plane_basis(lo.g.normal)
    r = lo.xl - lo.c.unsqueeze(2)  # padding repeats x_0: zero-area triangles
    p, q = (r * u.unsqueeze(2)).sum(-1), (r * v.unsqueeze(2)).sum(-1)
    p1, q1 = torch.roll(p, -1, 2), torch.roll(q, -1, 2)
    area = 0.5 * (p * q1 - p1 * q)
    suu = (area * (p * p + p1 * p1 + p * p1)).sum(-1) / 6
    svv = (area * (q * q + q1 * q1 + q * q1)).sum(-1) / 6
    suv = (area * (2 * p * q + 2 * p1 * q1 + p * q1 + p1 * q)).sum(-1) / 12
    theta = 0.5 * batch_invariant_atan2(2 * suv, suu - svv)
    long = torch.cos(theta).unsqueeze(-1) * u + torch.sin(theta).unsqueeze(-1) * v
    return long, torch.linalg.cross(lo.g.normal, long)


def cut_directions(tissue: Tissue, rule: Direction, cells: torch.Tensor | None = None,
                   loops: _Loops | None = None) -> torch.Tensor:
    """``[B, C, 3]`` the direction each cell's cut runs along (the plane holds it and the normal);
    ``[B, M, 3]`` for the cells ``cells [B, M]`` (``-1``: none) only, when given.

    Args:
        rule: ``"long"`` (Hertwig's rule: the cut crosses the long axis of the shape tensor,
            i.e. runs along the short axis), ``"short"`` (the cut crosses the short axis), or
            ``"random"`` (uniform in the cell's plane: angle ``2π u`` from :func:`plane_basis`'s
            ``u``, ``u`` one draw per cell from the tissue's counter-based stream at its
            current ``rng_counter``); a fixed tissue axis ``[3]`` or ``[B, 3]``; a ``[B, C, 3]``
            tensor; or a callable of the tissue returning ``[B, C, 3]``.
        loops: the cells' measured loops, if the caller has them (else measured here).
    Raises:
        ValueError: an unknown rule name, or a tensor that does not broadcast to ``[B, C, 3]``.
    """
    B, C = tissue.batch_size, tissue.n_cells
    if isinstance(rule, str):
        if rule not in RULES:
            raise ValueError(f"unknown division direction rule {rule!r}; use one of {RULES}, an axis or a callable")
        lo = _Loops.of(tissue, cells) if loops is None else loops
        if rule == "random":
            u, v = plane_basis(lo.g.normal)
            angle = 2 * math.pi * rng.uniform(tissue.seed, tissue.rng_counter, (C, 2), tissue.dtype)[..., 0]
            if cells is not None:  # each cell's own draw, whichever cells are asked
                angle = angle.gather(1, cells.clamp_min(0))
            return torch.cos(angle).unsqueeze(-1) * u + torch.sin(angle).unsqueeze(-1) * v
        long, short = _shape_axes(lo)
        return short if rule == "long" else long
    d = rule(tissue) if callable(rule) else torch.as_tensor(rule, dtype=tissue.dtype, device=tissue.device)
    d = d.to(tissue.dtype)
    if d.dim() == 2:
        d = d.unsqueeze(1)
    try:
        d = d.expand(B, C, 3)
    except RuntimeError:
        raise ValueError(f"a division direction of shape {tuple(d.shape)} does not broadcast to "
                         f"[B, C, 3] = [{B}, {C}, 3]; give [3], [B, 3] or [B, C, 3]") from None
    return d if cells is None else _gather_rows(d, cells.clamp_min(0))


def _cut(tissue: Tissue, d: torch.Tensor, min_fraction: float, cells: torch.Tensor, lo: _Loops
         ) -> dict[str, torch.Tensor]:
    """The cut of the cells ``cells [B, M]`` (``-1``: none, ``lo`` their measured loops) along
    ``d`` ``[B, M, 3]``, as ``[B, C]`` tensors: the crossed loop slots ``i < j``, the fractions
    along them, the in-plane unit direction, whether the cut is valid and ``seen`` (the cells
    cut)."""
    B, C, K = tissue.batch_size, tissue.n_cells, tissue.max_sides
    mask, n = lo.mask, lo.g.normal
    dp = d - (d * n).sum(-1, keepdim=True) * n
    size = torch.linalg.vector_norm(dp, dim=-1)
    good = size > 1e-6 * torch.linalg.vector_norm(d, dim=-1)
    dp = dp / size.clamp_min(torch.finfo(d.dtype).tiny).unsqueeze(-1)
    m = torch.linalg.cross(n, dp)
    s = ((lo.xl - lo.c.unsqueeze(2)) * m.unsqueeze(2)).sum(-1)  # [B, C, K]
    s1 = torch.roll(s, -1, 2)  # the next slot (padding repeats x_0, which follows the last slot)
    cross = mask & ((s >= 0) != (s1 >= 0))
    slot = torch.arange(K, device=tissue.device)
    i = torch.where(cross, slot, K).amin(-1)
    j = torch.where(cross, slot, -1).amax(-1)
    frac = (s / (s - s1).where(cross, torch.ones_like(s))).clamp(min_fraction, 1 - min_fraction)
    seen = cells >= 0
    ok = good & (cross.sum(-1) == 2) & gather_at(tissue.cell_alive, cells) & seen
    i, j = torch.where(ok, i, 0), torch.where(ok, j, 0)
    fi, fj = frac.gather(2, i.unsqueeze(-1)).squeeze(-1), frac.gather(2, j.unsqueeze(-1)).squeeze(-1)
    ij = scatter_at(torch.zeros(B, C, 2, dtype=i.dtype, device=i.device), cells, torch.stack([i, j], -1), seen)
    f = scatter_at(torch.zeros(B, C, 2, dtype=fi.dtype, device=fi.device), cells, torch.stack([fi, fj], -1), seen)
    flags = scatter_at(torch.zeros(B, C, 2, dtype=torch.bool, device=ok.device), cells, torch.stack([ok, seen], -1),
                       seen)
    direction = scatter_at(torch.zeros(B, C, 3, dtype=dp.dtype, device=dp.device), cells, dp, seen)
    return dict(i=ij[..., 0], j=ij[..., 1], fi=f[..., 0], fj=f[..., 1], direction=direction, ok=flags[..., 0],
                seen=flags[..., 1])


def _select(tissue: Tissue, want: torch.Tensor, cut: dict[str, torch.Tensor], rounds: int, min_sides: int = 3
            ) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """The divisions that go ahead ``[B, C]``, the outcome codes so far and the half-edges."""
    B, C, K = tissue.batch_size, tissue.n_cells, tissue.max_sides
    dev = tissue.device
    live = tissue.cell_alive & (tissue.status == RUNNING).unsqueeze(1)
    he = tissue.loop_he.long()
    a = he.gather(2, cut["i"].unsqueeze(-1)).squeeze(-1).clamp_min(0)
    b = he.gather(2, cut["j"].unsqueeze(-1)).squeeze(-1).clamp_min(0)
    face = tissue.face.long()
    na, nb = gather_at(face, a ^ 1), gather_at(face, b ^ 1)
    sides = tissue.sides
    span = cut["j"] - cut["i"]
    gain = lambda nbr, other: gather_at(sides, nbr) + 1 + (nbr == other).long()  # noqa: E731
    fits = ((sides - span + 2 <= K) & (span + 2 <= K) & ((na < 0) | (gain(na, nb) <= K))
            & ((nb < 0) | (gain(nb, na) <= K)))
    asked = want & live
    enough = (sides - span + 2 >= min_sides) & (span + 2 >= min_sides)
    ok = asked & cut["ok"] & fits & enough
    mothers = torch.arange(C, device=dev).expand(B, C)
    claims = torch.stack([mothers, na, nb], -1)
    win = select_disjoint(claims, ok, mothers, C, rounds)
    outcome = torch.full((B, C), NOT_ASKED, dtype=torch.int64, device=dev)
    outcome = torch.where(want, NOT_ALIVE, outcome)
    outcome = torch.where(asked, NO_CUT, outcome)
    outcome = torch.where(asked & cut["ok"], torch.where(enough, LOOP_FULL, TOO_FEW_SIDES), outcome)
    outcome = torch.where(ok | (asked & ~cut["seen"]), DEFERRED, outcome)
    return win, outcome, dict(a=a, b=b)


def _free_edges(tissue: Tissue) -> torch.Tensor:
    """``[B, E]`` dead edges a division may take: not the one a live many-fold vertex keeps
    for its split (the dead edge of largest id whose even half-edge starts at it,
    :mod:`.junctions`). Only that one: every spare edge of
    :meth:`~torchvertex.Tissue.with_capacity` starts at the first spare vertex, and once a
    division made that vertex live and merges made it many-fold, holding all of them
    stopped the tissue for want of capacity with hundreds of slots free."""
    B, V, E = tissue.batch_size, tissue.n_vertices, tissue.n_edges
    dev = tissue.device
    org = tissue.origin.long()
    live = tissue.edge_alive.repeat_interleave(2, dim=1).long()
    valence = torch.zeros(B, V, dtype=torch.long, device=dev).scatter_add_(1, org, live)
    key = torch.where(tissue.edge_alive, V, org[:, 0::2])
    own = torch.full((B, V + 1), -1, dtype=torch.long, device=dev).scatter_reduce_(
        1, key, torch.arange(E, device=dev).expand(B, E), "amax")[:, :V]
    keeps = tissue.vertex_alive & (valence >= 4) & (own >= 0)
    held = torch.zeros(B, E + 1, dtype=torch.bool, device=dev).scatter_(1, torch.where(keeps, own, E), True)
    return ~tissue.edge_alive & ~held[:, :E]


def division_capacity(tissue: Tissue, free_edges: torch.Tensor | None = None) -> torch.Tensor:
    """``[B]`` int64 the divisions each tissue has slots for (dead and spare cells, vertices
    and edges: ``min(cells, vertices // 2, edges // 3)``; ``free_edges [B, E]`` the edges of
    :func:`_free_edges`, if the caller has them)."""
    cells = (~tissue.cell_alive).sum(1)
    free = _free_edges(tissue) if free_edges is None else free_edges
    return torch.minimum(torch.minimum(cells, (~tissue.vertex_alive).sum(1) // 2), free.sum(1) // 3)


def _allocate(tissue: Tissue, win: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """The divisions that fit their tissue's slots, ``[B]`` the tissues that ran out, and the
    slots of each division: daughter cell, vertices ``p, q``, edges ``a₂, b₂, d``."""
    C = tissue.n_cells
    n = win.sum(1)
    free = _free_edges(tissue)
    short = (n > division_capacity(tissue, free)) & (n > 0)
    win = win & ~short.unsqueeze(1)
    rank = (torch.cumsum(win, 1) - 1).clamp_min(0)
    cells, _ = compact(~tissue.cell_alive, C)
    verts, _ = compact(~tissue.vertex_alive, 2 * C)
    edges, _ = compact(free, 3 * C)
    slots = dict(D=cells.gather(1, rank), p=verts.gather(1, 2 * rank), q=verts.gather(1, 2 * rank + 1),
                 ea=edges.gather(1, 3 * rank), eb=edges.gather(1, 3 * rank + 1), ed=edges.gather(1, 3 * rank + 2))
    return win, short, slots


def _rewire_edges(tissue: Tissue, win: torch.Tensor, he: dict[str, torch.Tensor], sl: dict[str, torch.Tensor],
                  span_he: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The new ``origin``, ``next``, ``face`` ``[B, H]`` of the winning divisions (module docstring)."""
    nxt, org, face = tissue.next.long(), tissue.origin.long(), tissue.face.long()
    a, b = he["a"], he["b"]
    ta, tb = a ^ 1, b ^ 1
    prev = prev_half_edges(nxt)
    pa, pb = gather_at(prev, ta), gather_at(prev, tb)
    a2, b2, d = 2 * sl["ea"], 2 * sl["eb"], 2 * sl["ed"]
    a2t, b2t, dt = a2 + 1, b2 + 1, d + 1
    M = torch.arange(tissue.n_cells, device=tissue.device).expand_as(a)
    w = lambda k: win.unsqueeze(-1).expand(*win.shape, k)  # noqa: E731
    nxt_new = scatter_at(nxt, torch.stack([a, d, b2, a2, b, dt, pa, a2t, pb, b2t], -1),
                         torch.stack([d, b2, gather_at(nxt, b), gather_at(nxt, a), dt, a2, a2t, ta, b2t, tb], -1),
                         w(10))
    p, q = sl["p"], sl["q"]
    org_new = scatter_at(org, torch.stack([a2, d, ta, a2t, b2, dt, tb, b2t], -1),
                         torch.stack([p, p, p, gather_at(org, ta), q, q, q, gather_at(org, tb)], -1), w(8))
    D = sl["D"]
    face_new = scatter_at(face, torch.stack([d, b2, a2, dt, a2t, b2t], -1),
                          torch.stack([M, M, D, D, gather_at(face, ta), gather_at(face, tb)], -1), w(6))
    span_ok = win.unsqueeze(-1) & (span_he >= 0)
    face_new = scatter_at(face_new, span_he, D.unsqueeze(-1).expand_as(span_he), span_ok)
    return org_new, nxt_new, face_new


def _new_vertices(tissue: Tissue, win: torch.Tensor, he: dict[str, torch.Tensor], cut: dict[str, torch.Tensor],
                  sl: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Positions, ``free`` and ``vertex_alive`` with the new vertices ``p, q`` on the crossed
    edges; a new vertex may move along an axis where either end of its edge may."""
    org = tissue.origin.long()
    h = torch.stack([he["a"], he["b"]], -1)  # [B, C, 2]
    v, f = torch.stack([sl["p"], sl["q"]], -1), torch.stack([cut["fi"], cut["fj"]], -1)
    B, C = win.shape
    u, w = gather_at(org, h).view(B, 2 * C), gather_at(org, h ^ 1).view(B, 2 * C)
    xu, xw = _gather_rows(tissue.x, u).view(B, C, 2, 3), _gather_rows(tissue.x, w).view(B, C, 2, 3)
    free = (_gather_rows(tissue.free, u) | _gather_rows(tissue.free, w)).view(B, C, 2, 3)
    w2 = win.unsqueeze(-1).expand(B, C, 2)
    return dict(x=scatter_at(tissue.x, v, xu + f.unsqueeze(-1) * (xw - xu), w2),
                free=scatter_at(tissue.free, v, free, w2),
                vertex_alive=scatter_at(tissue.vertex_alive, v, torch.ones_like(w2), w2))


def _new_edges(tissue: Tissue, win: torch.Tensor, he: dict[str, torch.Tensor], sl: dict[str, torch.Tensor]
               ) -> dict[str, torch.Tensor]:
    """Edge state of the three new edges: alive, the split edges' noise on their second
    halves, a fresh noise draw on the new edge, no T1 history."""
    C = tissue.n_cells
    e = torch.stack([sl["ea"], sl["eb"], sl["ed"]], -1)
    w3 = win.unsqueeze(-1).expand_as(e)
    fresh = 2 * rng.uniform(tissue.seed, tissue.rng_counter, (C, 2), tissue.dtype)[..., 1] - 1
    noise = torch.stack([gather_at(tissue.edge_noise, he["a"] >> 1), gather_at(tissue.edge_noise, he["b"] >> 1),
                         fresh], -1)
    return dict(
        edge_alive=scatter_at(tissue.edge_alive, e, torch.ones_like(w3), w3),
        edge_noise=scatter_at(tissue.edge_noise, e, noise, w3),
        edge_t1_count=scatter_at(tissue.edge_t1_count, e, torch.zeros_like(e), w3),
        edge_t1_time=scatter_at(tissue.edge_t1_time, e, torch.full_like(noise, -math.inf), w3),
    )


def divide(tissue: Tissue, cells: torch.Tensor, direction: Direction = "long", time: torch.Tensor | None = None,
           min_fraction: float = 0.1, rounds: int = 3, min_sides: int = 3, max_cells: int | None = None
           ) -> tuple[Tissue, Divisions]:
    """Divide the cells ``cells`` ``[B, C]`` (bool) of every tissue at once (module docstring).

    Args:
        tissue: the batch (spare slots from :meth:`~torchvertex.Tissue.with_capacity`).
        cells: ``[B, C]`` bool, the cells to divide (any number per tissue; dead cells and
            cells of stopped tissues are ignored).
        direction: the direction rule of :func:`cut_directions`: ``"long"`` (Hertwig),
            ``"short"``, ``"random"``, a fixed axis ``[3]``/``[B, 3]``, ``[B, C, 3]`` or a
            callable of the tissue.
        time: ``[B]`` time stamped on the events (default ``tissue.t``).
        min_fraction: the new vertices stay at least this fraction of the crossed edge's
            length from its ends (dimensionless, in ``(0, 0.5)``).
        rounds: greedy rounds of the conflict resolution (more rounds, fewer deferrals).
        min_sides: a division that would leave a daughter with fewer sides is refused
            (``TOO_FEW_SIDES``; 3, the default, refuses none: a cut through two adjacent
            edges makes a triangle, and a triangle on the sheet's edge is never extruded).
        max_cells: cut at most this many asked cells per tissue (those of lowest id; the
            others are ``DEFERRED``), measuring only their geometry: the cost follows the
            divisions, not the cell slots (``None``: every slot).
    Returns:
        The new batch and the :class:`Divisions` (the event log's tensors). Every running
        tissue's ``rng_counter`` advances by one (the call draws the random directions and
        the new edges' noise), whatever the rule and whether or not a cell divided.
    Raises:
        ValueError: ``cells`` is not a ``[B, C]`` mask, ``min_fraction`` is out of range or
            ``direction`` is not a rule (:func:`cut_directions`).
    """
    B, C, K = tissue.batch_size, tissue.n_cells, tissue.max_sides
    if tuple(cells.shape) != (B, C) or cells.dtype != torch.bool:
        raise ValueError(f"cells must be a [B, C] = [{B}, {C}] bool mask, got {cells.dtype} {tuple(cells.shape)}")
    if not 0 < min_fraction < 0.5:
        raise ValueError(f"min_fraction must lie in (0, 0.5), got {min_fraction}")
    if isinstance(min_sides, bool) or not isinstance(min_sides, int) or not 3 <= min_sides <= K:
        raise ValueError(f"min_sides must be an integer in [3, max_sides = {K}], got {min_sides!r}")
    if max_cells is not None and (isinstance(max_cells, bool) or not isinstance(max_cells, int) or max_cells < 1):
        raise ValueError(f"max_cells must be a positive integer or None, got {max_cells!r}")
    asked_cells = cells.to(tissue.device) & tissue.cell_alive
    ids = torch.arange(C, device=tissue.device).expand(B, C) if max_cells is None or max_cells >= C else \
        compact(asked_cells, max_cells)[0]
    lo = _Loops.of(tissue, ids)
    cut = _cut(tissue, cut_directions(tissue, direction, ids, lo), min_fraction, ids, lo)
    win, outcome, he = _select(tissue, cells.to(tissue.device), cut, rounds, min_sides)
    asked, (win, short, sl) = win, _allocate(tissue, win)
    slot = torch.arange(K, device=tissue.device)
    between = (slot > cut["i"].unsqueeze(-1)) & (slot <= cut["j"].unsqueeze(-1))
    span_he = torch.where(between, tissue.loop_he.long(), -1)
    org, nxt, face = _rewire_edges(tissue, win, he, sl, span_he)
    fs = scatter_at(tissue.face_start.long(), torch.stack([torch.arange(C, device=tissue.device).expand(B, C),
                                                           sl["D"]], -1),
                    torch.stack([he["a"], 2 * sl["ea"]], -1), win.unsqueeze(-1).expand(B, C, 2))
    running = tissue.status == RUNNING
    new = tissue.replace(
        **_new_vertices(tissue, win, he, cut, sl), **_new_edges(tissue, win, he, sl),
        cell_type=scatter_at(tissue.cell_type, sl["D"], tissue.cell_type, win),
        rng_counter=tissue.rng_counter + running.long(),
        status=torch.where(short & running, FAILED, tissue.status),
        reason=torch.where(short & running, REASON_CAPACITY, tissue.reason),
    ).with_topology(org.to(torch.int32), nxt.to(torch.int32), face.to(torch.int32), fs.to(torch.int32))
    outcome = torch.where(win, DIVIDED, torch.where(asked, NO_CAPACITY, outcome))
    return new, _record(tissue, win, outcome, cut, he, sl, time)


def _record(tissue: Tissue, win: torch.Tensor, outcome: torch.Tensor, cut: dict[str, torch.Tensor],
            he: dict[str, torch.Tensor], sl: dict[str, torch.Tensor], time: torch.Tensor | None) -> Divisions:
    """The :class:`Divisions` of a call."""
    w2 = win.unsqueeze(-1).expand(*win.shape, 2)
    return Divisions(
        divided=win, outcome=outcome, daughter=torch.where(win, sl["D"], -1),
        direction=cut["direction"] * win.unsqueeze(-1),
        vertices=torch.where(win.unsqueeze(-1), torch.stack([sl["p"], sl["q"]], -1), -1),
        edge=torch.where(win, sl["ed"], -1), crossed=torch.where(w2, torch.stack([he["a"], he["b"]], -1) >> 1, -1),
        halves=torch.where(w2, torch.stack([sl["ea"], sl["eb"]], -1), -1), cell_type=tissue.cell_type,
        time=tissue.t if time is None else time,
    )


__all__ = ["DEFERRED", "DIVIDED", "Direction", "Divisions", "LOOP_FULL", "NOT_ALIVE", "NOT_ASKED", "NO_CAPACITY",
           "NO_CUT", "OUTCOME_NAMES", "ROW_COLUMNS", "RULES", "TOO_FEW_SIDES", "cut_directions", "divide",
           "division_capacity", "plane_basis", "shape_axes"]
