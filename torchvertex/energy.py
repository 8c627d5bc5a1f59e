"""The vertex-model energy (DESIGN.md §1) and its forces by autograd.

``E = Σ_α [a_α (A_α − A0_α)² + b_α L_α²] + Σ_⟨ij⟩ σ_ij l_ij + Σ_⟨αβ⟩ c_αβ (1 − n_α·n_β)``

Each term is a small pure function returning per-cell (``[B, C]``) or per-edge
(``[B, E]``) energies; the total is their sum and the force is one autograd call on it.
"""

from __future__ import annotations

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
    b, e, _ = faces.shape
    idx = faces.clamp_min(0).reshape(b, 2 * e, 1).expand(b, 2 * e, 3)
    n = normal.gather(1, idx).view(b, e, 2, 3)
    interior = (faces >= 0).all(-1) & tissue.edge_alive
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
    terms = {
        "area": area_elasticity_energy(g.area, params.a, params.A0).sum(-1),
        "perimeter": perimeter_elasticity_energy(g.perimeter, params.b).sum(-1),
        "tension": line_tension_energy(g.edge_length, loop_tension(tissue, params.sigma)).sum(-1),
    }
    if _has_bending(params.c):
        terms["bending"] = bending_energy(g.normal, tissue, params.c).sum(-1)
    else:
        terms["bending"] = torch.zeros_like(terms["area"])
    return terms


def _total(x: torch.Tensor, tissue: Tissue, params: Params) -> torch.Tensor:
    g = geometry(x, tissue.loops, tissue.loop_mask)
    cell = area_elasticity_energy(g.area, params.a, params.A0) + perimeter_elasticity_energy(g.perimeter, params.b)
    cell = cell + line_tension_energy(g.edge_length, loop_tension(tissue, params.sigma))
    total = cell.sum(-1)
    if _has_bending(params.c):
        total = total + bending_energy(g.normal, tissue, params.c).sum(-1)
    return total


def energy(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None, per_term: bool = False
) -> torch.Tensor | dict[str, torch.Tensor]:
    """Total energy per tissue ``[B]`` (or the per-term breakdown when ``per_term``)."""
    if per_term:
        return energy_terms(tissue, params, x)
    return _total(tissue.x if x is None else x, tissue, params.resolve(tissue))


def energy_and_forces(
    tissue: Tissue, params: Params, x: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Energy ``[B]`` and forces ``−∂E/∂x`` ``[B, V, 3]`` from one autograd call.

    ``params`` may also be a :class:`~torchvertex.Pattern` (resolved at the tissue's state).
    The forces are not masked by the constraints (``tissue.free``); the dynamics does that.
    """
    params = params.resolve(tissue)
    x = (tissue.x if x is None else x).detach().requires_grad_(True)
    with torch.enable_grad():
        e = _total(x, tissue, params)
        (grad,) = torch.autograd.grad(e.sum(), x)
    return e.detach(), -grad


def forces(tissue: Tissue, params: Params, x: torch.Tensor | None = None) -> torch.Tensor:
    """Forces ``−∂E/∂x`` ``[B, V, 3]`` for the whole batch from one autograd call."""
    return energy_and_forces(tissue, params, x)[1]
