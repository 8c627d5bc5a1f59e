"""Equilibrium size of a uniform sheet, and boundary constraints."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from .errors import ParameterError
from .hexagon import equilibrium_side, hexagon_cell_energy
from .tissue import Tissue


def constrain(tissue: Tissue, vertices: Sequence[int] | torch.Tensor, axes: str = "") -> Tissue:
    """A copy in which ``vertices`` may move only along ``axes`` (e.g. ``"x"``, ``"xy"``, ``""``).

    Applies to every tissue of the batch. ``axes=""`` fixes the vertices completely.
    """
    bad = set(axes) - set("xyz")
    if bad:
        raise ParameterError(f"axes must be made of 'x', 'y', 'z', got {axes!r}")
    idx = torch.as_tensor(vertices, dtype=torch.long, device=tissue.device)
    if idx.numel() and (idx.min() < 0 or idx.max() >= tissue.n_vertices):
        raise ParameterError(f"vertex index out of range 0..{tissue.n_vertices - 1}")
    allowed = torch.tensor(["xyz"[k] in axes for k in range(3)], device=tissue.device)
    free = tissue.free.clone()
    free[:, idx] = allowed
    return tissue.replace(free=free)


def confine_to_plane(tissue: Tissue) -> Tissue:
    """A copy whose vertices cannot move in z (a 2D run of the same tissue)."""
    free = tissue.free.clone()
    free[..., 2] = False
    return tissue.replace(free=free)


__all__ = ["confine_to_plane", "constrain", "equilibrium_side", "hexagon_cell_energy"]
