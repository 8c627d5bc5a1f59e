"""The sweep is the batch: batched per-run parameters, the work queue, checkpoints and
resume, the compile choice, and one batched job read as a sweep (real runs, tiny sheet)."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from torchvertex.dynamics import DynamicsConfig
from torchvertex.errors import ConfigError, FileFormatError
from torchvertex.runner import COMPILE_WORK, compile_choice, refill_period
from torchvertex.settings import SheetConfig
from torchvertex.studies import budding
from torchvertex.sweep import aggregate

ROOT = Path(__file__).resolve().parent.parent
SHEET = SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3, max_sides=16)
DYN = DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=3.0, force_tol=1e-3, min_area=1e-4,
                     record_every=50, check_every=50, compile=False)
#: Columns that must agree bit for bit between two ways of running the same runs.
SAME = ["tissue", "T", "c", "f", "seed", "outcome", "t_end", "step_end", "energy", "height", "n_t1", "n_t2"]


def _config(**kw) -> budding.Config:
    base = dict(T=(7.0, 2.0), n_seeds=1, c=(0.0, 0.1), f=0.5, compare_2d=False, tissue=SHEET, dynamics=DYN,
                compact_every=50)
    return budding.Config(**{**base, **kw})


def _sorted(df: pd.DataFrame, keys: list[str]) -> pd.DataFrame:
    return df.sort_values(keys, kind="stable").reset_index(drop=True)


# ---------------------------------------------------------------- parameters
def test_every_per_run_parameter_takes_a_value_or_a_list_and_the_job_runs_their_product():
    config = budding.Config(T=(3.0, 4.0), c=(0.0, 0.05, 0.1), f=(1.0, 0.5), noise=0.1, n_seeds=2, compare_2d=False)
    table = budding.ensemble(config)
    assert len(table) == 2 * 3 * 2 * 2
    assert set(map(tuple, table[["c", "f", "T"]].drop_duplicates().to_numpy())) == \
        {(c, f, T) for c in (0.0, 0.05, 0.1) for f in (1.0, 0.5) for T in (3.0, 4.0)}
    assert (table["noise"] == 0.1).all() and set(table["seed"]) == {0, 1}
    assert config.c == (0.0, 0.05, 0.1) and budding.Config(c=0.2).c == (0.2,)
    pattern = budding.build_pattern(config, table)
    assert pattern.batch_size == len(table)


def test_a_points_table_from_a_list_csv_or_yaml_gives_the_same_runs(tmp_path):
    rows = [{"c": 0.0, "f": 0.5, "T": 4.0, "seed": 3}, {"c": 0.1, "f": 1.0, "T": 6.0, "seed": 5}]
    pd.DataFrame(rows).to_csv(tmp_path / "p.csv", index=False)
    (tmp_path / "p.yaml").write_text("\n".join(f"- {json.dumps(r)}" for r in rows))
    tables = [budding.ensemble(budding.Config(points=p, compare_2d=False))
              for p in (rows, str(tmp_path / "p.csv"), str(tmp_path / "p.yaml"))]
    for t in tables:
        assert t[["c", "f", "T", "seed"]].to_dict("records") == rows
    block = budding.ensemble(budding.Config(points=[{"f": 0.5, "c": [0.0, 0.1], "T": [3.0, 4.0]}], n_seeds=2,
                                            compare_2d=False))
    assert len(block) == 8 and set(block["f"]) == {0.5}


def test_shards_split_the_runs_and_together_hold_every_run_once():
    config = budding.Config(T=(3.0, 4.0, 5.0), c=(0.0, 0.1), n_seeds=2, compare_2d=False)
    whole = budding.ensemble(config)
    parts = [budding.ensemble(budding.Config(T=config.T, c=config.c, n_seeds=2, compare_2d=False, shard=i, shards=3))
             for i in range(3)]
    cols = ["T", "c", "seed"]
    union = pd.concat([p[cols] for p in parts]).sort_values(cols).reset_index(drop=True)
    assert union.equals(whole[cols].sort_values(cols).reset_index(drop=True))


@pytest.mark.parametrize(("kw", "message"), [
    ({"c": (0.0, -0.1)}, "experiment.c must be >= 0"),
    ({"f": 0.0}, "experiment.f must be positive"),
    ({"T": ()}, "experiment.T must be a number or a non-empty list"),
    ({"T": (1.0, float("nan"))}, "experiment.T must hold finite numbers"),
    ({"noise": 2.0}, "experiment.noise must lie in"),
    ({"seed": -1}, "experiment.seed must be an integer"),
    ({"points": [{"c": 0.1, "Tt": 3.0}]}, "unknown key 'Tt'"),
    ({"points": [{"f": -1.0}]}, r"experiment.points\[0\].f must be positive"),
    ({"points": "no/such.csv"}, "no such file"),
    ({"T": (3.0, 3.0)}, "listed twice"),
    ({"shard": 2, "shards": 2}, "experiment.shard must lie in"),
    ({"batch_size": 0}, "experiment.batch_size"),
])
def test_bad_parameters_are_refused_by_name(kw, message):
    with pytest.raises(ConfigError, match=message):
        budding.ensemble(budding.Config(compare_2d=False, **kw))


# ---------------------------------------------------------------- queue and resume
def test_queued_runs_equal_the_runs_of_one_batch_bit_for_bit():
    whole = budding.run(_config())
    queued = budding.run(_config(batch_size=2))
    assert queued["batch_size"] == 2 and whole["batch_size"] == 4
    assert whole["results"][SAME].equals(queued["results"][SAME])
    assert (whole["results"]["n_t1"] > 0).any()
    for name, keys in (("timeseries", ["tissue", "step"]), ("events", ["tissue", "time", "edge", "kind"])):
        assert _sorted(whole[name], keys).equals(_sorted(queued[name], keys)), name


def _app(args: list[str]) -> subprocess.Popen:
    env = {**os.environ, "CI": "true"}
    return subprocess.Popen([sys.executable, "-m", "torchvertex", *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _rows(path: Path) -> int:
    try:
        return len(pd.read_parquet(path / "results.parquet"))
    except (OSError, ValueError):
        return 0


def test_a_killed_queued_job_run_again_continues_to_the_uninterrupted_results(tmp_path):
    """SIGKILL once a checkpoint is on disk and a run has finished; the same command again
    skips the finished runs, continues the checkpoint's and starts the rest: the union of
    rows is every run once, equal bit for bit to the uninterrupted job's."""
    args = ["tissue=tiny", "experiment.T=[7.0,2.0,4.5]", "experiment.c=[0.0,0.1]", "experiment.n_seeds=1",
            "experiment.compare_2d=false", "experiment.batch_size=2", "experiment.checkpoint_every=100",
            "experiment.compact_every=50", "experiment.dynamics.t_max=4", "experiment.dynamics.check_every=50",
            "experiment.dynamics.record_every=50", "experiment.dynamics.max_step=0.03",
            "experiment.dynamics.dt_max=0.03", "threads=1", "progress=false"]
    job = tmp_path / "job"
    proc = _app([*args, f"hydra.run.dir={job}"])
    deadline = time.time() + 240
    while time.time() < deadline and proc.poll() is None:
        if (job / "checkpoint.json").exists() and _rows(job) >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, f"the job ended before it could be killed: {proc.stderr.read()[-2000:]}"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    before = _rows(job)
    ckpt = json.loads((job / "checkpoint.json").read_text())
    assert 1 <= before < 6 and ckpt["ids"] and not (job / "job_summary.json").exists()
    again = _app([*args, f"hydra.run.dir={job}"])
    assert again.wait(timeout=300) == 0, again.stderr.read()[-3000:]
    summary = json.loads((job / "job_summary.json").read_text())
    assert summary["resumed_runs"] == before and not (job / "checkpoint.json").exists()
    clean = tmp_path / "clean"
    ref = _app([*args, f"hydra.run.dir={clean}"])
    assert ref.wait(timeout=300) == 0, ref.stderr.read()[-3000:]
    got, want = (pd.read_parquet(d / "results.parquet") for d in (job, clean))
    assert got["tissue"].is_unique and len(got) == len(want) == 6
    assert _sorted(got, ["tissue"])[SAME].equals(_sorted(want, ["tissue"])[SAME])
    for name, keys in (("timeseries", ["tissue", "step"]), ("events", ["tissue", "time", "edge", "kind"])):
        a, b = (pd.read_parquet(d / f"{name}.parquet") for d in (job, clean))
        assert _sorted(a, keys).equals(_sorted(b, keys)), name


def test_a_run_directory_of_another_job_is_refused_not_resumed(tmp_path):
    budding.run(_config(T=(2.0,), c=0.0), out_dir=tmp_path)
    with pytest.raises(FileFormatError, match="another job"):
        budding.run(_config(T=(2.5,), c=0.0), out_dir=tmp_path)
    again = budding.run(_config(T=(2.0,), c=0.0), out_dir=tmp_path)  # the same job: every run skipped
    assert again["resumed_runs"] == 1 and again["tissue_steps"] == 0


# ---------------------------------------------------------------- compile, schedules
def test_compile_is_chosen_by_the_job_size_and_an_explicit_setting_wins():
    long = DynamicsConfig(dt_max=0.01, t_max=120.0, max_steps=40000)
    assert compile_choice(None, 400, long)[0] and not compile_choice(None, 4, DYN)[0]
    assert compile_choice(False, 400, long) == (False, "set by dynamics.compile")
    assert "tissue-steps" in compile_choice(None, 1, long)[1]
    n = -(-COMPILE_WORK // 12000)
    assert compile_choice(None, n, long)[0] and not compile_choice(None, n - 1, long)[0]
    config, why = budding.resolved(budding.Config())
    assert config.dynamics.compile is not None and "auto" in why


def test_runs_start_only_where_every_schedule_lines_up():
    t1 = budding.ensemble_of(_config(T=(2.0,), c=0.0)).topology
    assert refill_period(DYN, t1) == 50  # check 50, record 50, pinch every 10
    assert refill_period(DynamicsConfig(check_every=30, record_every=20, min_progress=1e-3, progress_window=200)) \
        == 600


# ---------------------------------------------------------------- one job as a sweep
def test_one_batched_job_and_a_multirun_of_its_shards_give_the_same_onset_table(tmp_path):
    config = _config(T=(2.0, 7.0), c=(0.0,), n_seeds=2)
    budding.run(config, out_dir=tmp_path / "one")
    for i in range(2):
        budding.run(budding.Config(**{**config.__dict__, "shard": i, "shards": 2}), out_dir=tmp_path / "multi" / str(i))
    from torchvertex.sweep import Aggregation

    spec = Aggregation.from_mapping({"by": ["c", "f"], "onsets": {"tcrit_closure": {
        "parameter": "T", "outcomes": ["pinched", "closed_flat", "collapsed"]}}})
    one, multi = (aggregate(tmp_path / d, spec, plot=False) for d in ("one", "multi"))
    a, b = one["onsets"]["tcrit_closure"], multi["onsets"]["tcrit_closure"]
    cols = [c for c in a.columns if c not in ("complete", "incomplete_jobs")]
    assert len(a) == 1 and a[cols].equals(b[cols])
    assert (one["job_status"]["status"] == "complete").all() and (multi["job_status"]["status"] == "complete").all()
    assert np.array_equal(np.sort(one["results"]["energy"]), np.sort(multi["results"]["energy"]))


@pytest.mark.slow
def test_compiled_queued_and_resumed_runs_equal_the_runs_of_one_batch_bit_for_bit(tmp_path):
    """Under ``dynamics.compile`` (the budding job's default at the phase diagram's size)
    the queue and a resume in another process give the runs of one batch bit for bit: the
    dynamic-width kernel is chosen without a timing, and a run's forces do not depend on
    its batch. (Slow: compiling the tiny sheet's kernels takes minutes on a cold cache.)"""
    dyn = dataclasses.replace(DYN, compile=True)
    whole = budding.run(_config(dynamics=dyn, T=(7.0, 2.0, 4.5)))
    queued = budding.run(_config(dynamics=dyn, T=(7.0, 2.0, 4.5), batch_size=2))
    assert whole["results"][SAME].equals(queued["results"][SAME])
    assert (whole["results"]["n_t1"] > 0).any()
    for name, keys in (("timeseries", ["tissue", "step"]), ("events", ["tissue", "time", "edge", "kind"])):
        assert _sorted(whole[name], keys).equals(_sorted(queued[name], keys)), name


def test_the_pinchoff_experiment_holds_the_committed_diagram_in_one_job():
    """``experiment=pinchoff`` composes into one budding job of the replaced diagram's 488
    runs (122 points x 4 seeds, the same (f, c, T) points), on its sheet, step and window,
    compiled by the job-size rule, checkpointed, in a fixed run directory (so the same
    command resumes it)."""
    from hydra import compose, initialize_config_dir

    from torchvertex.__main__ import CONFIG_DIR
    from torchvertex.app import study_config
    from torchvertex.config import register_configs

    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("config", overrides=["experiment=pinchoff"], return_hydra_config=True)
    study, config = study_config(cfg)
    table = budding.ensemble(config)
    previous = pd.read_csv(ROOT / "experiments" / "pinchoff_phase_diagram" / "previous" / "runs.csv")
    key = ["f", "c", "T", "seed"]
    assert len(table) == len(previous) == 488
    assert _sorted(table[key], key).equals(_sorted(previous[key].astype(table[key].dtypes.to_dict()), key))
    sheet = config.tissue
    assert (sheet.nx, sheet.ny, sheet.patch_radius, sheet.max_sides) == (20, 23, 3.1, 16)
    assert (config.dynamics.dt_max, config.dynamics.max_step, config.dynamics.t_max) == (0.01, 0.02, 120.0)
    assert not config.compare_2d and config.checkpoint_every > 0 and budding.resolved(config)[0].dynamics.compile
    assert cfg.hydra.run.dir == "outputs/pinchoff"


def test_the_appendage_batches_its_cable_amplitude_with_its_replicas():
    from torchvertex.studies import appendage

    config = appendage.Config(cable_amp=(1.0, 2.5), replicas=3)
    ens, _ = appendage.ensemble_of(config)
    assert ens.tissue.batch_size == 6 and ens.table["cable_amp"].tolist() == [1.0] * 3 + [2.5] * 3
    assert ens.table["seed"].tolist() == [0, 1, 2, 0, 1, 2] and ens.table["replica"].tolist() == [0, 1, 2] * 2
    assert ens.source.profiles[0].amp.tolist() == [1.0] * 3 + [2.5] * 3
    one, _ = appendage.ensemble_of(appendage.Config(cable_amp=2.0, replicas=2))
    assert one.table["cable_amp"].tolist() == [2.0, 2.0]
    with pytest.raises(ConfigError, match="cable_amp"):
        appendage.Config(cable_amp=())


def test_refinement_adds_a_tension_where_the_onset_interval_is_wide_and_stops_on_target_or_budget():
    """One round of ``experiment.refine``: a point whose closure-onset interval is wider than
    the target gets ``n_seeds`` runs at one new tension inside it (the posterior median, or
    the middle of the widest gap); a point already narrow gets none; the run budget is kept."""
    rows = []
    for c, flips in ((0.0, {3.0: 0, 4.0: 2, 5.0: 4}), (0.1, {3.0: 0, 3.1: 0, 3.2: 4, 5.0: 4})):
        for T, closed in flips.items():
            rows += [{"dim": 3, "c": c, "f": 0.5, "noise": 0.15, "T": T,
                      "outcome": "closed_flat" if k < closed else "max_time"} for k in range(4)]
    results = pd.DataFrame(rows)
    config = budding.Config(n_seeds=4, compare_2d=False, refine=budding.RefineConfig(enabled=True, width=0.5,
                                                                                     max_runs=40))
    new = budding.refinement(config, results)
    assert [p["c"] for p in new] == [0.0]  # c = 0.1 is bracketed within 0.1
    assert 3.0 < new[0]["T"] < 5.0 and new[0]["T"] not in (3.0, 4.0, 5.0) and new[0]["seeds"] == (0, 1, 2, 3)
    assert budding.refinement(dataclasses.replace(config, refine=dataclasses.replace(config.refine, max_runs=3)),
                              results) == []
    table = budding.ensemble(config, [new])
    assert len(table) == len(budding.ensemble(config)) + 4 and (table.tail(4)["T"] == new[0]["T"]).all()
    with pytest.raises(ConfigError, match="shards"):
        budding.run(budding.Config(refine=budding.RefineConfig(enabled=True), shards=2))


def test_a_refined_job_runs_its_new_tensions_in_the_same_job_and_files(tmp_path):
    refine = budding.RefineConfig(enabled=True, width=0.1, rounds=1, max_runs=8)
    out = budding.run(_config(T=(2.0, 7.0), c=0.0, n_seeds=2, refine=refine), out_dir=tmp_path)
    res = pd.read_parquet(tmp_path / "results.parquet")
    assert out["refinement_rounds"] == 1 and len(res) == len(out["results"]) == 6 and res["tissue"].is_unique
    new = res[~res["T"].isin([2.0, 7.0])]
    assert len(new) == 2 and 2.0 < new["T"].iloc[0] < 7.0
    assert json.loads((tmp_path / "job_summary.json").read_text())["tissues"] == 6


def test_a_second_job_in_a_running_jobs_directory_is_refused(tmp_path):
    """Two jobs in one directory would mix their rows: the second fails at once, naming the
    directory, while the first holds its lock, and may once it is released."""
    from torchvertex.runner import locked

    other = [sys.executable, "-c", f"from torchvertex.runner import locked\nwith locked({str(tmp_path)!r}): pass"]
    with locked(tmp_path):
        proc = subprocess.run(other, capture_output=True, text=True, timeout=120)
        assert proc.returncode != 0 and "RunDirectoryBusyError" in proc.stderr, proc.stderr[-2000:]
        assert str(tmp_path) in proc.stderr and "another job is running" in proc.stderr
        with locked(tmp_path):  # the holder may take it again
            pass
    assert subprocess.run(other, capture_output=True, timeout=120).returncode == 0  # released


def test_a_job_split_over_worker_processes_gives_the_runs_of_one_process(tmp_path):
    """``experiment.workers = 2``: two processes, a shard each in ``shard-<k>/``, the same
    rows bit for bit as one process; ``torchvertex.sweep`` reads the job's directory as one
    sweep of both shards; the automatic count is one per thread only for a compiled CPU job."""
    config = _config(T=(7.0, 2.0), c=(0.0, 0.1))
    one = budding.run(config)["results"]
    split = budding.run(dataclasses.replace(config, workers=2), out_dir=tmp_path)
    assert split["workers"] == 2 and sorted(p.name for p in tmp_path.glob("shard-*")) == ["shard-0", "shard-1"]
    key = ["T", "c", "seed"]
    cols = [c for c in SAME if c != "tissue"]
    assert _sorted(split["results"][cols], key).equals(_sorted(one[cols], key))
    from torchvertex.sweep import collect, job_status

    rows = collect(tmp_path)
    assert len(rows) == 4 and set(rows["job"]) == {"shard-0", "shard-1"}
    assert (job_status(tmp_path, rows, ["c"])["status"] == "complete").all()
    compiled = dataclasses.replace(config, dynamics=dataclasses.replace(DYN, compile=True))
    assert budding.worker_count(compiled, 2) == 2 and budding.worker_count(config, 2) == 1
    assert budding.worker_count(dataclasses.replace(compiled, device="cuda"), 8) == 1
