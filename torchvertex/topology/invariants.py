"""Mesh invariants of a batch of tissues (checked after topology changes in tests and with
``T1Pass(debug=True)``)."""

from __future__ import annotations

import torch

from ..errors import MeshError
from ..halfedge import gather_at
from ..tissue import Tissue, build_loops


class TopologyError(MeshError):
    """The half-edge mesh violates an invariant (raised by :func:`check_topology`)."""


def euler_characteristic(tissue: Tissue) -> torch.Tensor:
    """``[B]`` ``V − E + F`` over live vertices, live edges and live cells (1 for a disc)."""
    return tissue.vertex_alive.sum(1) - tissue.edge_alive.sum(1) + tissue.cell_alive.sum(1)


def topology_problems(tissue: Tissue, euler: torch.Tensor | None = None) -> list[str]:
    """Every violated mesh invariant, as messages naming the tissue and item (empty: valid).

    Checked over live half-edges: ``next`` is a permutation of them; the head of ``h`` is
    the origin of ``next[h]`` (so twins run in opposite directions: one orientation); a
    face's half-edges all lie on its one loop of ≥ 3 sides, which the padded loops match;
    every live edge separates two different cells or a cell and the outside; live edges
    use live vertices; the Euler characteristic equals ``euler`` (``[B]``) when given.
    """
    problems: list[str] = []
    B, H, C = tissue.batch_size, tissue.origin.shape[1], tissue.n_cells
    nxt, org, face = tissue.next.long(), tissue.origin.long(), tissue.face.long()
    live = tissue.edge_alive.repeat_interleave(2, dim=1)
    twin = torch.arange(H, device=tissue.device) ^ 1

    def report(bad: torch.Tensor, what: str) -> None:
        for b, k in torch.nonzero(bad)[:5].tolist():
            problems.append(f"tissue {b}: {what} (index {k})")

    report(live & ~gather_at(live, nxt), "next leads to a dead half-edge")
    hits = torch.zeros(B, H, dtype=torch.long, device=tissue.device).scatter_add_(1, nxt, live.long())
    report(live & (hits != 1), "half-edge is not the next of exactly one half-edge")
    head = org.gather(1, twin.expand(B, H))
    report(live & (gather_at(org, nxt) != head), "origin of next[h] is not the head of h")
    report(live & (gather_at(face, nxt) != face), "next[h] lies in another face")
    report(tissue.edge_alive & (tissue.edge_faces[..., 0] == tissue.edge_faces[..., 1]),
           "edge has the same face on both sides")
    report(live & ~gather_at(tissue.vertex_alive, org), "live half-edge starts at a dead vertex")
    report(live & (org == head), "edge joins a vertex to itself")
    loops, loop_he, overflow = build_loops(tissue.origin, tissue.next, tissue.face_start, tissue.max_sides)
    report(overflow.unsqueeze(1), "a cell loop does not close within max_sides")
    report((loops != tissue.loops).any(-1) | (loop_he != tissue.loop_he).any(-1), "padded loop is out of date")
    sides = (loop_he >= 0).sum(-1)
    alive = tissue.cell_alive
    report(alive & (sides < 3), "cell has fewer than 3 sides")
    report(~alive & (sides > 0), "dead cell has a loop")
    own = gather_at(face, tissue.face_start.long()) == torch.arange(C, device=tissue.device)
    report(alive & ~own, "face_start not in its cell")
    per_face = torch.zeros(B, C + 1, dtype=torch.long, device=tissue.device)
    per_face.scatter_add_(1, torch.where(live & (face >= 0), face, C), torch.ones_like(face))
    report(per_face[:, :C] != sides, "cell has half-edges off its loop")
    if euler is not None:
        chi = euler_characteristic(tissue)
        report((chi != euler.to(chi.device)).unsqueeze(1), f"Euler characteristic changed to {chi.tolist()}")
    return problems


def check_topology(tissue: Tissue, euler: torch.Tensor | None = None) -> None:
    """Raise :class:`TopologyError` listing the violated invariants (see :func:`topology_problems`)."""
    problems = topology_problems(tissue, euler)
    if problems:
        raise TopologyError("invalid mesh after a topology change: " + "; ".join(problems[:10]))
