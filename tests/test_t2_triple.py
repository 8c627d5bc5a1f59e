"""T2 of three crushed triangles round a vertex (issue 33: the phase-diagram row's one failure)."""

from __future__ import annotations

import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.extrusion import crushed_triangles, extrude
from torchvertex.tissue import FAILED, REASON_NAMES
from torchvertex.topology.junctions import valences

torch.set_num_threads(1)


def loop_from(t: tv.Tissue, cell: int, v: int) -> list[int]:
    """The half-edges of ``cell``'s loop (tissue 0), the first one leaving vertex ``v``."""
    he = t.loop_he[0, cell][t.loop_he[0, cell] >= 0].tolist()
    k = [int(t.origin[0, h]) for h in he].index(v)
    return he[k:] + he[:k]


def triple_sheet(batch: int = 1, n: int = 7) -> tuple[tv.Tissue, int, list[int]]:
    """An ``n`` x ``n`` sheet whose three hexagons round its most central 3-fold vertex ``v`` were cut
    to three triangles round ``v`` (each: two T1s on its middle outer edge, which no cell of
    the three gains, then a merge at its first corner): the patch's last three cells in the
    phase-diagram row's failing run, corners of valence 4, 4 and 3 (``v``)."""
    t = tv.hex_sheet(n, n, batch_size=batch, seed=list(range(batch)))
    x = t.x[0]
    far = ((x - x[t.vertex_alive[0]].mean(0)) ** 2).sum(-1)
    for v in torch.argsort(far).tolist():
        cells = [k for k in range(t.n_cells) if v in t.loops[0, k][t.loop_mask[0, k]].tolist()]
        if len(cells) == 3:
            break
    for c in cells:
        for _ in range(2):
            t, _ = topo.transition(t, torch.full((batch,), loop_from(t, c, v)[2] >> 1))
        t, _ = topo.transition(t, torch.full((batch,), loop_from(t, c, v)[1] >> 1), policy="merge")
    assert t.sides[0, cells].tolist() == [3, 3, 3]
    return t, v, cells


def ring_cable(t: tv.Tissue, cells: list[int], sigma: float) -> tv.Params:
    """Tension ``sigma`` on the live edges between ``cells`` and the rest (1 elsewhere)."""
    faces = t.edge_faces[0].long()
    inside = torch.zeros(t.n_cells + 1, dtype=torch.bool)
    inside[cells] = True
    ring = (inside[faces[:, 0]] ^ inside[faces[:, 1]]) & t.edge_alive[0]
    sig = torch.ones(t.batch_size, t.n_edges, dtype=t.dtype)
    sig[:, ring] = sigma
    return tv.Params(sigma=sig)


def test_three_crushed_triangles_round_a_vertex_are_candidates_not_blocked():
    t, v, cells = triple_sheet()
    assert int(valences(t)[0, v]) == 3
    short = torch.zeros(1, t.n_edges, dtype=torch.bool)
    crushed, blocked = crushed_triangles(t, short, 1.0, 0.06)  # all three below 0.06 A0
    assert crushed[0, cells].all() and not bool(blocked.any())
    crushed, blocked = crushed_triangles(t, short, 1.0, 0.047)  # one of them (0.044) alone: blocked
    assert not bool(crushed.any()) and int(blocked.sum()) == 1


def test_the_triple_is_extruded_as_one_with_the_mesh_valid():
    """With a lone crushed triangle in the same pass (cell 10 of a 9 x 9 sheet, three T1s,
    far enough from the triple that the two do not conflict)."""
    t, v, cells = triple_sheet(batch=2, n=9)
    lone = 10
    for e in [h >> 1 for h in t.loop_he[0, lone].tolist()][0::2]:
        t, _ = topo.transition(t, torch.full((2,), e))
    assert int(t.sides[0, lone]) == 3
    before = topo.euler_characteristic(t)
    around = sorted({int(f) for c in cells for h in loop_from(t, c, v) for f in [t.face[0, h ^ 1]]} - set(cells))
    sides = t.sides[0, around]
    crushed = torch.zeros(2, t.n_cells, dtype=torch.bool)
    crushed[:, cells + [lone]] = True
    new, rows, refused = extrude(t, crushed)
    topo.check_topology(new, euler=before)
    assert new.n_t2.tolist() == [4, 4] and refused.tolist() == [0, 0]
    assert not new.cell_alive[:, cells].any() and not bool(new.vertex_alive[:, v].any())
    assert (new.sides[0, around] == sides - 1).all()  # each outer neighbour loses one side
    done = rows[rows[:, -1] > 0]
    assert sorted(done[done[:, 0] == 0, 2].long().tolist()) == sorted(cells + [lone])
    assert ((new.edge_alive ^ t.edge_alive).sum(1) == 6 + 3).all()  # the triple's outer edges and spokes, the lone's 3
    assert ((new.vertex_alive ^ t.vertex_alive).sum(1) == 3 + 2).all()  # v and two corners, the lone's two


def test_a_cable_crushing_three_triangles_round_a_vertex_no_longer_kills_the_run():
    """The row's failure on a tiny sheet: the three triangles shrink together under the cable.
    With no T2 the run stops at ``min_area`` (failed, "cell area collapsed"; so it did with
    T2 before the triple's, 60 T2s blocked by t = 0.05: none can be extruded alone); with T2
    the three go at once and the run goes on."""
    t, v, cells = triple_sheet()
    p = ring_cable(t, cells, 3.0)
    cfg = tv.DynamicsConfig(t_max=0.2, force_tol=1e-6, max_step=0.02, dt_max=0.01)
    dead = tv.simulate(t, p, cfg, topology=topo.T1Pass("intercalate", threshold=0.05))
    assert int(dead.tissue.status[0]) == FAILED and REASON_NAMES[int(dead.tissue.reason[0])] == "cell area collapsed"
    tp = topo.T1Pass("intercalate", threshold=0.05, t2_area=0.05, debug=True)
    res = tv.simulate(t, p, cfg, topology=tp)
    assert res.outcomes == ["max_time"] and int(res.tissue.n_t2[0]) == 3
    t2 = tp.events().query("kind == 't2'")
    assert sorted(t2["cell"].astype(int)) == sorted(cells) and t2["time"].nunique() == 1
    assert tp.refusals.get("t2_blocked", 0) == 0
