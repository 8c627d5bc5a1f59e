"""Sweeps: T_crit estimation, aggregation of partial sweeps, and real tiny multiruns through launchers."""

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from omegaconf import OmegaConf

from torchvertex import stats
from torchvertex.results import write_parquet
from torchvertex.sweep import (
    Aggregation,
    Onset,
    aggregate,
    collect,
    logistic_posterior,
    main,
    swept_parameters,
    tcrit_table,
)

ROOT = Path(__file__).resolve().parent.parent
#: The budding study's aggregation, as the app config carries it.
BUDDING = Aggregation.from_mapping(OmegaConf.to_container(OmegaConf.load(ROOT / "conf" / "aggregate" / "budding.yaml")))
PINCH, CLOSURE = BUDDING.onsets["tcrit"], BUDDING.onsets["tcrit_closure"]


def _synthetic(T_crit: float, seeds: int = 4, grid=(2.0, 3.0, 4.0, 5.0, 6.0), c=0.0, f=1.0) -> pd.DataFrame:
    rows = [dict(T=T, seed=s, c=c, f=f, dim=3, energy=1.0, outcome="pinched" if T > T_crit else "equilibrated")
            for T in grid for s in range(seeds)]
    return pd.DataFrame(rows)


def test_logistic_posterior_lies_in_the_gap_of_separated_data():
    T = np.repeat([2.0, 3.0, 4.0, 5.0], 4)
    fit = logistic_posterior(T, T >= 4.0)
    assert 3.0 < fit["estimate"] < 4.0
    assert 2.9 <= fit["lower"] < fit["estimate"] < fit["upper"] <= 4.1


def test_logistic_posterior_recovers_a_known_curve():
    rng = np.random.default_rng(0)
    T = np.repeat(np.linspace(2, 6, 9), 40)
    pinched = rng.random(T.size) < 1 / (1 + np.exp(-(T - 4.3) / 0.4))
    fit = logistic_posterior(T, pinched)
    assert fit["lower"] < 4.3 < fit["upper"]
    assert fit["upper"] - fit["lower"] < 0.6
    assert 0.2 < fit["width"] < 0.8


def test_fewer_seeds_give_wider_intervals():
    wide = tcrit_table(_synthetic(3.5, seeds=1), ("c", "f"), PINCH).iloc[0]
    narrow = tcrit_table(_synthetic(3.5, seeds=8), ("c", "f"), PINCH).iloc[0]
    assert narrow["T_crit_hi"] - narrow["T_crit_lo"] < wide["T_crit_hi"] - wide["T_crit_lo"]


def test_tcrit_table_brackets_and_censoring():
    df = pd.concat([_synthetic(3.5, c=0.0), _synthetic(4.5, c=0.1), _synthetic(9.0, c=0.2), _synthetic(0.0, c=0.3)])
    df = pd.concat([df, df.assign(dim=2, outcome="equilibrated")])  # 2D twins do not count
    tc = tcrit_table(df, ("c", "f"), PINCH, BUDDING.where).set_index("c")
    assert len(tc) == 4 and (tc["n_tissues"] == 20).all()
    assert (tc.loc[0.0, "T_lo"], tc.loc[0.0, "T_hi"]) == (3.0, 4.0)
    assert 3.0 < tc.loc[0.0, "T_crit"] < 4.0 and 4.0 < tc.loc[0.1, "T_crit"] < 5.0
    assert tc.loc[0.2, "censored"] == "above" and np.isnan(tc.loc[0.2, "T_crit"]) and tc.loc[0.2, "T_lo"] == 6.0
    assert tc.loc[0.3, "censored"] == "below" and np.isnan(tc.loc[0.3, "T_lo"]) and tc.loc[0.3, "T_hi"] == 2.0


def test_ring_closure_counts_collapses_as_events():
    df = _synthetic(3.5)
    high = df["T"] >= 5.0
    df.loc[high, "outcome"] = "collapsed"  # the cable crushes the patch before it pinches
    pinch = tcrit_table(df, ("c", "f"), PINCH).iloc[0]
    close = tcrit_table(df, ("c", "f"), CLOSURE).iloc[0]
    assert pinch["n_event"] == (df["outcome"] == "pinched").sum() and close["n_event"] == (~df["outcome"].isin(
        ["equilibrated"])).sum()
    assert close["event"] == "pinched|closed_flat|collapsed" and (close["T_lo"], close["T_hi"]) == (3.0, 4.0)
    assert 3.0 < close["T_crit"] < 4.0


def test_aggregation_of_a_partial_sweep(tmp_path, capsys):
    for job, (c, f) in enumerate([(0.0, 1.0), (0.0, 0.5), (0.1, 1.0)]):
        (tmp_path / str(job)).mkdir()
        write_parquet(_synthetic(3.5 + c * 10, c=c, f=f), tmp_path / str(job) / "results.parquet")
    (tmp_path / "3").mkdir()  # a job killed before its first row
    (tmp_path / "4").mkdir()
    (tmp_path / "4" / "results.parquet").write_bytes(b"PAR1 truncated")  # a foreign broken file
    out = aggregate(tmp_path, dataclasses.replace(BUDDING, by=("c", "f")))
    assert len(out["results"]) == 60 and out["results"]["job"].nunique() == 3
    assert len(out["onsets"]["tcrit"]) == 3
    assert len(out["onsets"]["tcrit_closure"]) == 3
    for name in ("sweep_results.parquet", "tcrit.csv", "tcrit_closure.csv", "phase_diagram.png", "outcomes.png"):
        assert (tmp_path / name).is_file()
    assert len(collect(tmp_path)) == 60  # the sweep's own table is not gathered again
    main([str(tmp_path), "--no-plot", "--by", "c", "f", "--onset", "tcrit", "T", "pinched"])
    assert "tissues from 3 jobs" in capsys.readouterr().out


# --------------------------------------------------------------- real multiruns
#: The tiny budding sweep: 2 x 2 outer points, a batched T grid, 2 seeds, tiny sheets.
TINY = ["experiment=budding", "tissue=tiny", "experiment.T=[1.0,8.0]", "experiment.n_seeds=2",
        "experiment.compare_2d=false", "experiment.save_geometry=false", "experiment.dynamics.t_max=8",
        "experiment.dynamics.check_every=50", "experiment.c=0,0.05", "experiment.f=1,0.5", "threads=1",
        "progress=false"]


def _multirun(tmp_path: Path, launcher: list[str]) -> pd.DataFrame:
    env = {**os.environ, "CI": "true"}
    out = subprocess.run([sys.executable, "-m", "torchvertex", "-m", *launcher, *TINY, f"hydra.sweep.dir={tmp_path}"],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    # the callback aggregated at the end of the multirun; the command does the same again
    assert (tmp_path / "tcrit.csv").is_file()
    agg = aggregate(tmp_path)
    assert agg["by"] == ["c", "f"]  # the swept parameters, from multirun.yaml
    results, tcrit = agg["results"], agg["onsets"]["tcrit"]
    assert len(results) == 2 * 2 * 2 * 2  # (c, f) x T x seeds, one row per tissue
    assert results.groupby(["c", "f", "T", "seed"]).size().eq(1).all()
    assert len(tcrit) == 4 and len(pd.read_csv(tmp_path / "tcrit.csv")) == 4
    assert len(agg["jobs"]) == 4 and (agg["jobs"]["tissues"] == 4).all()
    assert (results[results["T"] == 8.0]["outcome"] == "pinched").any()
    assert not (results[results["T"] == 1.0]["outcome"] == "pinched").any()
    resolved = tcrit[tcrit["censored"] == ""]
    assert len(resolved) >= 1
    assert ((resolved["T_crit"] > resolved["T_min"]) & (resolved["T_crit"] < resolved["T_max"])).all()
    return results


@pytest.mark.slow  # two 4-job multiruns of fresh processes (~70 s each); the joblib launcher is in test_app
def test_tiny_sweep_through_joblib(tmp_path):
    _multirun(tmp_path, ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])


@pytest.mark.slow
def test_tiny_sweep_through_submitit_local(tmp_path):
    results = _multirun(tmp_path, ["hydra/launcher=local"])
    assert (tmp_path / ".submitit").is_dir()
    assert results["job"].nunique() == 4


# ------------------------------------------------------------ any study's sweep
def _hydra_job(root: Path, name: str, overrides: list[str], rows: pd.DataFrame, summary: dict | None) -> Path:
    """A job directory as Hydra and the runner leave it: overrides, config, rows, summary."""
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    (job / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    write_parquet(rows, job / "results.parquet")
    if summary is not None:
        (job / "job_summary.json").write_text(json.dumps(summary))
    return job


def test_another_study_is_keyed_by_its_own_swept_parameters(tmp_path):
    # an appendage-like sweep: replicas in a job, cable amplitude and step size swept over jobs;
    # the step size is no column of the study's table, so the sweep adds it from the job's overrides
    task = ["experiment=appendage", "experiment.cable_amp=1,2,3", "experiment.dynamics.dt_max=0.01,0.02"]
    OmegaConf.save(OmegaConf.create({"hydra": {"overrides": {"task": task}}}), tmp_path / "multirun.yaml")
    job = 0
    for amp in (1.0, 2.0, 3.0):
        for dt in (0.01, 0.02):
            rows = pd.DataFrame({"tissue": range(6), "replica": range(6), "seed": range(6), "z_noise": 0.02,
                                 "cable_amp": amp, "outcome": ["collapsed" if amp + 0.1 * r > 2.2 else "max_time"
                                                               for r in range(6)],
                                 "t_end": 60.0, "appendage_height": 0.5})
            _hydra_job(tmp_path, str(job), [f"experiment.cable_amp={amp:g}", f"experiment.dynamics.dt_max={dt}"],
                       rows, {"tissues": 6})
            job += 1
    assert swept_parameters(tmp_path) == ["cable_amp", "dt_max"]
    spec = Aggregation(onsets={"collapse": Onset("cable_amp", ("collapsed",))})
    out = aggregate(tmp_path, spec)
    results = out["results"]
    assert out["by"] == ["cable_amp", "dt_max"] and list(results.columns[:2]) == ["job", "dt_max"]
    assert sorted(results["dt_max"].unique()) == [0.01, 0.02]
    onset = out["onsets"]["collapse"].set_index("dt_max")  # the fit parameter is not part of the point
    assert len(onset) == 2 and (onset["n_tissues"] == 18).all() and (onset["n_collapsed"] == 9).all()
    assert (onset["cable_amp_lo"] == 1.0).all() and (onset["cable_amp_hi"] == 2.0).all()
    assert ((onset["cable_amp_crit"] > 1.0) & (onset["cable_amp_crit"] < 3.0)).all()
    assert "T_crit" not in onset and "n_pinched" not in onset
    assert (out["job_status"]["status"] == "complete").all() and len(out["job_status"]) == 6
    assert (tmp_path / "collapse.csv").is_file() and (tmp_path / "outcomes.png").is_file()
    # and the stats report of the same sweep groups by the same swept parameters
    tables, key = stats.load_tables(tmp_path)
    assert stats.parameter_columns(tables["results"], key, stats.settings_of(tmp_path)) == \
        ["dt_max", "z_noise", "cable_amp"]


def test_budding_and_another_study_differ_only_in_their_aggregation(tmp_path):
    # the same tables gathered with budding's aggregation and with none: no study name is built in
    for i, (c, f) in enumerate([(0.0, 1.0), (0.1, 1.0)]):
        _hydra_job(tmp_path, str(i), [f"experiment.c={c}", f"experiment.f={f}"], _synthetic(3.5, c=c, f=f), None)
    bare = aggregate(tmp_path, Aggregation(), plot=False)
    assert bare["onsets"] == {} and not (tmp_path / "tcrit.csv").exists()
    assert bare["by"] == ["c"]  # without multirun.yaml: the override whose value differs between jobs
    budding = aggregate(tmp_path, BUDDING, plot=False)
    assert set(budding["onsets"]) == {"tcrit", "tcrit_closure"} and len(budding["onsets"]["tcrit"]) == 2


def test_a_job_summary_without_its_speed_keys_is_read(tmp_path, capsys):
    _hydra_job(tmp_path, "0", ["experiment.c=0"], _synthetic(3.5), {"tissues": 20})
    _hydra_job(tmp_path, "1", ["experiment.c=0.1"], _synthetic(3.5, c=0.1), {"tissues": 20, "wall_time": 2.0})
    main([str(tmp_path), "--no-plot"])
    out = capsys.readouterr().out
    assert "20 tissues per job" in out and "wall time per job: mean 2.0 s" in out
    assert "steps/s" not in out


def test_an_unknown_aggregation_key_is_an_error_naming_it():
    from torchvertex.errors import ConfigError

    with pytest.raises(ConfigError, match=r"aggregate\.onsets\.tcrit\.colour"):
        Aggregation.from_mapping({"onsets": {"tcrit": {"parameter": "T", "outcomes": ["pinched"], "colour": "red"}}})
    with pytest.raises(ConfigError, match=r"aggregate\.bye"):
        Aggregation.from_mapping({"bye": ["c"]})
    spec = Aggregation.from_mapping({"by": ["c", "f"], "onsets": {"x": {"parameter": "T", "outcomes": ["pinched"]}}})
    assert spec.by == ("c", "f") and spec.onsets["x"] == Onset("T", ("pinched",))
