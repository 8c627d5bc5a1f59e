"""The vertex-model energy (DESIGN.md §1) and its forces by autograd.

``E = Σ_α [a_α (A_α − A0_α)² + b_α L_α²] + Σ_⟨ij⟩ σ_ij l_ij + Σ_⟨αβ⟩ c_αβ (1 − n_α·n_β)``

Each term is a small pure function returning per-cell (``[B, C]``) or per-edge
(``[B, E]``) energies; the total is their sum and the force is one autograd call on it.
"""

from __future__ import annotations

import math

import torch

from .geometry import Geometry, geometry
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
    return _pair_bending(normal, faces, (faces >= 0).all(-1) & tissue.edge_alive, c)


def _pair_bending(normal: torch.Tensor, faces: torch.Tensor, interior: torch.Tensor, c: Value) -> torch.Tensor:
    """``[B, E]`` bending of the cell pairs ``faces [B, E, 2]`` where ``interior [B, E]``."""
    B, E, _ = faces.shape
    n = normal.gather(1, faces.clamp_min(0).reshape(B, 2 * E, 1).expand(B, 2 * E, 3)).view(B, E, 2, 3)
    return c * (1.0 - (n[:, :, 0] * n[:, :, 1]).sum(-1)) * interior


def _has_bending(c: Value) -> bool:
    return isinstance(c, torch.Tensor) or float(c) != 0.0


def energy_terms(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, geom: Geometry | None = None
) -> dict[str, torch.Tensor]:
    """Per-tissue energy of each term, ``{name: [B]}``.

    Names: ``area``, ``perimeter``, ``tension``, ``bending``.
    """
    params = params.resolve(tissue)
    x = tissue.x if x is None else x
    g = geometry(x, tissue.loops, tissue.loop_mask) if geom is None else geom
    alive = tissue.cell_alive
    terms = {
        "area": (area_elasticity_energy(g.area, params.a, params.A0) * alive).sum(-1),
        "perimeter": (perimeter_elasticity_energy(g.perimeter, params.b) * alive).sum(-1),
        "tension": line_tension_energy(g.edge_length, loop_tension(tissue, params.sigma)).sum(-1),
    }
    if _has_bending(params.c):
        terms["bending"] = bending_energy(g.normal, tissue, params.c).sum(-1)
    else:
        terms["bending"] = torch.zeros_like(terms["area"])
    return terms


def _batched(v: Value, batch: int, n: int) -> Value:
    """A per-element parameter as a ``[B, n]`` view (numbers stay numbers)."""
    return v.expand(batch, n) if isinstance(v, torch.Tensor) else v


def _kernel_args(tissue: Tissue, params: Params) -> tuple:
    """The tensors the energy kernel needs, every batched one with the batch first."""
    B, C = tissue.batch_size, tissue.n_cells
    c = params.c if _has_bending(params.c) else None
    faces = interior = None
    if c is not None:
        faces = tissue.edge_faces.long()
        interior = (faces >= 0).all(-1) & tissue.edge_alive
        c = _batched(c, B, tissue.n_edges)
        if not isinstance(c, torch.Tensor):
            c = torch.full((B, tissue.n_edges), float(c), dtype=tissue.dtype, device=tissue.device)
    return (tissue.loops, tissue.loop_mask, loop_tension(tissue, params.sigma).expand(tissue.loops.shape),
            _batched(params.a, B, C), _batched(params.b, B, C), _batched(params.A0, B, C), c, faces, interior)


def _kernel_with_area(x: torch.Tensor, loops: torch.Tensor, mask: torch.Tensor, wsig: torch.Tensor, a: Value,
                      b: Value, A0: Value, c: torch.Tensor | None, faces: torch.Tensor | None,
                      interior: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
    """Total energy ``[B]`` from plain tensors (the function autograd and compile see) and,
    as a by-product for the failure checks, the smallest cell area ``[B]``."""
    g = geometry(x, loops, mask)
    alive = mask[..., 0]  # a dead (extruded) cell has no real loop slot and no energy
    cell = (area_elasticity_energy(g.area, a, A0) + perimeter_elasticity_energy(g.perimeter, b)) * alive
    total = (cell + line_tension_energy(g.edge_length, wsig)).sum(-1)
    if c is not None:
        total = total + _pair_bending(g.normal, faces, interior, c).sum(-1)
    area = torch.where(alive, g.area.detach(), torch.full_like(g.area.detach(), math.inf))
    return total, area.amin(-1)


def _kernel(x: torch.Tensor, *args: object) -> torch.Tensor:
    return _kernel_with_area(x, *args)[0]


def _kernel_energy_and_forces(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    with torch.enable_grad():
        e, min_area = _kernel_with_area(x, *args)
        (grad,) = torch.autograd.grad(e.sum(), x)
    return e.detach(), -grad, min_area


_COMPILED: dict[str, object] = {}


def _compiled_kernel() -> object:
    if "kernel" not in _COMPILED:
        _COMPILED["kernel"] = torch.compile(_kernel_energy_and_forces, dynamic=False)
    return _COMPILED["kernel"]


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
    chunk_size: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Energy ``[B]`` and forces ``−∂E/∂x`` ``[B, V, 3]`` from one autograd call.

    Args:
        params: :class:`Params`, or a :class:`~torchvertex.Pattern` (resolved at the tissue's state).
        x: positions ``[B, V, 3]`` to evaluate at (default ``tissue.x``).
        compile: evaluate with a ``torch.compile``-d kernel (same result to rounding; the
            first call per shape compiles for tens of seconds).
        chunk_size: evaluate the batch in chunks of this many tissues, which keeps the
            intermediates in cache at large batch (one autograd call per chunk).
    The forces are not masked by the constraints (``tissue.free``); the dynamics does that.
    """
    e, f, _ = energy_forces_min_area(tissue, params, x, compile, chunk_size)
    return e, f


def energy_forces_min_area(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, compile: bool = False,
    chunk_size: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`energy_and_forces` plus the smallest cell area ``[B]`` of each tissue."""
    params = params.resolve(tissue)
    x = tissue.x if x is None else x
    args = _kernel_args(tissue, params)
    fn = _compiled_kernel() if compile else _kernel_energy_and_forces
    B = x.shape[0]
    if chunk_size is None or chunk_size >= B:
        return fn(x, *args)
    parts = []
    for lo in range(0, B, chunk_size):  # fixed-size chunks of the batch, for cache locality
        sl = slice(lo, lo + chunk_size)
        parts.append(fn(x[sl], *(a[sl] if isinstance(a, torch.Tensor) else a for a in args)))
    return tuple(torch.cat([p[k] for p in parts]) for k in range(3))


def forces(tissue: Tissue, params: Params, x: torch.Tensor | None = None) -> torch.Tensor:
    """Forces ``−∂E/∂x`` ``[B, V, 3]`` for the whole batch from one autograd call."""
    return energy_and_forces(tissue, params, x)[1]
