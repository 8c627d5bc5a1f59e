"""Growth, cycle clocks, divisions in the dynamics and apoptosis (torchvertex.growth, T1Pass(life=...))."""

from __future__ import annotations

import math

import pytest
import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.errors import ConfigError
from torchvertex.extrusion import extrude
from torchvertex.geometry import tissue_geometry
from torchvertex.growth import GrowthConfig, LifeCycle, start_apoptosis
from torchvertex.tissue import RUNNING
from torchvertex.topology.division import divide
from torchvertex.topology.invariants import check_topology, euler_characteristic
from torchvertex.trajectory import read_tissue, write_tissue

G = math.log(2) / 3.0  # doubling in one mean cycle


def flat_sheet(nx: int = 5, ny: int = 5, batch: int = 1, seed: int | list[int] = 0, capacity: int = 60) -> tv.Tissue:
    """A 2D-confined sheet with a free boundary and spare slots."""
    t = tv.hex_sheet(nx, ny, batch_size=batch, seed=seed, max_sides=16)
    free = torch.ones_like(t.free)
    free[..., 2] = False
    return t.replace(free=free).with_capacity(capacity)


def living(sheet: tv.Tissue, **kw: object) -> tuple[tv.Pattern, tv.Tissue]:
    kw = {"growth_rate": {"outside": G, "patch": G}, "trigger": "clock",
          "cycle_mean": {"outside": 3.0, "patch": 3.0}, "direction": "random", **kw}
    pattern = tv.uniform_pattern(sheet.type_names, sigma=0.2, b=0.05).with_life(GrowthConfig(**kw))
    return pattern, pattern.life.start(sheet)


def same_bits(a: tv.Tissue, b: tv.Tissue) -> bool:
    for name, v in vars(a).items():
        w = getattr(b, name)
        if isinstance(v, torch.Tensor):
            if v.is_floating_point():
                v, w = v.view(torch.int64), w.view(torch.int64)
            if not torch.equal(v, w):
                return False
    return True


def test_config_errors_name_the_field():
    for kw, field in ((dict(trigger="often"), "growth.trigger"), (dict(growth_rate={"patch": -1.0}), "growth_rate"),
                      (dict(trigger="clock"), "growth.cycle_mean"),
                      (dict(cycle_distribution="gamma", cycle_shape=2.5), "growth.cycle_shape"),
                      (dict(axis=(0, 0, 0)), "growth.axis"), (dict(apoptosis_contractility=0.5),
                                                             "growth.apoptosis_contractility"),
                      (dict(min_sides=2), "growth.min_sides"), (dict(direction="diagonal"), "growth.direction")):
        with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
            GrowthConfig(**kw)
    with pytest.raises(ConfigError, match="names cell type 'stem'"):
        tv.uniform_pattern(("cell",)).with_life(GrowthConfig(growth_rate={"stem": 0.1}))


def test_growth_raises_A0_exponentially_or_linearly_from_half_the_mother():
    sheet = flat_sheet(3, 3)
    sheet = sheet.replace(cell_type=(torch.arange(sheet.n_cells) % 2).unsqueeze(0))
    for law, grow in (("exponential", lambda x: math.exp(0.3 * x)), ("linear", lambda x: 1 + 0.3 * x)):
        pattern = tv.uniform_pattern(sheet.type_names, A0=2.0).with_life(
            GrowthConfig(growth_rate={"outside": 0.3}, growth_law=law))
        t = sheet.replace(t=torch.tensor([2.5], dtype=sheet.dtype))
        A0 = pattern.resolve(t).A0
        outside = (t.cell_type == 0) & t.cell_alive
        torch.testing.assert_close(A0[outside], torch.full_like(A0[outside], 2.0 * grow(2.5)), rtol=1e-14, atol=0)
        patch = A0[(t.cell_type == 1) & t.cell_alive]
        assert patch.numel() > 0 and (patch == 2.0).all()  # no growth rate: A0 as the table's
        # a division at t = 2.5: both daughters start from half the mother's A0 and grow from there
        want = torch.zeros(1, t.n_cells, dtype=torch.bool)
        want[0, 0] = True
        new, div = divide(t, want, "long")
        new = pattern.life.born(t, new, div.divided, div.daughter, want)
        d = int(div.daughter[0, 0])
        later = new.replace(t=torch.tensor([3.5], dtype=t.dtype))
        A0 = pattern.resolve(later).A0[0]
        for c in (0, d):
            assert float(new.cell_birth[0, c]) == 2.5 and int(new.n_div[0]) == 1
            assert math.isclose(float(A0[c]), 2.0 * grow(2.5) / 2 * grow(1.0), rel_tol=1e-14)


def test_cycle_durations_follow_the_named_distribution():
    types = torch.zeros(1, 20000, dtype=torch.long)
    for dist, shape, cv in (("gamma", 4, 0.5), ("lognormal", 0.3, math.sqrt(math.exp(0.09) - 1)),
                            ("exponential", 1, 1.0), ("fixed", 1, 0.0)):
        life = LifeCycle.build(GrowthConfig(trigger="clock", cycle_mean={"cell": 2.0}, cycle_distribution=dist,
                                            cycle_shape=shape), ("cell",), torch.ones(1, 1, dtype=torch.float64))
        seed = torch.tensor([7])
        u = tv.rng.uniform(seed, torch.tensor([0]), (20000, life.config.draws), torch.float64)
        d = life.durations(types, u)[0]
        assert abs(float(d.mean()) - 2.0) < 0.03, dist
        assert abs(float(d.std() / d.mean()) - cv) < 0.02, dist
    rate = LifeCycle.build(GrowthConfig(trigger="rate", division_rate={"cell": 0.5}), ("cell",),
                           torch.ones(1, 1, dtype=torch.float64))
    assert math.isclose(float(rate.cycle_mean[0]), 2.0)  # Poisson in time: exponential waits of mean 1/rate


def run(sheet: tv.Tissue, pattern: tv.Pattern, t_max: float, min_threshold: float = 0.02, **kw: object
        ) -> tuple[tv.SimResult, topo.T1Pass]:
    tp = topo.T1Pass("intercalate", t2_area=0.2, life=pattern.life, min_threshold=min_threshold, **kw)
    cfg = tv.DynamicsConfig(t_max=t_max, dt_max=0.02, min_area=0.0, record_every=10)
    return tv.simulate(sheet, pattern, cfg, topology=tp), tp


def test_divisions_in_the_dynamics_are_logged_counted_and_keep_the_mesh():
    pattern, sheet = living(flat_sheet(5, 5, batch=2, seed=[1, 2]))
    chi = euler_characteristic(sheet)
    r, tp = run(sheet, pattern, 2.0, debug=True)
    t = r.tissue
    check_topology(t, chi)
    ev = tp.events()
    div = ev[ev["kind"] == "division"]
    assert (t.n_div > 5).all() and len(div) == int(t.n_div.sum())
    assert (t.cell_alive.sum(1) == 25 + t.n_div - t.n_t2).all()
    assert set(topo.t1pass.LIFE_COLUMNS) <= set(ev.columns)
    assert (div["daughter"] >= 25).all() and (div["gained_a"] == div["cell"]).all()
    assert ((div[["dx", "dy"]] ** 2).sum(axis=1) - 1).abs().max() < 1e-12 and (div["dz"] == 0).all()
    ts = r.timeseries
    assert {"n_div", "n_apoptosis", "n_cells"} <= set(ts.columns)
    last = ts.groupby("tissue").tail(1)
    assert last["n_div"].tolist() == t.n_div.tolist() and last["n_cells"].tolist() == t.cell_alive.sum(1).tolist()
    assert ts.groupby("tissue")["n_cells"].apply(lambda s: s.is_monotonic_increasing).all()
    # every divided cell was due: its clock is in the future again, and it was born at a division
    born = t.cell_birth > 0
    assert (t.cell_division[born] > t.cell_birth[born]).all()


@pytest.mark.parametrize("every", [1, 4])
def test_a_batch_equals_single_runs_bit_for_bit_with_divisions(every):
    pattern, sheet = living(flat_sheet(4, 4, batch=3, seed=[5, 6, 7]))
    both, tp = run(sheet, pattern, 1.5, divide_every=every)
    assert (both.tissue.n_div > 0).all()
    for b in range(3):
        one, tp1 = run(sheet.select([b]), pattern, 1.5, divide_every=every)
        assert same_bits(one.tissue, both.tissue.select([b])), b
        ev, ev1 = tp.events(), tp1.events()
        assert ev[ev["tissue"] == b].drop(columns="tissue").reset_index(drop=True).equals(
            ev1.drop(columns="tissue").reset_index(drop=True))


def test_living_state_survives_compaction_and_a_trajectory_frame(tmp_path):
    pattern, sheet = living(flat_sheet(4, 4, batch=2, seed=[3, 4]))
    r, _ = run(sheet, pattern, 1.0)
    t = r.tissue
    assert torch.isfinite(t.cell_division[t.cell_alive]).all() and (t.cell_growth[t.cell_alive] < 1).any()
    write_tissue(tmp_path / "f.h5", t, source=pattern)
    back = read_tissue(tmp_path / "f.h5")
    assert same_bits(back, t)
    assert same_bits(t.select([1]), tv.Tissue.stack([t.select([0]), t.select([1])]).select([1]))
    # resumed from the frame, the run goes on as the uninterrupted one
    go = back.replace(status=torch.full_like(back.status, RUNNING))
    a, _ = run(go, pattern, 1.5)
    b, _ = run(t.replace(status=torch.full_like(t.status, RUNNING)), pattern, 1.5)
    assert same_bits(a.tissue, b.tissue)


def test_apoptosis_shrinks_the_cell_until_t2_removes_it_and_logs_it():
    sheet = flat_sheet(5, 5, capacity=4)
    pattern = tv.uniform_pattern(sheet.type_names, sigma=0.2, b=0.05).with_life(
        GrowthConfig(apoptosis_time=2.0, apoptosis_contractility=20.0))
    centre = 12
    dying = torch.zeros(1, sheet.n_cells, dtype=torch.bool)
    dying[0, centre] = True
    t = start_apoptosis(sheet, dying, torch.tensor([0.5], dtype=sheet.dtype))
    p = pattern.resolve(t.replace(t=torch.tensor([1.5], dtype=t.dtype)))
    assert math.isclose(float(p.A0[0, centre]), 1.5 * math.sqrt(3) * 0.5, rel_tol=1e-14)
    assert math.isclose(float(p.b[0, centre]), 0.05 * (1 + 19 * 0.5), rel_tol=1e-14) and float(p.b[0, 0]) == 0.05
    r, tp = run(t, pattern, 4.0, min_threshold=0.05)
    ev = tp.events()
    apo = ev[ev["kind"] == "apoptosis"]
    assert apo["cell"].tolist() == [centre] and int(r.tissue.n_apoptosis[0]) == 1
    assert not bool(r.tissue.cell_alive[0, centre]) and int(r.tissue.n_t2[0]) == 1
    t2 = ev[ev["kind"] == "t2"]
    assert t2["cell"].tolist() == [centre] and float(t2["time"].iloc[0]) == float(apo["time"].iloc[0])
    assert int(r.tissue.n_t1[0]) >= 3  # a hexagon becomes a triangle by T1s before the T2
    assert r.timeseries["n_apoptosis"].iloc[-1] == 1


def test_a_runner_job_with_a_life_cycle_reports_its_divisions_apoptoses_and_cells(tmp_path):
    import pandas as pd

    from torchvertex.results import STANDARD_COLUMNS
    from torchvertex.runner import Ensemble, run_ensemble

    pattern, sheet = living(flat_sheet(5, 5, batch=2, seed=[1, 2]), apoptosis_time=2.0,
                            apoptosis_contractility=20.0)
    dying = torch.zeros(2, sheet.n_cells, dtype=torch.bool)
    dying[0, 12] = True
    sheet = start_apoptosis(sheet, dying, torch.zeros(2, dtype=sheet.dtype))
    tp = topo.T1Pass("intercalate", t2_area=0.2, life=pattern.life, min_threshold=0.05)
    table = pd.DataFrame({"tissue": [0, 1], "seed": [1, 2]})
    cfg = tv.DynamicsConfig(t_max=4.0, dt_max=0.02, min_area=0.0, record_every=10, check_every=50)
    sol = run_ensemble(Ensemble(sheet, pattern, table, topology=tp), cfg, tmp_path)
    res = pd.read_parquet(tmp_path / "results.parquet")
    assert list(res.columns)[:len(table.columns) + len(STANDARD_COLUMNS)] == [*table.columns, *STANDARD_COLUMNS]
    assert STANDARD_COLUMNS[-3:] == ["n_div", "n_apoptosis", "n_cells"]
    t = sol.state.tissue
    assert res["n_div"].tolist() == t.n_div.tolist() and (res["n_div"] > 5).all()
    assert res["n_apoptosis"].tolist() == [1, 0]
    assert res["n_cells"].tolist() == (25 + res["n_div"] - res["n_t2"]).tolist()


def test_the_pass_refuses_clocks_that_were_never_started():
    sheet = flat_sheet(3, 3)
    pattern = tv.uniform_pattern(sheet.type_names).with_life(
        GrowthConfig(trigger="clock", cycle_mean={"outside": 1.0}))
    with pytest.raises(ConfigError, match="life.start"):
        tv.simulate(sheet, pattern, tv.DynamicsConfig(t_max=0.1), topology=topo.T1Pass(life=pattern.life))


def test_area_trigger_divides_the_cells_that_reach_the_area():
    sheet = flat_sheet(4, 4)
    area = tissue_geometry(sheet).area[0]
    pattern, t = living(sheet, trigger="area", division_area={"outside": float(area.max()) * 1.2})
    r, tp = run(t, pattern, 1.0)
    ev = tp.events()
    div = ev[ev["kind"] == "division"]
    assert len(div) > 0 and (div["cell_type"] == 0).all()


def random_mix(B: int, steps: int, seed: int) -> tuple[int, int, int]:
    """Random divisions, T1s, merges and T2s on B sheets, every invariant checked after each."""
    t = tv.hex_sheet(5, 5, z_noise=0.05, batch_size=B, seed=list(range(B)), max_sides=14).with_capacity(100 * steps)
    chi = euler_characteristic(t)
    gen = torch.Generator().manual_seed(seed)
    n_div = n_t2 = 0
    for k in range(steps):
        want = (torch.rand(B, t.n_cells, generator=gen) < 0.3) & t.cell_alive
        t, ev = divide(t, want, ("random", "long", "short")[k % 3])
        n_div += int(ev.divided.sum())
        check_topology(t, chi)
        edges = torch.randint(0, t.n_edges, (B, 6), generator=gen)
        t, _ = tv.transition(t, torch.where(t.edge_alive.gather(1, edges), edges, -1),
                             policy="merge" if k % 4 == 3 else "intercalate")
        check_topology(t, chi)
        tri = (t.sides == 3) & t.cell_alive & (torch.rand(B, t.n_cells, generator=gen) < 0.5)
        t, rows, _ = extrude(t, tri, 8, 3, 12)
        n_t2 += int(rows[:, -1].sum())
        check_topology(t, chi)
    assert (t.status == RUNNING).all()
    return n_div, n_t2, int(t.n_t1.sum())


def test_random_divisions_t1s_merges_and_t2s_keep_every_invariant():
    n_div, n_t2, n_t1 = random_mix(16, 6, seed=1)
    assert n_div >= 600 and n_t2 > 0 and n_t1 > 0


@pytest.mark.slow
def test_ten_thousand_random_divisions_on_64_sheets_keep_every_invariant():
    n_div, n_t2, n_t1 = random_mix(64, 13, seed=2)
    assert n_div >= 10_000 and n_t2 > 0 and n_t1 > 0


@pytest.mark.slow
def test_a_sheet_grows_from_100_to_1000_cells_in_one_run():
    """100 -> 1000+ cells on a cycle of 30 in one run (61 s here; 123 s with the CPU shared). Without
    boundary T1s and T2s (``free_boundary=False``) it failed at t = 69.5 (520 cells) with a
    step size underflow: an edge from the free edge into the sheet had shrunk to 1e-7 and a
    T1 needed both of its vertices interior (docs/physics.md §3.1)."""
    # a cycle of 30 against the sheet's relaxation: with a cycle of 3 the free edge cannot
    # follow the growth against the vertices' friction, cells fall to a third of their A0
    # and a fifth of the divisions end in a T2 (benchmarks/bench_growth.py's figures)
    T = 30.0
    pattern, sheet = living(flat_sheet(10, 10, capacity=1100), growth_rate={"outside": math.log(2) / T},
                            cycle_mean={"outside": T})
    chi = euler_characteristic(sheet)
    tp = topo.T1Pass("intercalate", t2_area=0.2, life=pattern.life, min_threshold=0.02, free_boundary=True)
    cfg = tv.DynamicsConfig(t_max=3.6 * T, dt_max=0.1, min_area=0.0, stall_fraction=None)
    r = tv.simulate(sheet, pattern, cfg, topology=tp)
    t = r.tissue
    check_topology(t, chi)
    assert int(t.cell_alive.sum()) >= 1000 and r.outcomes == ["max_time"]
    ev = tp.events()
    assert len(ev.query("kind == 'division'")) == int(t.n_div[0])
    t1 = ev.query("kind == 't1'")
    at_edge = (t1[["lost_a", "lost_b", "gained_a", "gained_b"]] < 0).any(axis=1)
    assert at_edge.sum() > 0 and (~at_edge).sum() > 0  # both kinds of T1 took place
    assert int(t.cell_alive.sum()) == 100 + int(t.n_div[0]) - int(t.n_t2[0])


def test_the_division_step_and_the_growth_modifier_make_no_host_sync():
    """On the stand-in accelerator of tests/test_host_sync.py the pass's division step (as on
    an accelerator: no skip) and the pattern's growth and apoptosis modifier queue their work
    without one host read."""
    from test_host_sync import DEVICE, OnDevice, stand_in_accelerator

    with stand_in_accelerator() as acc:
        t = tv.hex_sheet(5, 5, batch_size=2, seed=[0, 1], device=str(DEVICE)).with_capacity(30)
        assert isinstance(t.x, OnDevice)
        cfg = GrowthConfig(growth_rate={"outside": G}, trigger="clock", cycle_mean={"outside": 0.5},
                           direction="random", apoptosis_rate={"outside": 0.1})
        pattern = tv.uniform_pattern(t.type_names, device=str(DEVICE)).with_life(cfg)
        t = pattern.life.start(t)
        tp = topo.T1Pass(life=pattern.life, skip_idle=False)
        tp.validate(t)  # as the pass's first call does: the policy codes' one copy to the device
        acc.recording = True
        for _ in range(3):
            t = t.replace(t=t.t + 0.5)
            pattern.resolve(t)
            t = tp._divide(t, skip=False)
        acc.recording = False
        n_div = t.n_div.inner.clone()
    assert not acc.syncs, [str(s) for s in acc.syncs]
    assert bool((n_div > 0).all())
