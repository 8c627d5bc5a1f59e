"""The buckling, appendage and intercalation studies own their run directories as the
ensemble runner does (issue 32, item 1): a directory holding another job's files is
refused by name and left whole, ``overwrite`` clears it first, the same job again is a
re-run, a live job's lock stops a second one, and every table carries the job's
identity. Real runs of each study on a small sheet, a few steps (about 1-4 s each)."""

from __future__ import annotations

import dataclasses
import json
import shutil
import subprocess
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import torch

from torchvertex import sweep
from torchvertex.errors import ForeignJobError, RunDirectoryBusyError
from torchvertex.results import config_hash, table_identity
from torchvertex.studies import appendage as ap
from torchvertex.studies import buckling
from torchvertex.studies import intercalation as icl

torch.set_num_threads(1)

CABLE = buckling.CableConfig(nx=5, ny=5, patch_radius=1.1, T_values=(1.0, 3.0), stretches=(1.0,), bendings=(0.0,),
                             n_bisect=0, lambda_rtol=0.0, render=False, max_steps=3000)
STIFFNESS = buckling.StiffnessConfig(nx=5, ny=5, patch_radius=1.1, f_values=(0.2, 1.0), stretches=(1.0,),
                                     bendings=(0.0,), n_bisect=0, lambda_rtol=0.0, render=False, max_steps=3000)
INTERCALATION = icl.Config(nx=4, ny=4, t_max=0.05)
#: One replica on a 9 x 7 sheet: its first T1 comes at t = 0.40 (the study's statistics need one).
APPENDAGE = ap.Config(nx=9, ny=7, n_appendage=3, n_floor=5, appendage_row=2, replicas=1,
                      dynamics=dataclasses.replace(ap.Config().dynamics, t_max=0.6))


@dataclasses.dataclass(frozen=True)
class Study:
    """A study under test: its config, another job's config, its run and its own files."""

    name: str
    config: Any
    other: Any
    run: Callable[..., Any]
    own: tuple[str, ...]


STUDIES = {
    "cable_buckling": Study("cable_buckling", CABLE, dataclasses.replace(CABLE, T_values=(1.0, 2.0, 3.0)),
                            buckling.run_cable, ("cable_critical.parquet", "cable_tissues.csv", "cable_height.png")),
    "stiffness_buckling": Study("stiffness_buckling", STIFFNESS, dataclasses.replace(STIFFNESS, f_values=(0.5, 1.0)),
                                buckling.run_stiffness, ("stiffness_critical.parquet", "stiffness_lambda.png")),
    "intercalation": Study("intercalation", INTERCALATION, dataclasses.replace(INTERCALATION, seed=7), icl.run,
                           ("intercalation_timeseries.parquet", "intercalation_summary.csv",
                            "intercalation_cases.png")),
    "appendage": Study("appendage", APPENDAGE, dataclasses.replace(APPENDAGE, seed=5), ap.run,
                       ("appendage_height.parquet", "appendage_config.json", "stats", "energy_profiles.png")),
}


def _snapshot(d: Path) -> dict[str, bytes]:
    """Every file under ``d`` (but the lock) by its relative path, with its bytes."""
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file() and p.name != ".lock"}


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> dict[str, Path]:
    """One finished job of each study (its ``config``)."""
    root = tmp_path_factory.mktemp("studies")
    for name, study in STUDIES.items():
        study.run(study.config, out_dir=root / name)
    return {name: root / name for name in STUDIES}


def _copy(finished: dict[str, Path], name: str, tmp_path: Path) -> Path:
    d = tmp_path / name
    shutil.copytree(finished[name], d)
    return d


@pytest.mark.parametrize("name", STUDIES)
def test_every_table_and_the_summary_carry_the_jobs_identity(finished, name):
    d, study = finished[name], STUDIES[name]
    summary = json.loads((d / "job_summary.json").read_text())
    tables = [p for p in d.glob("*.parquet")]
    assert len(tables) >= 2
    for path in tables:
        identity = table_identity(path)
        assert identity is not None, path.name
        assert identity["job_hash"] == summary["job_hash"] and identity["config_hash"] == summary["config_hash"]
    results = pd.read_parquet(d / "results.parquet")
    assert summary["runs"] == len(results) and sorted(results["tissue"]) == list(range(len(results)))
    assert sweep.job_status(d)["status"].tolist() == ["complete"]
    assert all((d / f).exists() for f in study.own)


@pytest.mark.parametrize("name", STUDIES)
def test_another_job_of_the_study_is_refused_by_name_and_leaves_the_directory_whole(finished, tmp_path, name):
    d, study = _copy(finished, name, tmp_path), STUDIES[name]
    before = _snapshot(d)
    with pytest.raises(ForeignJobError) as err:
        study.run(study.other, out_dir=d)
    msg = str(err.value)
    assert str(d) in msg and "another job" in msg and "results.parquet" in msg and "job_summary.json" in msg
    assert "overwrite" in msg
    assert _snapshot(d) == before
    assert sweep.job_status(d)["status"].tolist() == ["complete"]


@pytest.mark.parametrize(("name", "into"), [("intercalation", "cable_buckling"), ("cable_buckling", "appendage"),
                                            ("appendage", "intercalation"), ("stiffness_buckling", "cable_buckling")])
def test_a_job_of_another_study_is_refused(finished, tmp_path, name, into):
    d, study = _copy(finished, into, tmp_path), STUDIES[name]
    before = _snapshot(d)
    with pytest.raises(ForeignJobError, match="another job"):
        study.run(study.config, out_dir=d)
    assert _snapshot(d) == before


@pytest.mark.parametrize("name", STUDIES)
def test_overwrite_clears_the_old_jobs_files_first(finished, tmp_path, name):
    d, study = _copy(finished, name, tmp_path), STUDIES[name]
    old = table_identity(d / "results.parquet")
    (d / "old_figure.png").write_bytes(b"old")
    (d / "notes.md").write_text("mine")
    study.run(dataclasses.replace(study.other, overwrite=True), out_dir=d)
    new = table_identity(d / "results.parquet")
    assert new["config_hash"] == config_hash(study.other) != old["config_hash"]
    assert len(pd.read_parquet(d / "results.parquet")) == new["runs"]
    assert not (d / "old_figure.png").exists() and (d / "notes.md").read_text() == "mine"
    summary = json.loads((d / "job_summary.json").read_text())
    assert summary["job_hash"] == new["job_hash"]
    assert sweep.job_status(d)["status"].tolist() == ["complete"]


@pytest.mark.parametrize("name", ["cable_buckling", "intercalation", "appendage"])
def test_the_same_job_again_is_a_rerun_that_ends_as_the_first(finished, tmp_path, name):
    d, study = _copy(finished, name, tmp_path), STUDIES[name]
    first = pd.read_parquet(d / "results.parquet")
    (d / "old_figure.png").write_bytes(b"left by the first run")
    study.run(study.config, out_dir=d)
    again = pd.read_parquet(d / "results.parquet")
    timing = [c for c in first.columns if "wall" in c]  # the runner's per-row wall time
    pd.testing.assert_frame_equal(again.drop(columns=timing), first.drop(columns=timing))
    assert table_identity(d / "results.parquet") == table_identity(finished[name] / "results.parquet")
    assert not (d / "old_figure.png").exists()  # the old run's files went before the re-run wrote its own
    assert sweep.job_status(d)["status"].tolist() == ["complete"]


@contextmanager
def _held_lock(d: Path) -> Iterator[None]:
    """Another process holding ``d/.lock`` (a live job), for as long as the block runs."""
    code = ("import fcntl, sys, time; f = open(sys.argv[1], 'a+'); fcntl.flock(f, fcntl.LOCK_EX); "
            "print('held', flush=True); time.sleep(60)")
    d.mkdir(parents=True, exist_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", code, str(d / ".lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        yield
    finally:
        proc.kill()
        proc.wait()


def test_a_live_jobs_lock_stops_a_second_job_of_any_study(finished, tmp_path):
    d = _copy(finished, "intercalation", tmp_path)
    before = _snapshot(d)
    with _held_lock(d):
        for study in STUDIES.values():
            with pytest.raises(RunDirectoryBusyError, match="another job is running"):
                study.run(dataclasses.replace(study.config, overwrite=True), out_dir=d)
    assert _snapshot(d) == before


def _lock_is_held(d: Path) -> bool:
    """Whether another process finds ``d/.lock`` taken."""
    code = ("import fcntl, sys; f = open(sys.argv[1], 'a+')\ntry: fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)\n"
            "except BlockingIOError: sys.exit(3)")
    return subprocess.run([sys.executable, "-c", code, str(d / ".lock")]).returncode == 3


@pytest.mark.parametrize(("module", "function", "run", "config"), [
    (buckling, "_write", buckling.run_cable, CABLE),
    (icl, "plot", icl.run, INTERCALATION),
])
def test_the_lock_is_held_while_the_study_writes_its_own_files(tmp_path, monkeypatch, module, function, run, config):
    # not only while the runner writes its tables: the study's own files come after them
    held = []
    real = getattr(module, function)

    def spy(*args: Any, **kw: Any) -> Any:
        held.append(_lock_is_held(tmp_path))
        return real(*args, **kw)

    monkeypatch.setattr(module, function, spy)
    run(config, out_dir=tmp_path)
    assert held == [True]
    assert not _lock_is_held(tmp_path)
