"""The vertex-model energy (DESIGN.md §1) and its forces by autograd.

``E = Σ_α [a_α (A_α − A0_α)² + b_α L_α²] + Σ_⟨ij⟩ σ_ij l_ij + Σ_⟨αβ⟩ c_αβ (1 − n_α·n_β)``

Each term is a small pure function returning per-cell (``[B, C]``) or per-edge
(``[B, E]``) energies; the total is their sum and the force is one autograd call on it.
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable

import torch

from .geometry import Geometry, geometry
from .kernels import any_true, gather_rows, live_width, norm, stored, sum_incident
from .kernels import slot_sum as kernel_slot_sum
from .params import Params, Value, half_edge_weights, loop_tension
from .tissue import Tissue, replaced_rows, rows_first, same_tables


def area_elasticity_energy(area: torch.Tensor, a: Value, A0: Value) -> torch.Tensor:
    """``[B, C]`` ``a (A − A0)²``."""
    return a * (area - A0) ** 2


def perimeter_elasticity_energy(perimeter: torch.Tensor, b: Value) -> torch.Tensor:
    """``[B, C]`` ``b L²``."""
    return b * perimeter**2


def line_tension_energy(edge_length: torch.Tensor, weighted_sigma: torch.Tensor | float) -> torch.Tensor:
    """``[B, C]`` per-cell share of ``Σ σ_ij l_ij`` (``weighted_sigma`` from :func:`loop_tension`)."""
    return (weighted_sigma * edge_length).sum(-1)


def bending_energy(normal: torch.Tensor, tissue: Tissue, c: Value) -> torch.Tensor:
    """``[B, E]`` ``c (1 − n_α·n_β)`` for the two cells of each live interior edge."""
    faces = tissue.edge_faces.long()
    return _pair_bending(normal, faces, tissue.interior_edges, c)


def _pair_bending(normal: torch.Tensor, faces: torch.Tensor, interior: torch.Tensor, c: Value) -> torch.Tensor:
    """``[B, E]`` bending of the cell pairs ``faces [B, E, 2]`` where ``interior [B, E]``."""
    B, E, _ = faces.shape
    n = normal.gather(1, faces.clamp_min(0).reshape(B, 2 * E, 1).expand(B, 2 * E, 3)).view(B, E, 2, 3)
    return c * (1.0 - (n[:, :, 0] * n[:, :, 1]).sum(-1)) * interior


def _has_bending(c: Value) -> bool:
    return isinstance(c, torch.Tensor) or float(c) != 0.0


def element_terms(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, geom: Geometry | None = None
) -> dict[str, torch.Tensor | None]:
    """Each term per element: ``area``, ``perimeter`` and ``tension`` (each cell's share)
    ``[B, C]`` (0 for dead cells), ``bending`` ``[B, E]`` (None without bending)."""
    params = params.resolve(tissue)
    x = tissue.x if x is None else x
    g = geometry(x, tissue.loops, tissue.loop_mask) if geom is None else geom
    alive = tissue.cell_alive
    return {
        "area": area_elasticity_energy(g.area, params.a, params.A0) * alive,
        "perimeter": perimeter_elasticity_energy(g.perimeter, params.b) * alive,
        "tension": line_tension_energy(g.edge_length, loop_tension(tissue, params.sigma)),
        "bending": bending_energy(g.normal, tissue, params.c) if _has_bending(params.c) else None,
    }


def energy_terms(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, geom: Geometry | None = None
) -> dict[str, torch.Tensor]:
    """Per-tissue energy of each term, ``{name: [B]}``.

    Names: ``area``, ``perimeter``, ``tension``, ``bending``.
    """
    terms = {k: v.sum(-1) for k, v in element_terms(tissue, params, x, geom).items() if v is not None}
    terms.setdefault("bending", torch.zeros_like(terms["area"]))
    return terms


def _batched(v: Value, batch: int, n: int) -> Value:
    """A per-element parameter as a ``[B, n]`` view (numbers stay numbers)."""
    return v.expand(batch, n) if isinstance(v, torch.Tensor) else v


_TOPOLOGY_CACHE: dict[str, tuple] = {}


def _fitted_topology(tissue: Tissue, with_incidence: bool = False) -> tuple[torch.Tensor | None, ...]:
    """Loops cut to the live width (and, on request, their incidence tables), cached per topology.

    Returns the loops *closed*, ``[B, C, K' + 1]`` int64 (``K'`` the largest live number of
    sides, rounded up to even): each loop followed by its first vertex again, so that the
    edge out of a cell's last slot always ends at a slot of its own (a padded slot or this
    extra one), whatever the width; the mask ``[B, K', C]``, the vertex → loop-slot
    incidence ``[B, M, V]`` int32 (the kernel's layout: its sums vectorise along the
    vertices), the cell → half-edge incidence ``[B, K', C]`` (sentinel ``H``),
    the tension weights ``[B, K', C]`` and the edge of each slot ``[B, K', C]`` (the kernel's
    layout: slots outside the cells). The cache holds the last topology seen (a step
    without a topology change reuses it; on CPU an equal copy is recognised by comparing
    the tables). The incidence tables are built only ``with_incidence`` and on CPU (``None``
    otherwise: the gathers keep their native scatter backward); off the CPU the width stays
    ``max_sides``: the width and ``M`` are host syncs. With the incidence tables the closed
    loops come slot-major, ``[B, K' + 1, C]`` int32, and the vertex incidence indexes them
    (each vertex's positions in the cell-major order, so the sums are added in the same
    order): the compiled kernel then loads indices and vectorises along the cells, not
    along the ``K' + 1`` slots.
    """
    if with_incidence and tissue.device.type == "cpu":
        value = _cached_topology(tissue, "compiled", _compiled_topology)
        return value["closed_t"], value["mask_t"], value["vinc"], value["finc"], value["weights_t"], value["edge_t"]
    value = _cached_topology(tissue, "eager", _eager_topology)
    return value["closed"], value["mask_t"], None, None, value["weights_t"], value["edge_t"]


def _cached_topology(tissue: Tissue, kind: str, build: Callable[[Tissue], dict]) -> dict:
    """``build(tissue)``, cached for the last topology of each ``kind``: recognised by the
    identity and version of its tables, or on CPU by comparing them."""
    key = (tissue.loops, tissue.loop_he, tissue.face)
    hit = _TOPOLOGY_CACHE.get(kind)
    fits = hit is not None and hit[2]["weights_t"].dtype == tissue.dtype and hit[2]["n_vertices"] == tissue.n_vertices
    if fits and same_tables(hit[0], hit[1], key):
        value = hit[2]
    else:
        value = _update_rows(hit, tissue) if fits and kind == "compiled" else None
        if value is None:
            value = build(tissue)
    _TOPOLOGY_CACHE[kind] = (key, tuple(t._version for t in key), value)
    return value


def _changed_rows(cached: tuple, now: tuple) -> torch.Tensor:
    """``[B]`` bool, the rows where any of the tables ``now`` differs from ``cached`` (same
    shapes). Where a T1 pass put rows back into the cached tables (:meth:`Tissue.put`, the
    same rows in each), only those rows are compared; all of them otherwise."""
    rows = [replaced_rows(b, a) for a, b in zip(cached, now)]
    if rows[0] is None or any(r is not rows[0] for r in rows):
        return _rows_differ(cached, now)
    index = rows[0]
    sub = _rows_differ(tuple(a.index_select(0, index) for a in cached), tuple(b.index_select(0, index) for b in now))
    return torch.zeros(now[0].shape[0], dtype=torch.int32, device=index.device).index_add_(0, index, sub.int()) > 0


def _rows_differ(cached: tuple, now: tuple) -> torch.Tensor:
    """``[B]`` bool, the rows where any of the tables ``now`` differs from ``cached``, compared
    as int64 words where the rows allow (half the elements of int32)."""
    changed = None
    for a, b in zip(cached, now):
        a, b = a.flatten(1), b.flatten(1)
        if a.dtype == torch.int32 and a.shape[1] % 2 == 0 and a.is_contiguous() and b.is_contiguous():
            a, b = a.view(torch.int64), b.view(torch.int64)
        row = any_true(a != b, 1)
        changed = row if changed is None else changed | row
    return changed


def _update_rows(hit: tuple, tissue: Tissue) -> dict | None:
    """The cached compiled tables ``hit`` updated in place for a tissue whose topology
    differs from the cached one in at most half of its rows (a T1 pass changes a few
    tissues of a batch): those rows are rebuilt at the cached width ``K'`` and walk length,
    the rest kept (CPU; finding the rows is a host sync). ``None`` where that does not
    apply: another batch or shapes, cached tables modified since, a changed row wider than
    ``K'`` or with a longer walk, or tables sharing storage. Kept at a wider ``K'`` or
    walk than a fresh build would choose, a tissue's energy and forces are the same bits
    (trailing empty slots add exact zeros, ``tests/test_fast.py``)."""
    cached, versions, value = hit
    now = (tissue.loops, tissue.loop_he, tissue.face)
    B = tissue.batch_size
    if (tissue.device.type != "cpu" or B < 3 or versions != tuple(t._version for t in cached)
            or any(a.shape != b.shape for a, b in zip(cached, now))):
        return None
    changed = _changed_rows(cached, now)
    n = int(changed.sum())
    inputs = _table_inputs(tissue)
    tables = [t for t in value.values() if isinstance(t, torch.Tensor)] + list(inputs)
    if n > B // 2 or len({t.untyped_storage().data_ptr() for t in tables}) < len(tables):
        return None
    rows = rows_first(changed, n)
    sub = tuple(t.index_select(0, rows) for t in inputs)
    K, walk = value["mask_t"].shape[1], value["vinc"].shape[1] // 2
    if live_width(sub[0] >= 0) > K or _walk_length(sub[3], sub[5], tissue.n_vertices) > walk:
        return None
    for name, t in _tables_call(sub, K, walk, tissue.dtype, tissue.n_vertices).items():
        if isinstance(t, torch.Tensor):
            value[name].index_copy_(0, rows, t)
    return value


def _table_inputs(tissue: Tissue) -> tuple[torch.Tensor, ...]:
    """What the compiled tables are built from: ``loop_he, loops, face, origin, next, edge_alive``."""
    return tissue.loop_he, tissue.loops, tissue.face, tissue.origin, tissue.next, tissue.edge_alive


def _eager_topology(tissue: Tissue) -> dict:
    """:func:`_fitted_topology`'s tables for eager: width ``K'`` (``max_sides`` off the CPU)."""
    return _loop_tables(*_cut_loops(tissue), tissue.face, tissue.dtype, tissue.n_vertices)


def _cut_loops(tissue: Tissue) -> tuple[torch.Tensor, torch.Tensor]:
    """Views of ``loop_he`` and ``loops`` cut to the live width ``K'`` (on CPU, a host sync)."""
    K = tissue.max_sides
    if tissue.device.type == "cpu":
        K = min(_even(live_width(tissue.loop_mask)), K)
    return tissue.loop_he[..., :K], tissue.loops[..., :K]


def _loop_tables(loop_he: torch.Tensor, loops: torch.Tensor, face: torch.Tensor, dtype: torch.dtype,
                 n_vertices: int) -> dict:
    """The eager tables from the cut ``loop_he, loops [B, C, K]`` and ``face [B, H]``: the
    closed loops ``[B, C, K + 1]`` (int64) and, slots outside the cells, the mask, tension
    weights and edges ``[B, K, C]``."""
    he = loop_he.long()
    mask = he >= 0
    weights = half_edge_weights(loop_he, face, dtype)
    loops = loops.long()
    edge = he.clamp_min(0) >> 1
    return {"closed": torch.cat([loops, loops[..., :1]], -1), "n_vertices": n_vertices,
            "mask_t": mask.transpose(1, 2).contiguous(), "weights_t": weights.transpose(1, 2).contiguous(),
            "edge_t": edge.transpose(1, 2).contiguous()}


def _compiled_topology(tissue: Tissue) -> dict:
    """The compiled kernel's tables (CPU): the loops cut to the live width (as for eager; the
    width is a dynamic dimension of the compiled graph, :func:`_mark_dynamic`), closed and
    slot-major, with the vertex incidence (:func:`_incidence`) and the cell → half-edge
    incidence ``finc [B, K, C]`` (sentinel ``H``, slot-major). Built by a ``torch.compile``-d
    :func:`_incidence_tables` (rebuilt after every T1, many small ops: `benchmarks/bench_widths.py` times the
    rebuild on the budding sheet, README); the tables are the same either way."""
    inputs = _table_inputs(tissue)
    walk = _walk_length(tissue.origin, tissue.edge_alive, tissue.n_vertices)
    return _tables_call(inputs, _cut_loops(tissue)[0].shape[2], walk, tissue.dtype, tissue.n_vertices)


def _tables_call(inputs: tuple[torch.Tensor, ...], K: int, walk: int, dtype: torch.dtype, n_vertices: int) -> dict:
    """The compiled :func:`_incidence_tables` of the :func:`_table_inputs` ``inputs`` at width
    ``K`` and walk length ``walk`` (batch and width dynamic)."""
    args = (inputs[0][..., :K], inputs[1][..., :K]) + tuple(inputs[2:])
    for a in args:
        torch._dynamo.maybe_mark_dynamic(a, 0)
    for a in args[:2]:
        torch._dynamo.maybe_mark_dynamic(a, 2)
    if "tables" not in _COMPILED:
        _COMPILED["tables"] = torch.compile(_incidence_tables, dynamic=None, options=TABLE_OPTIONS)
    return _COMPILED["tables"](*args, dtype, n_vertices, walk)


def _incidence_tables(loop_he: torch.Tensor, loops: torch.Tensor, face: torch.Tensor, origin: torch.Tensor,
                      next_he: torch.Tensor, edge_alive: torch.Tensor, dtype: torch.dtype, n_vertices: int,
                      walk: int) -> dict:
    """The compiled kernel's tables (int32 indices: half the index traffic): the mask, tension
    weights and edges of :func:`_loop_tables`, the closed slot-major loops ``closed_t [B, K + 1, C]``,
    ``vinc [B, M, V]`` and ``finc [B, K, C]`` (slot-major, as ``closed_t``)."""
    value = _loop_tables(loop_he, loops, face, dtype, n_vertices)
    he = loop_he.long()
    mask = he >= 0
    vinc = _incidence(he, mask, face.shape[1], n_vertices, origin, next_he, edge_alive, walk)
    closed = value.pop("closed")
    return dict(value, vinc=vinc.transpose(1, 2).int().contiguous(), closed_t=closed.transpose(1, 2).int().contiguous(),
                finc=torch.where(mask, he, face.shape[1]).transpose(1, 2).int().contiguous())


def _walk_length(origin: torch.Tensor, edge_alive: torch.Tensor, n_vertices: int) -> int:
    """Steps of the walk round a vertex: the largest number of live half-edges leaving a
    vertex, at least 3 (a host sync); ``origin [B, H]``, ``edge_alive [B, E]``."""
    org = torch.where(edge_alive.repeat_interleave(2, dim=1), origin.long(), n_vertices)
    valence = torch.zeros(origin.shape[0], n_vertices + 1, dtype=torch.long, device=origin.device)
    valence.scatter_add_(1, org, torch.ones_like(org))
    return max(int(valence[:, :-1].amax()), 3)


def _incidence(he: torch.Tensor, mask: torch.Tensor, H: int, V: int, origin: torch.Tensor, next_he: torch.Tensor,
               edge_alive: torch.Tensor, walk: int) -> torch.Tensor:
    """``[B, V, M]`` each vertex's positions ``k·C + c`` in the closed slot-major loops
    ``[B, K + 1, C]`` that may carry a gradient (sentinel ``(K + 1)·C``), found by walking
    ``walk`` steps round the vertex (:func:`_walk_length`) instead of sorting: for each live
    half-edge leaving it, its slot in its cell's loop and, where that is slot 0, the closing
    slot ``sides·C + c`` that repeats the first vertex (``M = 2 · walk``). Entries come in
    walk order from the vertex's lowest half-edge: a fixed order per tissue, so a tissue's
    forces do not depend on its batch."""
    B, C, K = he.shape
    dev = he.device
    cell = torch.arange(C, device=dev).view(1, C, 1)
    dest = torch.where(mask, he, H).view(B, C * K)
    pos = torch.full((B, H + 1), (K + 1) * C, dtype=torch.long, device=dev)
    close = pos.clone()
    pos.scatter_(1, dest, (torch.arange(K, device=dev).view(1, 1, K) * C + cell).expand(B, C, K).reshape(B, C * K))
    close.scatter_(1, dest[:, ::K], (mask.sum(-1, keepdim=True) * C + cell[..., 0:1]).view(B, C))
    pos[:, H], close[:, H] = (K + 1) * C, (K + 1) * C  # the padded slots' dump: the sentinel again
    org = torch.where(edge_alive.repeat_interleave(2, dim=1), origin.long(), V)
    first = torch.full((B, V + 1), H, dtype=torch.long, device=dev)
    first = first.scatter_reduce_(1, org, torch.arange(H, device=dev).expand(B, H), "amin")[:, :V]
    nxt = torch.cat([next_he.long(), torch.full((B, 2), H, dtype=torch.long, device=dev)], 1)
    h, done, cols = first, first >= H, []
    for _ in range(walk):  # round a vertex (its valence), not over vertices
        at = torch.where(done, H, h)
        cols += [pos.gather(1, at), close.gather(1, at)]
        h = nxt.gather(1, at ^ 1)
        done = done | (h == first)
    return torch.stack(cols, -1)


def _even(n: int) -> int:
    """``n`` rounded up to even: few distinct widths."""
    return n + n % 2


_ARGS_CACHE: dict[str, tuple] = {}


def _args_key(tissue: Tissue, params: Params, topology: tuple) -> tuple:
    """What the kernel arguments depend on beyond the cached topology: the topology tensors
    themselves (by identity), the live edges and the parameters (by identity and version)."""
    refs = topology + (tissue.face, tissue.edge_alive, params, *(getattr(params, n) for n in ("a", "b", "A0",
                                                                                            "sigma", "c")))
    return refs, tuple(v._version if isinstance(v, torch.Tensor) else None for v in refs)


def _kernel_args(tissue: Tissue, params: Params, with_incidence: bool = False, dynamic_widths: bool = False
                 ) -> tuple:
    """The tensors the energy kernel needs, every batched one with the batch first; the
    incidence tables (``None`` without them) are for the compiled kernel, since eager on CPU
    measured the native scatter backward faster (README, "Speed and memory").

    The tuple is cached for the last (topology, live edges, parameters) seen, so a step
    without a change rebuilds nothing; its tensors' batch dimension (and with
    ``dynamic_widths`` their widths, :func:`_mark_dynamic`) is marked dynamic once.
    """
    topology = _fitted_topology(tissue, with_incidence)
    refs, versions = _args_key(tissue, params, topology)
    kind = "dynamic" if dynamic_widths and topology[2] is not None else "static"  # widths: CPU tables only
    hit = _ARGS_CACHE.get(kind)
    if hit is not None and hit[1] == versions and len(hit[0]) == len(refs) and all(
            a is b for a, b in zip(hit[0], refs)):
        return hit[2]
    built = _build_kernel_args(tissue, params, topology)
    if kind == "dynamic":  # other tensor objects (views) than the static tuple's: the marks are theirs
        built = tuple(v.view(v.shape) if isinstance(v, torch.Tensor) else v for v in built)
    args = _mark_dynamic(built, kind == "dynamic")
    _ARGS_CACHE[kind] = (refs, versions, args)
    _PICKED.clear()  # the choices held the previous tuples
    return args


def _mark_dynamic(args: tuple, widths: bool = False) -> tuple:
    """``args``, each tensor's batch dimension marked dynamic for ``torch.compile`` (once per
    cached tuple, so chunks and compacted batches reuse the compiled code) and, with
    ``widths`` (the compiled kernel's arguments), the slot and incidence widths too: one
    compiled graph then serves every loop width that T1s bring, and its sums over slots
    run as one loop over the slots per vector of cells, so trailing zero slots change no
    bit (``tests/test_fast.py``). A graph per width (static) is hardly faster at a
    fixed width (``benchmarks/bench_widths.py``, README) and not batch-invariant."""
    for v in args:
        if isinstance(v, torch.Tensor) and v.dim() >= 1:
            torch._dynamo.maybe_mark_dynamic(v, 0)
    if widths:  # loops [B, K + 1, C], vinc [B, M, V], mask, wsig, finc [B, K, C]
        for i, dim in ((0, 1), (1, 1), (2, 1), (3, 1), (9, 1)):
            if isinstance(args[i], torch.Tensor):
                torch._dynamo.maybe_mark_dynamic(args[i], dim)
    return args


def _build_kernel_args(tissue: Tissue, params: Params, topology: tuple) -> tuple:
    """:func:`_kernel_args` without the cache."""
    B, C = tissue.batch_size, tissue.n_cells
    loops, mask, vinc, finc, weights, edge = topology
    sigma = params.sigma
    if isinstance(sigma, torch.Tensor):
        sig = sigma.to(tissue.dtype).expand(B, tissue.n_edges)
        wsig = weights * sig.gather(1, edge.flatten(1)).view_as(edge)
    else:
        wsig = weights * sigma
    c = params.c if _has_bending(params.c) else None
    hface = interior = None
    if c is not None:
        faces = tissue.edge_faces.long()
        interior = tissue.interior_edges
        hface = faces.clamp_min(0).view(B, -1)
        c = _batched(c, B, tissue.n_edges)
        if not isinstance(c, torch.Tensor):
            c = torch.full((B, tissue.n_edges), float(c), dtype=tissue.dtype, device=tissue.device)
    if vinc is not None:  # the compiled kernel's indices as int32 (half the index traffic), vinc [B, M, V]
        loops, vinc, finc = loops.int(), vinc.int(), finc.int()
        hface = None if hface is None else hface.int()
    return (loops, vinc, mask, wsig, _batched(params.a, B, C), _batched(params.b, B, C),
            _batched(params.A0, B, C), c, hface, finc, interior)


def slot_sum(v: torch.Tensor) -> torch.Tensor:
    """``[..., K, C] -> [..., C]``: the sum over loop slots (the axis outside the cells), added
    in slot order (:class:`~torchvertex.kernels.SlotSum`).

    The loops are cut to the widest live cell of the batch, so a tissue's loops carry as
    many trailing padding slots (exact zeros) as the widest cell of its batch asks for. A
    vectorised reduction would add them in a width-dependent order and change the last
    bit; added one slot after the other, trailing zeros change nothing, so a tissue's
    energy and forces are the same bits whatever batch it is in. With the slot axis
    outside the cells every slot is a contiguous ``[..., C]`` slice. Inside ``torch.compile``
    it is a plain sum: the slot axis is a dynamic dimension there, and the generated code
    runs that reduction as one loop over the slots per vector of cells, the same order
    (``tests/test_fast.py`` checks the bits).
    """
    if torch.compiler.is_compiling():  # the slot axis is dynamic there (_mark_dynamic)
        return v.sum(-2)
    return kernel_slot_sum(v)


def _kernel_with_area(x: torch.Tensor, loops: torch.Tensor, vinc: torch.Tensor | None, mask: torch.Tensor,
                      wsig: torch.Tensor, a: Value, b: Value, A0: Value, c: torch.Tensor | None,
                      hface: torch.Tensor | None, finc: torch.Tensor | None,
                      interior: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Total energy ``[B]`` from plain tensors (the function autograd and compile see) and,
    as a by-product for the failure checks, the smallest cell area ``[B]``.

    ``x [B, V, 3]``; ``loops`` closed, ``[B, C, K + 1]``, or ``[B, K + 1, C]`` with
    ``vinc [B, M, V]`` (:func:`_fitted_topology`'s, whose sums vectorise along the vertices);
    the rest as :func:`_kernel_on_loops`.
    The index tables are int64, or int32 with ``vinc`` (:func:`_build_kernel_args`).
    """
    # [B, 3, K + 1, C]: each coordinate contiguous, the slot axis outside the cells (slot_sum).
    # The closed loops end with the first vertex again: the edge out of slot k ends at slot
    # k + 1, never wrapping round to slot 0, so the gradient at a cell's closing vertex takes
    # the same path (its own slot) whether or not the cell has padding, i.e. whatever the
    # width of the batch (a wrap-around would add it to slot 0's first: other rounding).
    if vinc is None:  # cell-major loops: the native scatter backward adds in this order
        B, C, K1 = loops.shape
        xl = gather_rows(x, loops.view(B, C * K1)).view(B, C, K1, 3).permute(0, 3, 2, 1).contiguous()
    else:
        B, K1, C = loops.shape
        xl = gather_rows(x.transpose(1, 2), loops.view(B, K1 * C), vinc, columns=True).view(B, 3, K1, C)
    return _kernel_on_loops(xl, mask, wsig, a, b, A0, c, hface, finc, interior)


def _kernel_on_loops(xl: torch.Tensor, mask: torch.Tensor, wsig: torch.Tensor, a: Value, b: Value, A0: Value,
                     c: torch.Tensor | None, hface: torch.Tensor | None, finc: torch.Tensor | None,
                     interior: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_kernel_with_area` from the closed loops' positions ``xl [B, 3, K + 1, C]``.

    ``mask, wsig [B, K, C]`` (slots outside the cells); ``c, interior [B, E]``; ``hface
    [B, H]`` the cell of each half-edge; ``finc [B, K, C]`` (or ``None``: the native gather).
    The vector area is taken about each loop's first vertex, detached: the sum is
    origin-independent, so every derivative is unchanged.
    """
    B = xl.shape[0]
    xc = xl - xl[:, :, :1].detach()
    xr, xn = xc[:, :, :-1], xc[:, :, 1:]
    (x0, y0, z0), (x1, y1, z1) = xr.unbind(1), xn.unbind(1)
    # with the cell incidence (the compiled kernel's tables) the vector areas and normals
    # stay coordinate-first, [B, 3, C]: their loops vectorise along the cells, not the 3 axes
    axis = 1 if finc is not None else -1
    va = 0.5 * torch.stack((slot_sum(y0 * z1 - z0 * y1), slot_sum(z0 * x1 - x0 * z1),
                            slot_sum(x0 * y1 - y0 * x1)), axis)
    area = norm(va, dim=axis)
    length = norm(xn - xr, mask, dim=1)
    alive = mask[:, 0]  # a dead (extruded) cell has no real loop slot and no energy
    cell = (area_elasticity_energy(area, a, A0) + perimeter_elasticity_energy(slot_sum(length), b)) * alive
    total = (cell + slot_sum(wsig * length)).sum(-1)
    if c is not None:
        normal = va / area.clamp_min(torch.finfo(xl.dtype).tiny).unsqueeze(axis)
        if finc is not None:  # [B, 3, E, 2]: the normals of each edge's two cells
            n = gather_rows(normal, hface, finc, columns=True).view(B, 3, -1, 2)
            dot = (n[..., 0] * n[..., 1]).sum(1)
        else:
            n = gather_rows(normal, hface).view(B, -1, 2, 3)
            dot = (n[:, :, 0] * n[:, :, 1]).sum(-1)
        total = total + (c * (1.0 - dot) * interior).sum(-1)
    area = area.detach()
    return total, torch.where(alive, area, math.inf).amin(-1)


def _kernel(x: torch.Tensor, *args: object) -> torch.Tensor:
    return _kernel_with_area(x, *args)[0]


def _kernel_energy_and_forces(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return _forces_of(_kernel_with_area, x, args)


def _forces_of(fn: object, x: torch.Tensor, args: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Energy ``[B]``, forces ``[B, V, 3]`` (one autograd call) and smallest area ``[B]`` of ``fn``."""
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        e, min_area = fn(x, *args)
        (grad,) = torch.autograd.grad(e.sum(), x)
    return e.detach(), -grad, min_area


def _energy_grad(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_kernel_energy_and_forces` by ``torch.func.grad``: one graph holding the energy
    and its backward, which ``torch.compile`` fuses as a whole.

    With the vertex incidence ``vinc`` (args[1]) the gradient is taken with respect to the
    gathered loop positions and carried back to the vertices by the gather's adjoint,
    :func:`~torchvertex.kernels.sum_incident` (the chain rule's last step, written out):
    traced through ``torch.func.grad``, the :class:`~torchvertex.kernels.IncidenceGather`
    of the function's own input is inlined as a plain gather, whose backward inductor runs
    as a serial ``scatter_add`` fallback with an int64 copy of the index.
    """
    loops, vinc = args[0], args[1]
    if vinc is None:
        def total(x: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
            e, min_area = _kernel_with_area(x, *args)
            return e.sum(), (e, min_area)

        grad, (e, min_area) = torch.func.grad(total, has_aux=True)(x)
        return e, -grad, min_area
    B, K1, C = loops.shape

    def total_on_loops(xl: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        e, min_area = _kernel_on_loops(xl.view(B, 3, K1, C), *args[2:])
        return e.sum(), (e, min_area)

    xl = stored(gather_rows(x.transpose(1, 2), loops.view(B, K1 * C), columns=True))  # [B, 3, (K + 1)·C]
    g, (e, min_area) = torch.func.grad(total_on_loops, has_aux=True)(xl)
    forces = -sum_incident(g, vinc, columns=True).transpose(1, 2)  # [B, V, 3], a view of [B, 3, V]
    # float64: the [B, V, 3] copy in the graph. float32: out of it (the caller's copy), since
    # the copy fused into the sums vectorises along the 3 coordinates, 3 of 8 lanes
    # (benchmarks/bench_layouts.py, README); the same bits either way
    return e, forces if torch.finfo(x.dtype).bits < 64 else forces.contiguous(), min_area


_COMPILED: dict[str, object] = {}

#: Inductor options of the compiled kernel. ``cpp.simdlen`` 256 (AVX2 width) on x86: its
#: loops are short rows of 304 cells, 6-7 slots, 3 coordinates, and 512-bit vectors ran
#: 1.6x slower on this AVX-512 CPU (0.17 against 0.11 ms per tissue, float64; README).
#: No indirect-indexing asserts: every index is built from the tissue's own tables, with
#: in-range sentinels, and eager (the default path) checks the same gathers.
COMPILE_OPTIONS: dict[str, object] = {"assert_indirect_indexing": False}
if platform.machine().lower() in ("x86_64", "amd64"):
    COMPILE_OPTIONS["cpp.simdlen"] = 256

#: Inductor options of the table build (:func:`_incidence_tables`): chains of indirect loads
#: and scatters, which vectorised code gathers lane by lane (as the T1 kernel's, see
#: :data:`torchvertex.topology.compiled.COMPILE_OPTIONS`), so no vectorisation.
TABLE_OPTIONS: dict[str, object] = {"assert_indirect_indexing": False, "cpp.simdlen": 1}


def _compiled_energy_and_forces(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_energy_grad` ``torch.compile``-d (:data:`COMPILE_OPTIONS`); the batch dimension
    is dynamic, so chunks of another size and compacted batches reuse the compiled code."""
    return _run_compiled(_energy_grad, x, args)


def _run_compiled(fn: Callable, x: torch.Tensor, args: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``fn(x, *args)`` through its ``torch.compile``-d wrapper (made once per function), with
    ``x``'s batch dimension marked dynamic (the arguments were marked once: _kernel_args, _chunks)."""
    if fn.__name__ not in _COMPILED:
        _COMPILED[fn.__name__] = torch.compile(fn, dynamic=None, options=COMPILE_OPTIONS)
    x = x.detach()
    torch._dynamo.maybe_mark_dynamic(x, 0)
    return _COMPILED[fn.__name__](x, *args)


def _energy_grad_any_width(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_energy_grad` under its own name: the graphs compiled with dynamic widths are
    cached apart from the per-width ones."""
    return _energy_grad(x, *args)


def _compiled_any_width(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_compiled_energy_and_forces` for arguments marked with dynamic widths
    (:func:`_mark_dynamic`): one graph for every loop width."""
    return _run_compiled(_energy_grad_any_width, x, args)


def _total(x: torch.Tensor, tissue: Tissue, params: Params) -> torch.Tensor:
    return _kernel(x, *_kernel_args(tissue, params))


def energy(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, per_term: bool = False
) -> torch.Tensor | dict[str, torch.Tensor]:
    """Total energy per tissue ``[B]`` (or the per-term breakdown when ``per_term``)."""
    if per_term:
        return energy_terms(tissue, params, x)
    return _total(tissue.x if x is None else x, tissue, params.resolve(tissue))


def energy_and_forces(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, compile: bool = False,
    chunk_size: int | None = None, dynamic_widths: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Energy ``[B]`` and forces ``−∂E/∂x`` ``[B, V, 3]`` from one autograd call.

    Args:
        params: :class:`Params`, or a :class:`~torchvertex.Pattern` (resolved at the tissue's state).
        x: positions ``[B, V, 3]`` to evaluate at (default ``tissue.x``).
        compile: allow a ``torch.compile``-d kernel (same result to rounding). It is used
            only where a timing on this device, dtype and shape, made once after the first
            compile (tens of seconds; a few more for each new loop width), found it faster
            than eager (:func:`compile_decisions`).
        chunk_size: evaluate the batch in chunks of this many tissues (one autograd call
            per chunk); ``None`` picks a chunk whose loop arrays fit in cache (CPU) or in a
            memory budget (GPU), see :func:`auto_chunk_size`.
        dynamic_widths: with ``compile``, one compiled graph for every loop width (CPU):
            no recompiles when T1s change the widest cell, and a tissue's forces the same
            bits in any batch; about as fast as a graph per width at a fixed width.
            :func:`~torchvertex.simulate` sets it when the run has a topology pass.
    The forces are not masked by the constraints (``tissue.free``); the dynamics does that.
    """
    e, f, _ = energy_forces_min_area(tissue, params, x, compile, chunk_size, dynamic_widths)
    return e, f


#: Bytes of one ``[chunk, C, K, 3]`` loop array per chunk. Compiled: about the L2 cache of
#: a core, counting also 16 bytes of index tables per loop slot (loops, vertex and cell
#: incidence, half-edge cells; the same in float32 and float64; measured best: 32-48
#: tissues of 304 cells in either dtype, the budget gives 35 in float64, 51 in float32); eager measured no gain from
#: cache-sized chunks on this CPU (the op count grows with the number of chunks), so its
#: chunks only bound the memory; GPU: a memory budget.
CHUNK_BYTES = {"eager": 1 << 23, "compiled": 5 << 19, "cuda": 1 << 28}


def auto_chunk_size(batch: int, n_cells: int, width: int, dtype: torch.dtype, device: torch.device,
                    compiled: bool = False) -> int:
    """Tissues per chunk: the loop array ``[chunk, C, K, 3]`` (compiled on CPU: and 16
    bytes of indices per slot) fits :data:`CHUNK_BYTES`."""
    kind = "cuda" if device.type != "cpu" else ("compiled" if compiled else "eager")
    per_slot = 3 * torch.finfo(dtype).bits // 8 + (16 if kind == "compiled" else 0)
    per_tissue = n_cells * width * per_slot
    return max(1, min(batch, CHUNK_BYTES[kind] // max(per_tissue, 1)))


_DECISIONS: dict[tuple, bool] = {}


def compile_decisions() -> dict[tuple, bool]:
    """The measured choices so far: ``(device, dtype, chunk, kernel, shapes) -> compiled is
    faster``; for the graph with dynamic widths the shapes are ``(V, C)``, one timing for every width."""
    return dict(_DECISIONS)


def _best_times(calls: list[tuple[object, tuple]], x: torch.Tensor, reps: int = 5) -> list[float]:
    """Best seconds per call of each ``fn(x, *args)`` in ``calls``, the calls taking turns
    ``reps`` times: a burst of load on a shared machine then slows one round of every
    call, not all the rounds of one of them (timed one after the other, best of 3 each, a
    burst during the compiled kernel's few milliseconds picked eager now and then at
    several times the cost)."""
    sync = torch.cuda.synchronize if x.device.type == "cuda" else (lambda: None)
    best = [math.inf] * len(calls)
    for _ in range(reps):
        for i, (fn, args) in enumerate(calls):
            sync()
            t0 = time.perf_counter()
            fn(x, *args)
            sync()
            best[i] = min(best[i], time.perf_counter() - t0)
    return best


def _without_incidence(args: tuple) -> tuple:
    """The eager arguments: int64 cell-major loops ``[B, C, K + 1]``, no incidence tables."""
    if args[1] is None:
        return args
    hface = None if args[8] is None else args[8].long()
    return (args[0].transpose(1, 2).long().contiguous(), None) + args[2:8] + (hface, None) + args[10:]


def _pick_kernel(compile: bool, x: torch.Tensor, args: tuple, dynamic_widths: bool = False
                 ) -> tuple[object, tuple]:
    """Eager (native scatter backward), or the compiled kernel (incidence backward) where a
    one-off timing on these shapes found it faster; returns the function and its arguments."""
    if not compile:
        return _kernel_energy_and_forces, _without_incidence(args)
    picked = _PICKED.get(id(args))
    if picked is not None and picked[0] is args:
        return picked[1]
    compiled_fn = _compiled_any_width if dynamic_widths and args[1] is not None else _compiled_energy_and_forces
    # the graph of every width is timed once per batch and sheet size: the widths are its
    # dynamic dimensions, and a new timing per width risks another choice, i.e. other bits
    shapes = (x.shape[1], args[2].shape[-1]) if compiled_fn is _compiled_any_width else tuple(
        tuple(a.shape[1:]) for a in args if isinstance(a, torch.Tensor))
    key = (str(x.device), x.dtype, x.shape[0], compiled_fn.__name__, shapes)
    if key not in _DECISIONS:
        compiled_fn(x, *args)  # compiles (or loads the cached code)
        compiled, eager = _best_times([(compiled_fn, args), (_kernel_energy_and_forces, _without_incidence(args))], x)
        _DECISIONS[key] = compiled < eager
    choice = (compiled_fn, args) if _DECISIONS[key] else (_kernel_energy_and_forces, _without_incidence(args))
    if len(_PICKED) > 4096:
        _PICKED.clear()
    _PICKED[id(args)] = (args, choice)
    return choice


#: ``id(args) -> (args, (function, its arguments))``: the choice for the cached argument
#: tuple and its chunks (held, so an id is not reused while its entry lives; emptied when
#: :func:`_kernel_args` builds a new tuple).
_PICKED: dict[int, tuple] = {}


def energy_forces_min_area(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, compile: bool = False,
    chunk_size: int | None = None, dynamic_widths: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`energy_and_forces` plus the smallest cell area ``[B]`` of each tissue."""
    params = params.resolve(tissue)
    x = tissue.x if x is None else x
    dynamic_widths = bool(compile and dynamic_widths)
    args = _kernel_args(tissue, params, with_incidence=compile, dynamic_widths=dynamic_widths)
    B = x.shape[0]
    if chunk_size is None:
        chunk_size = auto_chunk_size(B, tissue.n_cells, args[2].shape[1], x.dtype, x.device, compile)
    narrow = dynamic_widths and args[1] is not None  # the compiled tables, widths dynamic: cut per chunk
    if chunk_size >= B and not narrow:
        fn, a = _pick_kernel(compile, x, args, dynamic_widths)
        return _contiguous_forces(fn(x, *a))
    parts = _chunks(args, B, chunk_size, dynamic_widths, narrow)
    if len(parts) == 1:
        fn, a = _pick_kernel(compile, x, parts[0][1], dynamic_widths)
        return _contiguous_forces(fn(x, *a))
    e, f = x.new_empty(B), torch.empty_like(x)
    min_area = x.new_empty(B)
    for sl, a in parts:  # chunks, for cache locality
        xs = x[sl]
        fn, a = _pick_kernel(compile, xs, a, dynamic_widths)
        e[sl], f[sl], min_area[sl] = fn(xs, *a)
    return e, f, min_area


def _contiguous_forces(out: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``out`` with the forces ``[B, V, 3]`` contiguous (the float32 kernel returns a view)."""
    e, f, min_area = out
    return e, f.contiguous(), min_area


_CHUNKS: dict[str, tuple] = {}


def _chunks(args: tuple, batch: int, chunk_size: int, widths: bool = False, narrow: bool = False
            ) -> list[tuple[slice, tuple]]:
    """The kernel arguments cut into chunks of at most ``chunk_size`` tissues (as even as can
    be, none of one tissue where the batch has more: dynamo would compile a batch of one
    again), cached for the last ``args`` (batch dimension, and with ``widths`` the widths,
    marked dynamic once). ``narrow``: each chunk of the compiled kernel's tables cut to its
    own widest cell (:func:`_narrowed`)."""
    hit = _CHUNKS.get("last")
    if hit is not None and hit[0] is args and hit[1] == (chunk_size, narrow):
        return hit[2]
    n = -(-batch // chunk_size)
    if n > 1 and batch // n < 2:
        n = batch // 2
    bounds = [i * batch // n for i in range(n + 1)]
    sides = any_true(args[2], 2).sum(1).tolist() if narrow else None  # each tissue's widest cell (one sync)
    out = []
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        sl = slice(lo, hi)
        part = tuple(v[sl] if isinstance(v, torch.Tensor) else v for v in args)
        out.append((sl, _mark_dynamic(_narrowed(part, max(sides[lo:hi])) if narrow else part, widths)))
    _CHUNKS["last"] = (args, (chunk_size, narrow), out)
    return out


def _narrowed(args: tuple, width: int | None = None) -> tuple:
    """The compiled kernel's arguments (:func:`_build_kernel_args`, with the incidence tables)
    cut to the widest live cell ``K''`` of their tissues: views of the loops' first ``K'' + 1``
    slots and of the mask, tension weights and cell incidence's first ``K''`` (no copies);
    the vertex incidence as it is, since :func:`~torchvertex.kernels.sum_incident` maps its
    entries past the narrower loops (padding: every real entry, a slot up to a cell's
    closing one, lies below ``(K'' + 1)·C``) to its zero; ``width``: ``K''`` if known. The
    slots cut off are padding (exact zeros), so a tissue's energy and forces are the same
    bits (``tests/test_fast.py``) at less work: a batch's tables are as wide as its widest
    cell, and kept wider after an in-place row update (:func:`_update_rows`)."""
    mask = args[2]  # the positions of _build_kernel_args (and _mark_dynamic): loops 0, wsig 3, finc 9
    width = max(int(any_true(mask, 2).sum(1).amax()) if width is None else width, 1)
    if width >= mask.shape[1]:
        return args
    return (args[0][:, :width + 1], args[1], mask[:, :width], args[3][:, :width]) + args[4:9] + (
        args[9][:, :width],) + args[10:]


def forces(tissue: Tissue, params: Params, x: torch.Tensor | None = None) -> torch.Tensor:
    """Forces ``−∂E/∂x`` ``[B, V, 3]`` for the whole batch from one autograd call."""
    return energy_and_forces(tissue, params, x)[1]
