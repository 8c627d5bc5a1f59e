"""Cell division as a batched topology change (issue 34, first slice: the operation)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.extrusion import extrude
from torchvertex.geometry import tissue_geometry
from torchvertex.tissue import FAILED, REASON_CAPACITY, REASON_NAMES, RUNNING
from torchvertex.topology.division import (
    DEFERRED,
    DIVIDED,
    LOOP_FULL,
    NO_CAPACITY,
    NO_CUT,
    NOT_ASKED,
    ROW_COLUMNS,
    cut_directions,
    divide,
    division_capacity,
    shape_axes,
)
from torchvertex.topology.invariants import check_topology, euler_characteristic

torch.set_num_threads(1)
CENTRE = 24  # the central cell of a 7 x 7 sheet


def one_cell(vertices: list[tuple[float, float]]) -> tv.Tissue:
    """A tissue of one polygon (its boundary fixed), with room for one division."""
    return tv.Tissue.from_polygons(np.asarray(vertices, dtype=float), [list(range(len(vertices)))]).with_capacity(1)


def mask_of(t: tv.Tissue, cells: dict[int, list[int]]) -> torch.Tensor:
    m = torch.zeros(t.batch_size, t.n_cells, dtype=torch.bool)
    for b, cs in cells.items():
        m[b, cs] = True
    return m


def same_state(a: tv.Tissue, b: tv.Tissue) -> bool:
    """Every tensor field equal bit for bit (floats compared as integers)."""
    for name, v in vars(a).items():
        w = getattr(b, name)
        if isinstance(v, torch.Tensor):
            if v.is_floating_point():
                v, w = v.view(torch.int64), w.view(torch.int64)
            if not torch.equal(v, w):
                return False
    return True


def test_with_capacity_adds_dead_slots_that_carry_no_energy():
    t = tv.hex_sheet(4, 4, z_noise=0.05, batch_size=2, seed=[1, 2])
    s = t.with_capacity(5)
    assert (s.n_cells, s.n_vertices, s.n_edges) == (t.n_cells + 5, t.n_vertices + 10, t.n_edges + 15)
    check_topology(s, euler_characteristic(t))
    assert division_capacity(s).tolist() == [5, 5] and division_capacity(t).tolist() == [0, 0]
    e0, f0 = tv.energy_and_forces(t, tv.Params(c=0.5))
    e1, f1 = tv.energy_and_forces(s, tv.Params(c=0.5))
    assert torch.equal(e0, e1) and torch.equal(f0, f1[:, :t.n_vertices]) and not f1[:, t.n_vertices:].any()
    assert t.with_capacity(0) is t
    with pytest.raises(tv.MeshError, match="divisions"):
        t.with_capacity(-1)


def test_square_and_hexagon_cut_along_a_fixed_axis():
    square = one_cell([(0, 0), (2, 0), (2, 2), (0, 2)])
    new, ev = divide(square, mask_of(square, {0: [0]}), direction=[1.0, 0.0, 0.0])
    check_topology(new, euler_characteristic(square))
    assert ev.outcome[0, 0] == DIVIDED and ev.daughter[0, 0] == 1
    p, q = ev.vertices[0, 0].tolist()
    assert sorted(new.x[0, [p, q], 0].tolist()) == [0.0, 2.0] and new.x[0, [p, q], 1].tolist() == [1.0, 1.0]
    area = tissue_geometry(new).area[0]
    assert area.tolist() == [2.0, 2.0] and new.sides[0].tolist() == [4, 4]
    assert not new.free[0, [p, q]].any()  # on the fixed boundary, the new vertices stay fixed
    torch.testing.assert_close(ev.direction[0, 0], torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64))

    sheet = tv.hex_sheet(3, 3).with_capacity(1)  # flat-top hexagons: a vertical cut crosses top and bottom
    before = sheet.sides[0].clone()
    g0 = tissue_geometry(sheet)
    new, ev = divide(sheet, mask_of(sheet, {0: [4]}), direction=[0.0, 1.0, 0.0])
    check_topology(new, euler_characteristic(sheet))
    d = int(ev.daughter[0, 4])
    g = tissue_geometry(new)
    assert new.sides[0, 4] == 5 and new.sides[0, d] == 5
    torch.testing.assert_close(g.area[0, 4], g0.area[0, 4] / 2)
    torch.testing.assert_close(g.area[0, d], g0.area[0, 4] / 2)
    centre = tv.cell_centroids(sheet)[0, 4]
    torch.testing.assert_close(new.x[0, ev.vertices[0, 4], 0], centre[0].expand(2))
    gained = (new.sides[0, :d] - before[:d]).tolist()  # the two neighbours across the cut gain a side
    assert gained[4] == -1 and sorted(gained) == [-1] + [0] * 6 + [1, 1]
    assert new.free[0, ev.vertices[0, 4]].all()  # interior edges: the new vertices move


def test_hertwig_cuts_an_elongated_cell_across_its_long_axis():
    angles = np.deg2rad(np.arange(6) * 60.0 + 10.0)
    cell = one_cell([(3 * math.cos(a), math.sin(a)) for a in angles])  # long along x
    long, short = shape_axes(cell)
    assert abs(float(long[0, 0, 0])) > 0.999 and abs(float(short[0, 0, 1])) > 0.999
    for rule, axis in (("long", 0), ("short", 1)):
        new, ev = divide(cell, mask_of(cell, {0: [0]}), direction=rule)
        assert ev.divided[0, 0]
        xs = new.x[0, ev.vertices[0, 0], axis]
        # the cut crosses the axis at the centroid: both new vertices lie near it along that axis
        assert xs.abs().max() < 0.35 * (3.0 if axis == 0 else 1.0)
        g = tissue_geometry(new)
        torch.testing.assert_close(g.area[0, 0] + g.area[0, 1], tissue_geometry(cell).area[0, 0])
    # on a stretched sheet Hertwig's rule cuts every interior cell across the stretch (x)
    # sheets stretched 1.6-fold along angles φ: Hertwig's cut is perpendicular to φ, the short rule's along it
    phi = torch.tensor([0.0, 0.4, 1.1, 2.0, 2.9], dtype=torch.float64)
    sheet = tv.hex_sheet(6, 6, batch_size=len(phi))
    e = torch.stack([torch.cos(phi), torch.sin(phi), torch.zeros_like(phi)], -1).unsqueeze(1)  # [B, 1, 3]
    x = sheet.x + 0.6 * (sheet.x * e).sum(-1, keepdim=True) * e
    sheet = sheet.replace(x=x).with_capacity(40)
    for rule, along in (("long", False), ("short", True)):
        new, ev = divide(sheet, sheet.cell_alive.clone(), rule)
        cosine = (ev.direction * e).sum(-1).abs()[ev.divided]
        assert ev.divided.sum() > 8 * len(phi) and ((cosine > 0.99) if along else (cosine < 0.01)).all()
        check_topology(new, euler_characteristic(sheet))


def test_random_directions_are_reproducible_and_independent_of_the_batch():
    seeds = [5, 7, 9]
    t = tv.hex_sheet(6, 6, z_noise=0.05, batch_size=3, seed=seeds).with_capacity(12)
    masks = mask_of(t, {0: [3, 14, 22, 30], 1: [7, 8, 20, 27, 33], 2: [0, 35]})
    a, ea = divide(t, masks, "random")
    b, eb = divide(t, masks, "random")
    assert same_state(a, b) and torch.equal(ea.direction, eb.direction)
    for k, s in enumerate(seeds):
        alone = tv.hex_sheet(6, 6, z_noise=0.05, seed=s).with_capacity(12)
        single, es = divide(alone, masks[k:k + 1], "random")
        assert same_state(single, a.select([k])) and torch.equal(es.direction, ea.direction[k:k + 1])
    other = tv.hex_sheet(6, 6, z_noise=0.05, batch_size=3, seed=[6, 7, 9]).with_capacity(12)
    assert not torch.equal(cut_directions(other, "random")[0], cut_directions(t, "random")[0])
    assert (a.rng_counter == t.rng_counter + 1).all()


def test_random_rule_is_uniform_in_the_cell_plane():
    t = tv.hex_sheet(10, 10, batch_size=20, seed=list(range(20)))
    d = cut_directions(t, "random")
    angle = torch.atan2(d[..., 1], d[..., 0]).remainder(math.pi).flatten()  # a cut line's angle in [0, π)
    counts = torch.histc(angle, bins=8, min=0, max=math.pi)
    expected = angle.numel() / 8
    assert ((counts - expected) ** 2 / expected).sum() < 30  # chi² with 7 dof: p < 1e-4 above 30
    assert d[..., 2].abs().max() < 1e-12


def test_hundreds_of_random_divisions_t1s_and_merges_keep_every_invariant():
    B = 8
    t = tv.hex_sheet(5, 5, z_noise=0.05, batch_size=B, seed=list(range(B)), max_sides=12).with_capacity(160)
    chi = euler_characteristic(t)
    gen = torch.Generator().manual_seed(3)
    rates = torch.linspace(0.05, 0.4, B).unsqueeze(1)
    total, again, reused, n_v = 0, 0, 0, t.n_vertices - 2 * 160
    born = torch.zeros(B, t.n_cells, dtype=torch.bool)
    rules = ["random", "long", "short", [1.0, 0.3, 0.0]]
    for k in range(16):
        want = (torch.rand(B, t.n_cells, generator=gen) < rates) & t.cell_alive
        area0 = tissue_geometry(t).vector_area
        t_new, ev = divide(t, want, rules[k % len(rules)])
        check_topology(t_new, chi)
        assert ((ev.outcome == NOT_ASKED) == ~want).all() and not (ev.divided & ~want).any()
        va = tissue_geometry(t_new).vector_area
        m = ev.divided
        d = ev.daughter.clamp_min(0).unsqueeze(-1).expand_as(va)
        summed = va + va.gather(1, d)
        torch.testing.assert_close(summed[m], area0[m], rtol=1e-12, atol=1e-12)
        again += int((m & born).sum())
        born = born | ev.divided | torch.zeros_like(born).scatter(1, ev.daughter.clamp_min(0), ev.divided)
        total += int(m.sum())
        t = t_new
        reused += int((ev.vertices[m] < n_v).sum())
        edges = torch.randint(0, t.n_edges, (B, 3), generator=gen)
        policy = "merge" if k % 3 == 2 else "intercalate"  # merges leave dead slots for divisions to take
        t, _ = tv.transition(t, torch.where(t.edge_alive.gather(1, edges), edges, -1), policy=policy)
        check_topology(t, chi)
    assert total >= 300 and again >= 50 and reused > 0
    # the fast-dividing sheets ran out of spare slots and stopped, as documented; the others go on
    stopped = t.status == FAILED
    assert ((t.status == RUNNING) | (stopped & (t.reason == REASON_CAPACITY))).all()
    assert stopped.any() and not stopped[:2].any() and (t.cell_alive.sum(1) > 25).all()
    e, f = tv.energy_and_forces(t, tv.Params(c=0.2))
    assert torch.isfinite(e).all() and torch.isfinite(f).all()


def test_planar_and_curved_daughters_sum_to_the_mother():
    for z in (0.0, 0.2):
        t = tv.hex_sheet(5, 5, z_noise=z, batch_size=2, seed=[0, 1]).with_capacity(25)
        g0 = tissue_geometry(t)
        new, ev = divide(t, t.cell_alive.clone(), "random")
        g = tissue_geometry(new)
        m, d = ev.divided, ev.daughter.clamp_min(0)
        va = g.vector_area + g.vector_area.gather(1, d.unsqueeze(-1).expand_as(g.vector_area))
        torch.testing.assert_close(va[m], g0.vector_area[m], rtol=1e-13, atol=1e-13)  # exact for any cell
        if z == 0.0:
            torch.testing.assert_close((g.area + g.area.gather(1, d))[m], g0.area[m], rtol=1e-13, atol=1e-13)


def test_divisions_sharing_a_crossed_edge_defer_the_higher_cell():
    t = tv.hex_sheet(4, 4).with_capacity(4)
    # cells 5 and 6 share an edge; a cut along the line between their centres crosses it in both
    c = tv.cell_centroids(t)[0]
    axis = (c[6] - c[5]).tolist()
    new, ev = divide(t, mask_of(t, {0: [5, 6]}), axis)
    assert ev.outcome[0, 5] == DIVIDED and ev.outcome[0, 6] == DEFERRED
    check_topology(new, euler_characteristic(t))
    again, ev2 = divide(new, mask_of(new, {0: [6]}), axis)
    assert ev2.outcome[0, 6] == DIVIDED
    check_topology(again, euler_characteristic(t))


def test_a_division_that_would_overflow_a_loop_is_refused_and_the_mesh_kept():
    t = tv.hex_sheet(4, 4, max_sides=6).with_capacity(2)  # neighbours would get 7 sides
    new, ev = divide(t, mask_of(t, {0: [5]}), "random")
    assert ev.outcome[0, 5] == LOOP_FULL and not ev.divided.any() and (new.status == RUNNING).all()
    assert torch.equal(new.origin, t.origin) and torch.equal(new.next, t.next) and torch.equal(new.x, t.x)


def test_capacity_exhaustion_stops_that_tissue_before_the_call():
    t = tv.hex_sheet(6, 6, batch_size=2, seed=[0, 1]).with_capacity(2)
    want = mask_of(t, {0: [0, 14, 28], 1: [0, 28]})
    new, ev = divide(t, want, "long")
    assert int(new.status[0]) == FAILED and REASON_NAMES[int(new.reason[0])] == "division capacity exhausted"
    assert (ev.outcome[0, [0, 14, 28]] == NO_CAPACITY).all() and not ev.divided[0].any()
    assert same_state(new.select([0]).replace(status=t.status[:1], reason=t.reason[:1],
                                              rng_counter=t.rng_counter[:1]), t.select([0]))
    assert int(new.status[1]) == RUNNING and ev.divided[1].sum() == 2
    assert division_capacity(new).tolist() == [2, 0]
    check_topology(new)
    later, ev = divide(new, want, "long")  # a stopped tissue divides no more
    assert not ev.divided.any() and int(later.status[1]) == FAILED


def test_dead_slots_of_a_t2_are_reused_first():
    t = tv.hex_sheet(7, 7)
    edges = [h >> 1 for h in t.loop_he[0, CENTRE].tolist()]
    for e in edges[0::2]:
        t, _ = topo.transition(t, torch.full((1,), e))
    t, _, _ = extrude(t, mask_of(t, {0: [CENTRE]}))
    assert int(t.n_t2[0]) == 1 and division_capacity(t).tolist() == [1]
    spare = t.with_capacity(3)
    new, ev = divide(spare, mask_of(spare, {0: [10, 40]}), "long")
    assert ev.daughter[0, 10] == CENTRE and ev.daughter[0, 40] == t.n_cells  # the T2's slot, then a spare one
    check_topology(new, euler_characteristic(spare))


def test_events_rows_inherit_and_a_divided_sheet_relaxes():
    t = tv.hex_sheet(5, 5, patch_radius=1.0, batch_size=2, seed=[3, 4]).with_capacity(12)
    want = t.cell_alive & (torch.arange(t.n_cells) % 3 == 0)
    new, ev = divide(t, want, "random", time=torch.tensor([1.5, 2.5], dtype=torch.float64))
    rows = ev.rows()
    assert rows.shape == (2 * t.n_cells, len(ROW_COLUMNS))
    valid = rows[rows[:, -1] == 1]
    assert len(valid) == int(ev.divided.sum()) > 4 and set(valid[:, 1].tolist()) <= {1.5, 2.5}
    d = ev.daughter[ev.divided]
    assert torch.equal(new.cell_type.gather(1, ev.daughter.clamp_min(0))[ev.divided], t.cell_type[ev.divided])
    A0 = torch.rand(2, t.n_cells, dtype=torch.float64) + 2.0
    inherited = ev.inherit(A0)
    assert torch.equal(inherited[ev.daughter >= 0], A0[ev.divided]) or d.numel() == 0
    assert torch.equal(ev.inherit(torch.arange(t.n_cells)), ev.inherit(torch.arange(t.n_cells).expand(2, -1)))
    sigma = ev.inherit_edges(torch.arange(t.n_edges, dtype=torch.float64), -1.0)
    assert torch.equal(sigma.gather(1, ev.halves.clamp_min(0).flatten(1)).view_as(ev.crossed)[ev.divided],
                       ev.crossed[ev.divided].double())
    assert (sigma.gather(1, ev.edge.clamp_min(0))[ev.divided] == -1).all()
    p = tv.Params(A0=ev.inherit(torch.full((2, t.n_cells), 2.6, dtype=torch.float64)), c=0.0)
    e, f = tv.energy_and_forces(new, p)
    assert torch.isfinite(e).all() and torch.isfinite(f).all()
    res = tv.simulate(new, p, tv.DynamicsConfig(t_max=1.0, force_tol=1e-6, max_step=2e-3),
                      topology=topo.T1Pass("intercalate", threshold=0.02, t2_area=0.005, debug=True))
    assert all(o in ("equilibrated", "max_time") for o in res.outcomes)
    check_topology(res.tissue)
    assert tv.energy_and_forces(res.tissue, p)[0].lt(e).all()


def test_divide_makes_no_host_sync():
    """On the stand-in accelerator of tests/test_host_sync.py a division pass (rules long,
    random and a device-side axis) queues its work without one host read."""
    from test_host_sync import DEVICE, OnDevice, stand_in_accelerator

    with stand_in_accelerator() as acc:
        t = tv.hex_sheet(5, 5, z_noise=0.05, batch_size=2, seed=[0, 1], device=str(DEVICE)).with_capacity(30)
        assert isinstance(t.x, OnDevice)
        want = t.cell_alive & (torch.arange(t.n_cells, device=DEVICE) % 4 == 1)
        axis = torch.zeros(3, dtype=t.dtype, device=DEVICE) + torch.arange(3, device=DEVICE).eq(0)
        acc.recording = True
        counts = []
        for rule in ("long", "random", axis):
            t, ev = divide(t, want, rule)
            ev.rows()
            counts.append(ev.divided.sum(1))
        acc.recording = False
        counts = [c.inner.clone() for c in counts]
        status = t.status.inner.clone()
    assert not acc.syncs, [str(s) for s in acc.syncs]
    assert all(bool((c > 0).all()) for c in counts) and bool((status == RUNNING).all())


def test_the_energy_jumps_by_the_daughters_and_the_new_edge_terms():
    """Flat sheet, per-edge σ and per-cell A0 inherited: the split edges keep their total
    length and σ, so ΔE = Σ_divisions [f(M') + f(D) − f(M)] + σ_new l_new with the cell terms
    f = a (A − A0)² + b P² (bending is 0 in the plane; :mod:`torchvertex.energy`)."""
    B = 2
    t = tv.hex_sheet(6, 6, batch_size=B, seed=[0, 1]).with_capacity(12)
    gen = torch.Generator().manual_seed(0)
    sigma = 1 + 0.3 * torch.rand(B, t.n_edges, generator=gen, dtype=torch.float64)
    A0 = 2 + torch.rand(B, t.n_cells, generator=gen, dtype=torch.float64)
    a, b, s_new = 1.3, 0.1, 0.7
    e0, _ = tv.energy_and_forces(t, tv.Params(a=a, b=b, sigma=sigma, A0=A0, c=0.3))
    new, ev = divide(t, mask_of(t, {0: [0, 8, 15, 22, 29], 1: [3, 9, 14, 27, 35]}), "random")
    assert int(ev.divided.sum()) >= 8
    p1 = tv.Params(a=a, b=b, sigma=ev.inherit_edges(sigma, s_new), A0=ev.inherit(A0), c=0.3)
    e1, f1 = tv.energy_and_forces(new, p1)
    g0, g1 = tissue_geometry(t), tissue_geometry(new)
    d = ev.daughter.clamp_min(0)
    f = lambda area, per: a * (area - A0) ** 2 + b * per**2  # noqa: E731
    jump = (f(g1.area, g1.perimeter) + f(g1.area.gather(1, d), g1.perimeter.gather(1, d))
            - f(g0.area, g0.perimeter)) * ev.divided
    p, q = ev.vertices.clamp_min(0).unbind(-1)
    length = torch.linalg.vector_norm(gather_rows(new.x, p) - gather_rows(new.x, q), dim=-1)
    torch.testing.assert_close(e1 - e0, (jump + s_new * length * ev.divided).sum(1), rtol=1e-11, atol=1e-11)
    assert torch.isfinite(f1).all()


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return x.gather(1, idx.unsqueeze(-1).expand(*idx.shape, x.shape[-1]))


def test_a_nonconvex_cell_crossed_four_times_is_refused():
    u = one_cell([(0, 0), (3, 0), (3, 3), (2, 3), (2, 1), (1, 1), (1, 3), (0, 3)])
    new, ev = divide(u, mask_of(u, {0: [0]}), [1.0, 0.0, 0.0])  # a horizontal cut crosses both arms
    assert ev.outcome[0, 0] == NO_CUT and torch.equal(new.next, u.next)
    new, ev = divide(u, mask_of(u, {0: [0]}), [0.0, 1.0, 0.0])  # a vertical one, the base twice
    assert ev.divided[0, 0] and new.sides[0].tolist() == [6, 6]
    check_topology(new, euler_characteristic(u))


def test_callable_and_tensor_rules_and_bad_arguments():
    t = tv.hex_sheet(5, 5, batch_size=2, seed=[0, 1]).with_capacity(6)
    want = mask_of(t, {0: [6, 18], 1: [12]})
    axis = torch.tensor([0.6, 0.8, 0.0], dtype=torch.float64)
    a, ea = divide(t, want, axis)
    b, eb = divide(t, want, lambda tissue: axis.expand(tissue.batch_size, tissue.n_cells, 3))
    c, ec = divide(t, want, axis.expand(2, 3))
    assert same_state(a, b) and same_state(a, c) and torch.equal(ea.outcome, eb.outcome)
    with pytest.raises(ValueError, match="unknown division direction"):
        divide(t, want, "diagonal")
    with pytest.raises(ValueError, match="broadcast"):
        divide(t, want, torch.ones(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="bool mask"):
        divide(t, want.long(), "long")
    with pytest.raises(ValueError, match="min_fraction"):
        divide(t, want, "long", min_fraction=0.5)
    new, ev = divide(t, want, [0.0, 0.0, 1.0])  # along the normal: no plane to cut in
    assert (ev.outcome[want] == NO_CUT).all() and not ev.divided.any()


def test_float32_tissues_divide_in_their_dtype():
    t = tv.hex_sheet(6, 6, z_noise=0.1, batch_size=3, seed=[0, 1, 2], dtype=torch.float32).with_capacity(40)
    chi = euler_characteristic(t)
    gen = torch.Generator().manual_seed(1)
    for rule in ("random", "long", "short"):
        t, ev = divide(t, t.cell_alive & (torch.rand(3, t.n_cells, generator=gen) < 0.4), rule)
        check_topology(t, chi)
        assert ev.divided.any() and ev.direction.dtype == t.x.dtype == t.edge_noise.dtype == torch.float32
    e, f = tv.energy_and_forces(t, tv.Params())
    assert torch.isfinite(e).all() and torch.isfinite(f).all() and (t.status == RUNNING).all()


def test_max_cells_cuts_only_the_first_asked_cells_and_defers_the_rest():
    t = tv.hex_sheet(5, 5, z_noise=0.05, batch_size=2, seed=[0, 1], max_sides=12).with_capacity(12)
    want = torch.zeros(2, t.n_cells, dtype=torch.bool)
    want[0, [2, 12, 20]] = True
    want[1, [7]] = True
    for rule in ("random", "long", [1.0, 0.2, 0.0]):
        full, ev_full = divide(t, want, rule)
        some, ev = divide(t, want, rule, max_cells=3)
        assert same_state(full, some) and torch.equal(ev.outcome, ev_full.outcome)
        two, ev2 = divide(t, want, rule, max_cells=2)
        assert ev2.outcome[0, 20] == DEFERRED and ev2.divided[0, [2, 12]].all() and ev2.divided[1, 7]
        assert torch.equal(ev2.direction[0, 2], ev_full.direction[0, 2])
    with pytest.raises(ValueError, match="max_cells"):
        divide(t, want, max_cells=0)
