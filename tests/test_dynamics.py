"""Overdamped dynamics, the FIRE relaxer, batching and failures."""

import math

import numpy as np
import torch

import torchvertex as tv
from torchvertex.tissue import EQUILIBRATED, FAILED, MAX_TIME, REASON_AREA, REASON_NAN


def noisy(nx=5, ny=5, seed=0, amp=0.05, batch=1):
    t = tv.hex_sheet(nx, ny, batch_size=batch, seed=seed, z_noise=amp)
    g = torch.Generator().manual_seed(seed)
    x = t.x + amp * torch.randn(t.x.shape, generator=g, dtype=t.dtype) * t.free
    return t.replace(x=x)


def test_energy_never_increases_with_constant_parameters():
    t = noisy(6, 6, amp=0.1)
    for integ in ("euler", "heun"):
        cfg = tv.DynamicsConfig(integrator=integ, t_max=3.0, record_every=1, dt_max=0.05)
        r = tv.simulate(t, tv.Params(c=0.05), cfg)
        e = r.timeseries["energy"].to_numpy()
        assert len(e) > 20
        assert np.all(np.diff(e) <= 1e-12 * abs(e[0])), integ
        assert e[-1] < e[0]


def test_relaxer_and_dynamics_reach_the_same_equilibrium():
    t = noisy(4, 4, amp=0.08)
    p = tv.Params(c=0.3, sigma=0.8)
    relaxed = tv.relax(t, p, tv.FireConfig(force_tol=1e-8))
    assert int(relaxed.status[0]) == EQUILIBRATED
    for integ in ("euler", "heun"):
        cfg = tv.DynamicsConfig(integrator=integ, t_max=2e3, force_tol=1e-8, dt_max=1.0)
        r = tv.simulate(t, p, cfg)
        assert r.outcomes == ["equilibrated"], integ
        assert (r.tissue.x - relaxed.x).abs().max() < 1e-6
        assert abs(float(tv.energy(r.tissue, p) - tv.energy(relaxed, p))) < 1e-10


def test_batch_equals_single_runs():
    seeds = [3, 4, 5]
    singles = [noisy(4, 4, seed=s, amp=0.1) for s in seeds]
    pats = [tv.uniform_pattern(("outside", "patch"), sigma=s, c=0.01 * k) for k, s in enumerate((0.6, 1.0, 1.3))]
    batch = tv.Tissue.stack(singles)
    pat = tv.Pattern.stack(pats)
    e_b, f_b = tv.energy_and_forces(batch, pat)
    cfg = tv.DynamicsConfig(integrator="heun", t_max=0.5, record_every=2)
    rb = tv.simulate(batch, pat, cfg)
    for k, (s, p) in enumerate(zip(singles, pats)):
        e, f = tv.energy_and_forces(s, p)
        assert torch.equal(e[0], e_b[k]) and torch.equal(f[0], f_b[k])
        r = tv.simulate(s, p, cfg)
        assert torch.allclose(r.tissue.x[0], rb.tissue.x[k], rtol=0, atol=1e-13)
        assert float(r.tissue.t[0]) == float(rb.tissue.t[k])
    # each tissue had its own adaptive clock
    first = rb.timeseries.groupby("tissue").dt.first()
    assert first.nunique() > 1


def test_stretched_sheet_interior_stays_flat():
    t = tv.hex_sheet(6, 6, stretch=1.04, z_noise=1e-3, seed=2)
    relaxed = tv.relax(t, tv.Params(), tv.FireConfig(force_tol=1e-9))
    assert float(tv.max_height(relaxed)[0]) < 1e-7


def test_failing_tissue_is_marked_and_the_rest_continue():
    base = [noisy(4, 4, seed=s, amp=0.05) for s in (1, 2, 3)]
    batch = tv.Tissue.stack(base)
    ext = torch.zeros_like(batch.x)
    ext[1, int(torch.nonzero(batch.free[1, :, 0])[0]), 0] = float("nan")
    # tissue 2 starts with one crushed cell (area below min_area)
    x = batch.x.clone()
    loop = batch.loops[2, 5, :6]
    centre = x[2, loop].mean(0)
    x[2, loop] = centre + 1e-3 * (x[2, loop] - centre)
    batch = batch.replace(x=x)
    cfg = tv.DynamicsConfig(t_max=1.0)
    r = tv.simulate(batch, tv.Params(), cfg, ext=ext)
    assert r.tissue.status.tolist() == [MAX_TIME, FAILED, FAILED]
    assert r.tissue.reason[1] == REASON_NAN and r.tissue.reason[2] == REASON_AREA
    alone = tv.simulate(base[0], tv.Params(), cfg)
    assert torch.allclose(alone.tissue.x[0], r.tissue.x[0], atol=1e-13)
    assert set(r.timeseries.tissue) == {0, 1, 2}


def test_convergence_order_of_fixed_step_integrators():
    t = noisy(3, 3, amp=0.1)
    p = tv.Params(c=0.05)
    T = 0.1

    def run(integ, dt):
        cfg = tv.DynamicsConfig(integrator=integ, dt0=dt, dt_min=dt, dt_max=dt, max_step=1e9, atol=1e9,
                                t_max=T, force_tol=1e-14)
        return tv.simulate(t, p, cfg).tissue.x

    ref = run("heun", 5e-4)
    for integ, order in (("euler", 1), ("heun", 2)):
        errs = [float((run(integ, dt) - ref).abs().max()) for dt in (0.02, 0.01, 0.005)]
        slopes = [math.log2(errs[i] / errs[i + 1]) for i in range(2)]
        assert all(abs(s - order) < 0.25 for s in slopes), (integ, slopes)


def test_external_force_pulls_vertices():
    t = tv.hex_sheet(5, 5)
    right = t.x[0, :, 0] > t.x[0, :, 0].max() - 1e-9
    t = tv.constrain(t, torch.nonzero(right).flatten(), "x")
    ext = torch.zeros_like(t.x)
    ext[0, right, 0] = 3.0
    r = tv.simulate(t, tv.Params(), tv.DynamicsConfig(t_max=2.0), ext=ext)
    assert float(r.tissue.x[0, right, 0].min()) > float(t.x[0, right, 0].min()) + 1e-3
    assert torch.equal(r.tissue.x[0, right, 1], t.x[0, right, 1])


def test_crushed_cell_can_be_a_collapse_outcome():
    t = noisy(4, 4, seed=1, amp=0.05)
    x = t.x.clone()
    loop = t.loops[0, 5, :6]
    centre = x[0, loop].mean(0)
    x[0, loop] = centre + 1e-3 * (x[0, loop] - centre)
    t = t.replace(x=x)
    r = tv.simulate(t, tv.Params(), tv.DynamicsConfig(t_max=1.0, area_outcome="collapsed"))
    assert r.outcomes == ["collapsed"] and int(r.tissue.reason[0]) == REASON_AREA
    try:
        tv.DynamicsConfig(area_outcome="crushed")
    except tv.ConfigError as err:
        assert "area_outcome" in str(err)
    else:
        raise AssertionError("a bad area_outcome was accepted")


def test_topology_jumps_do_not_count_as_stiffness():
    """A velocity jump made by a topology change must not shrink the next steps (T1 storms)."""
    t = noisy(5, 5, seed=4, amp=0.05)
    k = int(torch.nonzero(t.free[0, :, 0])[0])

    def flip(tissue, params):  # a "topology change" every step: vertex k moves a hair, its force flips
        x = tissue.x.clone()
        x[:, k, 2] += 1e-12
        return tissue.replace(x=x, n_t1=tissue.n_t1 + 1)

    def ext(tissue):
        f = torch.zeros_like(tissue.x)
        f[:, k, 0] = 2.0 * (tissue.n_t1 % 2).to(tissue.dtype) - 1.0
        return f

    cfg = tv.DynamicsConfig(t_max=0.5, dt_max=0.01, max_step=0.01, record_every=1)
    r = tv.simulate(t, tv.Params(), cfg, ext=ext, topology=flip)
    dts = r.timeseries["dt"].to_numpy()[5:]
    assert dts.min() > 1e-3, dts.min()


def test_compiled_step_tensors_equal_the_eager_ones():
    """``compile`` runs the Euler update and the end of a step (stiffness, status) compiled
    (``dynamics._fused``): the same statuses and reasons as eager, positions, clocks and
    steps to rounding, on a batch with a stuck, a non-finite, an equilibrated and a timed-out
    tissue, and a compacted batch reuses the compiled code."""
    from torchvertex import dynamics as dyn
    from torchvertex.tissue import RUNNING

    g = torch.Generator().manual_seed(0)
    B, V = 6, 40
    x, v = torch.randn(B, V, 3, generator=g, dtype=torch.float64), torch.randn(B, V, 3, generator=g,
                                                                               dtype=torch.float64)
    v[1] *= 1e9  # a step below dt_min: stuck
    v[3] *= 1e-9  # force below tol: equilibrated
    t = torch.tensor([0.0, 0.1, 0.2, 0.3, 9.999, 0.5], dtype=torch.float64)
    dt = torch.full((B,), 1e-3, dtype=torch.float64)
    status = torch.full((B,), RUNNING, dtype=torch.long)
    status[5] = FAILED
    reason = torch.zeros(B, dtype=torch.long)
    stiffness = torch.tensor([math.nan, 2.0, 50.0, 0.0, 1.0, 3.0], dtype=torch.float64)
    limits = (1e-7, 1e-2, 0.01, 1.0)
    seen: set[int] = set()
    for rows in (slice(None), slice(0, 4)):  # then a compacted batch: no recompile
        args = (x[rows], t[rows], dt[rows], status[rows], reason[rows], v[rows], stiffness[rows], *limits)
        with torch._dynamo.config.patch(error_on_recompile=rows != slice(None)):
            fused = dyn._fused(dyn._euler_step, *args)
        eager = dyn._euler_step(*args)
        for a, b in zip(fused, eager):
            assert torch.allclose(a, b, rtol=1e-14, atol=0) if a.is_floating_point() else torch.equal(a, b)
        x1, t1 = eager[0], eager[1]
        energy = torch.ones_like(t1)
        energy[2] = math.nan
        accept = torch.tensor([True, False, True, True, True, False])[rows]
        nxt = torch.arange(8).repeat(B, 1)[rows]
        rewired = nxt.clone()
        rewired[2, :2] = rewired[2, [1, 0]]  # the pass changed tissue 2's topology: its stiffness is kept
        rest = (x1, v[rows] * 0.5, accept, stiffness[rows], eager[3], eager[4], t1, energy, v[rows] * 1e-3,
                torch.full_like(t1, 0.1), None, x1.clone(), nxt, rewired, 1e-3, 1e-5 * 1e-3 * 10, 10.0, FAILED)
        with torch._dynamo.config.patch(error_on_recompile=rows != slice(None)):
            fused = dyn._fused(dyn._settle, x[rows], v[rows], *rest)
        eager = dyn._settle(x[rows], v[rows], *rest)
        assert torch.allclose(fused[0], eager[0], rtol=1e-14, atol=0, equal_nan=True)
        assert eager[0][1] == stiffness[1] and eager[0][2] == stiffness[2]  # not accepted; rewired
        assert eager[0][3] != stiffness[3]  # accepted, unchanged: a new estimate
        assert torch.equal(fused[1], eager[1]) and torch.equal(fused[2], eager[2])
        if rows == slice(None):
            seen = set(eager[1].tolist())
    assert seen == {RUNNING, FAILED, EQUILIBRATED, MAX_TIME}  # every branch taken in the full batch


def test_relax_marks_a_spent_step_budget_max_steps():
    from torchvertex.tissue import MAX_STEPS

    t = tv.Tissue.stack([noisy(4, 4, seed=1, amp=0.1), tv.hex_sheet(4, 4)])
    t = t.replace(status=torch.tensor([0, MAX_TIME]))
    out = tv.relax(t, tv.Params(), tv.FireConfig(max_steps=10, check_every=5, force_tol=1e-12))
    assert out.status.tolist() == [MAX_STEPS, MAX_TIME]  # the stopped tissue is left as it was
    assert not torch.equal(out.x[0], t.x[0]) and torch.equal(out.x[1], t.x[1])
    done = tv.relax(noisy(4, 4, seed=1, amp=0.1), tv.Params(), tv.FireConfig(force_tol=1e-8))
    assert int(done.status[0]) == EQUILIBRATED
