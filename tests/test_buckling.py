"""Cable and stiffness buckling studies (docs/physics.md §6.1-6.2) on a small sheet.

10 x 11 hexagons with a 10-cell patch (radius 1.6 spacings): every case crosses in
T ∈ [1.5, 3.5] and f ∈ [0.1, 0.5]. The critical values of this sheet are larger than
those of the 16 x 19 sheet (the fixed boundary is closer), the orderings are the same.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
import torch

from torchvertex import FireConfig, Pattern, Tissue, hex_sheet
from torchvertex.errors import ConfigError
from torchvertex.stability import relax_batch
from torchvertex.studies.buckling import (
    CableConfig,
    StiffnessConfig,
    cable_pattern,
    patch_height,
    run_cable,
    run_stiffness,
)
from torchvertex.tissue import EQUILIBRATED, RUNNING

torch.set_num_threads(1)

SMALL = dict(nx=10, ny=11, patch_radius=1.6, n_bisect=2, max_steps=6000)


@pytest.fixture(scope="module")
def cable(tmp_path_factory):
    out = tmp_path_factory.mktemp("cable")
    cfg = CableConfig(T_values=tuple(np.round(np.linspace(1.5, 3.5, 9), 6)), **SMALL)
    return cfg, run_cable(cfg, out_dir=out), out


def test_cable_lambda_and_height_below_and_above(cable):
    cfg, res, _ = cable
    df = res.tissues
    assert len(df) == 4 * len(cfg.T_values) and df.flat_converged.all()
    low, high = df[df["T"] == min(cfg.T_values)], df[df["T"] == max(cfg.T_values)]
    assert (low.lambda_m < 0).all() and (high.lambda_m > 0).all()
    assert (low.h < cfg.z_noise).all()
    assert (high.h > 0.3).all()


def test_cable_critical_values_agree_within_grid(cable):
    _, res, _ = cable
    crit = res.critical
    assert crit.crit_lambda.notna().all() and crit.crit_h.notna().all()
    assert crit.agree.all(), crit.to_string()
    assert ((crit.crit_lambda - crit.crit_h).abs() <= crit.spacing).all()


def test_cable_ordering_with_bending_and_stretch(cable):
    _, res, _ = cable
    for col in ("crit_lambda", "crit_h"):
        v = res.critical.set_index(["stretch", "c"])[col]
        assert v[(1.0, 0.03)] > v[(1.0, 0.0)] and v[(1.04, 0.03)] > v[(1.04, 0.0)]  # bending
        assert v[(1.04, 0.0)] > v[(1.0, 0.0)] and v[(1.04, 0.03)] > v[(1.0, 0.03)]  # stretch


def test_cable_regression_values(cable):
    """Stored critical T of the small sheet. Regenerate with
    ``python -c "import numpy as np; from torchvertex.studies.buckling import CableConfig, run_cable;
    print(run_cable(CableConfig(T_values=tuple(np.round(np.linspace(1.5, 3.5, 9), 6)), nx=10, ny=11,
    patch_radius=1.6, n_bisect=2, max_steps=6000)).critical)"``."""
    _, res, _ = cable
    assert res.critical.crit_lambda.to_numpy() == pytest.approx([2.257128, 2.512739, 2.956792, 3.224511], abs=2e-3)
    assert res.critical.crit_h.to_numpy() == pytest.approx([2.28125, 2.53125, 2.96875, 3.21875], abs=1e-6)


def test_cable_outputs_written(cable):
    _, res, out = cable
    names = {p.name for p in res.files}
    assert {"results.parquet", "cable_tissues.csv", "cable_critical.csv", "cable_critical.parquet"} <= names
    assert pd.read_parquet(out / "cable_critical.parquet").shape == pd.read_csv(out / "cable_critical.csv").shape
    # the job's standard results: the same rows in the runner's layout (tissue, scan point, outcome, ...)
    results = pd.read_parquet(out / "results.parquet")
    pd.testing.assert_frame_equal(results[list(res.tissues.columns)], res.tissues)
    pd.testing.assert_frame_equal(pd.read_csv(out / "cable_tissues.csv"), res.tissues)
    assert list(results.columns[:10]) == ["tissue", "case", "stretch", "c", "T", "seed", "outcome", "reason",
                                          "energy", "height"]
    assert (results["outcome"] == "equilibrated").all() and (results["height"] >= results["h"]).all()
    assert json.loads((out / "job_summary.json").read_text())["tissues"] == len(results)
    assert json.loads((out / "config.json").read_text())["T_values"] == list(res.tissues["T"].unique())
    for png in ("cable_height.png", "cable_lambda.png", "cable_render.png"):
        assert (out / png).stat().st_size > 10_000
    assert list(res.critical.columns) == ["case", "stretch", "c", "crit_lambda", "crit_h", "crit_h_lo",
                                          "crit_h_hi", "spacing", "agree", "crit_lambda_bisect", "crit_lambda_lo",
                                          "crit_lambda_hi"]
    assert set(res.timings) == {"flat_relax", "eigensolver", "relax_3d", "bisection", "lambda_bisection", "total"}


def test_lambda_crossing_is_bisected_to_the_relative_tolerance(cable):
    _, res, _ = cable
    crit = res.critical
    width = crit.crit_lambda_hi - crit.crit_lambda_lo
    assert (width > 0).all() and (width <= 1e-3 * crit.crit_lambda_bisect).all()
    # inside the grid interval that the interpolated crossing came from, and close to it
    assert ((crit.crit_lambda_bisect - crit.crit_lambda).abs() < crit.spacing).all()


def test_no_bistability_just_below_the_transition(cable):
    """A buckled state, put just below T_crit, relaxes back to flat."""
    cfg, res, _ = cable
    crit = float(res.critical.crit_lambda.iloc[0])  # equilibrium size, c = 0
    df = res.tissues
    k = int(np.flatnonzero((df.case == df.case.iloc[0]).to_numpy() & (df["T"] > crit + 0.2).to_numpy())[0])
    start = res.buckled.select([k])
    assert float(patch_height(start)[0]) > 0.3
    T_below = crit - 0.05
    fire = FireConfig(force_tol=cfg.force_tol, max_steps=20_000, dt_max=cfg.fire_dt_max)
    back = relax_batch(start.replace(status=torch.full_like(start.status, RUNNING)),
                       Pattern.stack([cable_pattern(T_below, 0.0)]), fire)
    assert int(back.status[0]) == EQUILIBRATED
    assert float(patch_height(back)[0]) < cfg.z_noise


def test_stiffness_ordering_lambda_only():
    """Linear stability alone (quick): smaller f is needed when stretched or with bending."""
    from torchvertex.stability import StabilityConfig, crossing, linear_stability
    from torchvertex.studies.buckling import stiffness_pattern

    fs = tuple(np.round(np.linspace(0.1, 0.5, 9), 6))
    cases = [(s, c) for s in (1.0, 1.04) for c in (0.0, 0.03)]
    t = Tissue.stack([hex_sheet(10, 11, patch_radius=1.6, stretch=s, batch_size=len(fs)) for s, _ in cases])
    pat = Pattern.stack([stiffness_pattern(f, c) for _, c in cases for f in fs])
    lam = linear_stability(t, pat, StabilityConfig()).lambda_max.view(4, -1).numpy()
    fc = {cs: crossing(fs, lam[i], unstable_above=False) for i, cs in enumerate(cases)}
    assert all(math.isfinite(v) for v in fc.values())
    assert fc[(1.0, 0.03)] < fc[(1.0, 0.0)] and fc[(1.04, 0.03)] < fc[(1.04, 0.0)]
    assert fc[(1.04, 0.0)] < fc[(1.0, 0.0)] and fc[(1.04, 0.03)] < fc[(1.0, 0.03)]


@pytest.mark.slow
def test_stiffness_study_full(tmp_path):
    cfg = StiffnessConfig(f_values=tuple(np.round(np.linspace(0.1, 0.5, 9), 6)), **SMALL)
    res = run_stiffness(cfg, out_dir=tmp_path)
    crit = res.critical.set_index(["stretch", "c"])
    assert res.critical.agree.all(), res.critical.to_string()
    for col in ("crit_lambda", "crit_h"):
        v = crit[col]
        assert v[(1.0, 0.03)] < v[(1.0, 0.0)] and v[(1.04, 0.03)] < v[(1.04, 0.0)]
        assert v[(1.04, 0.0)] < v[(1.0, 0.0)] and v[(1.04, 0.03)] < v[(1.0, 0.03)]
    df = res.tissues
    assert (df[df.f == max(cfg.f_values)].h < cfg.z_noise).all()
    assert (df[df.f == min(cfg.f_values)].h > cfg.h_tol).all()
    assert (tmp_path / "stiffness_height.png").exists() and (tmp_path / "stiffness_render.png").exists()


def test_configs_validate():
    with pytest.raises(ConfigError):
        CableConfig(T_values=(2.0, 1.0))
    with pytest.raises(ConfigError):
        StiffnessConfig(f_values=(0.0, 0.5))
    with pytest.raises(ConfigError):
        CableConfig(z_noise=0.1, h_tol=0.05)
    with pytest.raises(TypeError):
        CableConfig(T_value=(1.0, 2.0))  # unknown field
