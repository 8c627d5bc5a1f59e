"""The vertex-model energy (docs/physics.md §1) and its forces by autograd.

``E = Σ_α [a_α (A_α − A0_α)² + b_α L_α²] + Σ_⟨ij⟩ σ_ij l_ij + Σ_⟨αβ⟩ c_αβ (1 − n_α·n_β)``

with, per cell ``α``, its area ``A_α``, preferred area ``A0_α``, perimeter ``L_α`` and unit
normal ``n_α``; per edge ``ij`` its length ``l_ij`` and line tension ``σ_ij``; and the
bending modulus ``c_αβ`` of each pair of cells that share an edge.

Each term is a small pure function returning per-cell (``[B, C]``) or per-edge
(``[B, E]``) energies; the total is their sum and the force is one autograd call on it.
:func:`energy_terms` evaluates the terms on the :func:`~torchvertex.geometry.geometry` of a
tissue; :func:`energy` and :func:`energy_and_forces` evaluate the same sum on the loops of
vertices gathered once per call (:func:`_kernel_with_area`). How that kernel is fed and run
fast — its index tables and their caches, chunks, ``torch.compile`` and the choice between
compiled and eager — is :mod:`torchvertex.engine`'s business, not the physics'.
"""

from __future__ import annotations

import math

import torch

from . import engine
from .engine import has_bending, slot_sum
from .geometry import Geometry, geometry
from .kernels import gather_rows, norm, stored, sum_incident
from .params import Params, Value, loop_tension
from .tissue import Tissue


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
        "bending": bending_energy(g.normal, tissue, params.c) if has_bending(params.c) else None,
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


def _kernel_with_area(x: torch.Tensor, loops: torch.Tensor, vinc: torch.Tensor | None, mask: torch.Tensor,
                      wsig: torch.Tensor, a: Value, b: Value, A0: Value, c: torch.Tensor | None,
                      hface: torch.Tensor | None, finc: torch.Tensor | None,
                      interior: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Total energy ``[B]`` from plain tensors (the function autograd and compile see) and,
    as a by-product for the failure checks, the smallest cell area ``[B]``.

    ``x [B, V, 3]``; ``loops`` closed, ``[B, C, K + 1]``, or ``[B, K + 1, C]`` with
    ``vinc [B, M, V]`` (the engine's tables, :func:`~torchvertex.engine.kernel_args`, whose
    sums vectorise along the vertices); the rest as :func:`_kernel_on_loops`. The index
    tables are int64, or int32 with ``vinc``.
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
    """Total energy ``[B]`` of :func:`_kernel_with_area`."""
    return _kernel_with_area(x, *args)[0]


def _kernel_energy_and_forces(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Energy ``[B]``, forces ``[B, V, 3]`` and smallest area ``[B]`` of :func:`_kernel_with_area`
    by one autograd call (eager: the gathers' native scatter backward)."""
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


def _energy_grad_any_width(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_energy_grad` under its own name: the graphs compiled with dynamic widths are
    cached apart from the per-width ones."""
    return _energy_grad(x, *args)


def _compiled_energy_and_forces(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_energy_grad` compiled by the engine (:func:`~torchvertex.engine.run_compiled`),
    a graph per loop width."""
    return engine.run_compiled(_energy_grad, x, args)


def _compiled_any_width(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_compiled_energy_and_forces` for arguments marked with dynamic widths: one graph
    for every loop width."""
    return engine.run_compiled(_energy_grad_any_width, x, args)


#: The energy in the forms the engine runs (eager autograd, compiled per width, compiled
#: for any width).
_KERNEL = engine.Kernel(eager=_kernel_energy_and_forces, compiled=_compiled_energy_and_forces,
                        any_width=_compiled_any_width)


def energy(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, per_term: bool = False
) -> torch.Tensor | dict[str, torch.Tensor]:
    """Total energy per tissue ``[B]`` (or the per-term breakdown when ``per_term``)."""
    if per_term:
        return energy_terms(tissue, params, x)
    params = params.resolve(tissue)
    return _kernel(tissue.x if x is None else x, *engine.kernel_args(tissue, params))


def energy_and_forces(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, compile: bool = False,
    chunk_size: int | None = None, dynamic_widths: bool = False,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Energy ``[B]`` and forces ``−∂E/∂x`` ``[B, V, 3]`` from one autograd call.

    Args:
        params: :class:`Params`, or a :class:`~torchvertex.Pattern` (resolved at the tissue's state).
        x: positions ``[B, V, 3]`` to evaluate at (default ``tissue.x``).
        compile: allow a ``torch.compile``-d kernel (same result to rounding). With
            ``dynamic_widths`` it is always used (no timing, so the bits do not depend on
            the machine's load); otherwise only where a timing on this device, dtype and
            shape, made once after the first compile (tens of seconds; a few more for each
            new loop width), found it faster than eager
            (:func:`~torchvertex.engine.compile_decisions`).
        chunk_size: evaluate the batch in chunks of this many tissues (one autograd call
            per chunk); ``None`` picks a chunk whose loop arrays fit in cache (CPU) or in a
            memory budget (GPU), see :func:`~torchvertex.engine.auto_chunk_size`.
        dynamic_widths: with ``compile``, one compiled graph for every loop width (CPU):
            no recompiles when T1s change the widest cell, and a tissue's forces the same
            bits in any batch; about as fast as a graph per width at a fixed width.
            :func:`~torchvertex.simulate` sets it when the run has a topology pass.
    The forces are not masked by the constraints (``tissue.free``); the dynamics does that.
    """
    e, f, _ = energy_forces_min_area(tissue, params, x, compile, chunk_size, dynamic_widths)
    return e, f


def energy_forces_min_area(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, compile: bool = False,
    chunk_size: int | None = None, dynamic_widths: bool = False,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`energy_and_forces` plus the smallest cell area ``[B]`` of each tissue."""
    return engine.evaluate(_KERNEL, tissue, params, x, compile, chunk_size, dynamic_widths)


def forces(tissue: Tissue, params: Params, x: torch.Tensor | None = None) -> torch.Tensor:
    """Forces ``−∂E/∂x`` ``[B, V, 3]`` for the whole batch from one autograd call."""
    return energy_and_forces(tissue, params, x)[1]


#: Names of the engine reached through this module before it moved out (tests and
#: benchmarks use them), under their new names.
_RENAMED = {"_kernel_args": "kernel_args", "_run_compiled": "run_compiled"}


def __getattr__(name: str) -> object:
    """The engine's names (``energy._kernel_args``, ``energy._TOPOLOGY_CACHE``, …), reachable
    from this module as they were before :mod:`torchvertex.engine` took them."""
    target = _RENAMED.get(name, name)
    if not name.startswith("__") and hasattr(engine, target):
        return getattr(engine, target)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
