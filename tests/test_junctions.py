"""Many-fold vertices and their resolution by force (issue 33)."""

from __future__ import annotations

import collections
import dataclasses
from pathlib import Path

import pandas as pd
import pytest
import torch

import torchvertex as tv
from torchvertex import export, trajectory
from torchvertex import topology as topo
from torchvertex.errors import ConfigError
from torchvertex.extrusion import extrude
from torchvertex.runner import state_at
from torchvertex.settings import SheetConfig, TopologyConfig
from torchvertex.studies import budding
from torchvertex.studies.intercalation import central_edge
from torchvertex.tissue import FAILED, RUNNING
from torchvertex.topology import junctions

torch.set_num_threads(1)

TYPES = ("cell", "ab", "cd")
TINY = SheetConfig(nx=8, ny=9, patch_radius=1.6, z_noise=0.3, max_sides=16)
EULER = dict(integrator="euler", dt0=1e-2, dt_max=1e-2, force_tol=1e-9)


def four_cells(t: tv.Tissue, e: int, b: int = 0) -> tuple[int, int, int, int]:
    """Cells A, B sharing edge ``e`` and C, D at its ends."""
    nxt, face = t.next[b].long(), t.face[b].long()
    return int(face[2 * e]), int(face[2 * e + 1]), int(face[nxt[2 * e + 1] ^ 1]), int(face[nxt[2 * e] ^ 1])


def four_fold(s_ab: float, s_cd: float, batch: int = 1, z_noise: float = 0.0, noise: float = 0.0
              ) -> tuple[tv.Tissue, tv.Pattern, tuple[int, int, int, int]]:
    """A sheet whose central edge merged into a four-fold vertex; the cells A, B that lost
    contact are typed ``ab``, the cells C, D at its ends ``cd``: ``s_ab`` is the tension of a
    new A|B edge (the split that restores them), ``s_cd`` of a new C|D edge (the T1)."""
    t = tv.hex_sheet(6, 6, type_names=TYPES, batch_size=batch, z_noise=z_noise, seed=list(range(batch)))
    e = central_edge(t)
    A, B, C, D = four_cells(t, e)
    ty = t.cell_type.clone()
    ty[:, [A, B]], ty[:, [C, D]] = 1, 2
    pat = tv.Pattern.build(TYPES, tension={("ab", "ab"): s_ab, ("cd", "cd"): s_cd},
                           noise={("ab", "ab"): noise, ("cd", "cd"): noise})
    merged, _ = topo.transition(t.replace(cell_type=ty), [e] * batch, policy="merge")
    return merged, pat, (A, B, C, D)


def valence_counts(t: tv.Tissue, b: int = 0) -> list[int]:
    return junctions.valences(t)[b][t.vertex_alive[b]].bincount(minlength=6).tolist()


# ------------------------------------------------------------------ forces
def test_corner_forces_add_up_to_the_vertex_forces():
    t, pat, _ = four_fold(1.0, 1.0, z_noise=0.2)
    t, _ = topo.transition(t, [central_edge(t) + 1], policy="merge")  # and a rosette where it fits
    pat = dataclasses.replace(pat, c=pat.c + 0.3, has_bending=True)
    params = pat.resolve(t)
    cells = torch.arange(t.n_cells).unsqueeze(0)
    f_out, f_in, _ = junctions.corner_forces(t, params, cells)
    mask = t.loop_mask[0]
    total = torch.zeros(t.n_vertices, 3, dtype=t.dtype).index_add_(0, t.loops[0][mask].long(),
                                                                     (f_out + f_in)[0][mask])
    exact = tv.forces(t, params)[0]
    alive = t.vertex_alive[0]
    assert max(valence_counts(t)[4:]) > 0
    torch.testing.assert_close(total[alive], exact[alive], rtol=0, atol=1e-12)


def test_separation_rate_is_the_relative_speed_of_a_vanishing_split():
    """The rate of the chosen split is ``(f_w − f_v)·d`` of the split made with a new edge of
    length 1e-7 (forces by autograd on the split sheet, new edge's tension from the pattern's
    rule, noise included)."""
    t, pat, _ = four_fold(3.0, 0.5, z_noise=0.1, noise=0.3)
    params = pat.resolve(t)
    stars = junctions._stars(t, junctions.manyfold(t), 8, 8)
    junctions.split_rates(t, params, pat, stars)
    best, opt = stars["w"].max(-1)
    m = int(best[0].argmax())
    d = stars["d"][0, m, int(opt[0, m])]
    new, rows, _ = junctions.split_manyfold(t, params, pat, torch.ones(1, dtype=torch.bool), threshold=1e-7,
                                            factor=2.0, min_threshold=0.0, new_length_factor=1.0)
    row = rows[rows[:, -1] > 0]
    assert len(row) == 1
    e, v = int(row[0, 2]), int(row[0, 15])
    w = int(torch.nonzero(new.vertex_alive[0] & ~t.vertex_alive[0])[0])
    resolved = pat.resolve(new)
    assert float(resolved.sigma[0, e]) == pytest.approx(float(stars["sigma"][0, m, int(opt[0, m])]), rel=1e-12)
    f = tv.forces(new, resolved)[0]
    assert float((f[w] - f[v]) @ d) == pytest.approx(float(best[0, m]), rel=1e-4)
    topo.check_topology(new, euler=topo.euler_characteristic(t))


# --------------------------------------------------------- the two cases
@pytest.mark.parametrize(("s_ab", "s_cd", "gained"), [(4.0, 0.2, "CD"), (0.2, 4.0, "AB")])
def test_four_fold_vertex_splits_the_way_its_tensions_favour(s_ab, s_cd, gained):
    t, pat, (A, B, C, D) = four_fold(s_ab, s_cd)
    tp = topo.T1Pass("resolve", pattern=pat, debug=True)
    res = tv.simulate(t, pat, tv.DynamicsConfig(t_max=0.5, **EULER), topology=tp)
    ev = tp.events()
    assert list(ev["kind"]) == ["split"] and ev.loc[0, "valence_before"] == 4 and ev.loc[0, "valence_after"] == 3
    pair = {int(ev.loc[0, "gained_a"]), int(ev.loc[0, "gained_b"])}
    assert pair == ({C, D} if gained == "CD" else {A, B})
    assert int(res.tissue.n_t1[0]) == (1 if gained == "CD" else 0)  # a T1 exchanges neighbours
    assert valence_counts(res.tissue)[4:] == [0, 0]


def test_four_fold_vertex_under_symmetric_tension_stays_four_fold():
    t, pat, _ = four_fold(4.0, 4.0)
    tp = topo.T1Pass("resolve", pattern=pat, debug=True)
    res = tv.simulate(t, pat, tv.DynamicsConfig(t_max=1.0, **EULER), topology=tp)
    assert len(tp.events()) == 0 and valence_counts(res.tissue)[4] == 1
    assert int(res.tissue.status[0]) != FAILED


def test_short_edges_at_a_four_fold_vertex_merge_into_it():
    """``merge_after`` keeps a stubborn junction as a four-fold vertex; an edge at it that
    gets short merges into it (a T1 needs two 3-fold ends) instead of shrinking to nothing."""
    t, pat, _ = four_fold(1.0, 1.0)
    v = int(torch.nonzero(junctions.valences(t)[0] == 4)[0])
    ev = t.edge_vertices[0].long()
    e = int(torch.nonzero(t.edge_alive[0] & (ev[:, 0] == v))[0])
    x = t.x.clone()
    x[0, ev[e, 1]] = 0.9 * x[0, v] + 0.1 * x[0, ev[e, 1]]
    tp = topo.T1Pass("stochastic", threshold=0.2)
    new = tp(t.replace(x=x), pat.resolve(t))
    log = tp.events()
    assert list(log["kind"]) == ["merge"] and log.loc[0, "valence_before"] + log.loc[0, "valence_after"] in (8, 9)
    assert valence_counts(new)[5] == 1
    topo.check_topology(new)


@pytest.mark.parametrize(("s_ab", "length", "held"), [(1.0, 0.3, False), (1.8, 0.3, False), (1.8, 0.6, True)])
def test_a_split_is_made_only_where_its_new_edge_lengthens_at_its_threshold_length(s_ab, length, held):
    """The restoring split of a four-fold vertex separates in the limit of a vanishing edge
    (without the test it is made in every case); it is kept only where the new edge, made at
    its threshold length, lengthens: the sign of the relative speed of its two vertices along
    it, from the exact forces (``tv.forces``) of the sheet split without the test. A long
    threshold and a tension near the arms' make it shrink there: the vertex stays."""
    t, pat, _ = four_fold(s_ab, 1.0)
    params, one = pat.resolve(t), torch.ones(1, dtype=torch.bool)
    kw = dict(threshold=length, factor=2.0, min_threshold=0.0, new_length_factor=1.0)
    free, rows_free, _ = junctions.split_manyfold(t, params, pat, one, hold=False, **kw)
    kept, rows_kept, _ = junctions.split_manyfold(t, params, pat, one, **kw)
    assert rows_free[:, -1].sum() == 1
    e = int(rows_free[rows_free[:, -1] > 0][0, 2])
    w, v = free.edge_vertices[0, e].long().tolist()
    f, d = tv.forces(free, pat.resolve(free))[0], free.x[0, w] - free.x[0, v]
    lengthens = float(((f[w] - f[v]) * d).sum()) > 0
    assert lengthens != held
    assert bool(rows_kept[:, -1].any()) == lengthens
    assert junctions.valences(kept)[0].amax() == (4 if held else 3)


def test_a_split_restoring_an_earlier_merges_contact_is_no_t1():
    """A five-fold vertex of two merges (the central edge, A | B, then an edge at its vertex):
    its fastest split restores A | B into the slot of the second merge's edge. It restores a
    contact, so it is no T1 (``n_t1`` stays 0, ``lost_a = -1``); judged by the slot's own
    cells, as before, it was counted as one. C | D never lost a contact: a new edge between
    them would be an exchange."""
    t, pat, (A, B, C, D) = four_fold(0.2, 4.0)
    v = int(torch.nonzero(junctions.valences(t)[0] == 4)[0])
    ev = t.edge_vertices[0].long()
    second = int(torch.nonzero(t.edge_alive[0] & ((ev[:, 0] == v) | (ev[:, 1] == v)))[0])
    t, _ = topo.transition(t, [second], policy="merge")
    assert valence_counts(t)[4:] == [0, 1]
    cells = torch.tensor([[A, C]]), torch.tensor([[B, D]])
    assert junctions.restores(t, *cells).tolist() == [[True, False]]
    one = torch.ones(1, dtype=torch.bool)
    new, rows, _ = junctions.split_manyfold(t, pat.resolve(t), pat, one, threshold=0.05, factor=2.0,
                                            min_threshold=0.0, new_length_factor=2.2, hold=False)
    row = rows[rows[:, -1] > 0]
    assert len(row) == 1 and {int(row[0, 5]), int(row[0, 6])} == {A, B} and int(row[0, 2]) == second
    assert int(row[0, 3]) == -1 and int(new.n_t1[0]) == 0
    topo.check_topology(new)


def stable_and_unstable_four_fold(n_stable: int) -> tuple[tv.Tissue, tv.Pattern, list[int], int]:
    """A 12 × 12 sheet with ``n_stable + 1`` four-fold vertices far apart: the ``n_stable`` of
    the lowest vertex ids are those of :func:`four_fold` (4.0, 4.0): either split makes an
    edge of tension 4 against arms of 1, and they stay, as in the symmetric test above; the
    one of the highest id has cells of tension 1 alone (it separates). Returns the sheet, its pattern, the stable
    vertices and the unstable one."""
    t = tv.hex_sheet(12, 12, type_names=TYPES)
    interior = torch.nonzero(t.interior_edges[0]).flatten().tolist()
    order = sorted(interior, key=lambda e: int(t.edge_vertices[0, e].min()))
    picked: list[int] = []
    used: set[int] = set()
    nb = {c: set() for c in range(t.n_cells)}
    for e in range(t.n_edges):
        a, b = int(t.face[0, 2 * e]), int(t.face[0, 2 * e + 1])
        if a >= 0 and b >= 0:
            nb[a].add(b)
            nb[b].add(a)

    def near(e: int) -> set[int] | None:  # the four cells and their neighbours, None at the boundary
        cells = set(four_cells(t, e))
        return None if -1 in cells else cells.union(*(nb[c] for c in cells))

    for e in order[:len(order) // 2]:  # low ids: the stable ones
        if len(picked) < n_stable and (n := near(e)) is not None and not n & used:
            picked.append(e)
            used |= n
    last = next(e for e in reversed(order) if (n := near(e)) is not None and not n & used)
    ty = t.cell_type.clone()
    for e in picked:
        A, B, C, D = four_cells(t, e)
        ty[0, [A, B]], ty[0, [C, D]] = 1, 2
    t = t.replace(cell_type=ty)
    for e in picked + [last]:
        t, _ = topo.transition(t, [e], policy="merge")
    pat = tv.Pattern.build(TYPES, tension={("ab", "ab"): 4.0, ("cd", "cd"): 4.0})
    four = torch.nonzero(junctions.valences(t)[0] == 4).flatten().tolist()
    return t, pat, four[:-1], four[-1]


def test_every_many_fold_vertex_is_tested_when_there_are_more_than_the_pass_takes():
    """The Fig. 6 run that failed under ``resolve`` (c = 0, seed 7, cell area collapsed at
    t = 22.3): 15 many-fold vertices, the pass tests 8, always the 8 of the lowest ids, which
    were stable; a seven-fold vertex of a higher id that separates (rate 6.9) was never
    tested, and the triangle at it was crushed (its T2 would make a 9-fold vertex). Here three
    stable four-fold vertices of low ids and one that separates, of the highest id, with
    room for two candidates a pass: it splits within a few passes, the stable ones stay."""
    t, pat, stable, loose = stable_and_unstable_four_fold(3)
    assert len(stable) == 3 and loose > max(stable)
    params = pat.resolve(t)
    one = torch.ones(1, dtype=torch.bool)
    for k in range(10):
        t = t.replace(t=torch.full_like(t.t, 0.01 * k))
        t, rows, _ = junctions.split_manyfold(t, params, pat, one, threshold=0.05, factor=2.0, min_threshold=0.0,
                                              new_length_factor=2.2, max_vertices=2)
        if rows[:, -1].any():
            break
    assert junctions.valences(t)[0, loose] == 3, f"not split after {k + 1} passes"
    assert (junctions.valences(t)[0, stable] == 4).all()
    topo.check_topology(t)


# ----------------------------------------------------------- invariants
def random_events(batch: int, rounds: int, seed: int = 0) -> dict[str, int]:
    """Random T1s, merges, forced splits and T2s on ``batch`` sheets, every invariant checked
    after each round. Returns the counts of each kind."""
    gen = torch.Generator().manual_seed(seed)
    t = tv.hex_sheet(6, 6, batch_size=batch, seed=list(range(batch)), z_noise=0.1)
    chi = topo.euler_characteristic(t)
    params = tv.Params()
    counts = {"t1": 0, "merge": 0, "split": 0, "t2": 0}
    for r in range(rounds):
        eligible = topo.eligible_edges(t) & (t.status == RUNNING).unsqueeze(1)
        score = torch.rand(eligible.shape, generator=gen, dtype=torch.float64).masked_fill(~eligible, -1)
        top = score.topk(6, dim=1)
        policy = "merge" if r % 3 == 2 else "intercalate"
        t, log = topo.transition(t, torch.where(top.values > 0, top.indices, -1), policy=policy)
        counts["t1" if policy == "intercalate" else "merge"] += len(log)
        force = torch.rand(t.vertex_alive.shape, generator=gen) < 0.5
        t, rows, _ = junctions.split_manyfold(t, params, None, torch.ones(batch, dtype=torch.bool), threshold=0.05,
                                              factor=2.0, min_threshold=0.0, new_length_factor=1.0, force=force)
        counts["split"] += int(rows[:, -1].sum())
        tri = (t.sides == 3) & (torch.rand(t.sides.shape, generator=gen) < 0.5)
        t, rows, _ = extrude(t, tri, max_events=4)
        counts["t2"] += int(rows[:, -1].sum())
        topo.check_topology(t, euler=chi)
        t = t.replace(status=torch.where(t.status == FAILED, RUNNING, t.status))
    return counts


def test_ten_thousand_random_events_on_64_sheets_keep_every_invariant():
    counts = random_events(batch=64, rounds=60)
    assert sum(counts.values()) >= 10_000 and min(counts.values()) > 300, counts


# ---------------------------------------------------- state and outputs
def test_resolve_run_resumed_from_its_trajectory_equals_uninterrupted(tmp_path: Path):
    """One sheet keeps its four-fold vertex, the other splits its own at once; the run
    resumed from a frame of its trajectory (with the controller state) ends as the whole."""
    (a, pa, _), (b, pb, _) = four_fold(4.0, 4.0, z_noise=0.05), four_fold(4.0, 0.2, z_noise=0.05)
    tissue, pat = tv.Tissue.stack([a, b]), tv.Pattern.stack([pa, pb])
    cfg = tv.DynamicsConfig(t_max=1e9, force_tol=1e-14, max_steps=80, check_every=20)
    path = tmp_path / "t.h5"
    with trajectory.TrajectoryWriter(path, every=20, source=pat) as rec:
        whole = tv.simulate(tissue, pat, cfg, topology=topo.T1Pass("resolve", pattern=pat), on_check=rec)
    tr = trajectory.Trajectory(path)
    state = state_at(tr, 2)
    assert valence_counts(state.tissue, 0)[4] == 1 and valence_counts(state.tissue, 1)[4] == 0
    rest = tv.simulate(state.tissue, tr.source(), cfg, topology=topo.T1Pass("resolve", pattern=pat), state=state)
    for f in dataclasses.fields(tv.Tissue):
        x, y = getattr(rest.tissue, f.name), getattr(whole.tissue, f.name)
        assert torch.equal(x, y) if isinstance(x, torch.Tensor) else x == y, f.name


def test_compaction_of_a_resolve_budding_run_equals_the_uncompacted_run():
    dyn = dataclasses.replace(budding.Config().dynamics, t_max=2.5, check_every=20, record_every=10)
    config = budding.Config(T=(1.0, 8.0), n_seeds=1, tissue=TINY, dynamics=dyn, save_geometry=False,
                            compact_every=0, topology=TopologyConfig(min_threshold=0.05, t2_area=0.05,
                                                                     junctions="resolve"))
    plain = budding.run(config)
    compacted = budding.run(dataclasses.replace(config, compact_every=40))
    cols = ["tissue", "outcome", "t_end", "step_end", "energy", "n_t1"]
    pd.testing.assert_frame_equal(plain["results"][cols], compacted["results"][cols], check_exact=True)
    ev = plain["events"]
    assert (ev["kind"] == "merge").any()
    pd.testing.assert_frame_equal(ev.reset_index(drop=True), compacted["events"].reset_index(drop=True))


def test_many_fold_vertices_survive_compaction_and_the_file_round_trips(tmp_path: Path):
    t, pat, _ = four_fold(4.0, 4.0, batch=3, z_noise=0.1)
    t, _ = topo.transition(t, [central_edge(t) + 1] * 3, policy="merge")
    assert valence_counts(t, 2)[4:] != [0, 0]
    sub = t.select([2, 0])
    assert valence_counts(sub, 0) == valence_counts(t, 2)
    tp = topo.T1Pass("resolve", pattern=pat.expand(3))
    tp.select([2, 0])
    assert tp.split_pattern.batch_size == 2
    path = tmp_path / "m.h5"
    trajectory.write_tissue(path, t, source=pat, run="final")
    back = trajectory.read_tissue(path, run="final")
    for f in dataclasses.fields(tv.Tissue):
        a, b = getattr(back, f.name), getattr(t, f.name)
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, f.name
    export.write_vtu(tmp_path / "m.vtu", t, b=2)
    mesh = export.read_mesh(tmp_path / "m.vtu")
    # the file keeps live vertices only (renumbered): the same polygons, corners and valences
    for p, q in zip(mesh.polygons(0), t.polygons(2), strict=True):
        torch.testing.assert_close(mesh.x[0, p], t.x[2, q].to(mesh.x.dtype), rtol=0, atol=1e-6)
    assert valence_counts(mesh) == valence_counts(t, 2)


# ----------------------------------------------------------- the setting
def test_the_junction_setting_picks_the_policy():
    assert TopologyConfig().junctions == "paper"
    assert TopologyConfig().build().policies == ("stochastic",)
    assert TopologyConfig(junctions="resolve").build().policies == ("resolve",)
    assert TopologyConfig(junctions="energy").build(pattern=tv.uniform_pattern(("outside", "patch"))).energy_rule \
        is not None
    with pytest.raises(tv.errors.ConfigError, match="junctions"):
        TopologyConfig(junctions="magic")


def test_a_short_edge_is_judged_by_the_vertex_its_merge_would_make():
    """The splits of the vertex a short edge would merge into, rated before the merge
    (:func:`junctions.merged_stars`), are those of the merged vertex: the same rates to the
    edge's length; an edge whose merge would split straight back is left alone."""
    t = tv.hex_sheet(6, 6, type_names=TYPES, z_noise=0.1)
    e = central_edge(t)
    A, B, C, D = four_cells(t, e)
    ty = t.cell_type.clone()
    ty[:, [A, B]], ty[:, [C, D]] = 1, 2
    t = t.replace(cell_type=ty)
    i, j = t.edge_vertices[0, e].long().tolist()
    x = t.x.clone()
    mid = 0.5 * (x[0, i] + x[0, j])
    x[0, i], x[0, j] = mid + 1e-7 * (x[0, i] - mid), mid + 1e-7 * (x[0, j] - mid)
    t = t.replace(x=x)
    short = torch.zeros(1, t.n_edges, dtype=torch.bool)
    short[0, e] = True
    for s_ab, s_cd, back in ((0.2, 4.0, True), (4.0, 0.2, False)):
        pat = tv.Pattern.build(TYPES, tension={("ab", "ab"): s_ab, ("cd", "cd"): s_cd})
        params = pat.resolve(t)
        before = junctions.merged_stars(t, short)
        junctions.split_rates(t, params, pat, before)
        merged, _ = topo.transition(t, [e], policy="merge")
        after = junctions._stars(merged, junctions.manyfold(merged), 8, 8)
        junctions.split_rates(merged, pat.resolve(merged), pat, after)
        w0, w1 = before["w"][0, 0], after["w"][0, 0]
        torch.testing.assert_close(w0[torch.isfinite(w0)].sort().values, w1[torch.isfinite(w1)].sort().values,
                                   rtol=1e-5, atol=1e-5)
        assert bool(junctions.restoring(t, params, pat, short)[0, e]) == back


def test_no_host_sync_in_the_resolve_pass():
    """The ``"resolve"`` pass on its GPU path (no host-side test, fixed shapes) queues its
    work without a host sync between two checks of the budding loop (the stand-in
    accelerator of tests/test_host_sync.py), with merges and splits in the window."""
    import test_host_sync as hs

    from torchvertex.dynamics import RunState, integrate

    config = budding.Config(T=(8.0,), n_seeds=2, f=0.5, compare_2d=False, tissue=hs._TINY, dynamics=hs._DYNAMICS,
                            device=str(hs.DEVICE), topology=TopologyConfig(min_threshold=0.05, t2_area=0.05,
                                                                           junctions="resolve"))
    cfg = config.dynamics
    with hs.stand_in_accelerator() as acc:
        ens = budding.ensemble_of(config)
        topo_pass = ens.topology
        topo_pass.skip_idle = False
        topo_pass.flush_every = 100 * cfg.check_every
        state = integrate(RunState.start(ens.tissue, cfg), ens.source, cfg, ens.ext, topo_pass, until=cfg.check_every)
        topo_pass.take_events()
        acc.recording = True
        state = integrate(state, ens.source, cfg, ens.ext, topo_pass, until=state.step + cfg.check_every)
        acc.recording = False
        events = topo_pass.take_events()
    syncs = collections.Counter(str(s) for s in acc.syncs)
    assert not syncs, "\n".join(f"{n} x {s}" for s, n in syncs.most_common())
    assert {"merge", "split"} <= set(events["kind"])


def test_a_star_wider_than_the_walks_is_no_candidate():
    t, pat, _ = four_fold(1.0, 1.0)
    v = int(torch.nonzero(junctions.valences(t)[0] == 4)[0])
    short = t.edge_alive & (t.edge_vertices.long() == v).any(-1)  # the four edges at the four-fold vertex
    assert not bool(junctions.restoring(t, pat.resolve(t), pat, short, 8, max_valence=4).any())


@pytest.mark.slow  # eight Fig. 6 runs to closure, about 20-60 s on one core
def test_the_fig6_runs_at_c0_close_without_a_failure_under_resolve(tmp_path: Path):
    """The Fig. 6 case (§8 sheet, f = 0.5, T = 5.5, c = 0, 8 seeds, t ≤ 40) under
    ``resolve``: seed 7 failed (cell area collapsed at t = 22.3) while the pass took the
    first many-fold vertices by id; now every run closes, with a repeat fraction under 1/2."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments" / "junction_policy"))
    from run import storm_measures

    base = budding.Config()
    config = dataclasses.replace(
        base, T=(5.5,), f=0.5, c=(0.0,), n_seeds=8, compare_2d=False,
        tissue=dataclasses.replace(base.tissue, nx=20, ny=23, patch_radius=3.1, z_noise=0.1),
        topology=dataclasses.replace(base.topology, junctions="resolve"),
        dynamics=dataclasses.replace(base.dynamics, t_max=40.0, max_steps=12_000, check_every=50, dt_max=0.03,
                                     max_step=0.03, compile=False))
    result = budding.run(config, out_dir=tmp_path)
    res = result["results"]
    assert set(res["outcome"]) <= {"pinched", "closed_flat"}, res[["seed", "outcome", "reason", "t_end"]]
    assert storm_measures(result["events"])["repeat_fraction"].median() < 0.5


@pytest.mark.parametrize("setting", [{"policy": "intercalate"}, {"energy_rule": True}, {"merge_after": 3}])
def test_a_paper_rule_setting_under_resolve_is_refused_by_name(setting):
    """Under ``junctions = resolve`` the paper rule's ``policy``, ``energy_rule`` and
    ``merge_after`` are not used; set, they are refused by name, not silently dropped."""
    name = next(iter(setting))
    with pytest.raises(ConfigError, match=f"topology.{name} = .*junctions=paper"):
        TopologyConfig(junctions="resolve", **setting)
    TopologyConfig(junctions="paper", **setting)
