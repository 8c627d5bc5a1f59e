"""The growth-driven folding study (torchvertex.studies.growth): a tiny real run, its
tables, its shape measures and its refusals."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest
import torch

from torchvertex.errors import ConfigError
from torchvertex.results import table_identity
from torchvertex.settings import SheetConfig
from torchvertex.studies import growth as gs
from torchvertex.studies import load_study


def tiny(**kw: object) -> gs.Config:
    """The 10 x 11 sheet with its 14-cell patch, g = 0 and a fast-growing patch, 3D and 2D, to t = 8.5
    (the growing 3D patch passed the onset threshold near t = 7.6 when this was written)."""
    dyn = dataclasses.replace(gs._default_dynamics(), t_max=8.5, record_every=10, check_every=50)
    base = dict(g=(0.0, 0.15), c=0.0, n_seeds=1, tissue=SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.05,
                                                                      max_sides=16),
                dynamics=dyn, compact_every=0)
    return gs.Config(**{**base, **kw})


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[gs.Config, dict, object]:
    out = tmp_path_factory.mktemp("growth")
    config = tiny()
    return config, gs.run(config, out_dir=out), out


def test_the_registry_names_the_study():
    assert load_study("growth").Config is gs.Config


def test_a_growing_patch_gains_cells_and_leaves_the_plane_in_3d_only(tiny_run):
    config, result, _ = tiny_run
    r = result["results"].set_index(["dim", "g"])
    assert config.n_patch == 14 and (r["n_patch"] == 14).all()
    grow3, grow2, still3, still2 = r.loc[(3, 0.15)], r.loc[(2, 0.15)], r.loc[(3, 0.0)], r.loc[(2, 0.0)]
    for row in (grow3, grow2):
        assert row["n_div"] > 14 and row["n_patch_end"] > 1.5 * row["n_patch"]
    for row in (still3, still2):
        assert row["n_div"] == 0 and row["n_patch_end"] == 14
    # the 2D twins stay exactly flat; the g = 0 control relaxes its z-noise; the growing 3D patch folds
    assert grow2["height"] == 0.0 and still2["height"] == 0.0 and not grow2["folded"]
    assert still3["height"] < 0.05 and not still3["folded"]
    threshold = grow3["onset_threshold"]
    assert grow3["folded"] and grow3["patch_height"] > threshold and grow3["n_lobes"] >= 1
    assert 0 < grow3["onset_time"] <= grow3["t_end"] and 14 < grow3["onset_n_patch"]
    assert abs(grow3["fold_sign"]) == 1 and still3["fold_sign"] == 0 and still3["n_lobes"] == 0
    assert grow2["crowding"] < 1 and abs(still2["crowding"] - 1) < 1e-3


def test_the_tables_have_their_columns_and_agree(tiny_run):
    config, result, out = tiny_run
    res = pd.read_parquet(out / "results.parquet")
    assert list(res.columns) == gs.RESULT_COLUMNS and len(res) == 4
    assert table_identity(out / "results.parquet") is not None  # the runner's job identity kept
    onset = pd.read_csv(out / "onset.csv")
    assert list(onset.columns) == ["dim", "g", "c", *gs.ONSET_COLUMNS]
    ts = pd.read_parquet(out / "timeseries.parquet")
    assert "n_patch" in ts.columns
    last = ts.sort_values("t").groupby("tissue").tail(1).set_index("tissue")["n_patch"]
    # the patch count the event log gives at the last record is the final tissue's
    assert (last.reindex(res["tissue"]).to_numpy() == res["n_patch_end"].to_numpy()).all()
    assert (ts[ts["tissue"].isin(res.loc[res["g"] == 0, "tissue"])]["n_patch"] == 14).all()
    for name in ("summary.png", "growth_config.json", "job_summary.json"):
        assert (out / name).stat().st_size > 0
    assert "fold onset" in gs.summarize(result)


def test_onsets_take_the_first_record_over_the_threshold():
    results = pd.DataFrame({"tissue": [0, 1], "onset_threshold": [0.5, 0.5]})
    ts = pd.DataFrame({"tissue": [0, 0, 0, 1, 1], "t": [1.0, 2.0, 3.0, 1.0, 2.0],
                       "height": [0.1, 0.6, 0.9, 0.2, 0.4], "n_patch": [7, 9, 12, 7, 8]})
    out = gs.onsets(results, ts)
    assert out["folded"].tolist() == [True, False]
    assert out.loc[0, "onset_time"] == 2.0 and out.loc[0, "onset_n_patch"] == 9
    assert np.isnan(out.loc[1, "onset_time"])
    table = gs.onset_table(out.assign(dim=3, g=0.1, c=0.0, height=[0.9, 0.4], aspect=0.0, n_lobes=0, n_div=0,
                                      crowding=1.0))
    assert table.loc[0, "folded"] == 0.5 and table.loc[0, "onset_time"] == 2.0


def test_patch_counts_follow_divisions_and_extrusions_of_patch_cells():
    ts = pd.DataFrame({"tissue": [0, 0, 0], "t": [0.5, 1.5, 2.5]})
    ev = pd.DataFrame({"tissue": [0, 0, 0, 0], "time": [1.0, 1.2, 2.0, 2.1], "cell_type": [1, 1, 1, 0],
                       "kind": ["division", "division", "t2", "t2"]})
    assert gs.patch_counts(ts, ev, 5).tolist() == [5, 7, 6]


def test_shape_measures_count_one_bud_or_two_folds():
    config = gs.Config(g=0.1, c=0.0, n_seeds=1, tissue=SheetConfig(nx=12, ny=13, patch_radius=4.1, z_noise=0.0))
    sheet, _, _ = gs.build(dataclasses.replace(config, compare_2d=False))
    x = sheet.x.clone()
    xy = x[..., :2]
    bud = torch.exp(-(xy ** 2).sum(-1) / 4.0)
    two = torch.exp(-((xy[..., 0] - 3) ** 2 + xy[..., 1] ** 2) / 2.0) - torch.exp(
        -((xy[..., 0] + 3) ** 2 + xy[..., 1] ** 2) / 2.0)
    for z, lobes, sign in ((2 * bud, 1, 1), (-2 * bud, 1, -1), (2 * two, 2, None)):
        free = sheet.free[..., 2]
        t = sheet.replace(x=torch.cat([xy, torch.where(free, z, 0.0).unsqueeze(-1)], -1))
        m = gs.shape_measures(t, threshold=0.5)
        assert m["n_lobes"].tolist() == [lobes]
        if sign is not None:
            assert m["fold_sign"].tolist() == [sign]
        assert m["aspect"][0] == pytest.approx(m["patch_height"][0] / m["patch_radius_end"][0])
    flat = gs.shape_measures(sheet, threshold=0.5)
    assert flat["n_lobes"].tolist() == [0] and flat["fold_sign"].tolist() == [0]


@pytest.mark.parametrize("kw, field", [
    (dict(g=-0.1), "experiment.g"), (dict(g=(0.1, 0.1)), "experiment.g"), (dict(c=()), "experiment.c"),
    (dict(n_seeds=0), "experiment.n_seeds"), (dict(trigger="often"), "experiment.trigger"),
    (dict(direction="short"), "experiment.direction"), (dict(onset_height=0.0), "experiment.onset_height"),
    (dict(xy_noise=-1.0), "experiment.xy_noise"), (dict(division_area=0.5), "experiment.division_area"),
    (dict(movie_g=0.2), "experiment.movie_g"), (dict(cycle_shape=2.5), "experiment.cycle_shape"),
    (dict(cycle_shape=64), "experiment.cycle_shape"), (dict(g=5.0), "experiment.max_divisions"),
    (dict(trajectory_every=30), "experiment.trajectory_every"), (dict(capacity_factor=0.0),
                                                                 "experiment.capacity_factor"),
    (dict(divide_every=0), "experiment.divide_every"),
])
def test_bad_configs_name_the_field(kw, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        tiny(**kw)


def test_a_queued_job_checking_divisions_every_few_steps_equals_the_whole_batch():
    """``divide_every = 3`` joins the refill period (lcm(50, 10, 3) = 150 steps): the runs
    the queue starts later see the division checks on the same steps of their own runs as
    the runs of one batch, and give the same results and events, bit for bit."""
    from torchvertex.runner import refill_period

    config = tiny(divide_every=3, dynamics=dataclasses.replace(tiny().dynamics, t_max=4.0))
    assert refill_period(config.dynamics, gs.ensemble_of(config).topology) == 150
    whole = gs.run(config)
    queued = gs.run(dataclasses.replace(config, batch_size=2))
    assert queued["batch_size"] == 2 and (whole["results"]["n_div"] > 0).any()
    same = ["tissue", "outcome", "t_end", "step_end", "energy", "height", "n_t1", "n_t2", "n_div"]
    assert whole["results"][same].equals(queued["results"][same])
    keys = ["tissue", "time", "edge", "kind"]
    ev = [r["events"].sort_values(keys, kind="stable").reset_index(drop=True) for r in (whole, queued)]
    assert ev[0].equals(ev[1])
