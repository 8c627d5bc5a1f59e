"""T1 transitions, merges, stochastic resolution, event log and pinch-off (issue 3)."""

from __future__ import annotations

import dataclasses
import math

import pandas as pd
import pytest
import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.errors import ConfigError, MeshError
from torchvertex.studies.intercalation import central_edge
from torchvertex.tissue import COLLAPSED, PINCHED, RUNNING

torch.set_num_threads(1)


def adjacency(t: tv.Tissue, b: int = 0) -> set[frozenset[int]]:
    """Pairs of cells sharing a live interior edge."""
    faces = t.edge_faces[b].tolist()
    alive = t.edge_alive[b].tolist()
    return {frozenset(f) for f, a in zip(faces, alive, strict=True) if a and min(f) >= 0}


def four_cells(t: tv.Tissue, e: int, b: int = 0) -> tuple[int, int, int, int]:
    """Cells A, B sharing edge ``e`` and C, D at its ends (C at the origin of ``2e``)."""
    nxt, face = t.next[b].long(), t.face[b].long()
    h, tw = 2 * e, 2 * e + 1
    return int(face[h]), int(face[tw]), int(face[nxt[tw] ^ 1]), int(face[nxt[h] ^ 1])


def marked_sheet(nx: int, ny: int, edges: list[int | None], batch: int | None = None) -> tv.Tissue:
    """A sheet whose tissue ``b`` has the two cells of ``edges[b]`` typed ``pair``."""
    sheet = tv.hex_sheet(nx, ny, batch_size=len(edges), type_names=("cell", "pair"), seed=list(range(len(edges))))
    types = sheet.cell_type.clone()
    for b, e in enumerate(edges):
        if e is not None:
            types[b, sheet.edge_faces[b, e].long()] = 1
    return sheet.replace(cell_type=types)


def pair_pattern(highs: list[float]) -> tv.Pattern:
    return tv.Pattern.stack([tv.uniform_pattern(("cell", "pair"), tension={("pair", "pair"): s}) for s in highs])


EULER = dict(integrator="euler", dt0=1e-3, dt_min=1e-3, dt_max=1e-3, force_tol=1e-9)


# ------------------------------------------------------------- single T1
def test_t1_swaps_the_expected_neighbours_and_is_undone_by_a_second_t1():
    t = tv.hex_sheet(5, 5)
    e = central_edge(t)
    A, B, C, D = four_cells(t, e)
    chi = topo.euler_characteristic(t)
    adj0, sides0 = adjacency(t), t.sides.clone()
    mid0 = tv.edge_midpoints(t)[0, e]
    len0 = float(tv.edge_lengths(t)[0, e])
    cen = tv.cell_centroids(t)[0]

    t1, log = topo.transition(t, [e])
    topo.check_topology(t1, euler=chi)
    assert len(log) == 1 and log.loc[0, "kind"] == "t1"
    assert {log.loc[0, "lost_a"], log.loc[0, "lost_b"]} == {A, B}
    assert {log.loc[0, "gained_a"], log.loc[0, "gained_b"]} == {C, D}
    assert adjacency(t1) == (adj0 - {frozenset((A, B))}) | {frozenset((C, D))}
    diff = t1.sides[0] - sides0[0]
    assert diff[[A, B]].tolist() == [-1, -1] and diff[[C, D]].tolist() == [1, 1]
    assert int(diff.abs().sum()) == 4
    assert sorted(t1.sides[0, [A, B, C, D]].tolist()) == [5, 5, 7, 7]
    # counts: nothing created or removed, ids kept
    assert t1.x.shape == t.x.shape and t1.origin.shape == t.origin.shape
    assert bool(t1.vertex_alive.all()) and bool(t1.edge_alive.all())
    assert int(t1.n_t1[0]) == 1 and int(t1.edge_t1_count[0, e]) == 1
    # the new edge's tension noise is redrawn (uniform in [-1, 1]), the others kept
    assert float(t1.edge_noise[0, e]) != 0.0 and abs(float(t1.edge_noise[0, e])) <= 1.0
    assert int((t1.edge_noise != t.edge_noise).sum()) == 1
    # orientation: every cell of the flat sheet still has its normal towards +z
    assert bool((tv.tissue_geometry(t1).vector_area[0, :, 2] > 0).all())
    # geometry of the new edge
    assert torch.allclose(tv.edge_midpoints(t1)[0, e], mid0)
    assert float(tv.edge_lengths(t1)[0, e]) == pytest.approx(2.2 * len0)
    i, j = t1.edge_vertices[0, e].long().tolist()
    vec = t1.x[0, i] - t1.x[0, j]
    towards_a = cen[A] - cen[B]
    assert float(torch.dot(vec, towards_a) / (vec.norm() * towards_a.norm())) == pytest.approx(1.0)

    t2, log2 = topo.transition(t1, [e])
    topo.check_topology(t2, euler=chi)
    assert {log2.loc[0, "lost_a"], log2.loc[0, "lost_b"]} == {C, D}
    assert adjacency(t2) == adj0
    assert torch.equal(t2.sides, sides0)
    assert int(t2.edge_t1_count[0, e]) == 2 and log2.loc[0, "attempt"] == 2


def test_t1_conditions_refuse_boundary_edges_and_conflicts():
    t = tv.hex_sheet(5, 5)
    boundary = int(torch.nonzero((t.edge_faces[0] < 0).any(-1))[0])
    t1, log = topo.transition(t, [boundary])
    assert len(log) == 0 and torch.equal(t1.next, t.next)
    e = central_edge(t)
    nb = int(t.next[0, 2 * e]) >> 1  # shares cell A and a vertex with e
    t2, log2 = topo.transition(t, [[e, nb]])
    assert len(log2) == 1
    topo.check_topology(t2)


def test_many_t1s_in_one_batched_pass_keep_the_mesh_valid():
    t = tv.hex_sheet(8, 8, batch_size=2)
    interior = torch.nonzero((t.edge_faces[0] >= 0).all(-1) & ~t.boundary_vertex[0, t.edge_vertices[0].long()].any(-1))
    ids = interior.flatten()[::3]
    chi = topo.euler_characteristic(t)
    new, log = topo.transition(t, torch.stack([ids, ids.flip(0)]))
    topo.check_topology(new, euler=chi)
    assert len(log) > 4
    for b in range(2):
        cells = log[log["tissue"] == b][["lost_a", "lost_b", "gained_a", "gained_b"]].to_numpy().ravel()
        assert len(set(cells.tolist())) == cells.size  # no two events share a cell
    assert torch.equal(new.n_t1, torch.tensor([len(log[log.tissue == 0]), len(log[log.tissue == 1])]))


# --------------------------------------------------------------- batching
def _run_pass(sheet: tv.Tissue, pattern: tv.Pattern, policy, t_max: float, dt: float = 1e-3):
    tp = topo.T1Pass(policy)
    cfg = tv.DynamicsConfig(t_max=t_max, record_every=50, **dict(EULER, dt0=dt, dt_min=dt, dt_max=dt))
    res = tv.simulate(sheet, pattern, cfg, topology=tp)
    topo.check_topology(res.tissue, euler=topo.euler_characteristic(sheet))
    return res, tp.events()


def edge_between(t: tv.Tissue, a: int, b: int) -> int:
    faces = t.edge_faces[0].tolist()
    return next(e for e, f in enumerate(faces) if set(f) == {a, b})


def test_batched_t1s_equal_single_runs():
    base = tv.hex_sheet(6, 7)
    e0 = central_edge(base)
    a, b = sorted(base.edge_faces[0, e0].tolist())
    e1 = edge_between(base, a + 2, b + 2)  # the horizontal edge two cells up the same column
    edges, highs = [e0, e1, e0], [4.0, 5.0, 6.0]
    policies = ["intercalate", "intercalate", "merge"]
    sheet, pattern = marked_sheet(6, 7, edges), pair_pattern(highs)
    batch, ev = _run_pass(sheet, pattern, policies, 0.5, dt=2e-3)
    assert sorted(set(ev["tissue"])) == [0, 1, 2]
    assert ev.groupby("tissue")["time"].min().nunique() == 3  # different times
    assert set(ev["edge"]) == {e0, e1}
    for k in range(3):
        single, ev_k = _run_pass(sheet.select([k]), pair_pattern([highs[k]]), policies[k], 0.5, dt=2e-3)
        mine = ev[ev["tissue"] == k].drop(columns="tissue").reset_index(drop=True)
        assert mine.equals(ev_k.drop(columns="tissue").reset_index(drop=True))
        for name in ("origin", "next", "face", "face_start", "loops", "edge_alive", "edge_t1_count", "n_t1"):
            assert torch.equal(getattr(batch.tissue, name)[k], getattr(single.tissue, name)[0]), name
        assert torch.allclose(batch.tissue.x[k], single.tissue.x[0], atol=1e-12, rtol=0)


# ------------------------------------------------------------------ merge
def test_merge_makes_a_four_fold_vertex_with_continuous_energy():
    t = marked_sheet(6, 6, [None])
    e = central_edge(t)
    A, B, C, D = four_cells(t, e)
    params = tv.uniform_pattern(("cell", "pair")).resolve(t)
    tp = topo.T1Pass("merge", debug=True)
    i, j = t.edge_vertices[0, e].long().tolist()
    threshold = float(tp.thresholds(t, params)[0, e])
    x = t.x.clone()
    mid = 0.5 * (x[0, i] + x[0, j])
    u = (x[0, i] - x[0, j]) / (x[0, i] - x[0, j]).norm()
    x[0, i], x[0, j] = mid + 0.25 * threshold * u, mid - 0.25 * threshold * u  # length threshold / 2
    t = t.replace(x=x)
    e_before = float(tv.energy(t, params))
    merged = tp(t, params)
    e_after = float(tv.energy(merged, params))
    ev = tp.events()
    assert list(ev["kind"]) == ["merge"] and int(merged.n_t1[0]) == 0
    assert not bool(merged.edge_alive[0, e]) and not bool(merged.vertex_alive[0, j])
    cells_at_i = {c for c in range(t.n_cells) if i in merged.polygons(0)[c]}
    assert cells_at_i == {A, B, C, D}
    assert all(j not in p for p in merged.polygons(0))
    # continuity: the change is of the order σ · l_T1, far below one cell's energy scale
    assert abs(e_after - e_before) < 2 * threshold
    # a second merge next to it grows a rosette (5-fold vertex), still valid
    k = [ed for ed in range(t.n_edges) if merged.edge_alive[0, ed] and i in merged.edge_vertices[0, ed].tolist()
         and A in merged.edge_faces[0, ed].tolist()][0]
    rosette, log = topo.transition(merged, [k], policy="merge")
    assert len(log) == 1
    topo.check_topology(rosette, euler=topo.euler_characteristic(t))
    i2 = rosette.origin[0, 2 * k].item()
    assert sum(i2 in p for p in rosette.polygons(0)) == 5


def test_merge_policy_never_exchanges_neighbours_in_a_run():
    sheet, pattern = marked_sheet(6, 6, [central_edge(tv.hex_sheet(6, 6))]), pair_pattern([3.0])
    adj0 = adjacency(sheet)
    res, ev = _run_pass(sheet, pattern, "merge", 1.2)
    assert list(ev["kind"]) == ["merge"]
    assert int(res.tissue.n_t1[0]) == 0
    assert adjacency(res.tissue) < adj0 and len(adj0 - adjacency(res.tissue)) == 1
    e = res.timeseries["energy"].to_numpy()
    assert (e[1:] - e[:-1]).max() <= 1e-9  # energy never rises, also not at the merge


# ------------------------------------------------------------ stochastic
def _stubborn(seed: int) -> tuple[tv.Tissue, tv.Params, int, float]:
    t = tv.hex_sheet(5, 5, seed=seed)
    e = central_edge(t)
    i, j = t.edge_vertices[0, e].long().tolist()
    x = t.x.clone()
    mid = 0.5 * (x[0, i] + x[0, j])
    x[0, i], x[0, j] = mid + (x[0, i] - mid) * 1e-3, mid + (x[0, j] - mid) * 1e-3
    time = torch.full_like(t.edge_t1_time, -math.inf)
    time[0, e] = -5e-3  # the junction changed 5 steps ago: it re-formed
    t = t.replace(x=x, edge_t1_time=time, edge_t1_count=torch.ones_like(t.edge_t1_count))
    return t, tv.Params(), e, float(tv.edge_lengths(t)[0, e])


def test_stochastic_resolution_draws_from_the_tissue_stream_and_counts_attempts():
    cfg = topo.StochasticResolution(window_steps=20, flip_probability=0.5, max_angle=30.0, length_spread=1.0)
    kinds = []
    for seed in range(12):
        t, params, e, length = _stubborn(seed)
        A, B, C, D = four_cells(t, e)
        tp = topo.T1Pass("stochastic", stochastic=cfg, debug=True)
        new = tp(t, params)
        ev = tp.events()
        assert len(ev) == 1 and ev.loc[0, "attempt"] == 2 and int(new.edge_t1_count[0, e]) == 2
        assert int(new.rng_counter[0]) == int(t.rng_counter[0]) + 1
        kinds.append(ev.loc[0, "kind"])
        new_len = float(tv.edge_lengths(new)[0, e])
        assert 2.2 * length * (1 - 1e-9) <= new_len <= 4.4 * length * (1 + 1e-9)
        i, j = new.edge_vertices[0, e].long().tolist()
        cen = tv.cell_centroids(t)[0]
        ref = cen[A] - cen[B] if ev.loc[0, "kind"] == "t1" else cen[C] - cen[D]
        vec = new.x[0, i] - new.x[0, j]
        cos = float(torch.dot(vec, ref) / (vec.norm() * ref.norm()))
        assert math.degrees(math.acos(max(-1.0, min(1.0, cos)))) <= 30.0 + 1e-6
        again = topo.T1Pass("stochastic", stochastic=cfg)(t, params)  # same seed, same outcome
        assert torch.equal(again.x, new.x)
    assert set(kinds) == {"t1", "kept"}


def test_junction_outside_the_window_is_resolved_deterministically():
    t, params, e, length = _stubborn(0)
    t = t.replace(edge_t1_time=torch.full_like(t.edge_t1_time, -1.0))
    new = topo.T1Pass("stochastic", stochastic=topo.StochasticResolution(window_steps=20))(t, params)
    ref, _ = topo.transition(t, [e])
    assert torch.allclose(new.x, ref.x) and torch.equal(new.next, ref.next)


def test_t1_storm_is_visible_in_the_log_and_damped_by_the_stochastic_policy():
    """Edges between two 'hot' cells (σ = 4) flip back and forth under the deterministic
    rule (docs/physics.md §8); the log shows it as many attempts per junction."""
    sheet = tv.hex_sheet(9, 10, type_names=("cell", "hot"))
    types = (torch.rand(2, sheet.n_cells, generator=torch.Generator().manual_seed(0))[1:] < 0.4).long()
    sheet = sheet.replace(cell_type=types)
    pattern = tv.uniform_pattern(("cell", "hot"), tension={("hot", "hot"): 4.0})
    cfg = tv.DynamicsConfig(integrator="euler", dt_max=0.002, max_step=0.01, t_max=0.5, record_every=100)
    attempts = {}
    for name, pol, st in (("det", "intercalate", None), ("sto", "stochastic", None),
                          ("merge", "stochastic", topo.StochasticResolution(merge_after=4))):
        tp = topo.T1Pass(pol, stochastic=st, debug=True)  # invariants checked after every step
        tv.simulate(sheet, pattern, cfg, topology=tp)
        ev = tp.events()
        assert (ev.groupby("edge")["attempt"].max() == ev.groupby("edge").size()).all()
        attempts[name] = (int(ev.groupby("edge").size().max()), ev["kind"].value_counts().to_dict())
    assert attempts["det"][0] >= 10  # a storm: one junction flipped at least 10 times
    assert attempts["sto"][0] < attempts["det"][0] and attempts["sto"][1]["kept"] > 0
    assert attempts["merge"][1]["merge"] > 0 and attempts["merge"][0] <= attempts["sto"][0]


def test_the_kernel_on_the_tissues_with_short_edges_only_gives_the_whole_batch_result():
    """On CPU the pass runs the T1 kernel on the sub-batch of tissues with a short edge
    (``skip_idle``); a run in a batch of four, two of them in a storm, ends bit for bit as
    with the kernel on the whole batch (``skip_idle=False``), with the same event log."""
    sheet = tv.hex_sheet(9, 10, batch_size=4, seed=[0, 1, 2, 3], type_names=("cell", "hot"))
    types = (torch.rand(4, sheet.n_cells, generator=torch.Generator().manual_seed(0)) < 0.4).long()
    sheet = sheet.replace(cell_type=types * torch.tensor([[1], [0], [1], [0]]))
    pattern = tv.uniform_pattern(("cell", "hot"), tension={("hot", "hot"): 4.0})
    cfg = tv.DynamicsConfig(integrator="euler", dt_max=0.002, max_step=0.01, t_max=0.5, record_every=100)
    policies = ["stochastic", "intercalate", "intercalate", "stochastic"]
    runs = []
    for skip in (True, False):
        tp = topo.T1Pass(policies, skip_idle=skip)
        runs.append((tv.simulate(sheet, pattern, cfg, topology=tp).tissue, tp.events()))
    (sub, ev_sub), (whole, ev_whole) = runs
    assert set(ev_sub["tissue"]) == {0, 2} and len(ev_sub) >= 10
    pd.testing.assert_frame_equal(ev_sub, ev_whole)
    for f in dataclasses.fields(sub):
        if isinstance(getattr(sub, f.name), torch.Tensor):
            assert torch.equal(getattr(sub, f.name), getattr(whole, f.name)), f.name


# ------------------------------------------------------------ event log
def test_event_log_is_buffered_on_device_and_flushed():
    sheet, pattern = marked_sheet(6, 6, [central_edge(tv.hex_sheet(6, 6))] * 2), pair_pattern([3.0, 3.0])
    tp = topo.T1Pass("intercalate", flush_every=7, log_capacity=4)
    res = tv.simulate(sheet, pattern, tv.DynamicsConfig(t_max=1.2, **EULER), topology=tp)
    ev = tp.events()
    assert list(ev.columns) == ["tissue", "time", "edge", "lost_a", "lost_b", "gained_a", "gained_b", "policy",
                                "kind", "attempt", "cell", "cell_type", "nb_a", "nb_b", "nb_c", "vertex",
                                "valence_before", "valence_after"]
    assert len(ev) == int(res.tissue.n_t1.sum()) == 2 and tp.dropped_events == 0
    assert ev["time"].between(0.5, 1.2).all()


# ----------------------------------------------------------- threshold
def test_default_threshold_is_two_sigma_eta_dt():
    t = tv.hex_sheet(4, 4).replace(dt=torch.tensor([2e-3], dtype=torch.float64))
    sigma = torch.rand(1, t.n_edges, dtype=torch.float64) + 0.5
    tp = topo.T1Pass(mobility=0.5)
    assert torch.allclose(tp.thresholds(t, tv.Params(sigma=sigma)), 2 * sigma * 0.5 * 2e-3)
    assert torch.allclose(topo.T1Pass(threshold=0.05).thresholds(t, tv.Params(sigma=sigma)),
                          torch.full_like(sigma, 0.05))


def test_min_threshold_floors_the_default_threshold():
    t = tv.hex_sheet(4, 4).replace(dt=torch.tensor([1e-5], dtype=torch.float64))
    tp = topo.T1Pass(min_threshold=0.05)
    assert torch.allclose(tp.thresholds(t, tv.Params()), torch.full((1, t.n_edges), 0.05, dtype=torch.float64))
    with pytest.raises(topo.ThresholdError, match="min_threshold"):
        topo.T1Pass(min_threshold=-1.0)


def _shorten(t: tv.Tissue, e: int, length: float) -> tv.Tissue:
    """Move the two vertices of edge ``e`` towards its midpoint until it is ``length`` long."""
    i, j = t.edge_vertices[0, e].long().tolist()
    x = t.x.clone()
    mid, d = 0.5 * (x[0, i] + x[0, j]), x[0, j] - x[0, i]
    d = d / d.norm()
    x[0, i], x[0, j] = mid - 0.5 * length * d, mid + 0.5 * length * d
    return t.replace(x=x)


def test_an_unresolvable_short_edge_does_not_block_the_others():
    t = tv.hex_sheet(5, 5)
    boundary = int(torch.nonzero((t.edge_faces[0] < 0).any(-1))[0])
    e = central_edge(t)
    assert boundary < e
    t = _shorten(_shorten(t, boundary, 0.01), e, 0.01)
    assert not bool(topo.eligible_edges(t)[0, boundary]) and bool(topo.eligible_edges(t)[0, e])
    out = topo.T1Pass("intercalate", threshold=0.05, max_events=1)(t, tv.Params())
    A, B, C, D = four_cells(t, e)
    assert frozenset((A, B)) not in adjacency(out) and frozenset((C, D)) in adjacency(out)
    assert int(out.n_t1[0]) == 1
    topo.check_topology(out)


# ------------------------------------------------------------- bad input
@pytest.mark.parametrize("threshold", [0.0, -0.1, float("nan")])
def test_bad_threshold_is_a_clear_error(threshold):
    with pytest.raises(topo.ThresholdError, match="threshold"):
        topo.T1Pass(threshold=threshold)
    assert issubclass(topo.ThresholdError, ValueError)


def test_unknown_policy_is_a_clear_error():
    with pytest.raises(topo.UnknownPolicyError, match="intercalate"):
        topo.T1Pass("flip")
    with pytest.raises(topo.UnknownPolicyError):
        topo.T1Pass(["intercalate", "rosette"])
    assert issubclass(topo.UnknownPolicyError, ConfigError)


def test_pinch_criterion_on_a_tissue_without_patch_is_a_clear_error():
    t = tv.hex_sheet(5, 5)  # no patch_radius: no patch cells
    tp = topo.T1Pass(pinch=topo.PinchCriterion())
    with pytest.raises(topo.NoPatchError, match="patch"):
        tp(t, tv.Params())
    with pytest.raises(topo.NoPatchError):
        topo.T1Pass(pinch=topo.PinchCriterion(patch="bud"), pattern=tv.uniform_pattern(("outside", "patch")))
    assert issubclass(topo.NoPatchError, ValueError)


def test_invariant_checker_catches_a_corrupt_mesh():
    t = tv.hex_sheet(4, 4)
    topo.check_topology(t)
    nxt = t.next.clone()
    nxt[0, 0], nxt[0, 1] = nxt[0, 1].clone(), nxt[0, 0].clone()
    with pytest.raises(topo.TopologyError, match="tissue 0"):
        topo.check_topology(t.replace(next=nxt))
    assert issubclass(topo.TopologyError, MeshError)


# -------------------------------------------------------------- pinch-off
def _patch_sheet() -> tuple[tv.Tissue, list[int], list[int], torch.Tensor]:
    t = tv.hex_sheet(9, 9, patch_radius=1.6)
    patch = t.cell_type[0] == 1
    faces = t.edge_faces[0].long()
    is_patch = patch[faces.clamp_min(0)] & (faces >= 0)
    ring = is_patch[:, 0] ^ is_patch[:, 1]
    ring_v = sorted(set(t.edge_vertices[0][ring].flatten().tolist()))
    patch_v = sorted({v for c in torch.nonzero(patch).flatten().tolist() for v in t.polygons(0)[c]} - set(ring_v))
    centre = tv.cell_centroids(t)[0][patch].mean(0)
    return t, ring_v, patch_v, centre


def test_pinch_off_is_detected_on_a_bud_with_a_closed_neck():
    t, ring_v, inner_v, centre = _patch_sheet()
    crit = topo.PinchCriterion(every=1)
    tp = topo.T1Pass(pinch=crit)
    params = tv.Params()
    assert int(tp(t, params).status[0]) == RUNNING  # the flat sheet
    x = t.x.clone()
    x[0, ring_v, :2] = centre[:2] + 0.05 * (x[0, ring_v, :2] - centre[:2])  # neck closed to 5 %
    x[0, inner_v, 2] = 2.0  # the patch above it
    bud = t.replace(x=x)
    m = crit.measure(bud, params.A0)
    assert float(m["ring_length"][0]) < 0.1 * 2 * math.sqrt(math.pi * float(m["patch_area"][0]))
    assert int(topo.T1Pass(pinch=crit)(bud, params).status[0]) == PINCHED
    x[0, inner_v, 2] = 0.3  # a wide, shallow neck: not pinched
    x[0, ring_v, :2] = t.x[0, ring_v, :2] * 0.7 + 0.3 * centre[:2]
    assert int(topo.T1Pass(pinch=crit)(t.replace(x=x), params).status[0]) == RUNNING


def test_simulate_stops_a_pinched_tissue():
    t, ring_v, inner_v, centre = _patch_sheet()
    x = t.x.clone()
    x[0, ring_v, :2] = centre[:2] + 0.05 * (x[0, ring_v, :2] - centre[:2])
    x[0, inner_v, 2] = 2.0
    bud = tv.Tissue.stack([t, t.replace(x=x)])
    tp = topo.T1Pass(pinch=topo.PinchCriterion(every=1), pattern=tv.uniform_pattern(("outside", "patch")))
    res = tv.simulate(bud, tv.uniform_pattern(("outside", "patch")).expand(2),
                      tv.DynamicsConfig(t_max=0.05, **EULER), topology=tp)
    assert res.outcomes == ["equilibrated", "pinched"]
    assert float(res.tissue.t[1]) == pytest.approx(1e-3)  # stopped after the step that pinched


def test_in_plane_collapse_is_reported_as_collapsed_not_pinched():
    t, ring_v, inner_v, centre = _patch_sheet()
    x = t.x.clone()
    v = ring_v + inner_v
    x[0, v, :2] = centre[:2] + 0.1 * (x[0, v, :2] - centre[:2])  # the ring contracts, the sheet stays flat
    out = topo.T1Pass(pinch=topo.PinchCriterion(every=1))(t.replace(x=x), tv.Params())
    assert int(out.status[0]) == COLLAPSED


def test_prev_half_edges_invert_next_and_match_the_walk_around_each_face():
    from torchvertex.halfedge import prev_half_edge, prev_half_edges

    t = tv.hex_sheet(6, 6, batch_size=2, seed=[0, 1], z_noise=0.1)
    for k in (3, 9, 14):
        edge = int(torch.nonzero(topo.eligible_edges(t)[1]).flatten()[k])
        t, _ = topo.transition(t, torch.tensor([[-1], [edge]]))
    nxt = t.next.long()
    prev = prev_half_edges(nxt)
    assert torch.equal(nxt.gather(1, prev), torch.arange(nxt.shape[1]).expand_as(nxt))
    inner = (t.face >= 0).nonzero()
    h = inner[:, 1].view(1, -1).expand(2, -1)
    walked = prev_half_edge(nxt, h, t.max_sides + 1)
    assert torch.equal(walked, prev.gather(1, h))
