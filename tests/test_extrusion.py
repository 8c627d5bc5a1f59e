"""T2 extrusion of crushed triangles, loop capacity, and the patch outcomes (issue 11)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.energy import energy_terms
from torchvertex.extrusion import crushed_triangles, extrude
from torchvertex.geometry import tissue_geometry
from torchvertex.outcomes import PinchCriterion, patch_measures
from torchvertex.tissue import CLOSED_FLAT, COLLAPSED, FAILED, PINCHED, REASON_NAMES, RUNNING
from torchvertex.topology.junctions import split_manyfold

torch.set_num_threads(1)
CENTRE = 24  # the central cell of a 7 x 7 sheet


def triangle_sheet(batch: int = 1) -> tv.Tissue:
    """A 7 x 7 sheet whose central hexagon was turned into a triangle by three T1s."""
    t = tv.hex_sheet(7, 7, batch_size=batch, seed=list(range(batch)))
    edges = [h >> 1 for h in t.loop_he[0, CENTRE].tolist()]
    for e in edges[0::2]:
        t, _ = topo.transition(t, torch.full((batch,), e))
    assert int(t.sides[0, CENTRE]) == 3
    return t


def cable_on(t: tv.Tissue, cell: int, sigma: float) -> tv.Params:
    """Tension ``sigma`` on the edges of ``cell`` (1 elsewhere)."""
    sig = torch.ones(t.batch_size, t.n_edges, dtype=t.dtype)
    edges = t.loop_he[0, cell][t.loop_he[0, cell] >= 0].long() >> 1
    sig[:, edges] = sigma
    return tv.Params(sigma=sig)


def cell_terms(t: tv.Tissue, p: tv.Params, cell: int) -> torch.Tensor:
    """``[B]`` the energy that belongs to ``cell`` alone: its area and perimeter terms and
    the full tension of its (interior) edges."""
    g = tissue_geometry(t)
    own = p.a * (g.area[:, cell] - p.A0) ** 2 + p.b * g.perimeter[:, cell] ** 2
    edges = t.loop_he[:, cell].clamp_min(0).long() >> 1
    sig = p.sigma.gather(1, edges) * t.loop_mask[:, cell]
    return own + (sig * g.edge_length[:, cell]).sum(-1)


def test_crushed_triangle_is_extruded_with_valid_mesh_and_continuous_energy():
    t = triangle_sheet()
    p = cable_on(t, CENTRE, 1.0)
    chi = topo.euler_characteristic(t)
    nb = set(t.edge_faces[0, t.loop_he[0, CENTRE, :3].long() >> 1].flatten().tolist()) - {CENTRE}
    sides = t.sides[0].clone()
    tp = topo.T1Pass("intercalate", threshold=0.01, t2_area=0.05, debug=True)
    after = tp(t, p)
    assert int(after.n_t2[0]) == 1 and not bool(after.cell_alive[0, CENTRE])
    topo.check_topology(after, euler=chi)
    assert int(after.vertex_alive[0].sum()) == int(t.vertex_alive[0].sum()) - 2
    assert int(after.edge_alive[0].sum()) == int(t.edge_alive[0].sum()) - 3
    for n in nb:  # each neighbour lost one side
        assert int(after.sides[0, n]) == int(sides[n]) - 1
    ev = tp.events()
    assert list(ev["kind"]) == ["t2"] and int(ev["cell"][0]) == CENTRE
    assert {int(ev[c][0]) for c in ("nb_a", "nb_b", "nb_c")} == nb
    # the energy loses the removed cell's own terms; the rest changes by O(its perimeter) only
    assert energy_terms(after, p)["area"].isfinite().all()
    jumps = []
    cfg = tv.DynamicsConfig(dt_max=1e-4, max_step=1e-3, force_tol=1e-9, min_area=1e-6)
    for _ in range(2):
        after = topo.T1Pass(threshold=0.001, t2_area=0.5)(t, p)
        rest = tv.energy(after, p) - (tv.energy(t, p) - cell_terms(t, p, CENTRE))
        jumps.append((float(rest.abs()[0]), float(tissue_geometry(t).perimeter[0, CENTRE])))
        t = tv.simulate(t, p, dataclasses.replace(cfg, t_max=float(t.t[0]) + 0.016)).tissue.replace(status=t.status)
    (big, per_big), (small, per_small) = jumps
    assert big < 4 * per_big and small < 4 * per_small and per_small < 0.5 * per_big
    assert abs(small / big - per_small / per_big) < 0.2 * per_small / per_big


def test_run_goes_on_past_the_t2_with_valid_invariants():
    t = triangle_sheet()  # its triangle shrinks under the cable: without a T2 the run would die
    p = cable_on(t, CENTRE, 3.0)
    cfg = tv.DynamicsConfig(t_max=3.0, force_tol=1e-6, max_step=2e-3, record_every=1)
    dead = tv.simulate(t, p, cfg, topology=topo.T1Pass("intercalate", threshold=0.02))
    assert dead.outcomes == ["failed"] and REASON_NAMES[int(dead.tissue.reason[0])] == "cell area collapsed"
    tp = topo.T1Pass("intercalate", threshold=0.02, t2_area=0.005, debug=True)
    res = tv.simulate(t, p, cfg, topology=tp)
    assert int(res.tissue.n_t2[0]) == 1 and res.outcomes[0] in ("equilibrated", "max_time")
    assert float(res.tissue.t[0]) > 10 * float(dead.tissue.t[0])
    t2_time = float(tp.events().query("kind == 't2'")["time"].iloc[0])
    assert t2_time > 0.002
    ts = res.timeseries
    before, after = ts[ts["t"] < t2_time], ts[ts["t"] > t2_time + 1e-9]
    assert len(before) > 3 and len(after) > 3
    assert (np.diff(before["energy"]) <= 1e-10).all() and (np.diff(after["energy"]) <= 1e-10).all()


def test_batch_equals_single_runs_with_t2s():
    t = triangle_sheet(batch=3)
    t = t.replace(x=t.x + 0.02 * torch.rand(t.x.shape, generator=torch.Generator().manual_seed(1),
                                             dtype=t.dtype) * t.free)
    sigmas = [2.0, 4.0, 8.0]
    sig = torch.cat([cable_on(t.select([b]), CENTRE, s).sigma for b, s in enumerate(sigmas)])
    cfg = tv.DynamicsConfig(t_max=3.0, force_tol=1e-6)

    def run(tissue: tv.Tissue, sigma: torch.Tensor) -> tuple[tv.Tissue, object]:
        tp = topo.T1Pass("stochastic", threshold=0.05, t2_area=0.05)
        return tv.simulate(tissue, tv.Params(sigma=sigma), cfg, topology=tp).tissue, tp.events()

    batch, ev = run(t, sig)
    assert int(batch.n_t2.sum()) >= 2
    for b in range(3):
        single, ev_b = run(t.select([b]), sig[b:b + 1])
        assert torch.equal(single.x, batch.x[b:b + 1]) and torch.equal(single.n_t2, batch.n_t2[b:b + 1])
        assert torch.equal(single.face_start, batch.face_start[b:b + 1])
        mine = ev[ev["tissue"] == b].drop(columns="tissue").reset_index(drop=True)
        assert mine.equals(ev_b.drop(columns="tissue").reset_index(drop=True))


def test_random_t1_merge_t2_sequences_keep_every_invariant():
    """≥ 10⁴ random T1s, merges, splits and T2s on small sheets, invariants checked after each round."""
    gen = torch.Generator().manual_seed(0)
    B = 64
    t = tv.hex_sheet(6, 6, batch_size=B, seed=list(range(B)))
    chi = topo.euler_characteristic(t)
    counts = {"t1": 0, "merge": 0, "t2": 0}
    for r in range(200):
        eligible = topo.eligible_edges(t) & (t.status == RUNNING).unsqueeze(1)
        score = torch.rand(eligible.shape, generator=gen, dtype=torch.float64).masked_fill(~eligible, -1)
        edges = torch.where(score.topk(6, dim=1).values > 0, score.topk(6, dim=1).indices, -1)
        policy = "merge" if r % 10 == 9 else "intercalate"
        t, log = topo.transition(t, edges, policy=policy)
        counts[policy if policy == "merge" else "t1"] += int((log["kind"] != "kept").sum())
        # many-fold vertices split again (by force, else a T1 could never reach their edges)
        t, _, _ = split_manyfold(t, tv.Params(), None, torch.ones(B, dtype=torch.bool), threshold=0.05, factor=2.0,
                                 min_threshold=0.0, new_length_factor=1.0, force=t.vertex_alive)
        tri = (t.sides == 3) & (torch.rand(t.sides.shape, generator=gen) < 0.5)
        t, rows, _ = extrude(t, tri, max_events=4)
        counts["t2"] += int(rows[:, -1].sum())
        topo.check_topology(t, euler=chi)
        t = t.replace(status=torch.where(t.status == FAILED, RUNNING, t.status))
    assert sum(counts.values()) >= 10_000 and min(counts.values()) > 100, counts


def test_t1_beyond_max_sides_stops_the_tissue_with_loop_overflow():
    t = tv.hex_sheet(6, 6, max_sides=6)
    e = int(torch.nonzero(topo.eligible_edges(t)[0]).flatten()[len(t.polygons(0)) // 2])
    i, j = t.edge_vertices[0, e].long().tolist()
    x = t.x.clone()
    mid = 0.5 * (x[0, i] + x[0, j])
    x[0, i], x[0, j] = mid + 0.001, mid - 0.001
    tp = topo.T1Pass("intercalate", threshold=0.05)
    after = tp(t.replace(x=x), tv.Params())
    assert int(after.status[0]) == FAILED and REASON_NAMES[int(after.reason[0])] == "loop overflow"
    assert tp.refusals["t1_capacity"] == 1 and int(after.n_t1[0]) == 0


def test_blocked_triangle_waits_for_its_triangular_neighbour():
    t = triangle_sheet()
    p = cable_on(t, CENTRE, 1.0)
    short = tv.edge_lengths(t) < 0.01
    crushed, blocked = crushed_triangles(t, short, p.A0, 0.05)
    assert bool(crushed[0, CENTRE]) and not bool(blocked.any())
    nb = int(t.edge_faces[0, int(t.loop_he[0, CENTRE, 0]) >> 1].max())
    sides = t.sides.clone()
    sides[0, nb] = 3  # pretend the neighbour is a triangle too
    fake = t.replace(loop_he=torch.where(torch.arange(t.max_sides) >= 3, -1, t.loop_he)
                     .where((torch.arange(t.n_cells) == nb).view(1, -1, 1), t.loop_he))
    crushed, blocked = crushed_triangles(fake, short, p.A0, 0.05)
    assert not bool(crushed[0, CENTRE]) and bool(blocked[0, CENTRE])


# ---------------------------------------------------------------- outcomes
def patch_sheet() -> tuple[tv.Tissue, torch.Tensor, torch.Tensor]:
    """An 11 x 11 sheet with a 14-cell patch, its patch-only and its ring vertices."""
    t = tv.hex_sheet(11, 11, patch_radius=2.1)
    patch = (t.cell_type[0] == 1)
    in_patch = torch.zeros(t.n_vertices, dtype=torch.bool)
    in_out = torch.zeros(t.n_vertices, dtype=torch.bool)
    in_patch[t.loops[0][patch].flatten().long()] = True
    in_out[t.loops[0][~patch].flatten().long()] = True
    return t, in_patch & ~in_out, in_patch & in_out


def classify(t: tv.Tissue) -> int:
    crit = PinchCriterion()
    return int(crit.classify(crit.measure(t, tv.params.REFERENCE_A0))[0])


def test_flat_sheet_has_no_outcome_yet():
    t, _, _ = patch_sheet()
    assert classify(t) == RUNNING


def test_closed_ring_around_a_bud_is_pinched():
    t, inner, ring = patch_sheet()
    x = t.x.clone()
    x[0, ring, :2] *= 0.03  # the neck closes to a point
    x[0, inner, 2] = 4.0  # the patch stands tall on one side of it
    assert classify(t.replace(x=x)) == PINCHED


def test_closed_ring_around_a_folded_or_flat_patch_is_not_a_pinch():
    t, inner, ring = patch_sheet()
    x = t.x.clone()
    x[0, ring, :2] *= 0.03
    x[0, inner, 2] = torch.where(x[0, inner, 0] > 0, 3.0, -3.0).to(x.dtype)  # on both sides of the neck plane
    assert classify(t.replace(x=x)) == CLOSED_FLAT
    x[0, inner, 2] = 0.1  # a low dome: lower than two neck radii
    assert classify(t.replace(x=x)) == CLOSED_FLAT


def test_patch_crushed_in_the_plane_or_extruded_is_collapsed():
    t, inner, ring = patch_sheet()
    x = t.x.clone()
    x[0, inner | ring, :2] *= 0.2  # every patch cell at 4 % of its area, flat
    assert classify(t.replace(x=x)) == COLLAPSED
    fs = torch.where(t.cell_type == 1, -1, t.face_start)  # every patch cell extruded
    assert classify(t.replace(face_start=fs)) == COLLAPSED


def test_patch_height_counts_the_ring_vertices():
    from torchvertex.settings import SheetConfig
    from torchvertex.studies import budding

    sheet = SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.0, max_sides=16)  # the main job's sheet
    t = budding.build(budding.Config(T=(4.0,), n_seeds=1, compare_2d=False, tissue=sheet))[0]
    patch = t.cell_type[0] == 1
    inner = torch.zeros(t.n_vertices, dtype=torch.bool)
    ring = torch.zeros(t.n_vertices, dtype=torch.bool)
    inner[t.loops[0][patch].flatten().long()] = True
    ring[t.loops[0][~patch].flatten().long()] = True
    inner, ring = inner & ~ring, inner & ring
    ids = torch.nonzero(ring).flatten()
    batch = t.select(torch.zeros(len(ids), dtype=torch.long))
    x = batch.x.clone()
    x[:, inner | ring, 2] = 0.0
    x[torch.arange(len(ids)), ids, 2] = 0.2  # a flat patch but for one ring vertex, lifted above flat_height
    m = patch_measures(batch.replace(x=x), 1, tv.params.REFERENCE_A0)
    assert torch.allclose(m["height"], torch.full_like(m["height"], 0.2), atol=1e-12, rtol=0)


def test_dead_cells_are_left_out_of_exports_and_renders(tmp_path):
    from matplotlib.figure import Figure

    from torchvertex.export import cell_quantities, tissue_mesh
    from torchvertex.render import plot_tissue_3d, plot_top_view

    t = triangle_sheet()
    p = cable_on(t, CENTRE, 1.0)
    after = topo.T1Pass("intercalate", threshold=0.01, t2_area=0.05)(t, p)
    mesh = tissue_mesh(after, 0, p)
    assert sum(len(block.data) for block in mesh.cells) == int(after.cell_alive.sum()) == after.n_cells - 1
    assert CENTRE not in np.concatenate(mesh.cell_data["cell_id"])
    q = cell_quantities(after, p)
    assert float(q["energy"][0].sum()) == pytest.approx(float(tv.energy(after, p)[0]), rel=1e-12)
    fig = Figure()
    plot_tissue_3d(after, 0, p, ax=fig.add_subplot(1, 2, 1, projection="3d"), colorbar=False)
    plot_top_view(after, 0, p, ax=fig.add_subplot(1, 2, 2))
    fig.savefig(tmp_path / "after.png")


def test_the_pinch_config_group_describes_the_criterion_with_its_defaults():
    """``PinchConfig`` (the app's settings) and ``PinchCriterion`` (the rules) name the same
    fields with the same defaults, so the config builds exactly the criterion it describes."""
    import dataclasses

    from torchvertex.settings import PinchConfig, TopologyConfig

    config = {f.name: f.default for f in dataclasses.fields(PinchConfig) if f.name != "enabled"}
    rules = {f.name: f.default for f in dataclasses.fields(PinchCriterion) if f.name != "patch"}
    assert config == rules
    built = TopologyConfig(pinch=PinchConfig(one_side=0.5)).build(patch="patch").pinch
    assert built == PinchCriterion(one_side=0.5)


# ------------------------------------------------------------ the free edge
def free_edge_sheet() -> tv.Tissue:
    """A 7 x 7 flat sheet with a free boundary (2D-confined)."""
    t = tv.hex_sheet(7, 7, max_sides=16)
    free = torch.ones_like(t.free)
    free[..., 2] = False
    return t.replace(free=free)


def neighbours(t: tv.Tissue, cell: int) -> list[int]:
    """The cells across ``cell``'s edges in loop order (-1: the outside)."""
    hs = t.loop_he[0, cell][t.loop_mask[0, cell]].long()
    return t.face[0, hs ^ 1].tolist()


def boundary_triangle(shrink: float) -> tuple[tv.Tissue, int]:
    """Cell 21 of the 7 x 7 sheet (one edge on the free edge) made a triangle by three T1s
    (two of them boundary T1s), its corners then pulled to ``shrink`` of their distance
    from its centroid."""
    t, cell = free_edge_sheet(), 21
    edges = [h >> 1 for h in t.loop_he[0, cell][t.loop_mask[0, cell]].tolist()]
    k = [i for i, n in enumerate(neighbours(t, cell)) if n < 0][0]
    for e in (edges[k:] + edges[:k])[1::2]:
        t, _ = topo.transition(t, [e], free_boundary=True)
    assert int(t.sides[0, cell]) == 3 and neighbours(t, cell).count(-1) == 1
    v = t.loops[0, cell, :3].long()
    x = t.x.clone()
    c = x[0, v].mean(0)
    x[0, v] = c + shrink * (x[0, v] - c)
    return t.replace(x=x), cell


def test_a_short_edge_at_the_free_edge_makes_a_boundary_t1_only_when_allowed():
    t = free_edge_sheet()
    chi = topo.euler_characteristic(t)
    face, ev = t.edge_faces[0], t.edge_vertices[0].long()
    inner = (face >= 0).all(-1)
    one_end = inner & (t.boundary_vertex[0][ev].sum(-1) == 1)  # an interior edge reaching the free edge
    valence = torch.zeros(t.n_vertices, dtype=torch.long).scatter_add_(0, t.origin[0].long(),
                                                                       torch.ones_like(t.origin[0].long()))
    on_edge = ~inner & (valence[ev] == 3).all(-1)  # a boundary edge between two three-fold vertices
    assert int(one_end.sum()) > 10 and int(on_edge.sum()) > 0
    for e in [*one_end.nonzero().flatten().tolist(), *on_edge.nonzero().flatten().tolist()]:
        kept, _ = topo.transition(t, [e])
        assert int(kept.n_t1[0]) == 0 and torch.equal(kept.next, t.next)
        new, log = topo.transition(t, [e], free_boundary=True)
        topo.check_topology(new, euler=chi)
        assert int(new.n_t1[0]) == 1, e
        lost = {int(log[c][0]) for c in ("lost_a", "lost_b")}
        gained = {int(log[c][0]) for c in ("gained_a", "gained_b")}
        assert -1 in lost | gained and set(new.edge_faces[0, e].tolist()) == gained  # the outside takes part
        for c in lost - {-1}:
            assert int(new.sides[0, c]) == int(t.sides[0, c]) - 1
        for c in gained - {-1}:
            assert int(new.sides[0, c]) == int(t.sides[0, c]) + 1
        ends = new.x[0, new.edge_vertices[0, e].long()]
        old = float((t.x[0, ev[e, 0]] - t.x[0, ev[e, 1]]).norm())
        assert abs(float((ends[0] - ends[1]).norm()) - 2.2 * old) < 1e-12
    with pytest.raises(tv.errors.ConfigError, match="free_boundary"):
        topo.T1Pass(free_boundary=True, compile=True)


def test_a_crushed_triangle_on_the_free_edge_is_extruded_only_when_allowed():
    t, cell = boundary_triangle(0.1)
    chi = topo.euler_characteristic(t)
    nb = neighbours(t, cell)
    short = torch.zeros(1, t.n_edges, dtype=torch.bool)
    A0 = float(tissue_geometry(free_edge_sheet()).area[0, cell])
    crushed, blocked = crushed_triangles(t, short, A0, 0.05)
    assert not bool(crushed[0, cell]) and bool(blocked[0, cell])  # the outside blocks it by default
    crushed, blocked = crushed_triangles(t, short, A0, 0.05, free_boundary=True)
    assert bool(crushed[0, cell]) and not bool(blocked[0, cell])
    assert int(crushed.sum()) == 1
    _, rows, refused = extrude(t, crushed, free_boundary=False)  # and extrude refuses it alone
    assert int(rows[:, -1].sum()) == 0 and int(refused[0]) == 1
    after, rows, refused = extrude(t, crushed, free_boundary=True)
    topo.check_topology(after, euler=chi)
    assert int(after.n_t2[0]) == 1 and not bool(after.cell_alive[0, cell]) and int(refused[0]) == 0
    for n in nb:
        if n >= 0:
            assert int(after.sides[0, n]) == int(t.sides[0, n]) - 1
    v0 = int(rows[rows[:, -1] > 0][0, 7])
    assert bool(after.boundary_vertex[0, v0])  # the merged vertex stays on the free edge
    assert int(after.vertex_alive[0].sum()) == int(t.vertex_alive[0].sum()) - 2
    # the pass does the same; a triangle not yet crushed is left alone
    p = tv.Params(A0=A0)
    tp = topo.T1Pass("intercalate", threshold=0.001, t2_area=0.05, free_boundary=True, debug=True)
    assert int(tp(t, p).n_t2[0]) == 1
    assert int(topo.T1Pass("intercalate", threshold=0.001, t2_area=0.05)(t, p).n_t2[0]) == 0
    roomy, _ = boundary_triangle(1.0)
    own = tv.Params(A0=float(tissue_geometry(roomy).area[0, cell]))  # at its preferred area
    assert int(tp(roomy, own).n_t2[0]) == 0


def test_interior_triangles_are_extruded_with_the_free_edge_allowed():
    t = triangle_sheet()
    tp = topo.T1Pass("intercalate", threshold=0.01, t2_area=0.05, free_boundary=True, debug=True)
    after = tp(t, cable_on(t, CENTRE, 1.0))
    assert int(after.n_t2[0]) == 1 and not bool(after.cell_alive[0, CENTRE])
