"""Appendage study (docs/physics.md §6.4): layout, ensemble features, reproducibility.

The default tests run the study's own sheet (13 × 10 cells) with 3 replicas over a short
time (the first intercalation happens at t ≈ 0.6); the full 12-replica ensemble, with the
out-of-plane growth of the appendage, is marked slow (``pytest -m slow``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import time

import numpy as np
import pandas as pd
import pytest
import torch
from scipy import stats as sps

from torchvertex import stats
from torchvertex.errors import ConfigError
from torchvertex.geometry import edge_midpoints
from torchvertex.studies import appendage as ap

torch.set_num_threads(1)

SHORT = ap.Config(replicas=3, dynamics=dataclasses.replace(ap.Config().dynamics, t_max=3.0))


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("appendage_a")
    return ap.run(SHORT, out_dir=out), out


@pytest.fixture(scope="module")
def short_again(tmp_path_factory):
    out = tmp_path_factory.mktemp("appendage_b")
    return ap.run(SHORT, out_dir=out), out


@pytest.fixture(scope="module")
def other_seeds():
    return ap.run(dataclasses.replace(SHORT, seed=100))


def _intervals_overlap(a: pd.DataFrame, b: pd.DataFrame, outcomes: list[str]) -> bool:
    """Whether the Wilson intervals of every outcome's fraction overlap between two ensembles."""
    fa = stats.outcome_fractions(a, by=(), outcomes=outcomes)
    fb = stats.outcome_fractions(b, by=(), outcomes=outcomes)
    lo_a, hi_a, lo_b, hi_b = (f[c].to_numpy() for f in (fa, fb) for c in ("lower", "upper"))
    return bool(((lo_a <= hi_b) & (lo_b <= hi_a)).all())


def _digest(path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# ------------------------------------------------------------------ layout
def test_config_rejects_bad_layouts():
    with pytest.raises(ConfigError, match="odd"):
        ap.Config(nx=11)
    with pytest.raises(ConfigError, match="n_appendage"):
        ap.Config(n_appendage=4)
    with pytest.raises(ConfigError, match="appendage_row"):
        ap.Config(appendage_row=8)
    with pytest.raises(ConfigError, match="crush_fraction"):
        ap.Config(crush_fraction=1.5)


def test_layout_and_cable_profile():
    cfg = ap.Config(replicas=2)
    tissue, pat = ap.build(cfg)
    types = tissue.cell_type[0]
    assert int((types == ap.APPENDAGE).sum()) == 5 and int((types == ap.FLOOR).sum()) == 7
    n_cable, off = ap.contacts(tissue)
    assert off.tolist() == [0, 0]  # every appendage cell touches the floor
    params = pat.resolve(tissue)
    t0, t1, boundary = pat.edge_types(tissue)
    pair = torch.sort(torch.stack([t0, t1], -1), -1).values
    cable = (pair[..., 0] == ap.FLOOR) & (pair[..., 1] == ap.APPENDAGE) & ~boundary
    sig = params.sigma[0][cable[0]]
    assert int(cable[0].sum()) == int(n_cable[0]) == 9
    # the tension peaks (1.4 + 2) on the one cable edge that crosses the midline, whose
    # midpoint lies straight above the appendage centre
    assert float(sig.max()) == pytest.approx(3.4)
    mid = edge_midpoints(tissue)[0][cable[0]]
    top = int(sig.argmax())
    centre = pat.profiles[0].centre[0]
    assert float(mid[top, 0]) == pytest.approx(float(centre[0]), abs=1e-9)
    assert float(mid[top, 1]) > float(centre[1])
    assert (torch.sort(sig).values[:-1] < 1.41).all()
    ring = (pair[..., 1] != ap.SURROUNDING) & (pair[..., 0] == ap.SURROUNDING) & ~boundary
    assert torch.allclose(params.sigma[0][ring[0]], torch.tensor(1.4, dtype=torch.float64))
    soft = (pair[..., 1] == ap.SURROUNDING) & ~boundary
    assert torch.allclose(params.sigma[0][soft[0]], torch.tensor(0.1, dtype=torch.float64))
    # the initial z-noise is the replica's own: different seeds, different noise
    assert not torch.equal(tissue.x[0, :, 2], tissue.x[1, :, 2])
    assert float(tissue.x[..., 2].abs().max()) <= cfg.z_noise


def test_topology_settings_reach_the_pass():
    hook = ap.topology_pass(ap.Config(merge_after=7, flip_probability=0.25, max_events=4, crush_fraction=0.05))
    assert hook.t1.policies == ("stochastic",) and hook.t1.max_events == 4
    assert hook.t1.stochastic.merge_after == 7 and hook.t1.stochastic.flip_probability == 0.25
    assert hook.fraction == 0.05


def test_junction_rule_reaches_the_pass():
    paper = ap.ensemble_of(ap.Config(replicas=2))[0].topology.t1
    assert paper.policies == ("stochastic",) and paper.split_pattern is None and paper.energy_rule is None
    ens, _ = ap.ensemble_of(ap.Config(replicas=2, junctions="resolve", max_events=5, t2_area=0.07))
    resolve = ens.topology.t1
    assert resolve.policies == ("resolve",) and resolve.split_pattern is ens.source  # the run's own pattern
    assert resolve.max_events == 5 and resolve.t2_area == 0.07 and resolve.energy_rule is None
    energy = ap.topology_pass(ap.Config(replicas=2, junctions="energy", flip_probability=0.25)).t1
    assert energy.policies == ("stochastic",) and energy.energy_rule is not None
    assert energy.stochastic.flip_probability == 0.25


def test_the_app_job_takes_resolve_and_python_keeps_paper():
    from hydra import compose, initialize_config_dir

    from torchvertex.__main__ import CONFIG_DIR
    from torchvertex.app import study_config
    from torchvertex.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        job = study_config(compose("config", overrides=["experiment=appendage"]))[1]
        paper = study_config(compose("config", overrides=["experiment=appendage", "experiment.junctions=paper"]))[1]
    assert job.junctions == "resolve" and paper.junctions == "paper" and ap.Config().junctions == "paper"


def test_config_refuses_an_unknown_junction_rule():
    with pytest.raises(ConfigError, match=r"appendage\.junctions = 'intercalate'.*paper"):
        ap.Config(junctions="intercalate")


# ----------------------------------------------------------------- ensemble
def test_every_replica_intercalates(short_run):
    res, _ = short_run
    results, events = res["results"], res["events"]
    assert len(results) == SHORT.replicas
    assert (results["n_t1"] >= 1).all()
    t1 = events[events["kind"] == "t1"]
    assert sorted(t1["tissue"].unique()) == list(range(SHORT.replicas))
    # the first T1 removes the central appendage cell from the floor
    assert (results["appendage_off_floor"] >= 1).all()
    assert results["first_t1"].between(0.0, SHORT.dynamics.t_max).all()


def test_profiles_differ_but_share_main_features(short_run):
    res, _ = short_run
    ts, results = res["timeseries"], res["results"]
    profiles = [sub["energy"].to_numpy() for _, sub in ts.groupby("tissue")]
    for i in range(len(profiles)):
        for j in range(i + 1, len(profiles)):
            n = min(len(profiles[i]), len(profiles[j]))
            assert not np.array_equal(profiles[i][:n], profiles[j][:n])
    change = (results["energy"] - results["energy_start"]).to_numpy()
    assert (change < 0).all()
    spread = results["energy"].max() - results["energy"].min()
    assert spread < 0.05 * abs(change.mean())
    # the kink: the energy drops faster around the first T1 than after it
    for b, sub in ts.groupby("tissue"):
        t_first = float(results.loc[b, "first_t1"])
        e = np.interp([t_first - 0.2, t_first + 0.2, t_first + 1.2], sub["t"], sub["energy"])
        assert (e[0] - e[1]) > (e[1] - e[2]) > 0


def test_appendage_moves_out_of_plane(short_run):
    res, _ = short_run
    assert (res["results"]["appendage_height"] > 0).all()
    start = ap.build(SHORT)[0]
    app = (res["tissue"].cell_type == ap.APPENDAGE).unsqueeze(-1) & res["tissue"].loop_mask
    loops = res["tissue"].loops
    dz = (res["tissue"].x[..., 2] - start.x[..., 2]).gather(1, loops.long().flatten(1)).view_as(loops)
    assert ((dz.abs() * app).flatten(1).amax(1) > 0).all()


def test_outputs_written(short_run):
    res, out = short_run
    for name in ("results.parquet", "timeseries.parquet", "events.parquet", "appendage_height.parquet",
                 "energy_profiles.png", "final_3d.png", "appendage_config.json", "stats/outcomes.csv"):
        assert (out / name).exists(), name
    assert list(res["results"].columns) == ap.RESULT_COLUMNS
    assert res["results"]["seed"].tolist() == SHORT.seeds
    assert set(res["stats"]) >= {"outcomes", "t1_counts", "attempts", "first_t1"}


# ---------------------------------------------------------- reproducibility
def test_same_seed_twice_is_bit_identical(short_run, short_again):
    (a, out_a), (b, out_b) = short_run, short_again
    pd.testing.assert_frame_equal(a["results"], b["results"], check_exact=True)
    assert _digest(out_a / "results.parquet") == _digest(out_b / "results.parquet")
    pd.testing.assert_frame_equal(pd.read_parquet(out_a / "results.parquet"),
                                  pd.read_parquet(out_b / "results.parquet"), check_exact=True)
    pd.testing.assert_frame_equal(a["timeseries"], b["timeseries"], check_exact=True)
    pd.testing.assert_frame_equal(a["events"], b["events"], check_exact=True)
    assert torch.equal(a["tissue"].x, b["tissue"].x)


def test_replica_in_the_batch_equals_its_single_run(short_run):
    single = ap.run(dataclasses.replace(SHORT, replicas=1, seed=SHORT.seed + 2))
    in_batch = short_run[0]["results"].iloc[[2]].drop(columns=["tissue", "replica"]).reset_index(drop=True)
    alone = single["results"].drop(columns=["tissue", "replica"]).reset_index(drop=True)
    pd.testing.assert_frame_equal(in_batch, alone, check_exact=True)
    assert torch.equal(short_run[0]["tissue"].x[2], single["tissue"].x[0])


def test_other_seeds_differ_but_are_compatible(short_run, other_seeds):
    a, b = short_run[0]["results"], other_seeds["results"]
    assert b["seed"].tolist() == [100, 101, 102]
    assert not np.array_equal(a["energy"].to_numpy(), b["energy"].to_numpy())
    assert not np.array_equal(a["first_t1"].to_numpy(), b["first_t1"].to_numpy())
    # compatible: final energies and first-T1 times agree within a few standard errors
    for col in ("energy", "first_t1"):
        x, y = a[col].to_numpy(), b[col].to_numpy()
        se = math.sqrt(x.var(ddof=1) / x.size + y.var(ddof=1) / y.size)
        assert abs(x.mean() - y.mean()) <= 4 * se + 1e-9 * abs(x.mean())
    assert _intervals_overlap(a, b, ["max_time", "collapsed"])


# ------------------------------------------------------------ full ensemble
@pytest.mark.slow
def test_full_ensemble(tmp_path):
    t0 = time.perf_counter()
    res = ap.run(ap.Config(), out_dir=tmp_path)
    wall = time.perf_counter() - t0
    results = res["results"]
    print(f"\nappendage ensemble: {len(results)} replicas, {res['steps']} steps, {wall:.1f} s wall")
    print(results[["replica", "seed", "outcome", "t_end", "n_t1", "n_attempts", "appendage_height"]].to_string())
    assert wall < 600
    assert len(results) == 12 and (results["n_t1"] >= 1).all()
    change = (results["energy"] - results["energy_start"]).to_numpy()
    assert (results["energy"].max() - results["energy"].min()) < 0.1 * abs(change.mean())
    assert (results["appendage_height"] > 0).all()
    # out of plane: after the initial z-noise has relaxed, the appendage rises again
    h = res["appendage_height"]
    rise = h.groupby("tissue")["appendage_height"].agg(lambda s: s.iloc[-1] / s.min())
    assert (rise > 2.0).mean() >= 0.5
    assert (results["appendage_height"] > SHORT.z_noise).sum() >= 3
    # another 12 seeds: a different ensemble, statistically compatible with the first
    other = ap.run(ap.Config(seed=100))["results"]
    print(other[["replica", "seed", "outcome", "t_end", "n_t1", "appendage_height"]].to_string())
    assert other["seed"].tolist() == list(range(100, 112))
    assert not np.array_equal(other["n_t1"].to_numpy(), results["n_t1"].to_numpy()) or \
        not np.array_equal(other["t_end"].to_numpy(), results["t_end"].to_numpy())
    for col in ("n_t1", "t_end", "energy"):
        assert sps.mannwhitneyu(results[col], other[col]).pvalue > 0.001, col
    assert _intervals_overlap(results, other, ["collapsed", "max_time"])


def test_the_appendage_tables_keep_the_jobs_identity(short_run):
    # the study rewrites results and timeseries with its own columns: they keep the
    # runner's identity, so the sweep checks them as it checks any job's tables
    from torchvertex.results import table_identity

    _, out = short_run
    summary = json.loads((out / "job_summary.json").read_text())
    for name in ("results", "timeseries"):
        identity = table_identity(out / f"{name}.parquet")
        assert identity is not None and identity["job_hash"] == summary["job_hash"]
