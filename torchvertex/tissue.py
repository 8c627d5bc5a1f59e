"""Batched tissues: positions, half-edge topology, masks and per-tissue run state.

A batch holds ``B`` independent tissues of equal sizes: ``V`` vertices, ``E`` edges
(``H = 2E`` half-edges) and ``C`` cells. Half-edges come in twin pairs: half-edge ``h``
has twin ``h ^ 1`` and belongs to edge ``h >> 1``; both ids are permanent, so topology
changes rewire slots (``origin``, ``next``, ``face``) and never renumber. A half-edge
outside the sheet has ``face == -1``.

For the energy, every cell is also held as a padded loop of vertex ids ``[B, C, K]``
(``K = max_sides``): a cell with ``n < K`` sides repeats its first vertex in the
trailing slots, so the padded edges have zero length and contribute nothing. The loops
are derived from the half-edges by :func:`build_loops`, once per topology change.
"""

from __future__ import annotations

import dataclasses
import math
import weakref
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from . import rng
from .errors import ConfigError, MeshError

#: Per-tissue status codes (``Tissue.status``).
#: The one outcome vocabulary of every study: ``closed_flat`` a cable ring that closed
#: without a bud, ``max_steps`` a tissue still running when the step budget ran out,
#: ``stalled`` a tissue that stopped making progress (its own step budget).
RUNNING, EQUILIBRATED, MAX_TIME, FAILED, PINCHED, COLLAPSED, CLOSED_FLAT, MAX_STEPS, STALLED = range(9)
STATUS_NAMES = ("running", "equilibrated", "max_time", "failed", "pinched", "collapsed", "closed_flat", "max_steps",
                "stalled")
#: Failure reasons (``Tissue.reason``), meaningful when ``status == FAILED``.
REASON_NAMES = ("", "non-finite state", "cell area collapsed", "step size underflow", "loop overflow",
                "division capacity exhausted")
NO_REASON, REASON_NAN, REASON_AREA, REASON_DT, REASON_OVERFLOW, REASON_CAPACITY = 0, 1, 2, 3, 4, 5

DEFAULT_MAX_SIDES = 10


@dataclass(frozen=True)
class Tissue:
    """A batch of ``B`` tissues; every tensor has the batch dimension first.

    Attributes:
        x: ``[B, V, 3]`` vertex positions (float64 by default).
        origin: ``[B, H]`` int32 vertex each half-edge starts at.
        next: ``[B, H]`` int32 next half-edge around the same face.
        face: ``[B, H]`` int32 cell on the left of each half-edge, ``-1`` outside.
        face_start: ``[B, C]`` int32 one half-edge of each cell; ``-1`` for a cell removed
            by a T2 extrusion (a dead slot: no loop, no energy, see :attr:`cell_alive`).
        loops: ``[B, C, K]`` int32 padded vertex loops (derived from the half-edges; int32
            like the other index slots, to keep the state small — ``.long()`` to index).
        loop_he: ``[B, C, K]`` int32 half-edge of each loop slot, ``-1`` in padding.
        free: ``[B, V, 3]`` bool, the degrees of freedom that may move.
        cell_type: ``[B, C]`` int64 index into ``type_names``.
        vertex_alive: ``[B, V]`` bool, false for vertices removed by a merge.
        edge_alive: ``[B, E]`` bool, false for edges collapsed by a merge.
        edge_noise: ``[B, E]`` uniform variate in [-1, 1] per edge; the tension factor is
            ``1 + amplitude * edge_noise`` (0 = no noise, see :class:`Pattern`).
        edge_t1_count: ``[B, E]`` int32 attempts of each junction (edge id): every T1,
            merge or stochastic re-extension of the edge (:mod:`torchvertex.topology`).
        edge_t1_time: ``[B, E]`` time of each edge's last attempt (-inf: none).
        n_t1: ``[B]`` int64 number of T1 transitions (neighbour exchanges) so far; merges
            and re-extensions that keep the neighbours are not counted.
        n_t2: ``[B]`` int64 number of T2 extrusions (cells removed) so far.
        seed: ``[B]`` int64 per-tissue random seed.
        rng_counter: ``[B]`` int64 number of random draws made so far.
        t: ``[B]`` simulated time. dt: ``[B]`` current step size.
        status: ``[B]`` int64 status code (``RUNNING`` ... ``COLLAPSED``).
        reason: ``[B]`` int64 failure reason code.
        type_names: names of the cell types.
        cell_birth: ``[B, C]`` time each cell was born (its last division; 0 for the cells
            a sheet starts with). Living state (:mod:`torchvertex.growth`): these fields
            follow select/compaction, trajectory frames and resume like the others; left
            out (``None``) they are filled as for a sheet that neither grows nor divides.
        cell_growth: ``[B, C]`` the cell's preferred area at birth as a factor of its
            type's ``A0`` (1 at the start; a division halves the mother's current factor).
        cell_division: ``[B, C]`` scheduled time of the cell's next division (``+inf``: none).
        cell_apoptosis: ``[B, C]`` time the cell starts (or started) apoptosis (``+inf``: never).
        n_div: ``[B]`` int64 number of cell divisions so far.
        n_apoptosis: ``[B]`` int64 number of apoptotic cells removed (by a T2) so far.
    """

    x: torch.Tensor
    origin: torch.Tensor
    next: torch.Tensor
    face: torch.Tensor
    face_start: torch.Tensor
    loops: torch.Tensor
    loop_he: torch.Tensor
    free: torch.Tensor
    cell_type: torch.Tensor
    vertex_alive: torch.Tensor
    edge_alive: torch.Tensor
    edge_noise: torch.Tensor
    edge_t1_count: torch.Tensor
    edge_t1_time: torch.Tensor
    n_t1: torch.Tensor
    n_t2: torch.Tensor
    seed: torch.Tensor
    rng_counter: torch.Tensor
    t: torch.Tensor
    dt: torch.Tensor
    status: torch.Tensor
    reason: torch.Tensor
    type_names: tuple[str, ...] = ("cell",)
    cell_birth: torch.Tensor | None = None
    cell_growth: torch.Tensor | None = None
    cell_division: torch.Tensor | None = None
    cell_apoptosis: torch.Tensor | None = None
    n_div: torch.Tensor | None = None
    n_apoptosis: torch.Tensor | None = None

    def __post_init__(self) -> None:
        if self.n_apoptosis is not None and self.cell_birth is not None and self.cell_growth is not None \
                and self.cell_division is not None and self.cell_apoptosis is not None and self.n_div is not None:
            return
        for name, value in living_defaults(self.x.shape[0], self.face_start.shape[1], self.x.dtype,
                                           self.x.device).items():
            if getattr(self, name) is None:
                object.__setattr__(self, name, value)

    # ------------------------------------------------------------------ sizes
    @property
    def batch_size(self) -> int:
        return self.x.shape[0]

    @property
    def n_vertices(self) -> int:
        return self.x.shape[1]

    @property
    def n_cells(self) -> int:
        return self.face_start.shape[1]

    @property
    def n_edges(self) -> int:
        return self.origin.shape[1] // 2

    @property
    def max_sides(self) -> int:
        return self.loops.shape[2]

    @property
    def dtype(self) -> torch.dtype:
        return self.x.dtype

    @property
    def device(self) -> torch.device:
        return self.x.device

    # ------------------------------------------------------------ derived views
    @property
    def loop_mask(self) -> torch.Tensor:
        """``[B, C, K]`` bool, true on real (non-padding) loop slots."""
        return self.loop_he >= 0

    @property
    def cell_alive(self) -> torch.Tensor:
        """``[B, C]`` bool, false for cells removed by a T2 extrusion."""
        return self.face_start >= 0

    @property
    def edge_faces(self) -> torch.Tensor:
        """``[B, E, 2]`` the cells on either side of each edge (``-1`` outside)."""
        return self.face.view(self.batch_size, -1, 2)

    @property
    def interior_edges(self) -> torch.Tensor:
        """``[B, E]`` bool: live edges with a cell on both sides."""
        return (self.edge_faces >= 0).all(-1) & self.edge_alive

    @property
    def edge_cell_types(self) -> torch.Tensor:
        """``[B, E, 2]`` the types of the cells on either side of each edge (``-1`` outside the sheet)."""
        faces = self.edge_faces.long()
        types = self.cell_type.gather(1, faces.clamp_min(0).flatten(1)).view_as(faces)
        return torch.where(faces >= 0, types, -1)

    def type_pair_edges(self, a: int, b: int) -> torch.Tensor:
        """``[B, E]`` bool: interior edges between a cell of type ``a`` and one of type ``b``."""
        t = self.edge_cell_types
        return self.interior_edges & (((t[..., 0] == a) & (t[..., 1] == b)) | ((t[..., 0] == b) & (t[..., 1] == a)))

    def vertices_of(self, cells: torch.Tensor) -> torch.Tensor:
        """``[B, V]`` bool: the vertices of the cells in the ``[B, C]`` bool mask ``cells``."""
        sel = cells.unsqueeze(-1) & self.loop_mask
        out = torch.zeros(self.batch_size, self.n_vertices, dtype=torch.long, device=self.device)
        return out.scatter_add_(1, self.loops.long().flatten(1), sel.flatten(1).long()) > 0

    @property
    def edge_vertices(self) -> torch.Tensor:
        """``[B, E, 2]`` the two vertices of each edge."""
        return self.origin.view(self.batch_size, -1, 2)

    @property
    def sides(self) -> torch.Tensor:
        """``[B, C]`` number of sides of each cell."""
        return self.loop_mask.sum(-1)

    @property
    def boundary_vertex(self) -> torch.Tensor:
        """``[B, V]`` bool, vertices on the outer boundary of the sheet."""
        outside = (self.face < 0).long()
        count = torch.zeros(self.x.shape[:2], dtype=torch.long, device=self.device)
        return count.scatter_add_(1, self.origin.long(), outside) > 0

    @property
    def running(self) -> torch.Tensor:
        """``[B]`` bool, tissues still being simulated."""
        return self.status == RUNNING

    def replace(self, **changes: object) -> Tissue:
        """A copy with some fields replaced (``dataclasses.replace``)."""
        return dataclasses.replace(self, **changes)

    def with_topology(self, origin: torch.Tensor, next: torch.Tensor, face: torch.Tensor,
                      face_start: torch.Tensor) -> Tissue:
        """A copy with new half-edge slots and loops rebuilt from them."""
        loops, loop_he, overflow = build_loops(origin, next, face_start, self.max_sides)
        status = torch.where(overflow & (self.status == RUNNING), FAILED, self.status)
        reason = torch.where(overflow & (self.status == RUNNING), REASON_OVERFLOW, self.reason)
        return self.replace(origin=origin, next=next, face=face, face_start=face_start,
                            loops=loops, loop_he=loop_he, status=status, reason=reason)

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> Tissue:
        """Move to a device and/or cast positions (and clocks) to a floating dtype.

        Raises:
            ConfigError: ``dtype`` is not float64 or float32.
            MeshError: the two ends of a live edge coincide once cast down to ``dtype`` (the
                message names the tissue, the edge and its vertices).
        """
        if dtype is not None and check_dtype(dtype).itemsize < self.dtype.itemsize:
            _check_cast(self, dtype)
        fields = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                if dtype is not None and v.is_floating_point():
                    v = v.to(dtype)
                if device is not None:
                    v = v.to(device)
            fields[f.name] = v
        return Tissue(**fields)

    def select(self, index: torch.Tensor | Sequence[int] | slice) -> Tissue:
        """The sub-batch of the tissues at ``index``."""
        if not isinstance(index, slice):
            index = torch.as_tensor(index, device=self.device)
            index = (index.nonzero() if index.dtype == torch.bool else index).long().view(-1)
            index = torch.where(index < 0, index + self.batch_size, index)  # as indexing does
        fields = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, torch.Tensor):
                v = v[index] if isinstance(index, slice) else v.index_select(0, index)
            fields[f.name] = v
        return Tissue(**fields)

    def put(self, index: torch.Tensor, before: Tissue, after: Tissue) -> Tissue:
        """This batch with the rows ``index`` ``[n]`` replaced by those of ``after``, the
        result of some step applied to ``before = self.select(index)``: only the fields
        that the step replaced (other objects in ``after`` than in ``before``) are copied, and
        each copy remembers which rows it replaced in which tensor (:func:`replaced_rows`).
        On CPU, where comparing costs no sync, a replaced field whose rows came back equal
        keeps this batch's tensor (a compiled step returns new tensors for fields it leaves
        alone), so the caches keyed on it still hit."""
        fields = {}
        for f in dataclasses.fields(self):
            v, old, new = getattr(self, f.name), getattr(before, f.name), getattr(after, f.name)
            if isinstance(v, torch.Tensor) and new is not old and not (v.device.type == "cpu"
                                                                        and _same_bits(new, old)):
                v = _rows_put(v, index, new)
            fields[f.name] = v
        return Tissue(**fields)

    def polygons(self, b: int = 0) -> list[list[int]]:
        """Vertex loops of tissue ``b`` as Python lists (for export and inspection)."""
        loops = self.loops[b].cpu().numpy()
        mask = self.loop_mask[b].cpu().numpy()
        return [[int(v) for v, m in zip(loop, row) if m] for loop, row in zip(loops, mask)]

    def with_capacity(self, divisions: int) -> Tissue:
        """A copy with spare slots for ``divisions`` more cell divisions in every tissue.

        A division (:func:`torchvertex.topology.division.divide`) takes one cell slot, two
        vertex slots and three edge slots. Dead slots (left by T2 extrusions and merges) are
        reused first; this appends ``divisions`` dead cells, ``2 divisions`` dead vertices
        and ``3 divisions`` dead edges at the end of each id range (existing ids are kept).
        A spare vertex sits at vertex 0 with ``free`` false; a spare half-edge starts at the
        first spare vertex, is its own ``next`` and has ``face == -1``; a spare cell has no
        loop (``face_start == -1``). Spare slots carry no energy. Shapes grow to
        ``V + 2n``, ``E + 3n``, ``C + n``.

        Raises:
            MeshError: ``divisions`` is not an integer ``>= 0``.
        """
        n = check_size(divisions, "divisions", 0)
        if n == 0:
            return self
        B, V, H, dev = self.batch_size, self.n_vertices, self.origin.shape[1], self.device

        def pad(t: torch.Tensor, k: int, value: object) -> torch.Tensor:
            fill = torch.full((B, k, *t.shape[2:]), value, dtype=t.dtype, device=dev) if not isinstance(
                value, torch.Tensor) else value.to(t.dtype).expand(B, k, *t.shape[2:])
            return torch.cat([t, fill], 1)

        spare_he = torch.arange(H, H + 6 * n, dtype=self.next.dtype, device=dev).expand(B, 6 * n)
        out = self.replace(
            x=pad(self.x, 2 * n, self.x[:, :1]), free=pad(self.free, 2 * n, False),
            vertex_alive=pad(self.vertex_alive, 2 * n, False), edge_alive=pad(self.edge_alive, 3 * n, False),
            edge_noise=pad(self.edge_noise, 3 * n, 0.0), edge_t1_count=pad(self.edge_t1_count, 3 * n, 0),
            edge_t1_time=pad(self.edge_t1_time, 3 * n, -float("inf")), cell_type=pad(self.cell_type, n, 0),
            cell_birth=pad(self.cell_birth, n, 0.0), cell_growth=pad(self.cell_growth, n, 1.0),
            cell_division=pad(self.cell_division, n, math.inf), cell_apoptosis=pad(self.cell_apoptosis, n, math.inf),
        )
        return out.with_topology(pad(self.origin, 6 * n, V), torch.cat([self.next, spare_he], 1),
                                 pad(self.face, 6 * n, -1), pad(self.face_start, n, -1))

    # ------------------------------------------------------------ constructors
    @staticmethod
    def from_polygons(
        vertices: Sequence[Sequence[float]] | np.ndarray | torch.Tensor,
        polygons: Sequence[Sequence[int]],
        batch_size: int = 1,
        cell_types: Sequence[int] | None = None,
        type_names: Sequence[str] = ("cell",),
        max_sides: int | None = None,
        fix_boundary: bool = True,
        seed: int | Sequence[int] = 0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> Tissue:
        """Build a batch of identical tissues from a polygon mesh.

        Args:
            vertices: ``(V, 3)`` (or ``(V, 2)``, z = 0) vertex positions.
            polygons: vertex-index loops, one per cell, of at least 3 vertices. Loops are
                re-oriented consistently (normals towards +z for a flat sheet).
            batch_size: number of copies ``B``.
            cell_types: ``(C,)`` type index per cell (default all 0).
            type_names: names of the cell types.
            max_sides: loop capacity ``K`` (default ``max(10, largest polygon)``).
            fix_boundary: fix the outer-boundary vertices in all three directions.
            seed: one seed, or ``B`` seeds, in ``[0, 2^32)`` (:data:`torchvertex.rng.SEED_LIMIT`),
                for the per-tissue random streams.
            dtype: float64 or float32; the mesh is checked in it (vertices that coincide
                once rounded to float32 are refused for a float32 tissue).
        Checks (each a :class:`MeshError` naming the item): polygons of at least 3 distinct,
        valid vertex indices, no duplicate polygon, no coincident vertices, no zero-length
        edge or zero-area polygon (relative tolerance ``max(1e-9, 64 eps)`` of the dtype),
        every polygon simple (no two of its edges cross or touch, tested in the plane normal
        to its vector area, which for a flat sheet is the sheet's plane), at most two cells
        per edge, an orientable mesh whose boundary is simple at every vertex, and, for a
        flat sheet, no cell folded over its neighbours (its area against the sheet's). A
        curved (3D) sheet's cells are tested one by one in their own planes: contact between
        different cells of a curved sheet is not checked.
        Raises:
            MeshError: the mesh is malformed; the message names the polygon, edge or vertex.
            ConfigError: ``batch_size``, ``seed`` or ``dtype`` is invalid, or the batch's state
                would not fit in the memory of ``device`` (the message names it and the estimate).
        """
        _check_batch_size(batch_size, dtype)
        topo = _polygon_topology(vertices, polygons, max_sides, dtype)
        n_cells = len(topo["polygons"])
        check_batch_memory(batch_size, state_bytes(len(topo["vertices"]), len(topo["origin"]) // 2, n_cells,
                                                   topo["max_sides"], dtype), device)
        seeds = _check_batch(batch_size, seed, dtype)  # [B] only once the batch is known to fit
        cell_types = _check_cell_types(cell_types, n_cells, type_names)

        def rep(a: np.ndarray, dt: torch.dtype) -> torch.Tensor:
            t = torch.as_tensor(np.ascontiguousarray(a), dtype=dt, device=device)
            return t.unsqueeze(0).expand(batch_size, *t.shape).clone()

        origin = rep(topo["origin"], torch.int32)
        nxt = rep(topo["next"], torch.int32)
        face = rep(topo["face"], torch.int32)
        face_start = rep(topo["face_start"], torch.int32)
        loops, loop_he, _ = build_loops(origin, nxt, face_start, topo["max_sides"])
        x = rep(topo["vertices"], dtype)
        n_v = x.shape[1]
        free = torch.ones(batch_size, n_v, 3, dtype=torch.bool, device=device)
        if fix_boundary:
            free[:, torch.as_tensor(topo["boundary"], dtype=torch.long, device=device)] = False
        zeros = torch.zeros(batch_size, dtype=torch.int64, device=device)
        n_e = origin.shape[1] // 2
        return Tissue(
            x=x, origin=origin, next=nxt, face=face, face_start=face_start, loops=loops,
            loop_he=loop_he, free=free, cell_type=rep(cell_types, torch.int64),
            vertex_alive=torch.ones(batch_size, n_v, dtype=torch.bool, device=device),
            edge_alive=torch.ones(batch_size, n_e, dtype=torch.bool, device=device),
            edge_noise=torch.zeros(batch_size, n_e, dtype=dtype, device=device),
            edge_t1_count=torch.zeros(batch_size, n_e, dtype=torch.int32, device=device),
            edge_t1_time=torch.full((batch_size, n_e), -float("inf"), dtype=dtype, device=device),
            n_t1=zeros.clone(), n_t2=zeros.clone(),
            seed=torch.as_tensor(seeds, device=device), rng_counter=zeros.clone(),
            t=torch.zeros(batch_size, dtype=dtype, device=device),
            dt=torch.full((batch_size,), 1e-3, dtype=dtype, device=device),
            status=zeros.clone(), reason=zeros.clone(), type_names=tuple(type_names),
        )

    @staticmethod
    def stack(tissues: Sequence[Tissue]) -> Tissue:
        """Concatenate batches of equal sizes (V, E, C, K and type names) into one."""
        if not tissues:
            raise MeshError("stack needs at least one tissue")
        ref = tissues[0]
        for i, t in enumerate(tissues):
            sizes = (t.n_vertices, t.n_edges, t.n_cells, t.max_sides, t.type_names)
            if sizes != (ref.n_vertices, ref.n_edges, ref.n_cells, ref.max_sides, ref.type_names):
                raise MeshError(f"tissue {i} has sizes (V, E, C, K, types) = {sizes}, tissue 0 has "
                                f"{(ref.n_vertices, ref.n_edges, ref.n_cells, ref.max_sides, ref.type_names)}")
        fields = {}
        for f in dataclasses.fields(ref):
            v = getattr(ref, f.name)
            fields[f.name] = torch.cat([getattr(t, f.name) for t in tissues]) if isinstance(v, torch.Tensor) else v
        return Tissue(**fields)


def living_defaults(batch: int, n_cells: int, dtype: torch.dtype, device: torch.device | str | None = None
                    ) -> dict[str, torch.Tensor]:
    """The living-state fields of a :class:`Tissue` that neither grows nor divides: born at 0,
    growth factor 1, no division or apoptosis scheduled (``[B, C]`` in ``dtype``), no
    divisions or apoptoses counted (``[B]`` int64)."""
    cells = (batch, n_cells)
    return dict(cell_birth=torch.zeros(cells, dtype=dtype, device=device),
                cell_growth=torch.ones(cells, dtype=dtype, device=device),
                cell_division=torch.full(cells, math.inf, dtype=dtype, device=device),
                cell_apoptosis=torch.full(cells, math.inf, dtype=dtype, device=device),
                n_div=torch.zeros(batch, dtype=torch.int64, device=device),
                n_apoptosis=torch.zeros(batch, dtype=torch.int64, device=device))


# ---------------------------------------------------------------------- loops
def build_loops(
    origin: torch.Tensor, next: torch.Tensor, face_start: torch.Tensor, max_sides: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Padded vertex loops from the half-edge slots, for every tissue and cell at once.

    Args:
        origin, next: ``[B, H]`` half-edge origins and successors.
        face_start: ``[B, C]`` one half-edge per cell.
        max_sides: capacity ``K``.
    Returns:
        loops ``[B, C, K]`` int32 (padded with the first vertex), loop_he ``[B, C, K]``
        int32 (``-1`` in padding) and overflow ``[B]`` bool (a cell has more than K sides).
        A dead cell (``face_start == -1``, removed by a T2, or a spare slot) has no real
        slot and repeats vertex 0 (not a vertex of the half-edges, which a later change
        could merge away under it, leaving its stored padding out of date).
    """
    origin_l, next_l = origin.long(), next.long()
    dead = face_start < 0
    start = face_start.long().clamp_min(0)
    h = start
    first = torch.where(dead, 0, origin_l.gather(1, h))
    done = dead.clone()
    loops, hes = [], []
    for _ in range(max_sides):  # loop over polygon slots, not over cells or tissues
        loops.append(torch.where(done, first, origin_l.gather(1, h)))
        hes.append(torch.where(done, -1, h))
        h = next_l.gather(1, h)
        done = done | (h == start)
    overflow = (~done).any(1)
    return torch.stack(loops, -1).to(torch.int32), torch.stack(hes, -1).to(torch.int32), overflow


# --------------------------------------------------------- mesh validation
#: Floating dtypes a tissue may hold (float16 / bfloat16 lack the precision of the
#: area and force balances: the energy differences of a step vanish below their epsilon).
SUPPORTED_DTYPES = (torch.float64, torch.float32)
#: Relative tolerance of the degenerate-geometry checks (edge length, polygon area).
_DEGENERATE = 1e-9


def rows_first(mask: torch.Tensor, n: int) -> torch.Tensor:
    """The ``n`` rows where ``mask [B]`` is true (in order), then others up to at least two:
    the sub-batch a step runs on, never a batch of one (dynamo would compile every function
    it meets again for it)."""
    return torch.argsort(~mask, stable=True)[:max(n, 2)]


def _same_bits(a: torch.Tensor, b: torch.Tensor) -> bool:
    """Whether ``a`` and ``b`` hold the same bits (floats compared as integers: ``-0.0`` is
    not ``0.0``, a NaN equals itself)."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.is_floating_point():
        bits = {8: torch.int64, 4: torch.int32, 2: torch.int16}[a.element_size()]
        a, b = a.view(bits), b.view(bits)
    return torch.equal(a, b)


def _rows_put(v: torch.Tensor, index: torch.Tensor, new: torch.Tensor) -> torch.Tensor:
    """``v`` with the rows ``index [n]`` replaced by ``new`` (a copy), which records them:
    the source (weakly), both tensors' versions and ``index``, for :func:`replaced_rows`."""
    out = v.index_copy(0, index, new)
    out._tv_rows_put = (weakref.ref(v), v._version, out._version, index)
    return out


def replaced_rows(now: torch.Tensor, before: torch.Tensor) -> torch.Tensor | None:
    """The rows ``[n]`` outside which ``now`` equals ``before``, where :meth:`Tissue.put` made
    ``now`` from ``before`` and neither was modified since; ``None`` otherwise (unknown)."""
    put = getattr(now, "_tv_rows_put", None)
    if put is None or put[0]() is not before or put[1] != before._version or put[2] != now._version:
        return None
    return put[3]


def same_tables(cached: Sequence[torch.Tensor], cached_versions: tuple, now: Sequence[torch.Tensor]) -> bool:
    """Whether the tensors ``now`` hold the cached tables ``cached`` (taken at tensor versions
    ``cached_versions``): the same objects, unmodified, or, on CPU, equal copies of cached
    tables that were not modified since (the compiled T1 pass returns new tensors even where
    it changed nothing; comparing there costs no host sync)."""
    if cached_versions == tuple(t._version for t in now) and all(a is b for a, b in zip(cached, now)):
        return True
    return (all(t.device.type == "cpu" for t in now) and cached_versions == tuple(t._version for t in cached)
            and all(a.shape == b.shape and a.device == b.device and _equal(a, b) for a, b in zip(cached, now)))


def _equal(before: torch.Tensor, now: torch.Tensor) -> bool:
    """``torch.equal(before, now)``, comparing only the rows a :meth:`Tissue.put` replaced
    where ``now`` came from ``before`` that way (:func:`replaced_rows`)."""
    rows = replaced_rows(now, before)
    if rows is None:
        return torch.equal(before, now)
    return torch.equal(before.index_select(0, rows), now.index_select(0, rows))


def _check_cast(tissue: Tissue, dtype: torch.dtype) -> None:
    """Refuse a cast of ``tissue`` to ``dtype`` under which the ends of a live edge coincide."""
    x = tissue.x.detach().to(dtype)
    ends = x.gather(1, tissue.origin.long().unsqueeze(-1).expand(-1, -1, 3)).view(tissue.batch_size, -1, 2, 3)
    same = (ends[:, :, 0] == ends[:, :, 1]).all(-1) & tissue.edge_alive
    if bool(same.any()):
        b, e = (int(i) for i in same.nonzero()[0])
        u, v = (int(i) for i in tissue.origin[b, 2 * e:2 * e + 2])
        raise MeshError(f"tissue {b}: vertices {u} and {v} (edge {e}) coincide in {str(dtype).removeprefix('torch.')}; "
                        "the sheet is too fine (or too far from the origin) for that dtype")


def check_dtype(dtype: object, name: str = "dtype") -> torch.dtype:
    """``dtype`` if it is float64 or float32, else :class:`ConfigError` naming ``name``."""
    if dtype not in SUPPORTED_DTYPES:
        raise ConfigError(f"{name} = {dtype} is not supported; use torch.float64 or torch.float32 "
                          "(float16 and bfloat16 are too coarse for the vertex model)")
    return dtype


def _check_batch_size(batch_size: object, dtype: object) -> None:
    """Refuse a ``batch_size`` that is not a positive integer, or a ``dtype`` not float64/32."""
    check_dtype(dtype)
    if isinstance(batch_size, bool) or not isinstance(batch_size, (int, np.integer)) or batch_size < 1:
        raise ConfigError(f"batch_size must be a positive integer, got {batch_size!r}")


def _check_batch(batch_size: object, seed: int | Sequence[int], dtype: object) -> np.ndarray:
    """The ``[B]`` int64 seeds, after checking ``batch_size``, ``seed`` (each in the
    generator's range, :func:`torchvertex.rng.check_seed`) and ``dtype``."""
    _check_batch_size(batch_size, dtype)
    if isinstance(seed, (np.ndarray, torch.Tensor)):
        seed = seed.tolist()
    scalar = isinstance(seed, (str, bytes)) or not isinstance(seed, (range, Sequence))
    values = [rng.check_seed(seed)] if scalar else [rng.check_seed(s, f"seed[{k}]") for k, s in enumerate(seed)]
    if not scalar and len(values) != batch_size:
        raise ConfigError(f"seed has {len(values)} values, but batch_size = {batch_size}; give one seed or "
                          f"{batch_size}")
    return np.broadcast_to(np.asarray(values, dtype=np.int64), (batch_size,)).copy()


def check_size(value: object, name: str, minimum: int = 1) -> int:
    """``value`` as an int if it is an integer ``>= minimum`` (a size: ``nx``, ``max_sides``);
    a bool, a float (even ``4.0``), a string or a smaller integer is a :class:`MeshError`
    naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise MeshError(f"{name} must be an integer, got {value!r} ({type(value).__name__})")
    if value < minimum:
        raise MeshError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def _check_real(value: object, name: str) -> float:
    """``value`` as a float if it is a real number (not a bool, a string or None), else a
    :class:`MeshError` naming ``name``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise MeshError(f"{name} must be a number, got {value!r} ({type(value).__name__})")
    return float(value)


def state_bytes(n_vertices: int, n_edges: int, n_cells: int, max_sides: int, dtype: torch.dtype) -> int:
    """Bytes of one tissue's state tensors (the fields of :class:`Tissue`) for ``V`` vertices,
    ``E`` edges, ``C`` cells of capacity ``K`` in ``dtype``: per vertex ``x`` and ``free``
    and ``vertex_alive``, per edge two half-edges of three int32 slots plus the edge's
    flags, noise, T1 count and time, per cell ``face_start``, ``cell_type``, the two
    ``[K]`` int32 loops and the four living-state clocks (about 130 kB for the 20 x 23 sheet in float64; a running step
    needs several times its state, ``benchmarks/bench_memory.py``)."""
    f = torch.empty((), dtype=dtype).element_size()
    per_vertex = 3 * f + 3 + 1
    per_edge = 2 * 3 * 4 + 1 + 2 * f + 4
    per_cell = 4 + 8 + 2 * 4 * max_sides + 4 * f
    return n_vertices * per_vertex + n_edges * per_edge + n_cells * per_cell + 12 * 8


def hex_sheet_sizes(nx: int, ny: int) -> tuple[int, int, int]:
    """``(V, E, C)`` of an ``nx`` x ``ny`` :func:`hex_sheet`, without building it: ``C = nx ny``,
    ``V = 2 nx ny + 2 nx + 2 ny`` and ``E = V + C - 1`` (Euler's formula of a disc)."""
    n_v, n_c = 2 * nx * ny + 2 * nx + 2 * ny, nx * ny
    return n_v, n_v + n_c - 1, n_c


def available_memory(device: torch.device | str | None = None) -> int:
    """Bytes of memory free for new tensors on ``device``: the GPU's free memory
    (``torch.cuda.mem_get_info``) for a CUDA device, else the host's ``MemAvailable``
    (``/proc/meminfo``), or its physical memory where that cannot be read."""
    device = torch.device(device if device is not None else "cpu")
    if device.type == "cuda" and torch.cuda.is_available():
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    import os

    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_batch_memory(batch_size: int, per_tissue: int, device: torch.device | str | None = None,
                       name: str = "batch_size") -> None:
    """Refuse, before anything is allocated, a batch whose state alone (``batch_size``
    tissues of ``per_tissue`` bytes, :func:`state_bytes`) exceeds the memory free on
    ``device`` (:func:`available_memory`).

    Raises:
        ConfigError: naming ``name``, its value, the estimate and the memory free.
    """
    need = batch_size * per_tissue
    free = available_memory(device)
    if need > free:
        raise ConfigError(f"{name} = {batch_size}: the tissues need about {_gb(need)} for their state alone "
                          f"({_gb(per_tissue)} each), more than the {_gb(free)} of memory free on "
                          f"{device or 'cpu'}; run fewer tissues at once (a study's batch_size queues them)")


def _gb(n: float) -> str:
    """Bytes ``n`` as a short human string (``160 kB``, ``3.2 GB``)."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= size:
            return f"{n / size:.3g} {unit}"
    return f"{int(n)} B"


def _check_cell_types(cell_types: Sequence[int] | None, n_cells: int, type_names: Sequence[str]) -> np.ndarray:
    """The ``(C,)`` int64 cell types (default all 0), each an index into ``type_names``."""
    cell_types = np.zeros(n_cells, dtype=np.int64) if cell_types is None else np.asarray(cell_types, dtype=np.int64)
    if cell_types.shape != (n_cells,):
        raise MeshError(f"cell_types has shape {cell_types.shape}, expected ({n_cells},)")
    if len(type_names) == 0 or cell_types.min() < 0 or cell_types.max() >= len(type_names):
        raise MeshError(f"cell_types must index type_names {tuple(type_names)}")
    return cell_types


def _vertex_index(i: object, c: int) -> int:
    """Vertex index ``i`` of polygon ``c`` as an int; a fractional or non-numeric index is refused."""
    try:
        value = float(i)
        index = int(i)
    except (TypeError, ValueError):
        raise MeshError(f"polygon {c} has a vertex index {i!r} that is not an integer") from None
    if value != index:
        raise MeshError(f"polygon {c} has a fractional vertex index {i!r}; indices must be integers")
    return index


def _check_polygon(p: object, c: int, n_v: int) -> list[int]:
    """Polygon ``c`` as a list of valid, distinct vertex indices."""
    if isinstance(p, (str, bytes)) or not hasattr(p, "__iter__"):
        raise MeshError(f"polygon {c} is not a sequence of integer vertex indices: {p!r}")
    p = [_vertex_index(i, c) for i in p]
    if len(p) < 3:
        raise MeshError(f"polygon {c} has {len(p)} vertices; a cell needs at least 3")
    out = [i for i in p if i < 0 or i >= n_v]
    if out:
        raise MeshError(f"polygon {c} refers to vertex {out[0]}, outside 0..{n_v - 1}")
    if len(set(p)) != len(p):
        raise MeshError(f"polygon {c} visits a vertex twice: {p}")
    return p


def _padded(polys: list[list[int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The polygons as padded arrays: sizes ``(C,)``, vertex ids ``(C, K)`` (padding 0), the
    id of each slot's successor around its polygon ``(C, K)`` and the mask of real slots."""
    sizes = np.array([len(p) for p in polys])
    index = np.zeros((len(polys), sizes.max()), dtype=np.int64)
    mask = np.arange(index.shape[1]) < sizes[:, None]
    index[mask] = np.concatenate(polys)
    after = np.take_along_axis(index, (np.arange(index.shape[1]) + 1) % sizes[:, None], axis=1)
    return sizes, index, after, mask


def _check_geometry(verts: np.ndarray, polys: list[list[int]], tol: float = 1e-9, dtype_name: str = "") -> None:
    """Refuse duplicate polygons, coincident vertices, zero-length edges, zero-area
    (collinear) polygons and polygons that are not simple, at the relative tolerance ``tol``
    (``dtype_name``: the dtype the vertices were rounded to, named in the messages)."""
    where = f" in {dtype_name}" if dtype_name else ""
    seen: dict[frozenset[int], int] = {}
    for c, p in enumerate(polys):
        key = frozenset(p)
        if key in seen:
            raise MeshError(f"polygon {c} duplicates polygon {seen[key]} (the same vertices {sorted(key)})")
        seen[key] = c
    _, first, counts = np.unique(verts, axis=0, return_index=True, return_counts=True)
    if (counts > 1).any():
        v = int(first[np.flatnonzero(counts > 1)[0]])
        twin = int(np.flatnonzero((verts == verts[v]).all(1))[1])
        raise MeshError(f"vertices {v} and {twin} coincide at {verts[v].tolist()}{where}")
    sizes, index, after, mask = _padded(polys)
    lengths = np.where(mask, np.linalg.norm(verts[after] - verts[index], axis=-1), np.inf)
    scale = np.where(mask, lengths, 0.0).sum(1)
    short = lengths.min(1) <= tol * scale
    if short.any():
        c = int(np.flatnonzero(short)[0])
        k = int(np.argmin(lengths[c]))
        raise MeshError(f"vertices {polys[c][k]} and {polys[c][(k + 1) % sizes[c]]} of polygon {c} coincide{where} "
                        f"(edge length {lengths[c, k]:.3g})")
    rel = verts[index] - verts[index[:, :1]]
    cross = np.cross(rel, verts[after] - verts[index[:, :1]]) * mask[..., None]
    normal = cross.sum(1)
    flat = 0.5 * np.linalg.norm(normal, axis=-1) <= tol * scale**2
    if flat.any():
        c = int(np.flatnonzero(flat)[0])
        raise MeshError(f"polygon {c} has zero area (its vertices {polys[c]} are collinear, or its loop crosses "
                        "itself so that its parts cancel)")
    _check_simple(rel, normal, sizes, scale, tol, polys)


#: Polygons tested for crossings at once (bounds the ``[chunk, K (K - 3) / 2]`` pair arrays).
_SIMPLE_CHUNK = 1 << 15


def _check_simple(rel: np.ndarray, normal: np.ndarray, sizes: np.ndarray, scale: np.ndarray, tol: float,
                  polys: list[list[int]]) -> None:
    """Refuse a polygon two of whose non-adjacent edges cross or touch.

    Each polygon is projected onto the plane normal to its vector area (``normal (C, 3)``;
    ``rel (C, K, 3)`` its vertices relative to its first), then every pair of its
    non-adjacent edges is tested at once with the four orientation signs and, for collinear
    pairs, their bounding boxes (touching within ``tol`` of the perimeter ``scale (C,)``
    counts as crossing). Vectorised over polygons and pairs: ``C K²/2`` tests, in chunks.
    """
    K = rel.shape[1]
    first, second = np.triu_indices(K, 2)
    n = normal / np.linalg.norm(normal, axis=-1, keepdims=True)
    axis = np.eye(3)[np.argmin(np.abs(n), axis=-1)]
    u = np.cross(n, axis)
    u /= np.linalg.norm(u, axis=-1, keepdims=True)
    v = np.cross(n, u)
    for lo in range(0, len(polys), _SIMPLE_CHUNK):
        sl = slice(lo, lo + _SIMPLE_CHUNK)
        q = np.stack([(rel[sl] * u[sl, None]).sum(-1), (rel[sl] * v[sl, None]).sum(-1)], -1)  # (c, K, 2)
        ends = np.take_along_axis(q, ((np.arange(K) + 1) % sizes[sl, None])[..., None], axis=1)
        m = sizes[sl, None]
        valid = (second < m) & ~((first == 0) & (second == m - 1))
        a, b, c, d = q[:, first], ends[:, first], q[:, second], ends[:, second]  # edge i = ab, edge j = cd
        eps = (tol * scale[sl] ** 2)[:, None]
        margin = (tol * scale[sl])[:, None, None]
        boxes = (np.maximum(np.minimum(a, b), np.minimum(c, d)) <= np.minimum(np.maximum(a, b), np.maximum(c, d))
                 + margin).all(-1)
        hit = (valid & boxes & (_orient2d(a, b, c, eps) * _orient2d(a, b, d, eps) <= 0)
               & (_orient2d(c, d, a, eps) * _orient2d(c, d, b, eps) <= 0))
        if hit.any():
            row, pair = (int(x[0]) for x in np.nonzero(hit))
            p, i, j = polys[lo + row], int(first[pair]), int(second[pair])
            raise MeshError(f"polygon {lo + row} is not simple: its edges {p[i]}-{p[(i + 1) % len(p)]} and "
                            f"{p[j]}-{p[(j + 1) % len(p)]} cross or touch (a cell must not intersect itself)")


def _orient2d(p: np.ndarray, r: np.ndarray, s: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Twice the signed area of the triangles ``p r s`` (``[..., 2]`` points), 0 within ``eps``."""
    o = (r[..., 0] - p[..., 0]) * (s[..., 1] - p[..., 1]) - (r[..., 1] - p[..., 1]) * (s[..., 0] - p[..., 0])
    return np.where(np.abs(o) <= eps, 0.0, o)


def _check_folds(verts: np.ndarray, polys: list[list[int]], tol: float) -> None:
    """For a flat sheet (every vertex within ``tol`` of the sheet's extent of one plane),
    refuse a cell folded over its neighbours: once the mesh is consistently oriented, its
    vector area points against the sheet's total (it overlaps the cells around it)."""
    sizes, index, after, mask = _padded(polys)
    rel, nxt = verts[index] - verts[index[:, :1]], verts[after] - verts[index[:, :1]]
    area = (np.cross(rel, nxt) * mask[..., None]).sum(1) / 2  # (C, 3) vector areas
    total = area.sum(0)
    extent = np.ptp(verts, axis=0).max()
    if not np.linalg.norm(total) > 0:
        return
    normal = total / np.linalg.norm(total)
    if np.ptp(verts @ normal) > tol * extent:
        return  # a curved sheet: cells may face any way
    folded = np.flatnonzero(area @ normal < 0)
    if folded.size:
        raise MeshError(f"cell {int(folded[0])} is folded over its neighbours (its area faces against the flat "
                        f"sheet's; the cells overlap)")


def _orient(verts: np.ndarray, polys: list[list[int]], edges: dict[tuple[int, int], list[tuple[int, int]]]
            ) -> list[list[int]]:
    """The polygons re-oriented consistently, each connected component's normal towards +z."""
    # BFS over the cell adjacency, flipping cells to agree with neighbours
    adj: list[list[tuple[int, int, int]]] = [[] for _ in polys]
    for users in edges.values():
        if len(users) == 2:
            (p, dp), (q, dq) = users
            adj[p].append((q, dp, dq))
            adj[q].append((p, dq, dp))
    flip = np.zeros(len(polys), dtype=np.int64)
    for root in range(len(polys)):
        if flip[root]:
            continue
        flip[root] = 1
        comp, queue = [root], deque([root])
        while queue:
            p = queue.popleft()
            for q, dp, dq in adj[p]:
                want = -flip[p] * dp * dq
                if flip[q] == 0:
                    flip[q] = want
                    comp.append(q)
                    queue.append(q)
                elif flip[q] != want:
                    raise MeshError(f"cells {p} and {q} cannot be oriented consistently "
                                    "(the mesh is not orientable)")
        # choose the component's sign so that its total vector area points to +z
        area = np.zeros(3)
        for c in comp:
            loop = verts[polys[c]] - verts[polys[c][0]]
            area += flip[c] * 0.5 * np.cross(loop, np.roll(loop, -1, axis=0)).sum(0)
        axis = 2 if abs(area[2]) > 1e-12 * max(1.0, np.abs(area).max()) else int(np.argmax(np.abs(area)))
        if area[axis] < 0:
            flip[comp] *= -1
    return [p if flip[c] > 0 else p[::-1] for c, p in enumerate(polys)]


def _read_vertices(vertices: object, dtype: torch.dtype) -> tuple[np.ndarray, float]:
    """The ``(V, 3)`` float64 vertex array, rounded to ``dtype`` (float32 values held in
    float64), and the relative tolerance of the degenerate-geometry checks in that dtype,
    ``max(1e-9, 64 eps)``; non-numeric, misshapen or non-finite input is a MeshError."""
    if isinstance(vertices, torch.Tensor):
        vertices = vertices.detach().cpu().numpy()
    try:
        verts = np.asarray(vertices, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise MeshError(f"vertices must be a numeric (V, 3) array: {exc}") from None
    if verts.ndim != 2 or verts.shape[1] not in (2, 3):
        raise MeshError(f"vertices must have shape (V, 3) or (V, 2), got {verts.shape}")
    if verts.shape[1] == 2:
        verts = np.concatenate([verts, np.zeros((len(verts), 1))], axis=1)
    bad = np.flatnonzero(~np.isfinite(verts).all(1))
    if bad.size:
        raise MeshError(f"vertex {bad[0]} has a non-finite coordinate {verts[bad[0]].tolist()}")
    np_dtype = np.float32 if dtype == torch.float32 else np.float64
    with np.errstate(over="ignore"):
        rounded = verts.astype(np_dtype).astype(np.float64)
    bad = np.flatnonzero(~np.isfinite(rounded).all(1))
    if bad.size:
        raise MeshError(f"vertex {bad[0]} has a coordinate {verts[bad[0]].tolist()} beyond the range of {dtype}")
    return rounded, max(_DEGENERATE, 64 * float(np.finfo(np_dtype).eps))


def _polygon_topology(vertices, polygons, max_sides: int | None, dtype: torch.dtype = torch.float64) -> dict:
    """Validate a polygon mesh and build its half-edge arrays (numpy, done once); the
    vertices are rounded to ``dtype`` first, so that the checks see what the tissue holds."""
    verts, tol = _read_vertices(vertices, dtype)
    n_v = len(verts)
    polys = [_check_polygon(p, c, n_v) for c, p in enumerate(polygons)]
    if not polys:
        raise MeshError("the mesh has no polygons")
    if max_sides is not None:
        check_size(max_sides, "max_sides", 3)
    _check_geometry(verts, polys, tol, "float32" if dtype == torch.float32 else "")
    used = np.zeros(n_v, dtype=bool)
    used[[i for p in polys for i in p]] = True
    if not used.all():
        raise MeshError(f"vertex {int(np.flatnonzero(~used)[0])} belongs to no polygon")
    k_max = max(len(p) for p in polys)
    if max_sides is None:
        max_sides = max(DEFAULT_MAX_SIDES, k_max)
    if k_max > max_sides:
        raise MeshError(f"a polygon has {k_max} vertices, more than max_sides={max_sides}")

    # undirected edge -> [(polygon, +1 if traversed low->high else -1)]
    edges: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for c, p in enumerate(polys):
        for k in range(len(p)):
            u, v = p[k], p[(k + 1) % len(p)]
            key = (min(u, v), max(u, v))
            edges.setdefault(key, []).append((c, 1 if u < v else -1))
    for key, users in edges.items():
        if len(users) > 2:
            raise MeshError(f"edge {key} is shared by {len(users)} cells {[u[0] for u in users]}; "
                            "at most two cells may share an edge")
        if len(users) == 2 and users[0][0] == users[1][0]:
            raise MeshError(f"edge {key} appears twice in polygon {users[0][0]}")

    polys = _orient(verts, polys, edges)
    _check_folds(verts, polys, tol)

    # half-edges: edge e has half-edges 2e and 2e + 1
    keys = sorted(edges)
    n_h = 2 * len(keys)
    origin = np.full(n_h, -1, dtype=np.int64)
    face = np.full(n_h, -1, dtype=np.int64)
    nxt = np.full(n_h, -1, dtype=np.int64)
    he_of: dict[tuple[int, int], int] = {}
    for e, (u, v) in enumerate(keys):
        origin[2 * e], origin[2 * e + 1] = u, v
        he_of[(u, v)], he_of[(v, u)] = 2 * e, 2 * e + 1
    face_start = np.zeros(len(polys), dtype=np.int64)
    for c, p in enumerate(polys):
        hs = [he_of[(p[k], p[(k + 1) % len(p)])] for k in range(len(p))]
        face[hs] = c
        nxt[hs] = np.roll(hs, -1)
        face_start[c] = hs[0]
    outside = np.flatnonzero(face < 0)
    out_from: dict[int, list[int]] = {}
    for h in outside:
        out_from.setdefault(int(origin[h]), []).append(int(h))
    for h in outside:
        target = int(origin[h ^ 1])
        succ = out_from.get(target, [])
        if len(succ) != 1:
            raise MeshError(f"vertex {target} lies on {len(succ)} boundary loops passing through it; "
                            "the boundary must be a simple curve at every vertex")
        nxt[h] = succ[0]
    boundary = np.unique(origin[outside]) if outside.size else np.zeros(0, dtype=np.int64)
    return dict(vertices=verts, polygons=polys, origin=origin, next=nxt, face=face,
                face_start=face_start, boundary=boundary, max_sides=max_sides)


# ---------------------------------------------------------------- hex sheets
def hexagon_polygons(nx: int, ny: int, side: float) -> tuple[np.ndarray, list[list[int]], np.ndarray]:
    """A rectangular patch of flat-top regular hexagons: ``nx`` columns of ``ny`` cells.

    Odd columns are shifted up by half a cell. Returns vertices ``(V, 3)``, polygons
    (counter-clockwise seen from +z) and cell centres ``(C, 2)``.
    """
    check_size(nx, "nx")
    check_size(ny, "ny")
    if not _check_real(side, "side") > 0:
        raise MeshError(f"hexagon side must be positive, got {side}")
    h = np.sqrt(3.0) * side
    angles = np.deg2rad(np.arange(6) * 60.0)
    corner = np.stack([np.cos(angles), np.sin(angles)], 1) * side
    index: dict[tuple[int, int], int] = {}
    verts: list[tuple[float, float]] = []
    polys: list[list[int]] = []
    centres = []
    for i in range(nx):
        for j in range(ny):
            cx, cy = 1.5 * side * i, h * (j + 0.5 * (i % 2))
            centres.append((cx, cy))
            loop = []
            for px, py in corner + (cx, cy):
                key = (round(px / side * 1e6), round(py / side * 1e6))
                if key not in index:
                    index[key] = len(verts)
                    verts.append((px, py))
                loop.append(index[key])
            polys.append(loop)
    v = np.zeros((len(verts), 3))
    v[:, :2] = verts
    return v, polys, np.asarray(centres)


def patch_cells(nx: int, ny: int, patch_radius: float) -> np.ndarray:
    """``(C,)`` bool, the cells of an ``nx`` x ``ny`` hexagonal sheet whose centres lie within
    ``patch_radius`` cell spacings (√3 ℓ) of the sheet centre (independent of ℓ)."""
    return _within(hexagon_polygons(nx, ny, 1.0)[2], patch_radius, 1.0)


def _within(centres: np.ndarray, patch_radius: float, side: float) -> np.ndarray:
    """``(C,)`` bool, the cell ``centres`` within ``patch_radius`` spacings of the sheet centre."""
    centres = centres - (centres.max(0) + centres.min(0)) / 2
    return np.hypot(*centres.T) <= patch_radius * np.sqrt(3.0) * side + 1e-9


def hex_sheet(
    nx: int,
    ny: int,
    side: float | None = None,
    patch_radius: float | None = None,
    stretch: float = 1.0,
    z_noise: float = 0.0,
    batch_size: int = 1,
    seed: int | Sequence[int] = 0,
    type_names: Sequence[str] = ("outside", "patch"),
    max_sides: int | None = None,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> Tissue:
    """A sheet of ``nx`` x ``ny`` regular hexagons centred on the origin, boundary fixed.

    Args:
        side: hexagon side ℓ; default the equilibrium side of the reference parameters
            (a = 1, b = 0.1, σ = 1, A0 = 3√3/2), see :func:`torchvertex.equilibrium_side`.
        patch_radius: cells whose centres lie within this many cell spacings (√3 ℓ) of
            the sheet centre get type 1 (``patch``); the others type 0 (``outside``).
        stretch: in-plane scale of the whole sheet (and so of its fixed boundary).
        z_noise: amplitude of a uniform random z-perturbation in ``[-z_noise, z_noise]``
            of the free vertices, drawn from each tissue's own seed.
        (``nx``, ``ny``: integers >= 1; the other arguments as :meth:`Tissue.from_polygons`.)
    Raises:
        MeshError: a size that is not an integer (``3.5``, ``"4"``), a length that is not
            a number, or an out-of-range value, naming the argument.
        ConfigError: ``batch_size``, ``seed``, ``dtype`` or the memory, as
            :meth:`Tissue.from_polygons`.
    """
    if side is None:
        from .hexagon import equilibrium_side

        side = equilibrium_side(1.0, 0.1, 1.0, 1.5 * np.sqrt(3.0))
    check_size(nx, "nx")
    check_size(ny, "ny")
    for name, value in (("side", side), ("patch_radius", patch_radius), ("stretch", stretch), ("z_noise", z_noise)):
        if value is not None or name in ("stretch", "z_noise"):
            _check_real(value, name)
    if not stretch > 0 or not math.isfinite(stretch):
        raise MeshError(f"stretch must be positive and finite, got {stretch}")
    if not 0 <= z_noise < math.inf:
        raise MeshError(f"z_noise must be finite and >= 0, got {z_noise}")
    if patch_radius is not None and not 0 <= patch_radius < math.inf:
        raise MeshError(f"patch_radius must be finite and >= 0 (or None), got {patch_radius}")
    verts, polys, centres = hexagon_polygons(nx, ny, side)
    mid = (centres.max(0) + centres.min(0)) / 2
    verts[:, :2] -= mid
    types = np.zeros(len(polys), dtype=np.int64)
    if patch_radius is not None:
        types[_within(centres, patch_radius, side)] = 1
    verts[:, :2] *= stretch
    tissue = Tissue.from_polygons(verts, polys, batch_size=batch_size, cell_types=types,
                                  type_names=type_names, max_sides=max_sides, seed=seed,
                                  dtype=dtype, device=device)
    if z_noise:
        dz = (2 * rng.uniform(tissue.seed, tissue.rng_counter, (tissue.n_vertices,), dtype) - 1) * z_noise
        x = tissue.x.clone()
        x[..., 2] += dz * tissue.free[..., 2]
        tissue = tissue.replace(x=x, rng_counter=tissue.rng_counter + 1)
    return tissue
