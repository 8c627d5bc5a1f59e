"""Geometry as one pure function of positions and topology.

All quantities follow docs/physics.md §1. A cell's vector area is
``A_vec = ½ Σ_k (x_k − x_0) × (x_{k+1} − x_0)`` over its loop (counter-clockwise seen
from the side its normal points to); subtracting ``x_0`` leaves the sum unchanged (the
vector area is origin-independent) and keeps float32 accurate far from the origin. The
area is ``|A_vec|`` and the unit normal ``A_vec / |A_vec|``: exact for planar polygons,
no triangulation about the centroid.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .kernels import cross, norm
from .tissue import Tissue


@dataclass(frozen=True)
class Geometry:
    """Geometric quantities of a batch (shapes with ``B`` tissues, ``C`` cells, ``K`` slots).

    Attributes:
        loop_x: ``[B, C, K, 3]`` loop vertex positions relative to each loop's first vertex.
        first: ``[B, C, 3]`` position of each loop's first vertex.
        edge_vec: ``[B, C, K, 3]`` vector of the loop edge from slot k to slot k + 1.
        edge_length: ``[B, C, K]`` edge lengths (0 in padding).
        vector_area: ``[B, C, 3]``. area: ``[B, C]``. normal: ``[B, C, 3]`` unit normals.
        perimeter: ``[B, C]``.
    """

    loop_x: torch.Tensor
    first: torch.Tensor
    edge_vec: torch.Tensor
    edge_length: torch.Tensor
    vector_area: torch.Tensor
    area: torch.Tensor
    normal: torch.Tensor
    perimeter: torch.Tensor

    def centroids(self, mask: torch.Tensor) -> torch.Tensor:
        """``[B, C, 3]`` vertex-average centre of each cell (``mask`` the loop mask)."""
        m = mask.unsqueeze(-1).to(self.loop_x.dtype)
        return self.first + (self.loop_x * m).sum(2) / m.sum(2).clamp_min(1)


def gather_loops(x: torch.Tensor, loops: torch.Tensor) -> torch.Tensor:
    """Gather vertex positions ``[B, V, 3]`` onto padded loops ``[B, C, K]`` -> ``[B, C, K, 3]``."""
    b, c, k = loops.shape
    idx = loops.long().reshape(b, c * k, 1).expand(b, c * k, 3)
    return x.gather(1, idx).view(b, c, k, 3)


def safe_norm(v: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Euclidean norm over the last axis with a finite (zero) gradient where ``v == 0``."""
    return norm(v, mask)


def geometry(x: torch.Tensor, loops: torch.Tensor, mask: torch.Tensor) -> Geometry:
    """Compute the geometry of every cell of every tissue.

    Args:
        x: ``[B, V, 3]`` positions.
        loops: ``[B, C, K]`` padded vertex loops.
        mask: ``[B, C, K]`` true on real loop slots.
    """
    return loop_geometry(gather_loops(x, loops), mask)


def loop_geometry(xl: torch.Tensor, mask: torch.Tensor) -> Geometry:
    """:func:`geometry` from the loop positions ``xl`` ``[B, C, K, 3]`` themselves (padding
    repeats the first vertex; ``mask`` ``[B, C, K]`` true on the slots whose edge to the next
    slot is real). Positions given per loop slot let a vertex shared by several cells be
    differentiated cell by cell (:func:`torchvertex.topology.junctions.corner_forces`)."""
    first = xl[:, :, 0]
    xr = xl - first.unsqueeze(2)
    xn = torch.roll(xr, -1, dims=2)
    vec_area = 0.5 * cross(xr, xn).sum(2)
    area = safe_norm(vec_area)
    normal = vec_area / area.clamp_min(torch.finfo(xl.dtype).tiny).unsqueeze(-1)
    edge_vec = xn - xr
    length = safe_norm(edge_vec, mask)
    return Geometry(loop_x=xr, first=first, edge_vec=edge_vec, edge_length=length,
                    vector_area=vec_area, area=area, normal=normal, perimeter=length.sum(-1))


def tissue_geometry(tissue: Tissue, x: torch.Tensor | None = None) -> Geometry:
    """Geometry of a tissue (optionally at other positions ``x`` ``[B, V, 3]``)."""
    return geometry(tissue.x if x is None else x, tissue.loops, tissue.loop_mask)


def cell_centroids(tissue: Tissue, x: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, C, 3]`` vertex-average centres of the cells."""
    return tissue_geometry(tissue, x).centroids(tissue.loop_mask)


def edge_midpoints(tissue: Tissue, x: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, E, 3]`` midpoints of the edges."""
    x = tissue.x if x is None else x
    ev = tissue.edge_vertices.long()
    b, e, _ = ev.shape
    p = x.gather(1, ev.reshape(b, 2 * e, 1).expand(b, 2 * e, 3)).view(b, e, 2, 3)
    return p.mean(2)


def edge_lengths(tissue: Tissue, x: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, E]`` edge lengths."""
    x = tissue.x if x is None else x
    ev = tissue.edge_vertices.long()
    b, e, _ = ev.shape
    p = x.gather(1, ev.reshape(b, 2 * e, 1).expand(b, 2 * e, 3)).view(b, e, 2, 3)
    return torch.linalg.vector_norm(p[:, :, 1] - p[:, :, 0], dim=-1)


def max_height(tissue: Tissue, x: torch.Tensor | None = None, vertices: torch.Tensor | None = None) -> torch.Tensor:
    """``[B]`` largest |z| above the mean plane of the fixed boundary vertices, over the live
    vertices, or over the ``[B, V]`` bool ``vertices`` (e.g. ``tissue.vertices_of(cells)``)."""
    x = tissue.x if x is None else x
    fixed = (~tissue.free[..., 2]).to(x.dtype)
    z_ref = (x[..., 2] * fixed).sum(1) / fixed.sum(1).clamp_min(1)
    dz = (x[..., 2] - z_ref.unsqueeze(1)).abs() * (tissue.vertex_alive if vertices is None else vertices)
    return dz.amax(1)
