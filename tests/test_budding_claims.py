"""The budding claims the experiment READMEs make, on the tiny sheet (10 x 11 hexagons,
a 2.1-spacing patch; the default main job's sheet): low T equilibrates flat, a moderate T
buckles the patch out of the plane below its flat 2D twin's energy, a high T closes the
ring and pinches a bud off in some seeds (3 of 6 in the run this was written against), and no tissue fails."""

from __future__ import annotations

import pytest

from torchvertex.dynamics import DynamicsConfig
from torchvertex.errors import ConfigError
from torchvertex.settings import SheetConfig, TopologyConfig
from torchvertex.studies import budding


@pytest.fixture(scope="module")
def runs():
    cfg = budding.Config(
        T=(1.0, 2.0, 4.5, 8.0), n_seeds=3, c=0.0, f=0.5, compare_2d=True,
        tissue=SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3, max_sides=16),
        dynamics=DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=25.0, force_tol=1e-3,
                                min_area=1e-4, record_every=50, check_every=50),
        save_geometry=False)
    return budding.run(cfg)["results"]


def test_low_tension_equilibrates_flat_without_rearrangements(runs):
    low = runs[runs["T"] == 1.0]
    assert (low["outcome"] == "equilibrated").all()
    assert (low["bud_height"] < 0.05).all() and (low["n_t1"] == 0).all()


def test_buckled_patch_ends_below_its_flat_2d_twin(runs):
    mid = runs[runs["T"] == 2.0].pivot(index="seed", columns="dim", values=["energy", "bud_height"])
    assert (mid[("bud_height", 3)] > 0.2).all()  # out of the plane, ring open
    assert (mid[("energy", 3)] < mid[("energy", 2)]).all()


def test_high_tension_closes_the_ring_and_pinches_off_a_bud(runs):
    high = runs[(runs["T"] >= 4.5) & (runs["dim"] == 3)]
    assert high["outcome"].isin(["pinched", "closed_flat"]).all()
    assert (high["outcome"] == "pinched").sum() >= 1
    bud = high[high["outcome"] == "pinched"]
    assert (bud["bud_height"] >= 2 * bud["neck_radius"]).all() and (bud["overhang"] <= 0.25 * bud["bud_height"]).all()
    flat = runs[(runs["T"] >= 4.5) & (runs["dim"] == 2)]
    assert (flat["outcome"] != "pinched").all() and (flat["bud_height"] == 0).all()  # a bud needs the third dimension


def test_no_tissue_fails(runs):
    assert not (runs["outcome"] == "failed").any(), runs[runs["outcome"] == "failed"]


@pytest.fixture(scope="module")
def stiffness_runs():
    """The tiny sheet at f = 0.2 (T = 3, 4.5), f = 1 (T = 3) and f = 0.2, c = 0.2 (T = 3), 3 seeds, t <= 32."""
    dyn = DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=32.0, force_tol=1e-3, min_area=1e-4,
                         record_every=50, check_every=50)
    sheet = SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3, max_sides=16)
    out = {}
    for f, c, Ts in ((0.2, 0.0, (3.0, 4.5)), (1.0, 0.0, (3.0,)), (0.2, 0.2, (3.0,))):
        cfg = budding.Config(T=Ts, n_seeds=3, c=c, f=f, compare_2d=False, tissue=sheet, dynamics=dyn,
                             save_geometry=False)
        out[f, c] = budding.run(cfg)["results"]
    return out


def test_ring_closure_onset_rises_with_stiffness_and_closure_comes_sooner_at_higher_tension(stiffness_runs):
    """The phase diagram's claims on the tiny sheet: at T = 3 the ring closes at f = 0.2 and
    stays wide open at f = 1 (the onset of closure rises with f), and at f = 0.2 the ring
    closes sooner at T = 4.5 than at T = 3."""
    closed = ["pinched", "closed_flat", "collapsed"]
    soft, stiff = stiffness_runs[0.2, 0.0], stiffness_runs[1.0, 0.0]
    at3 = soft[soft["T"] == 3.0]
    assert at3["outcome"].isin(closed).sum() >= 2
    assert (stiff["outcome"] == "max_time").all() and (stiff["neck_radius"] > 1.0).all()
    at45 = soft[soft["T"] == 4.5]
    assert at45["outcome"].isin(closed).all()
    assert at45["t_end"].max() < at3.loc[at3["outcome"].isin(closed), "t_end"].median()


def test_ring_closure_onset_rises_with_bending(stiffness_runs):
    """At f = 0.2, T = 3 the ring closes without bending and stays open with c = 0.2."""
    closed = ["pinched", "closed_flat", "collapsed"]
    flat = stiffness_runs[0.2, 0.0]
    assert flat.loc[flat["T"] == 3.0, "outcome"].isin(closed).sum() >= 2
    bent = stiffness_runs[0.2, 0.2]
    assert (bent["outcome"] == "max_time").all() and (bent["neck_radius"] > 1.0).all()


def test_high_tension_with_stiff_bending_crushes_the_patch_in_the_plane():
    """The phase diagram's in-plane collapse: at a high T, c = 0.2 crushes the patch flat
    (T2s extrude its cells, no bud), while c = 0 closes the ring out of the plane."""
    sheet = SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3, max_sides=16)
    dyn = DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=10.0, force_tol=1e-3, min_area=1e-4,
                         record_every=50, check_every=50)
    out = {c: budding.run(budding.Config(T=(8.0,), n_seeds=3, c=c, f=0.5, compare_2d=False, tissue=sheet,
                                         dynamics=dyn, save_geometry=False))["results"] for c in (0.0, 0.2)}
    assert (out[0.2]["outcome"] == "collapsed").all()
    assert (out[0.2]["bud_height"] < 0.05).all() and (out[0.2]["n_t2"] > 0).all()
    assert out[0.0]["outcome"].isin(["pinched", "closed_flat"]).all()
    assert (out[0.0]["bud_height"] > 0.5).all()


def test_merge_after_ends_flip_flopping_junctions_as_four_fold_vertices():
    """``topology.merge_after`` reaches the T1 pass from the budding config: at high T the
    junctions that keep flip-flopping are merged, and the T1 count falls against the same
    run without it."""
    sheet = SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3, max_sides=16)
    dyn = DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=8.0, force_tol=1e-3, min_area=1e-4,
                         record_every=50, check_every=50)
    out = {}
    for merge_after in (None, 2):
        topology = TopologyConfig(min_threshold=0.05, t2_area=0.05, merge_after=merge_after)
        cfg = budding.Config(T=(8.0,), n_seeds=2, compare_2d=False, tissue=sheet, dynamics=dyn, topology=topology,
                             save_geometry=False)
        out[merge_after] = budding.run(cfg)
    assert budding.Config().topology.merge_after is None
    merges = out[2]["events"]["kind"].eq("merge").sum()
    assert merges > 0 and out[None]["events"]["kind"].eq("merge").sum() == 0
    assert out[2]["results"]["n_t1"].sum() < out[None]["results"]["n_t1"].sum()
    with pytest.raises(ConfigError, match="merge_after"):
        TopologyConfig(merge_after=0).build()
