"""A run directory belongs to one job; completeness is read from the jobs' identities;
readers never swallow a bad input (issue 32, items 1-3). Real runs on a tiny sheet, few steps."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from torchvertex import app, runner, stats, sweep
from torchvertex.dynamics import DynamicsConfig
from torchvertex.errors import ConfigError, FileFormatError, ForeignJobError, RunDirectoryBusyError
from torchvertex.results import job_identity, table_identity, write_parquet
from torchvertex.settings import SheetConfig
from torchvertex.studies import budding

ROOT = Path(__file__).resolve().parent.parent
SHEET = SheetConfig(nx=6, ny=7, patch_radius=1.1, z_noise=0.3, max_sides=12)
DYN = DynamicsConfig(integrator="euler", dt_max=0.03, max_step=0.03, t_max=0.6, force_tol=1e-3, min_area=1e-4,
                     record_every=10, check_every=10, compile=False)
#: The files of a finished budding job.
FINISHED = {"results.parquet", "timeseries.parquet", "events.parquet", "final.h5", "final_geometry.npz",
            "job_summary.json", "summary.png", "config.json", "budding_config.json"}


def _config(**kw) -> budding.Config:
    base = dict(T=(7.0, 2.0), n_seeds=1, c=0.0, f=0.5, compare_2d=False, tissue=SHEET, dynamics=DYN, compact_every=10)
    return budding.Config(**{**base, **kw})


def _snapshot(d: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in d.iterdir() if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def jobs(tmp_path_factory) -> dict[str, Path]:
    """Two finished jobs: ``a`` (2 runs) and ``b`` (another config, 3 runs)."""
    root = tmp_path_factory.mktemp("jobs")
    budding.run(_config(), out_dir=root / "a")
    budding.run(_config(T=(7.0, 2.0, 4.5)), out_dir=root / "b")
    return {"a": root / "a", "b": root / "b"}


# ------------------------------------------------------------ 1. one job per run directory
def test_a_second_job_in_a_finished_jobs_directory_is_refused_and_leaves_it_whole(jobs, tmp_path):
    d = tmp_path / "a"
    shutil.copytree(jobs["a"], d)
    before = _snapshot(d)
    with pytest.raises(ForeignJobError) as err:
        budding.run(_config(T=(2.5,)), out_dir=d)
    msg = str(err.value)
    assert str(d) in msg and "another job" in msg and "job_summary.json" in msg and "results.parquet" in msg
    assert "overwrite" in msg
    assert _snapshot(d) == before  # nothing of the first job was touched, its summary included
    assert sweep.job_status(d)["status"].tolist() == ["complete"]


def test_overwrite_clears_every_file_of_the_old_job_first(jobs, tmp_path):
    d = tmp_path / "a"
    shutil.copytree(jobs["a"], d)
    (d / "trajectory.h5").write_bytes(b"old")
    (d / "checkpoint").mkdir()
    (d / "checkpoint.json").write_text("{}")
    out = budding.run(_config(T=(2.5,), save_geometry=False, overwrite=True), out_dir=d)
    left = {p.name for p in d.iterdir()} - {".lock"}
    assert left == {"results.parquet", "timeseries.parquet", "events.parquet", "job_summary.json", "summary.png",
                    "config.json", "budding_config.json"}  # no final.h5, final_geometry.npz, trajectory, checkpoint
    rows = pd.read_parquet(d / "results.parquet")
    assert rows["T"].tolist() == [2.5] and len(out["results"]) == 1
    summary = json.loads((d / "job_summary.json").read_text())
    assert summary["job_hash"] == table_identity(d / "results.parquet")["job_hash"] and summary["tissues"] == 1
    assert sweep.job_status(d)["status"].tolist() == ["complete"]


def test_a_second_job_killed_after_it_cleared_the_directory_never_reads_as_complete(jobs, tmp_path, monkeypatch):
    d = tmp_path / "a"
    shutil.copytree(jobs["a"], d)

    def killed(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(runner, "_loop", killed)
    with pytest.raises(KeyboardInterrupt):
        budding.run(_config(T=(2.5,), overwrite=True), out_dir=d)
    assert not (d / "job_summary.json").exists() and not (d / "summary.png").exists()
    status = sweep.job_status(d)
    assert status["status"].tolist() == ["unfinished"] and status["found"].tolist() == [0]


def test_the_same_job_again_in_its_own_directory_is_a_resume(jobs, tmp_path):
    d = tmp_path / "a"
    shutil.copytree(jobs["a"], d)
    before = pd.read_parquet(d / "results.parquet")
    again = budding.run(_config(batch_size=1), out_dir=d)  # a run-control key differs: still the same job
    assert again["resumed_runs"] == 2 and again["tissue_steps"] == 0
    pd.testing.assert_frame_equal(pd.read_parquet(d / "results.parquet")[["tissue", "T", "outcome", "energy"]],
                                  before[["tissue", "T", "outcome", "energy"]])


def test_two_jobs_at_once_in_one_directory_neither_loses_nor_mixes_data(tmp_path):
    """The first job runs in a process of its own; the second, started while the first
    holds the directory, fails at once; the first ends complete with its own rows."""
    d = tmp_path / "job"
    code = ("import sys; sys.path.insert(0, 'tests'); from test_reliability_jobs import _config; "
            "from torchvertex.studies import budding; import time; "
            "from torchvertex import runner; loop = runner._loop\n"
            "def slow(*a, **k):\n    time.sleep(3); return loop(*a, **k)\n"
            f"runner._loop = slow; budding.run(_config(), out_dir={str(d)!r})")
    first = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    while time.time() < deadline and not (d / "results.parquet").exists():
        time.sleep(0.1)
    assert first.poll() is None, first.stderr.read()[-2000:]
    with pytest.raises(RunDirectoryBusyError, match="another job is running"):
        budding.run(_config(T=(2.5,)), out_dir=d)
    assert first.wait(timeout=240) == 0, first.stderr.read()[-2000:]
    rows = pd.read_parquet(d / "results.parquet")
    assert sorted(rows["T"]) == [2.0, 7.0] and rows["tissue"].is_unique
    assert sweep.job_status(d)["status"].tolist() == ["complete"]


def _identity_b():
    return job_identity(budding.ensemble(_config(T=(2.5,))), _config(T=(2.5,)), DYN)


def _copy(name: str):
    return lambda src, d: shutil.copy(src / name, d / name)


@pytest.mark.parametrize(("what", "make", "named"), [
    ("another job's results table", _copy("results.parquet"), "results.parquet"),
    ("another job's summary", _copy("job_summary.json"), "job_summary.json"),
    ("another job's config", _copy("config.json"), "config.json"),
    ("another job's final state alone", _copy("final.h5"), "final.h5"),
    ("another job's figure alone", _copy("summary.png"), "summary.png"),
    ("another job's geometry alone", _copy("final_geometry.npz"), "final_geometry.npz"),
    ("a trajectory of no known job", lambda src, d: (d / "trajectory.h5").write_bytes(b"x"), "trajectory.h5"),
    ("a checkpoint of no known job", lambda src, d: (d / "checkpoint.json").write_text("{}"), "checkpoint.json"),
    ("an unreadable results table", lambda src, d: (d / "results.parquet").write_bytes(b"PAR1 junk"),
     "results.parquet"),
    ("another job's time series", _copy("timeseries.parquet"), "timeseries.parquet"),
    ("another job's events", _copy("events.parquet"), "events.parquet"),
])
def test_a_directory_holding_any_file_of_another_job_is_refused_by_name(jobs, tmp_path, what, make, named):
    make(jobs["a"], tmp_path)
    before = _snapshot(tmp_path)
    with pytest.raises(ForeignJobError, match="another job") as err:
        runner.claim_run_dir(tmp_path, _identity_b(), resume=True)
    assert str(tmp_path) in str(err.value) and named in str(err.value), what
    assert _snapshot(tmp_path) == before
    runner.claim_run_dir(tmp_path, _identity_b(), resume=True, overwrite=True)
    assert not (tmp_path / named).exists()


def test_a_killed_worker_jobs_directory_is_resumed_not_refused(tmp_path):
    """A job over worker processes names itself in ``workers.json`` before its shards start:
    killed, its directory holds shards and that file, and the same job resumes there."""
    from torchvertex.results import JobIdentity, config_hash

    h = config_hash(_config(workers=2))
    (tmp_path / "shard-0").mkdir()
    with pytest.raises(ForeignJobError, match="none of them names this job"):
        runner.claim_run_dir(tmp_path, JobIdentity(h, h, "", 0))
    (tmp_path / "workers.json").write_text(json.dumps({"config_hash": h, "scope": "study", "shards": 2}))
    runner.claim_run_dir(tmp_path, JobIdentity(h, h, "", 0))
    assert (tmp_path / "shard-0").is_dir()
    other = config_hash(_config(workers=2, T=(2.5,)))
    with pytest.raises(ForeignJobError, match="workers.json"):
        runner.claim_run_dir(tmp_path, JobIdentity(other, other, "", 0))


def test_unrelated_files_are_no_clash_and_are_kept(tmp_path):
    (tmp_path / "notes.md").write_text("mine")
    (tmp_path / "run.log").write_text("hydra's log")
    runner.claim_run_dir(tmp_path, _identity_b(), overwrite=True)
    assert (tmp_path / "notes.md").exists() and (tmp_path / "run.log").exists()


# ------------------------------------------------------------ Hydra's record of a job (.hydra/)
#: Hydra's record of the first job, as the app leaves it in its run directory.
FIRST_RECORD = {"config.yaml": "experiment:\n  name: budding\n", "overrides.yaml": "- experiment.c=0.0\n",
                "hydra.yaml": "hydra:\n  job:\n    name: first\n"}


def _with_record(src: Path, d: Path) -> Path:
    """A copy of the finished job ``src`` in ``d`` with a ``.hydra/`` record, and the staging
    directory into which Hydra has written a second job's record."""
    shutil.copytree(src, d)
    for root, text in ((d / ".hydra", None), (d / ".hydra-new-1", "second")):
        root.mkdir()
        for name, first in FIRST_RECORD.items():
            (root / name).write_text(first if text is None else f"{text} {name}\n")
    return d / ".hydra-new-1"


def _record(d: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in (d / ".hydra").iterdir()}


def _staging_left(d: Path) -> list[str]:
    return [p.name for p in d.iterdir() if p.name.startswith(app.HYDRA_STAGING)]


@pytest.mark.parametrize(("case", "config", "error", "kept"), [
    ("another job's files", _config(T=(2.5,)), ForeignJobError, True),
    ("another live job", _config(), RunDirectoryBusyError, True),
    ("the same job (a resume)", _config(batch_size=1), None, False),
    ("another job, overwrite", _config(T=(2.5,), overwrite=True), None, False),
])
def test_a_refused_job_leaves_the_first_jobs_hydra_record_as_it_was(jobs, tmp_path, case, config, error, kept):
    d = tmp_path / "a"
    staged = _with_record(jobs["a"], d)
    before = _snapshot(d)
    held = None
    if error is RunDirectoryBusyError:
        held = subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a+'); "
                                 "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)",
                                 str(d / ".lock")], stdout=subprocess.PIPE, text=True)
        assert held.stdout.readline().strip() == "held"
    try:
        if error is None:
            with app.claimed(d, config, staged):
                assert _record(d) == {name: f"second {name}\n" for name in FIRST_RECORD}, case
        else:
            with pytest.raises(error), app.claimed(d, config, staged):
                pytest.fail(f"{case}: the job ran")
    finally:
        if held is not None:
            held.kill()
            held.wait()
    assert _staging_left(d) == [], case
    if kept:
        assert _record(d) == FIRST_RECORD and _snapshot(d) == before, case
    else:
        assert _record(d) == {name: f"second {name}\n" for name in FIRST_RECORD}, case


def test_a_job_failing_before_its_claim_keeps_its_record_only_in_a_new_directory(jobs, tmp_path):
    new = tmp_path / "new"
    new.mkdir()
    (new / ".hydra-new-1").mkdir()
    (new / ".hydra-new-1" / "config.yaml").write_text("second")
    app.settle_record(new / ".hydra-new-1", new, owned=False)  # e.g. a config refused by the study
    assert (new / ".hydra" / "config.yaml").read_text() == "second" and _staging_left(new) == []
    d = tmp_path / "a"
    staged = _with_record(jobs["a"], d)
    app.settle_record(staged, d, owned=False)
    assert _record(d) == FIRST_RECORD and _staging_left(d) == []


def test_through_hydra_a_refused_job_keeps_the_first_jobs_hydra_and_overwrite_replaces_it(jobs, tmp_path):
    """Hydra writes its record before the job starts: into a staging directory, which
    becomes ``.hydra/`` only once the job owns the run directory."""
    d = tmp_path / "a"
    _with_record(jobs["a"], d)
    shutil.rmtree(d / ".hydra-new-1")
    before = _snapshot(d)
    tiny = ["experiment=intercalation", "experiment.nx=4", "experiment.ny=4", "experiment.t_max=0.05", "threads=1",
            "progress=false", f"hydra.run.dir={d}"]
    env = {**os.environ, "CI": "true", "HYDRA_FULL_ERROR": "0"}
    refused = subprocess.run([sys.executable, "-m", "torchvertex", *tiny], cwd=ROOT, env=env, capture_output=True,
                             text=True, timeout=120)
    assert refused.returncode != 0 and "ForeignJobError" in refused.stderr and str(d) in refused.stderr
    assert _record(d) == FIRST_RECORD and _staging_left(d) == []
    assert {k: v for k, v in _snapshot(d).items() if not k.endswith(".log")} == \
        {k: v for k, v in before.items() if not k.endswith(".log")}
    done = subprocess.run([sys.executable, "-m", "torchvertex", *tiny, "experiment.overwrite=true"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "experiment.overwrite=true" in (d / ".hydra" / "overrides.yaml").read_text()
    assert "intercalation" in (d / ".hydra" / "config.yaml").read_text() and _staging_left(d) == []
    assert sweep.job_status(d)["status"].tolist() == ["complete"] and not (d / "final.h5").exists()


# ------------------------------------------------------------ 2. completeness from identity
def _rewrite(path: Path, change) -> None:
    """Rewrite the table at ``path`` with ``change(df)``, keeping its identity metadata."""
    write_parquet(change(pd.read_parquet(path)), path, table_identity(path))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


#: (name, what is done to a copy of job a, status, words of the problem)
BAD_JOBS = [
    ("clean", lambda d, o: None, "complete", ""),
    ("one run lost", lambda d, o: _rewrite(d / "results.parquet", lambda df: df.iloc[:1]), "partial", ""),
    ("killed", lambda d, o: (d / "job_summary.json").unlink(), "unfinished", ""),
    ("a time series named results", lambda d, o: shutil.copy(d / "timeseries.parquet", d / "results.parquet"),
     "unreadable", "timeseries table"),
    ("truncated results", lambda d, o: _truncate(d / "results.parquet"), "unreadable", "not a readable parquet"),
    ("another job's results", lambda d, o: shutil.copy(o / "results.parquet", d / "results.parquet"), "foreign",
     "another job"),
    ("another job's results, this job killed", lambda d, o: (shutil.copy(o / "results.parquet", d / "results.parquet"),
                                                             (d / "job_summary.json").unlink()), "foreign",
     "another job"),
    ("a run twice", lambda d, o: _rewrite(d / "results.parquet", lambda df: pd.concat([df, df.iloc[:1]])),
     "duplicate", "duplicate row"),
    ("another job's rows without identity", lambda d, o: pd.read_parquet(o / "results.parquet").to_parquet(
        d / "results.parquet"), "extra", "runs this job does not have"),
    ("an unreadable summary", lambda d, o: (d / "job_summary.json").write_text("{not json"), "unreadable",
     "job_summary.json"),
]


@pytest.fixture(scope="module")
def bad_sweep(jobs, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("sweep")
    for i, (_, make, _, _) in enumerate(BAD_JOBS):
        shutil.copytree(jobs["a"], root / str(i))
        make(root / str(i), jobs["b"])
    return root


def test_the_sweep_gives_each_job_the_status_its_files_and_identity_say(bad_sweep):
    status = sweep.job_status(bad_sweep).set_index("job")
    for i, (name, _, want, words) in enumerate(BAD_JOBS):
        row = status.loc[str(i)]
        assert row["status"] == want, (name, row.to_dict())
        assert words in row["problem"], (name, row["problem"])
    assert status.loc["0", "found"] == status.loc["0", "expected"] == 2
    assert status.loc["6", "found"] == 0  # the other job's rows are none of this job's runs


def test_the_sweep_gathers_only_each_jobs_own_runs_once_and_says_what_it_left_out(bad_sweep, caplog):
    rows = sweep.collect(bad_sweep)
    per_job = rows.groupby("job").size().to_dict()
    assert per_job == {"0": 2, "1": 1, "2": 2, "7": 2, "9": 2}  # no foreign, unreadable, duplicate or extra row
    assert sorted(rows[rows["job"] == "7"]["tissue"]) == [0, 1]
    warned = caplog.text
    for i in (3, 4, 5, 6, 7, 8):
        assert str(bad_sweep / str(i) / "results.parquet") in warned, i
    assert "left out of the gathered results" in warned
    report = sweep.completeness_report(sweep.job_status(bad_sweep, rows))
    assert "2 foreign" in report and "1 duplicate" in report and "1 extra" in report and "3 unreadable" in report


def test_onset_points_of_a_job_with_foreign_rows_are_not_complete(bad_sweep):
    out = sweep.aggregate(bad_sweep, sweep.Aggregation(by=(), onsets={"t": sweep.Onset("T", ("pinched",))}),
                          plot=False)
    assert not out["onsets"]["t"]["complete"].all()
    assert "5:foreign" in out["onsets"]["t"]["incomplete_jobs"].iloc[0]


# ------------------------------------------------------------ 3. readers never swallow
def _garbage(name: str):
    return lambda d, o: (d / name).write_bytes(b"this is no parquet file")


#: (name, what is done to a copy of job a, error type, words of the message)
BAD_READS = [
    ("garbage events", _garbage("events.parquet"), FileFormatError, "events.parquet: not a readable parquet"),
    ("garbage time series", _garbage("timeseries.parquet"), FileFormatError, "timeseries.parquet: not a readable"),
    ("truncated results", lambda d, o: _truncate(d / "results.parquet"), FileFormatError,
     "results.parquet: not a readable parquet"),
    ("a time series named results", lambda d, o: shutil.copy(d / "timeseries.parquet", d / "results.parquet"),
     FileFormatError, "a timeseries table where the results table belongs"),
    ("another job's events", lambda d, o: shutil.copy(o / "events.parquet", d / "events.parquet"), ForeignJobError,
     "events.parquet: a table of another job"),
    ("a results table without outcomes", lambda d, o: _rewrite(d / "results.parquet",
                                                               lambda df: df.drop(columns="outcome")),
     FileFormatError, "lacks column(s) ['outcome']"),
    ("a run twice", lambda d, o: _rewrite(d / "results.parquet", lambda df: pd.concat([df, df.iloc[:1]])),
     FileFormatError, "results.parquet: 1 duplicate row(s) (runs [0])"),
]


@pytest.mark.parametrize(("name", "make", "error", "words"), BAD_READS, ids=[r[0] for r in BAD_READS])
@pytest.mark.parametrize("layout", ["job", "sweep"])
def test_stats_refuses_an_unreadable_or_foreign_input_by_file(jobs, tmp_path, name, make, error, words, layout):
    job = tmp_path / "0" if layout == "sweep" else tmp_path / "job"
    shutil.copytree(jobs["a"], job)
    if layout == "sweep":
        shutil.copytree(jobs["a"], tmp_path / "1")
    make(job, jobs["b"])
    with pytest.raises(error) as err:
        stats.load_tables(tmp_path if layout == "sweep" else job)
    text = str(err.value)
    assert words in text, text
    assert str(job) in text


def test_stats_on_a_sweep_whose_jobs_hold_events_only_in_part_is_an_error(jobs, tmp_path):
    for i in ("0", "1"):
        shutil.copytree(jobs["a"], tmp_path / i)
    (tmp_path / "1" / "events.parquet").unlink()
    with pytest.raises(FileFormatError, match=r"jobs \['1'\] have no events.parquet"):
        stats.load_tables(tmp_path)
    assert stats.main([str(tmp_path)]) == 2


@pytest.mark.parametrize(("argv", "words"), [
    (["--x", "nosuch"], "x = 'nosuch' is not one of the grouping columns"),
    (["--by", "nosuch"], "lacks column(s) ['nosuch']"),
])
def test_unknown_stats_options_are_errors(jobs, tmp_path, capsys, argv, words):
    assert stats.main([str(jobs["a"]), "--out", str(tmp_path), *argv]) == 2
    assert words in capsys.readouterr().err
    assert not (tmp_path / "outcomes.csv").exists()


@pytest.mark.parametrize(("argv", "words"), [
    (["--onset", "tc", "nosuch", "pinched"], "onset 'tc': no column 'nosuch'"),
    (["--where", "nosuch=3"], "where: no column 'nosuch'"),
    (["--by", "nosuch"], "by: no column 'nosuch'"),
])
def test_unknown_sweep_options_are_errors(jobs, tmp_path, argv, words):
    shutil.copytree(jobs["a"], tmp_path / "0")
    with pytest.raises(SystemExit) as err:
        sweep.main([str(tmp_path), "--no-plot", *argv])
    assert words in str(err.value)
    assert not (tmp_path / "tc.csv").exists()


def test_an_aggregation_that_cannot_be_fitted_is_a_config_error_or_a_warning(jobs, tmp_path, caplog):
    shutil.copytree(jobs["a"], tmp_path / "0")
    spec = sweep.Aggregation(onsets={"tc": sweep.Onset("nosuch", ("pinched",))})
    with pytest.raises(ConfigError, match="no column 'nosuch'"):
        sweep.aggregate(tmp_path, spec, plot=False, strict=True)
    out = sweep.aggregate(tmp_path, spec, plot=False)
    assert out["onsets"] == {} and "tc.csv is not written" in caplog.text
