"""The sweep aggregation reports missing, unfinished and partial jobs and marks their points."""

import dataclasses
import json
from pathlib import Path

import pandas as pd
from omegaconf import OmegaConf

from torchvertex.results import write_parquet
from torchvertex.sweep import Aggregation, aggregate, expected_jobs, job_status, main

ROOT = Path(__file__).resolve().parent.parent
#: The budding study's aggregation node (conf/aggregate/budding.yaml), as multirun.yaml holds it.
AGGREGATE = OmegaConf.load(ROOT / "conf" / "aggregate" / "budding.yaml")


def _rows(c: float, f: float, n: int) -> pd.DataFrame:
    grid = [2.0, 3.0, 4.0, 5.0, 6.0]
    return pd.DataFrame([dict(tissue=i, T=grid[i % 5], seed=i // 5, c=c, f=f, dim=3, energy=1.0,
                              outcome="pinched" if grid[i % 5] > 3.5 else "equilibrated") for i in range(n)])


def _job(root: Path, name: str, c: float, f: float, rows: int, summary: int | None) -> None:
    job = root / name
    (job / ".hydra").mkdir(parents=True)
    (job / "config.json").write_text(json.dumps({"T": [2.0, 6.0], "c": c, "f": f, "tissue": {"nx": 6}}))
    if rows:
        write_parquet(_rows(c, f, rows), job / "results.parquet")
    if summary is not None:
        (job / "job_summary.json").write_text(json.dumps({
            "tissues": summary, "steps": 10, "tissue_steps": 10 * summary, "wall_time": 1.0, "steps_per_second": 10.0,
            "tissue_steps_per_second": 10.0 * summary, "threads": 1}))


def _sweep(root: Path) -> None:
    """Six jobs (c in 0, 0.1, 0.2 x f in 1, 0.5): two complete, one partial, two unfinished, one missing."""
    task = ["experiment=budding", "experiment.T=[2.0,6.0]", "experiment.c=0,0.1,0.2", "experiment.f=1,0.5"]
    OmegaConf.save(OmegaConf.create({"hydra": {"overrides": {"task": task}}, "aggregate": AGGREGATE}),
                   root / "multirun.yaml")
    _job(root, "0", 0.0, 1.0, rows=20, summary=20)
    _job(root, "1", 0.0, 0.5, rows=20, summary=20)
    _job(root, "2", 0.1, 1.0, rows=15, summary=20)  # finished, but 5 rows never reached the table
    _job(root, "3", 0.1, 0.5, rows=10, summary=None)  # failed or killed after 10 tissues
    _job(root, "4", 0.2, 1.0, rows=0, summary=None)  # killed before its first tissue
    # job 5 (c = 0.2, f = 0.5) never started


def test_job_status_classifies_every_job(tmp_path: Path) -> None:
    _sweep(tmp_path)
    assert expected_jobs(tmp_path) == 6
    status = job_status(tmp_path).set_index("job")
    assert status["status"].to_dict() == {"0": "complete", "1": "complete", "2": "partial", "3": "unfinished",
                                          "4": "unfinished", "5": "missing"}
    assert (status.loc["2", "expected"], status.loc["2", "found"]) == (20, 15)
    assert (status.loc["4", "c"], status.loc["4", "f"]) == (0.2, 1.0)  # from its config, it wrote no row


def test_sweep_command_reports_and_tcrit_marks_incomplete_points(tmp_path: Path, capsys) -> None:
    _sweep(tmp_path)
    main([str(tmp_path), "--no-plot"])
    out = capsys.readouterr().out
    assert "jobs: 6; 2 complete, 1 partial, 2 unfinished, 1 missing" in out
    assert "partial: job 2 (c=0.1, f=1): 15 of 20 tissues in results.parquet" in out
    assert "unfinished: job 3 (c=0.1, f=0.5): no job_summary.json (failed, killed or still running); 10 tissues" in out
    assert "unfinished: job 4 (c=0.2, f=1)" in out and "missing: job 5: no job directory" in out
    for name in ("tcrit.csv", "tcrit_closure.csv"):
        tcrit = pd.read_csv(tmp_path / name, keep_default_na=False).set_index(["c", "f"])
        assert tcrit["complete"].to_dict() == {(0.0, 0.5): True, (0.0, 1.0): True, (0.1, 0.5): False,
                                               (0.1, 1.0): False}
        assert tcrit.loc[(0.1, 1.0), "incomplete_jobs"] == "2:partial"
        assert tcrit.loc[(0.1, 0.5), "incomplete_jobs"] == "3:unfinished"
    assert len(pd.read_csv(tmp_path / "job_status.csv")) == 6


def test_a_gap_in_job_numbers_is_a_missing_job(tmp_path: Path) -> None:
    _job(tmp_path, "0", 0.0, 1.0, rows=5, summary=5)
    _job(tmp_path, "2", 0.1, 1.0, rows=5, summary=5)
    spec = Aggregation.from_mapping(OmegaConf.to_container(AGGREGATE))
    out = aggregate(tmp_path, spec, plot=False)
    assert out["by"] == []  # no multirun.yaml and no job overrides: nothing is known to be swept
    assert out["job_status"].set_index("job")["status"].to_dict() == {"0": "complete", "1": "missing",
                                                                      "2": "complete"}
    assert not out["onsets"]["tcrit"]["complete"].any()  # one point over all jobs, one of them missing
    out = aggregate(tmp_path, dataclasses.replace(spec, by=("c", "f")), plot=False)
    assert len(out["onsets"]["tcrit"]) == 2 and out["onsets"]["tcrit"]["complete"].all()
