"""What became of a patch: pinch-off, a ring closed flat, in-plane collapse (docs/physics.md §3).

The *patch* is the set of live cells of type ``patch``; its *ring* (the cable) the live
interior edges between a patch cell and a cell of another type, oriented along the patch
cells' loops. Measured per tissue (:func:`patch_measures`):

* ``ring_length`` ``L`` and ``ring_edges``; the *neck*: centre ``c`` (mean of the ring
  edges' midpoints), unit normal ``n`` (direction of the ring's vector area
  ``½ Σ x_o × x_t`` over its oriented edges, which points to the patch's outer side) and
  radius ``r = L / 2π``;
* the patch vertices' signed distances ``d = (x − c)·n`` from the neck plane: the bud
  height ``H = max d`` on the bud's side and the overhang ``H⁻ = max(−d)`` on the other;
* ``patch_area`` (sum of the live patch cells' areas), ``relative_area`` (that over the
  sum of their ``A0``), ``height`` (largest |z| of a patch vertex above the fixed
  boundary's mean plane, :func:`torchvertex.geometry.max_height`'s reference) and
  ``n_patch``, the live patch cells (a patch cell extruded by a T2 no longer counts).

The rules of :class:`PinchCriterion` (every ``every`` calls of the topology pass):

* the ring is **closed** when ``L ≤ neck_fraction · 2√(π A_patch)`` (``2√(πA)`` is the
  perimeter of a flat disc of the patch's area: by the isoperimetric inequality a flat
  patch never satisfies it) or when at most ``min_ring_edges`` ring edges are left;
* closed **and** a bud — ``H ≥ bud_aspect · r`` and ``H⁻ ≤ one_side · H`` (the patch on one
  side of the neck plane, tall against the neck) — is ``pinched``: the patch would detach;
* closed without a bud (flat, or folded across the neck plane) is ``closed_flat``;
* ``collapsed``: every patch cell was extruded, or the mean patch area fell below
  ``collapse_fraction · A0`` while the patch is flat (every patch vertex within
  ``flat_height`` of the boundary plane). One small cell crushed is a T2, never an outcome.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .errors import ConfigError
from .geometry import geometry, max_height
from .tissue import CLOSED_FLAT, COLLAPSED, PINCHED, RUNNING, Tissue


class NoPatchError(ConfigError):
    """A pinch-off criterion was given for a tissue that has no patch cells."""


def ring_edges(tissue: Tissue, patch_type: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, E]`` bool ring edges and ``[B, E]`` int64 their half-edge on the patch side."""
    faces = tissue.edge_faces.long()
    patch = (tissue.cell_type == patch_type) & tissue.cell_alive
    is_patch = patch.gather(1, faces.clamp_min(0).flatten(1)).view_as(faces) & (faces >= 0)
    ring = (is_patch[..., 0] ^ is_patch[..., 1]) & tissue.interior_edges
    e = torch.arange(tissue.n_edges, device=tissue.device)
    return ring, torch.where(is_patch[..., 0], 2 * e, 2 * e + 1)


def _patch_cells(tissue: Tissue, patch_type: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``[B, P]`` ids of each tissue's cells of type ``patch_type`` (dead ones included; ``P``
    the largest count, padded with a repeat of the first id) and ``[B, P]`` which are real.
    Cell types never change during a run, so the result is cached per ``cell_type`` tensor
    (the count ``P`` is a host sync once per run and batch)."""
    ct = tissue.cell_type
    hit = _PATCH_CACHE.get("last")
    if hit is not None and hit[0] is ct and hit[1] == (ct._version, patch_type):
        return hit[2]
    is_patch = ct == patch_type
    P = max(int(is_patch.sum(1).amax()), 1)
    order = torch.argsort((~is_patch).to(torch.int8), dim=1, stable=True)[:, :P]
    real = is_patch.gather(1, order)
    ids = torch.where(real, order, order[:, :1])
    _PATCH_CACHE["last"] = (ct, (ct._version, patch_type), (ids, real))
    return ids, real


_PATCH_CACHE: dict[str, tuple] = {}


def patch_measures(tissue: Tissue, patch_type: int, A0: float | torch.Tensor) -> dict[str, torch.Tensor]:
    """The patch's and its ring's measures (module docstring), each ``[B]``.

    The geometry is computed on the patch cells only (the same per-cell arithmetic as the
    whole sheet's; the areas go back into a ``[B, C]`` array of zeros, so every sum over
    cells adds the same numbers in the same order)."""
    return measures_of(tissue, patch_type, A0, *_patch_cells(tissue, patch_type))


def measures_of(tissue: Tissue, patch_type: int, A0: float | torch.Tensor, ids: torch.Tensor, real: torch.Tensor
                ) -> dict[str, torch.Tensor]:
    """:func:`patch_measures` given the patch cells ``ids, real [B, P]`` (tensor ops only)."""
    dt = tissue.dtype
    B, P = ids.shape
    sub_loops = tissue.loops.gather(1, ids.unsqueeze(-1).expand(B, P, tissue.max_sides))
    sub_mask = tissue.loop_mask.gather(1, ids.unsqueeze(-1).expand(B, P, tissue.max_sides))
    g = geometry(tissue.x, sub_loops, sub_mask)
    patch = (tissue.cell_type == patch_type) & tissue.cell_alive
    pf = patch.to(dt)
    sub_patch = patch.gather(1, ids) & real
    area_all = torch.zeros_like(pf).scatter_(1, ids, torch.where(real, g.area, 0.0))
    area = (area_all * pf).sum(1)
    A0 = torch.as_tensor(A0, dtype=dt, device=tissue.device).expand_as(pf)
    rel_area = area / (A0 * pf).sum(1).clamp_min(torch.finfo(dt).tiny)
    ring, he = ring_edges(tissue, patch_type)
    rf = ring.to(dt)
    org = tissue.origin.long()
    x = tissue.x
    xo = x.gather(1, org.gather(1, he).unsqueeze(-1).expand(*he.shape, 3))
    xt = x.gather(1, org.gather(1, he ^ 1).unsqueeze(-1).expand(*he.shape, 3))
    seg = torch.linalg.vector_norm(xt - xo, dim=-1)
    length = (seg * rf).sum(1)
    n_ring = rf.sum(1)
    centre = (0.5 * (xo + xt) * rf.unsqueeze(-1)).sum(1) / n_ring.clamp_min(1).unsqueeze(-1)
    varea = 0.5 * (torch.cross(xo - centre.unsqueeze(1), xt - centre.unsqueeze(1), dim=-1) * rf.unsqueeze(-1)).sum(1)
    normal = varea / torch.linalg.vector_norm(varea, dim=-1, keepdim=True).clamp_min(torch.finfo(dt).tiny)
    slot = sub_mask & sub_patch.unsqueeze(-1)
    d = ((g.first.unsqueeze(2) + g.loop_x - centre.view(-1, 1, 1, 3)) * normal.view(-1, 1, 1, 3)).sum(-1)
    ninf = torch.full_like(d, -math.inf)
    up, down = torch.where(slot, d, ninf).flatten(1).amax(1), torch.where(slot, -d, ninf).flatten(1).amax(1)
    bud_up = up >= down
    return {"ring_length": length, "ring_edges": n_ring.long(), "patch_area": area, "relative_area": rel_area,
            "n_patch": patch.sum(1), "neck_radius": length / (2 * math.pi),
            "bud_height": torch.where(bud_up, up, down).clamp_min(0),
            "overhang": torch.where(bud_up, down, up).clamp_min(0),
            "height": max_height(tissue, vertices=tissue.vertices_of(patch))}


@dataclass(frozen=True)
class PinchCriterion:
    """When a patch pinches off, closes flat or collapses (rules in the module docstring).

    Attributes:
        patch: the cell type of the patch.
        neck_fraction: the ring is closed below this fraction of ``2√(π A_patch)``.
        min_ring_edges: ... or when at most this many ring edges are left.
        bud_aspect: a bud's height is at least this many neck radii.
        one_side: a bud's overhang across the neck plane is at most this fraction of its height.
        collapse_fraction: collapsed below this mean patch area over A0 while flat (0: off).
        flat_height: the patch is flat when no patch vertex is higher than this.
        every: test every this many calls of the topology pass.
    """

    patch: str = "patch"
    neck_fraction: float = 0.1
    min_ring_edges: int = 2
    bud_aspect: float = 2.0
    one_side: float = 0.25
    collapse_fraction: float = 0.1
    flat_height: float = 0.05
    every: int = 10

    def __post_init__(self) -> None:
        if not 0 < self.neck_fraction < 1:
            raise ConfigError(f"neck_fraction must lie in (0, 1), got {self.neck_fraction}")
        if self.min_ring_edges < 0:
            raise ConfigError(f"min_ring_edges must be >= 0, got {self.min_ring_edges}")
        if not self.bud_aspect > 0:
            raise ConfigError(f"bud_aspect must be positive, got {self.bud_aspect}")
        if not 0 <= self.one_side <= 1:
            raise ConfigError(f"one_side must lie in [0, 1], got {self.one_side}")
        if not 0 <= self.collapse_fraction < 1:
            raise ConfigError(f"collapse_fraction must lie in [0, 1), got {self.collapse_fraction}")
        if self.flat_height < 0:
            raise ConfigError(f"flat_height must be >= 0, got {self.flat_height}")
        if self.every < 1:
            raise ConfigError(f"every must be >= 1, got {self.every}")

    def validate(self, tissue: Tissue) -> None:
        """Raise :class:`NoPatchError` unless every tissue has a cell of type ``patch``."""
        if self.patch not in tissue.type_names:
            raise NoPatchError(f"pinch criterion needs cells of type {self.patch!r}, but the tissue's types are "
                               f"{tissue.type_names}; build the sheet with a patch (hex_sheet(patch_radius=...)) "
                               "or drop the criterion")
        k = tissue.type_names.index(self.patch)
        has = (tissue.cell_type == k).any(1)
        if not bool(has.all()):
            bad = torch.nonzero(~has).flatten().tolist()
            raise NoPatchError(f"tissues {bad} have no cell of type {self.patch!r} for the pinch criterion; "
                               "give them a patch (e.g. a larger patch_radius) or drop the criterion")

    def measure(self, tissue: Tissue, A0: float | torch.Tensor) -> dict[str, torch.Tensor]:
        """:func:`patch_measures` of the criterion's patch type."""
        return patch_measures(tissue, tissue.type_names.index(self.patch), A0)

    def classify(self, m: dict[str, torch.Tensor]) -> torch.Tensor:
        """``[B]`` status each tissue's measures call for (``RUNNING``: none yet)."""
        disc = 2.0 * torch.sqrt(math.pi * m["patch_area"])
        closed = (m["n_patch"] > 0) & ((m["ring_length"] <= self.neck_fraction * disc)
                                       | (m["ring_edges"] <= self.min_ring_edges))
        bud = (m["bud_height"] >= self.bud_aspect * m["neck_radius"]) & (m["overhang"] <= self.one_side
                                                                          * m["bud_height"])
        crushed = (m["relative_area"] < self.collapse_fraction) & (m["height"] <= self.flat_height)
        gone = m["n_patch"] == 0
        status = torch.where(closed & bud, PINCHED, torch.where(closed, CLOSED_FLAT, RUNNING))
        return torch.where(gone | (~closed & crushed), COLLAPSED, status)

    def apply(self, tissue: Tissue, A0: float | torch.Tensor) -> Tissue:
        """Stop running tissues whose patch pinched, closed flat or collapsed (tensor ops only)."""
        k = tissue.type_names.index(self.patch)
        return tissue.replace(status=self.stopped(tissue, A0, *_patch_cells(tissue, k)))

    def stopped(self, tissue: Tissue, A0: float | torch.Tensor, ids: torch.Tensor, real: torch.Tensor
                ) -> torch.Tensor:
        """``[B]`` the status after :meth:`apply`, given the patch cells ``ids, real [B, P]``
        (``_patch_cells``): tensor ops alone, which ``T1Pass(compile=True)`` compiles."""
        new = self.classify(measures_of(tissue, tissue.type_names.index(self.patch), A0, ids, real))
        return torch.where((tissue.status == RUNNING) & (new != RUNNING), new, tissue.status)


__all__ = ["NoPatchError", "PinchCriterion", "patch_measures", "ring_edges"]
