"""The engine that evaluates the energy of :mod:`torchvertex.energy` fast: the index tables
of its kernel, their caches and in-place upkeep, chunking, ``torch.compile`` and the choice
between compiled and eager.

The physics lives in :mod:`torchvertex.energy`; this module does not know its formula,
only the calling convention of its kernel (:class:`Kernel`): ``fn(x, *args) -> (energy
[B], forces [B, V, 3], smallest cell area [B])``, where ``x [B, V, 3]`` are the vertex
positions and ``args = (loops, vinc, mask, wsig, a, b, A0, c, hface, finc, interior)`` the
plain tensors :func:`kernel_args` lays out from a tissue's topology and its parameters.

**Tables.** The kernel reads each cell's loop of vertices as a dense ``[B, C, K]`` table cut
to the widest live cell ``K`` (rounded up to even, few distinct widths) and *closed* (the
first vertex repeated after the last), with the mask, tension weights and edge of each slot
laid out slots-outside-cells ``[B, K, C]``. The compiled kernel also gets incidence tables
(vertex → loop slots, cell → half-edges, int32) so that its backward is a gather-and-sum
(:func:`~torchvertex.kernels.sum_incident`), not a serial scatter. Building them costs host
syncs and many small ops, so:

* **Caches.** :func:`_fitted_topology` keeps the tables of the last topology seen (one entry
  eager, one compiled), recognised by the identity and version of ``loops, loop_he, face``
  or, on CPU, by comparing them; :func:`kernel_args` keeps the last argument tuple, keyed
  also by the parameters. A step without a topology change rebuilds nothing.
* **Row upkeep.** After a T1 pass changes a few tissues of a batch, :func:`_update_rows`
  rebuilds only those rows in place, at the cached width (trailing empty slots add exact
  zeros, so a wider table changes no bit).

**Chunking.** :func:`evaluate` cuts the batch into chunks whose loop arrays fit the cache
(:data:`CHUNK_BYTES`, :func:`auto_chunk_size`); with dynamic widths each chunk is cut to its
own widest cell (:func:`_narrowed`).

**Compile and kernel choice.** :func:`run_compiled` wraps a kernel once in ``torch.compile``
(:data:`COMPILE_OPTIONS`) with the batch (and, for ``dynamic_widths``, the slot widths)
marked dynamic, so compacted batches, chunks and new widths reuse one graph. A compiled
kernel is used only where a one-off timing of it against eager on the same shapes, the two
taking turns (:func:`_best_times`), found it faster (:func:`_pick_kernel`,
:func:`compile_decisions`); each choice is held per argument tuple (:data:`_PICKED`).

**Same bits.** Every sum over loop slots runs in slot order (:func:`slot_sum`), the vertex
incidence lists a vertex's slots in a fixed walk order, and padding adds exact zeros: a
tissue's energy and forces do not depend on its batch, its chunk or the table width
(``tests/test_fast.py``).
"""

from __future__ import annotations

import math
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch

from .kernels import any_true, live_width
from .kernels import slot_sum as kernel_slot_sum
from .params import Params, Value, half_edge_weights
from .tissue import Tissue, replaced_rows, rows_first, same_tables

#: A kernel's calling convention: ``fn(x, *args) -> (energy [B], forces [B, V, 3], min_area [B])``.
KernelFn = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


@dataclass(frozen=True)
class Kernel:
    """One energy in the forms the engine runs, each ``fn(x, *args) -> (energy [B], forces
    [B, V, 3], smallest cell area [B])`` on the :func:`kernel_args` tuple.

    Attributes:
        eager: autograd through the native gathers; given the arguments without the
            incidence tables (:func:`_without_incidence`).
        compiled: the ``torch.compile``-d kernel (:func:`run_compiled`), a graph per width.
        any_width: the same, for arguments with dynamic widths: one graph for every width.
            Its own function (its ``__name__`` keys :func:`compile_decisions`), so its graphs
            are cached apart from the per-width ones.
    """

    eager: KernelFn
    compiled: KernelFn
    any_width: KernelFn


def evaluate(kernel: Kernel, tissue: Tissue, params: Params, x: torch.Tensor | None = None, compile: bool = False,
             chunk_size: int | None = None, dynamic_widths: bool = False
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Energy ``[B]``, forces ``[B, V, 3]`` (contiguous) and smallest cell area ``[B]`` of
    ``kernel`` on ``tissue`` at positions ``x [B, V, 3]`` (default ``tissue.x``), in chunks of
    ``chunk_size`` tissues (``None``: :func:`auto_chunk_size`); the arguments are those of
    :func:`torchvertex.energy.energy_and_forces`."""
    params = params.resolve(tissue)
    x = tissue.x if x is None else x
    dynamic_widths = bool(compile and dynamic_widths)
    args = kernel_args(tissue, params, with_incidence=compile, dynamic_widths=dynamic_widths)
    B = x.shape[0]
    if chunk_size is None:
        chunk_size = auto_chunk_size(B, tissue.n_cells, args[2].shape[1], x.dtype, x.device, compile)
    narrow = dynamic_widths and args[1] is not None  # the compiled tables, widths dynamic: cut per chunk
    if chunk_size >= B and not narrow:
        fn, a = _pick_kernel(kernel, compile, x, args, dynamic_widths)
        return _contiguous_forces(fn(x, *a))
    parts = _chunks(args, B, chunk_size, dynamic_widths, narrow)
    if len(parts) == 1:
        fn, a = _pick_kernel(kernel, compile, x, parts[0][1], dynamic_widths)
        return _contiguous_forces(fn(x, *a))
    e, f = x.new_empty(B), torch.empty_like(x)
    min_area = x.new_empty(B)
    for sl, a in parts:  # chunks, for cache locality
        xs = x[sl]
        fn, a = _pick_kernel(kernel, compile, xs, a, dynamic_widths)
        e[sl], f[sl], min_area[sl] = fn(xs, *a)
    return e, f, min_area


def _contiguous_forces(out: tuple[torch.Tensor, torch.Tensor, torch.Tensor]
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``out`` with the forces ``[B, V, 3]`` contiguous (the float32 kernel returns a view)."""
    e, f, min_area = out
    return e, f.contiguous(), min_area


_ARGS_CACHE: dict[str, tuple] = {}


def _args_key(tissue: Tissue, params: Params, topology: tuple) -> tuple:
    """What the kernel arguments depend on beyond the cached topology: the topology tensors
    themselves (by identity), the live edges and the parameters (by identity and version)."""
    refs = topology + (tissue.face, tissue.edge_alive, params, *(getattr(params, n) for n in ("a", "b", "A0",
                                                                                            "sigma", "c")))
    return refs, tuple(v._version if isinstance(v, torch.Tensor) else None for v in refs)


def kernel_args(tissue: Tissue, params: Params, with_incidence: bool = False, dynamic_widths: bool = False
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
    """:func:`kernel_args` without the cache."""
    B, C = tissue.batch_size, tissue.n_cells
    loops, mask, vinc, finc, weights, edge = topology
    sigma = params.sigma
    if isinstance(sigma, torch.Tensor):
        sig = sigma.to(tissue.dtype).expand(B, tissue.n_edges)
        wsig = weights * sig.gather(1, edge.flatten(1)).view_as(edge)
    else:
        wsig = weights * sigma
    c = params.c if has_bending(params.c) else None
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


def _batched(v: Value, batch: int, n: int) -> Value:
    """A per-element parameter as a ``[B, n]`` view (numbers stay numbers)."""
    return v.expand(batch, n) if isinstance(v, torch.Tensor) else v


def has_bending(c: Value) -> bool:
    """Whether the bending modulus ``c`` (a number or a tensor) can be non-zero."""
    return isinstance(c, torch.Tensor) or float(c) != 0.0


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


def run_compiled(fn: Callable, x: torch.Tensor, args: tuple) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``fn(x, *args)`` through its ``torch.compile``-d wrapper (made once per function), with
    ``x``'s batch dimension marked dynamic (the arguments were marked once: kernel_args, _chunks)."""
    if fn.__name__ not in _COMPILED:
        _COMPILED[fn.__name__] = torch.compile(fn, dynamic=None, options=COMPILE_OPTIONS)
    x = x.detach()
    torch._dynamo.maybe_mark_dynamic(x, 0)
    return _COMPILED[fn.__name__](x, *args)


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


def _pick_kernel(kernel: Kernel, compile: bool, x: torch.Tensor, args: tuple, dynamic_widths: bool = False
                 ) -> tuple[KernelFn, tuple]:
    """``kernel.eager`` (native scatter backward), or its compiled form (incidence backward):
    the graph of every width (runs with topology changes) always, the others where a
    one-off timing on these shapes found it faster; returns the function and its arguments."""
    if not compile:
        return kernel.eager, _without_incidence(args)
    picked = _PICKED.get(id(args))
    if picked is not None and picked[0] is args and picked[1] is kernel:
        return picked[2]
    compiled_fn = kernel.any_width if dynamic_widths and args[1] is not None else kernel.compiled
    # the graph of every width is timed once per batch and sheet size: the widths are its
    # dynamic dimensions, and a new timing per width risks another choice, i.e. other bits
    shapes = (x.shape[1], args[2].shape[-1]) if compiled_fn is kernel.any_width else tuple(
        tuple(a.shape[1:]) for a in args if isinstance(a, torch.Tensor))
    key = (str(x.device), x.dtype, x.shape[0], compiled_fn.__name__, shapes)
    if key not in _DECISIONS and compiled_fn is kernel.any_width:
        # a run with topology changes (the dynamic-width graph): always compiled, never
        # timed, so that its bits do not depend on the machine's load: a run continued
        # from a checkpoint in another process, or moved to another batch by the work
        # queue, takes the kernel it took before (compiled is 3x eager on the budding step)
        _DECISIONS[key] = True
    if key not in _DECISIONS:
        compiled_fn(x, *args)  # compiles (or loads the cached code)
        compiled, eager = _best_times([(compiled_fn, args), (kernel.eager, _without_incidence(args))], x)
        _DECISIONS[key] = compiled < eager
    choice = (compiled_fn, args) if _DECISIONS[key] else (kernel.eager, _without_incidence(args))
    if len(_PICKED) > 4096:
        _PICKED.clear()
    _PICKED[id(args)] = (args, kernel, choice)
    return choice


#: ``id(args) -> (args, kernel, (function, its arguments))``: the choice for the cached
#: argument tuple and its chunks (held, so an id is not reused while its entry lives; emptied when
#: :func:`kernel_args` builds a new tuple).
_PICKED: dict[int, tuple] = {}

