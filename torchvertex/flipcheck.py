"""The energy rule for T1s: keep a flip only if it does not raise the energy.

VertAX's rule against flip-flopping junctions: a T1 is carried out only if the energy of
the flipped configuration is not above that of the unflipped one with its edge rescaled to
the same length (the ``"kept"`` resolution of :mod:`torchvertex.topology`: same midpoint,
same new length, across the old pair of cells). A rejected T1 becomes a ``"kept"`` event.

The two configurations differ only in the four cells around the junction and in the
bending pairs that touch them, so each candidate's energy difference is the sum of the
per-cell energies of its four cells and of the bending energies of the edges that touch
them. Candidates of one pass share no cell (the pass's conflict-free selection); a bending
pair between two candidates' cells is counted with the first cell's candidate.
"""

from __future__ import annotations

import torch

from .energy import element_terms
from .params import Params
from .tissue import Tissue


def cell_energies(tissue: Tissue, params: Params) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-cell energy ``[B, C]`` (area, perimeter and the cell's share of the line tension;
    0 for dead cells) and per-edge bending energy ``[B, E]`` of a tissue."""
    terms = element_terms(tissue, params)
    cell = terms["area"] + terms["perimeter"] + terms["tension"]
    bend = terms["bending"]
    if bend is None:
        bend = torch.zeros(tissue.batch_size, tissue.n_edges, dtype=tissue.dtype, device=tissue.device)
    return cell, bend.expand(tissue.batch_size, tissue.n_edges)


def local_energy(tissue: Tissue, params: Params, four: torch.Tensor, active: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` energy of each active candidate's four cells ``four`` ``[B, M, 4]`` and of
    the bending pairs that touch them (0 for inactive candidates)."""
    B, M = active.shape
    cell, bend = cell_energies(tissue, params)
    owner = torch.full((B, tissue.n_cells + 1), M, dtype=torch.long, device=tissue.device)
    slot = torch.arange(M, device=tissue.device).expand(B, M).unsqueeze(-1).expand(B, M, 4)
    target = torch.where(active.unsqueeze(-1) & (four >= 0), four, tissue.n_cells)
    owner.scatter_(1, target.reshape(B, -1), slot.reshape(B, -1))
    owner[:, tissue.n_cells] = M
    per = torch.zeros(B, M + 1, dtype=tissue.dtype, device=tissue.device)
    per.scatter_add_(1, owner[:, :-1], cell)
    faces = tissue.edge_faces.long()
    of = owner.gather(1, torch.where(faces >= 0, faces, tissue.n_cells).flatten(1)).view(B, -1, 2)
    edge_owner = torch.where(of[..., 0] < M, of[..., 0], of[..., 1])
    per.scatter_add_(1, edge_owner, bend)
    return torch.where(active, per[:, :M], 0.0)


def raises_energy(flipped: Tissue, flipped_params: Params, kept: Tissue, kept_params: Params,
                  four: torch.Tensor, candidates: torch.Tensor) -> torch.Tensor:
    """``[B, M]`` candidates whose flipped configuration has a higher local energy than the
    kept one (both tissues after all candidates of the pass; ``four`` ``[B, M, 4]`` the
    cells A, B, C, D of each candidate)."""
    e_flip = local_energy(flipped, flipped_params, four, candidates)
    e_kept = local_energy(kept, kept_params, four, candidates)
    return candidates & (e_flip > e_kept)


__all__ = ["cell_energies", "local_energy", "raises_energy"]
