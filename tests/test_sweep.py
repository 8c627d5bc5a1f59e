"""Sweeps: T_crit estimation, aggregation of partial sweeps, and real tiny multiruns through launchers."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd

from torchvertex.results import write_parquet
from torchvertex.sweep import CLOSURE, aggregate, collect, logistic_posterior, main, tcrit_table

ROOT = Path(__file__).resolve().parent.parent


def _synthetic(T_crit: float, seeds: int = 4, grid=(2.0, 3.0, 4.0, 5.0, 6.0), c=0.0, f=1.0) -> pd.DataFrame:
    rows = [dict(T=T, seed=s, c=c, f=f, dim=3, energy=1.0, outcome="pinched" if T > T_crit else "equilibrated")
            for T in grid for s in range(seeds)]
    return pd.DataFrame(rows)


def test_logistic_posterior_lies_in_the_gap_of_separated_data():
    T = np.repeat([2.0, 3.0, 4.0, 5.0], 4)
    fit = logistic_posterior(T, T >= 4.0)
    assert 3.0 < fit["T_crit"] < 4.0
    assert 2.9 <= fit["T_crit_lo"] < fit["T_crit"] < fit["T_crit_hi"] <= 4.1


def test_logistic_posterior_recovers_a_known_curve():
    rng = np.random.default_rng(0)
    T = np.repeat(np.linspace(2, 6, 9), 40)
    pinched = rng.random(T.size) < 1 / (1 + np.exp(-(T - 4.3) / 0.4))
    fit = logistic_posterior(T, pinched)
    assert fit["T_crit_lo"] < 4.3 < fit["T_crit_hi"]
    assert fit["T_crit_hi"] - fit["T_crit_lo"] < 0.6
    assert 0.2 < fit["width"] < 0.8


def test_fewer_seeds_give_wider_intervals():
    wide = tcrit_table(_synthetic(3.5, seeds=1)).iloc[0]
    narrow = tcrit_table(_synthetic(3.5, seeds=8)).iloc[0]
    assert narrow["T_crit_hi"] - narrow["T_crit_lo"] < wide["T_crit_hi"] - wide["T_crit_lo"]


def test_tcrit_table_brackets_and_censoring():
    df = pd.concat([_synthetic(3.5, c=0.0), _synthetic(4.5, c=0.1), _synthetic(9.0, c=0.2), _synthetic(0.0, c=0.3)])
    df = pd.concat([df, df.assign(dim=2, outcome="equilibrated")])  # 2D twins do not count
    tc = tcrit_table(df).set_index("c")
    assert len(tc) == 4 and (tc["n_tissues"] == 20).all()
    assert (tc.loc[0.0, "T_lo"], tc.loc[0.0, "T_hi"]) == (3.0, 4.0)
    assert 3.0 < tc.loc[0.0, "T_crit"] < 4.0 and 4.0 < tc.loc[0.1, "T_crit"] < 5.0
    assert tc.loc[0.2, "censored"] == "above" and np.isnan(tc.loc[0.2, "T_crit"]) and tc.loc[0.2, "T_lo"] == 6.0
    assert tc.loc[0.3, "censored"] == "below" and np.isnan(tc.loc[0.3, "T_lo"]) and tc.loc[0.3, "T_hi"] == 2.0


def test_ring_closure_counts_collapses_as_events():
    df = _synthetic(3.5)
    high = df["T"] >= 5.0
    df.loc[high, "outcome"] = "collapsed"  # the cable crushes the patch before it pinches
    pinch = tcrit_table(df).iloc[0]
    close = tcrit_table(df, events=CLOSURE).iloc[0]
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
    out = aggregate(tmp_path)
    assert len(out["results"]) == 60 and out["results"]["job"].nunique() == 3
    assert len(out["tcrit"]) == 3
    assert len(out["closure"]) == 3
    for name in ("sweep_results.parquet", "tcrit.csv", "tcrit_closure.csv", "phase_diagram.png", "outcomes.png"):
        assert (tmp_path / name).is_file()
    assert len(collect(tmp_path)) == 60  # the sweep's own table is not gathered again
    main([str(tmp_path), "--no-plot"])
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
    results, tcrit = agg["results"], agg["tcrit"]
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


def test_tiny_sweep_through_joblib(tmp_path):
    _multirun(tmp_path, ["hydra/launcher=joblib", "hydra.launcher.n_jobs=2"])


def test_tiny_sweep_through_submitit_local(tmp_path):
    results = _multirun(tmp_path, ["hydra/launcher=local"])
    assert (tmp_path / ".submitit").is_dir()
    assert results["job"].nunique() == 4
