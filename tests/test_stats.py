"""Ensemble statistics against hand-computed values on small fixed tables."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from matplotlib.figure import Figure
from scipy import stats as sps

from torchvertex import stats
from torchvertex.errors import ConfigError

Z95 = 1.959963984540054  # the 97.5 % standard normal quantile


# ------------------------------------------------------------- intervals
def test_wilson_interval_3_of_10_matches_closed_form():
    lo, hi = stats.wilson_interval(3, 10)
    p, n, z = 0.3, 10, Z95
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z / (1 + z * z / n) * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    assert lo == pytest.approx(centre - half, abs=1e-12)
    assert hi == pytest.approx(centre + half, abs=1e-12)
    # the same numbers to four places, as tabulated (e.g. Newcombe 1998, Table I style)
    assert (round(float(lo), 4), round(float(hi), 4)) == (0.1078, 0.6032)


def test_wilson_interval_edges_and_vectorised():
    lo, hi = stats.wilson_interval(np.array([0, 10, 0]), np.array([10, 10, 0]))
    z2 = Z95**2
    assert lo[0] == 0.0 and hi[0] == pytest.approx(z2 / (10 + z2))  # k = 0: upper bound z²/(n + z²)
    assert hi[1] == pytest.approx(1.0) and lo[1] == pytest.approx(10 / (10 + z2))
    assert np.isnan(lo[2]) and np.isnan(hi[2])
    with pytest.raises(ConfigError):
        stats.wilson_interval(4, 3)


def test_clopper_pearson_matches_beta_quantiles():
    lo, hi = stats.clopper_pearson_interval(3, 10)
    assert lo == pytest.approx(sps.beta.ppf(0.025, 3, 8), rel=1e-12)
    assert hi == pytest.approx(sps.beta.ppf(0.975, 4, 7), rel=1e-12)
    assert (round(float(lo), 4), round(float(hi), 4)) == (0.0667, 0.6525)
    # k = 0 and k = n have closed forms: upper 1 − (α/2)^{1/n}, lower (α/2)^{1/n}
    lo0, hi0 = stats.clopper_pearson_interval(0, 12)
    lon, hin = stats.clopper_pearson_interval(12, 12)
    assert lo0 == 0 and hi0 == pytest.approx(1 - 0.025 ** (1 / 12))
    assert hin == 1 and lon == pytest.approx(0.025 ** (1 / 12))
    # exact interval is wider than Wilson's here
    wlo, whi = stats.wilson_interval(3, 10)
    assert lo < wlo and hi > whi


def test_binomial_interval_rejects_unknown_method():
    with pytest.raises(ConfigError, match="wilson"):
        stats.binomial_interval(1, 2, method="wald")


# ------------------------------------------------------------- bootstrap
def test_bootstrap_two_point_sample_has_known_quantiles():
    # resample means of [1, 2] are 1, 1.5, 2 with probabilities 1/4, 1/2, 1/4, so the
    # 2.5 % and 97.5 % quantiles are the extremes
    est, lo, hi = stats.bootstrap_interval([1.0, 2.0], np.mean, n_resamples=4000, rng=7)
    assert (est, lo, hi) == (1.5, 1.0, 2.0)


def test_bootstrap_follows_documented_recipe_with_fixed_seed():
    sample = np.array([0.5, 1.5, 2.0, 4.0, 7.5, 3.0, 2.5])
    est, lo, hi = stats.bootstrap_interval(sample, np.median, n_resamples=500, confidence=0.9, rng=123)
    gen = np.random.default_rng(123)
    meds = np.median(sample[gen.integers(0, sample.size, size=(500, sample.size))], axis=1)
    assert est == 2.5
    assert (lo, hi) == tuple(np.quantile(meds, [0.05, 0.95]))
    assert stats.bootstrap_interval(sample, np.median, 500, 0.9, rng=123) == (est, lo, hi)
    assert stats.bootstrap_interval(sample, np.mean, 500, 0.9, rng=124)[1:] != \
        stats.bootstrap_interval(sample, np.mean, 500, 0.9, rng=123)[1:]


def test_bootstrap_mean_interval_agrees_with_normal_theory():
    x = np.random.default_rng(1).normal(3.0, 2.0, size=400)
    est, lo, hi = stats.bootstrap_interval(x, np.mean, n_resamples=4000, rng=0)
    half = Z95 * x.std(ddof=1) / math.sqrt(x.size)
    assert est == pytest.approx(x.mean())
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.1)
    assert (lo + hi) / 2 == pytest.approx(est, abs=0.1 * half)


def test_bootstrap_needs_an_explicit_seed_and_handles_empty():
    with pytest.raises(ConfigError, match="seed"):
        stats.bootstrap_interval([1.0, 2.0], rng=None)
    assert all(math.isnan(v) for v in stats.bootstrap_interval([], rng=0))


# ---------------------------------------------------------- fixed tables
@pytest.fixture
def results() -> pd.DataFrame:
    """Two parameter points T = 1, 2 of 10 tissues each."""
    outcomes = ["pinched"] * 3 + ["equilibrated"] * 7 + ["pinched"] * 8 + ["max_time"] * 2
    return pd.DataFrame({
        "tissue": np.arange(20),
        "T": [1.0] * 10 + [2.0] * 10,
        "c": 0.0,
        "seed": np.arange(100, 120),
        "outcome": outcomes,
        "t_end": [4.0, 6.0, 8.0] + [50.0] * 7 + [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 50.0, 50.0],
        "energy": np.linspace(-1, 1, 20),
        "height": 0.5,
        "n_t1": [0, 1, 1, 3, 0, 0, 2, 1, 0, 0] + [2] * 10,
    })


@pytest.fixture
def events() -> pd.DataFrame:
    """T1 log: tissue 0 flips edge 5 three times and edge 7 once; tissue 1 edge 5 once;
    tissue 10 edge 2 twice."""
    return pd.DataFrame({
        "tissue": [0, 0, 0, 0, 1, 10, 10],
        "time": [1.0, 2.0, 3.0, 1.5, 0.5, 0.25, 0.75],
        "edge": [5, 5, 5, 7, 5, 2, 2],
        "attempt": [1, 2, 3, 1, 1, 1, 2],
    })


def test_parameter_columns_skip_outputs(results):
    assert stats.parameter_columns(results) == ["T", "c"]


def test_outcome_fractions_counts_and_wilson(results):
    table = stats.outcome_fractions(results, by="T")
    assert list(table.columns) == ["T", "outcome", "count", "n", "fraction", "lower", "upper"]
    assert list(table["outcome"][:3]) == ["equilibrated", "pinched", "max_time"]  # display order, zeros kept
    row = table[(table["T"] == 1.0) & (table["outcome"] == "pinched")].iloc[0]
    assert (row["count"], row["n"], row["fraction"]) == (3, 10, 0.3)
    assert (row["lower"], row["upper"]) == pytest.approx(tuple(map(float, stats.wilson_interval(3, 10))))
    zero = table[(table["T"] == 1.0) & (table["outcome"] == "max_time")].iloc[0]
    assert zero["count"] == 0 and zero["lower"] == 0.0
    cp = stats.outcome_fractions(results, by=["T", "c"], method="clopper_pearson")
    row = cp[(cp["T"] == 2.0) & (cp["outcome"] == "pinched")].iloc[0]
    assert row["lower"] == pytest.approx(sps.beta.ppf(0.025, 8, 3))
    assert stats.outcome_fractions(results, by=())["n"].unique().tolist() == [20]
    assert len(stats.outcome_fractions(results)) == 2 * 3  # by inferred: T and c


def test_outcome_fractions_missing_column_names_it(results):
    with pytest.raises(ConfigError, match="'f'"):
        stats.outcome_fractions(results, by="f")


def test_count_distribution_and_summary(results):
    dist = stats.count_distribution(results, by="T")
    t1 = dist[dist["T"] == 1.0]
    assert t1["n_t1"].tolist() == [0, 1, 2, 3]
    assert t1["tissues"].tolist() == [5, 3, 1, 1]
    assert t1["fraction"].tolist() == [0.5, 0.3, 0.1, 0.1]
    assert dist[dist["T"] == 2.0]["tissues"].tolist() == [0, 0, 10]
    summ = stats.count_summary(results, by="T", rng=3)
    s1 = summ[summ["T"] == 1.0].iloc[0]
    assert (s1["n"], s1["mean"], s1["median"], s1["min"], s1["max"], s1["any"]) == (10, 0.8, 0.5, 0, 3, 5)
    assert s1["mean_lower"] <= 0.8 <= s1["mean_upper"]
    s2 = summ[summ["T"] == 2.0].iloc[0]
    assert s2["mean_lower"] == s2["mean_upper"] == 2.0  # constant sample
    assert stats.count_summary(results, by="T", rng=3).equals(summ)


def test_junction_attempts_from_column_and_from_counts(events):
    table = stats.junction_attempts(events)
    assert table[["tissue", "edge", "attempts", "events"]].values.tolist() == [
        [0, 5, 3, 3], [0, 7, 1, 1], [1, 5, 1, 1], [10, 2, 2, 2]]
    assert table["first_time"].tolist() == [1.0, 1.5, 0.5, 0.25]
    assert table["last_time"].tolist() == [3.0, 1.5, 0.5, 0.75]
    no_col = stats.junction_attempts(events.drop(columns="attempt"))
    assert no_col["attempts"].tolist() == [3, 1, 1, 2]


def test_attempts_distribution_per_parameter_point(events, results):
    dist = stats.attempts_distribution(events, results, by="T")
    assert dist[dist["T"] == 1.0][["attempts", "junctions"]].values.tolist() == [[1, 2], [2, 0], [3, 1]]
    assert dist[dist["T"] == 2.0][["attempts", "junctions"]].values.tolist() == [[1, 0], [2, 1]]
    assert dist[dist["T"] == 1.0]["fraction"].tolist() == pytest.approx([2 / 3, 0, 1 / 3])


def test_first_t1_times_with_censoring(events, results):
    first = stats.first_event_times(results, events)
    assert first.loc[first["tissue"] == 0, "first_time"].item() == 1.0
    assert first.loc[first["tissue"] == 1, "first_time"].item() == 0.5
    assert first.loc[first["tissue"] == 2, "observed_time"].item() == 8.0  # censored at t_end
    assert first["had_event"].sum() == 3
    table = stats.time_to_first_t1(results, events, by="T", rng=0)
    r1 = table[table["T"] == 1.0].iloc[0]
    assert (r1["n"], r1["events"], r1["mean"], r1["median"]) == (10, 2, 0.75, 0.75)
    assert 0.5 <= r1["mean_lower"] <= r1["mean_upper"] <= 1.0
    assert (r1["fraction_lower"], r1["fraction_upper"]) == pytest.approx(
        tuple(map(float, stats.wilson_interval(2, 10))))


def test_time_to_pinch_off(results):
    table = stats.time_to_outcome(results, by="T", rng=0)
    r1, r2 = table.iloc[0], table.iloc[1]
    assert (r1["events"], r1["mean"], r1["median"]) == (3, 6.0, 6.0)
    assert (r2["events"], r2["mean"], r2["median"]) == (8, 4.5, 4.5)
    assert r2["mean_lower"] < 4.5 < r2["mean_upper"]
    assert r2["fraction"] == 0.8


def test_align_profiles_on_first_event(events):
    t = np.linspace(0, 4, 41)
    ts = pd.concat([pd.DataFrame({"tissue": k, "t": t, "energy": slope * t + 10 * k})
                    for k, slope in ((0, -1.0), (1, -2.0), (5, 0.0))])
    al = stats.align_profiles(ts, events, window=(-0.5, 0.5), n_points=11)
    assert sorted(al["tissue"].unique()) == [0, 1]  # tissue 5 had no event
    a0 = al[al["tissue"] == 0]
    np.testing.assert_allclose(a0["tau"], np.linspace(-0.5, 0.5, 11))
    np.testing.assert_allclose(a0["energy"], -np.linspace(-0.5, 0.5, 11), atol=1e-12)
    a1 = al[al["tissue"] == 1]
    assert a1["event_time"].iloc[0] == 0.5
    np.testing.assert_allclose(a1["energy"], -2 * np.linspace(-0.5, 0.5, 11), atol=1e-12)
    # second event of tissue 0 is at t = 1.5 (edge 7); outside its series the profile is NaN
    second = stats.align_profiles(ts, events, event_index=1, window=(-2.0, 0.0), n_points=5, relative=False)
    s0 = second[second["tissue"] == 0]
    assert np.isnan(s0["energy"].iloc[0]) and s0["energy"].iloc[-1] == pytest.approx(-1.5)
    summ = stats.profile_summary(al, by=())
    mid = summ[np.isclose(summ["tau"], 0.0)].iloc[0]
    assert (mid["n"], mid["mean"]) == (2, 0.0)
    assert summ.iloc[0]["mean"] == pytest.approx((0.5 + 1.0) / 2)


def test_ensemble_report_writes_tables_and_figures(results, events, tmp_path):
    ts = pd.DataFrame({"tissue": np.repeat(np.arange(20), 5), "t": np.tile(np.linspace(0, 4, 5), 20),
                       "energy": np.tile([4.0, 3.0, 2.5, 2.0, 1.8], 20), "force_norm": 1.0, "height": 0.1,
                       "n_t1": 0})
    out = stats.ensemble_report(results, events, ts, by="T", x="T", out_dir=tmp_path, rng=5)
    for name in ("outcomes", "t1_counts", "t1_summary", "pinch_time", "attempts", "first_t1", "aligned",
                 "aligned_summary"):
        assert isinstance(out[name], pd.DataFrame)
        assert (tmp_path / f"{name}.csv").exists() and (tmp_path / f"{name}.txt").exists()
    for name in ("fig_outcomes", "fig_t1_counts", "fig_attempts", "fig_aligned"):
        assert isinstance(out[name], Figure)
        assert (tmp_path / f"{name}.png").stat().st_size > 1000
    again = stats.ensemble_report(results, events, ts, by="T", rng=5)
    pd.testing.assert_frame_equal(again["first_t1"], out["first_t1"])
    assert "fraction" in (tmp_path / "outcomes.txt").read_text()


def test_grouping_on_a_gathered_sweep_key(results, events):
    # two jobs with the same tissue ids: the key must include the job
    res = pd.concat([results.assign(job=0), results.assign(job=1, T=results["T"] + 10)], ignore_index=True)
    ev = pd.concat([events.assign(job=0), events.iloc[:1].assign(job=1)], ignore_index=True)
    table = stats.time_to_first_t1(res, ev, by="T", key=("job", "tissue"), rng=0)
    assert table["events"].tolist() == [2, 1, 1, 0]
    dist = stats.attempts_distribution(ev, res, by="T", key=("job", "tissue"))
    assert set(dist["T"]) == {1.0, 2.0, 11.0}


def test_wilson_bounds_are_exact_at_the_edges():
    lo, hi = stats.wilson_interval(np.array([0, 12]), np.array([12, 12]))
    assert lo[0] == 0.0 and hi[1] == 1.0


def test_report_uses_t1_rows_for_first_times_and_all_rows_for_attempts(results, events):
    ev = events.assign(kind=["kept", "t1", "t1", "t1", "t1", "t1", "kept"])
    out = stats.ensemble_report(results, ev, by="T", rng=0)
    r1 = out["first_t1"][out["first_t1"]["T"] == 1.0].iloc[0]
    assert r1["mean"] == pytest.approx((1.5 + 0.5) / 2)  # tissue 0's first T1 is at 1.5, not the attempt at 1.0
    assert out["attempts"]["attempts"].max() == 3


def _write_job(path, results, events):
    path.mkdir(parents=True)
    results.to_parquet(path / "results.parquet", index=False)
    events.to_parquet(path / "events.parquet", index=False)


def test_load_tables_of_a_job_and_of_a_sweep(results, events, tmp_path):
    _write_job(tmp_path / "job", results, events)
    tables, key = stats.load_tables(tmp_path / "job")
    assert key == ["tissue"] and tables["timeseries"] is None
    pd.testing.assert_frame_equal(tables["results"], results)
    sweep = tmp_path / "sweep"
    _write_job(sweep / "0", results, events)
    _write_job(sweep / "1", results.assign(T=results["T"] + 10), events.iloc[:2])
    tables, key = stats.load_tables(sweep)
    assert key == ["job", "tissue"]
    assert len(tables["results"]) == 40 and sorted(tables["results"]["job"].unique()) == ["0", "1"]
    assert len(tables["events"]) == len(events) + 2
    with pytest.raises(FileNotFoundError):
        stats.load_tables(tmp_path / "nothing")


def test_command_line_report(results, events, tmp_path, capsys):
    sweep = tmp_path / "sweep"
    _write_job(sweep / "0", results, events)
    _write_job(sweep / "1", results.assign(T=results["T"] + 10), events)
    assert stats.main([str(sweep), "--by", "T", "--x", "T", "--out", str(tmp_path / "report")]) == 0
    text = capsys.readouterr().out
    assert "== outcomes" in text and "== first_t1" in text
    table = pd.read_csv(tmp_path / "report" / "outcomes.csv")
    assert sorted(table["T"].unique()) == [1.0, 2.0, 11.0, 12.0]
    assert (tmp_path / "report" / "fig_outcomes.png").exists()
    assert stats.main([str(tmp_path / "missing")]) == 2
    assert "error:" in capsys.readouterr().err


def test_kaplan_meier_by_hand():
    # times 1, 2, 2 (censored), 3, 4 (censored): S = 4/5 after t = 1, then 4/5 · 3/4 = 0.6 after
    # t = 2 (the censoring at 2 counts as still at risk), then 0.6 · 1/2 = 0.3 after t = 3
    km = stats.kaplan_meier([1, 2, 2, 3, 4], [True, True, False, True, False])
    assert km["time"].tolist() == [1.0, 2.0, 3.0]
    assert km["at_risk"].tolist() == [5, 4, 2]
    assert km["events"].tolist() == [1, 1, 1]
    assert km["survival"].tolist() == pytest.approx([0.8, 0.6, 0.3])
    assert stats.kaplan_meier_median([1, 2, 2, 3, 4], [True, True, False, True, False]) == 3.0
    assert math.isnan(stats.kaplan_meier_median([1, 5, 5], [True, False, False]))
    # without censoring the KM median is the lower sample median
    assert stats.kaplan_meier_median([4, 1, 3, 2], [True] * 4) == 2.0


def test_km_median_in_time_tables(results, events):
    table = stats.time_to_outcome(results, by="T", rng=0)
    # T = 2: pinch times 1..8 and two censored at 50 -> S drops by 1/10 per event, 0.5 at t = 5
    assert table.loc[table["T"] == 2.0, "km_median"].item() == 5.0
    # T = 1: 3 of 10 pinched, KM never reaches 0.5
    assert math.isnan(table.loc[table["T"] == 1.0, "km_median"].item())
    first = stats.time_to_first_t1(results, events, by="T", rng=0)
    assert math.isnan(first.loc[first["T"] == 1.0, "km_median"].item())


def test_attempts_distribution_without_zero_rows(events, results):
    dist = stats.attempts_distribution(events, results, by="T", zeros=False)
    assert dist[["T", "attempts", "junctions"]].values.tolist() == [[1.0, 1, 2], [1.0, 3, 1], [2.0, 2, 1]]


def test_outcome_table_is_wide_and_readable(results):
    wide = stats.outcome_table(stats.outcome_fractions(results, by="T"))
    assert list(wide.columns) == ["T", "n", "equilibrated", "pinched", "max_time"]
    assert wide.loc[wide["T"] == 1.0, "pinched"].item() == "3/10 = 0.30 [0.11, 0.60]"
    one = stats.outcome_table(stats.outcome_fractions(results, by=()))
    assert one["n"].item() == 20 and one["pinched"].item().startswith("11/20 = 0.55")


def test_parameter_columns_of_two_studies_tables():
    # budding: the ensemble table (dim, T, seed, c, f, n_patch), the runner's outputs, the study's measures
    budding = pd.DataFrame({"tissue": range(4), "dim": 3, "T": [1.0, 2.0, 4.5, 8.0], "seed": 0, "c": 0.0, "f": 0.5,
                            "n_patch": 14, "outcome": "max_time", "reason": "", "t_end": 40.0, "step_end": 10,
                            "energy": 1.0, "height": 0.1, "n_t1": 0, "n_t2": 0, "bud_height": 0.2,
                            "wall_time": 1.0})
    # one seed: T names each tissue alone, so only the job's settings say it is a parameter
    assert stats.parameter_columns(budding) == ["dim", "c", "f", "n_patch"]
    assert stats.parameter_columns(budding, settings=["T", "c", "f", "n_seeds"]) == ["dim", "T", "c", "f", "n_patch"]
    assert stats.parameter_columns(pd.concat([budding, budding.assign(tissue=budding["tissue"] + 4, seed=1)])) == \
        ["dim", "T", "c", "f", "n_patch"]
    # appendage: replicas of one parameter point; the replica number is no parameter, the height no input
    appendage = pd.DataFrame({"tissue": range(3), "replica": range(3), "seed": range(3), "z_noise": 0.02,
                              "cable_amp": 2.0, "outcome": "max_time", "t_end": 60.0, "appendage_height": 0.5})
    assert stats.parameter_columns(appendage) == ["z_noise", "cable_amp"]
    fractions = stats.outcome_fractions(appendage)
    assert fractions[["z_noise", "cable_amp", "count", "n"]].values.tolist() == [[0.02, 2.0, 3, 3]]


def test_profile_summary_of_runs_without_any_event_is_an_empty_table():
    """An ensemble in which no tissue made a T1 has no aligned profile: the summary is an
    empty table with its columns (it raised a TypeError on the object column)."""
    ts = pd.DataFrame({"tissue": [0, 0], "t": [0.0, 1.0], "energy": [2.0, 1.0]})
    none = pd.DataFrame({"tissue": pd.Series([], dtype="int64"),
                         "time": pd.Series([], dtype="float64"), "kind": pd.Series([], dtype="object"),
                         "edge": pd.Series([], dtype="int64")})
    al = stats.align_profiles(ts, none, window=(-0.5, 0.5), n_points=5)
    summ = stats.profile_summary(al, by=())
    assert summ.empty and {"tau", "n", "mean", "median", "lower", "upper"} <= set(summ.columns)
