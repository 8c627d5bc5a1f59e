"""The Hydra app: config composition, typed errors, threads per job, crash-safe job output."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf

from torchvertex.__main__ import CONFIG_DIR
from torchvertex.app import job_threads, show_progress, study_config
from torchvertex.config import register_configs
from torchvertex.errors import ConfigError
from torchvertex.studies import PRESETS, STUDIES

ROOT = Path(__file__).resolve().parent.parent
EXPERIMENTS = sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml"))

#: A budding job of seconds: the tiny sheet, one tissue, a short t_max.
QUICK = ["tissue=tiny", "experiment.T=[2.0]", "experiment.n_seeds=1", "experiment.dynamics.t_max=0.5",
         "experiment.dynamics.record_every=5", "experiment.compare_2d=false", "threads=1", "progress=false"]


def _compose(overrides: list[str]):
    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        return compose("config", overrides=overrides)


def _app(args: list[str], **kw) -> subprocess.CompletedProcess:
    env = {**os.environ, "CI": "true", "HYDRA_FULL_ERROR": "0"}
    return subprocess.run([sys.executable, "-m", "torchvertex", *args], cwd=kw.pop("cwd", ROOT), env=env,
                          capture_output=True, text=True, timeout=kw.pop("timeout", 120), **kw)


def test_every_registered_study_has_an_experiment_config():
    assert set(STUDIES) | set(PRESETS) == set(EXPERIMENTS) and set(PRESETS.values()) <= set(STUDIES)


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_each_experiment_composes_into_its_study_config(name):
    study_name = PRESETS.get(name, name)
    pytest.importorskip(STUDIES[study_name].module)
    cfg = _compose([f"experiment={name}"])
    assert cfg.experiment.name == study_name
    study, config = study_config(cfg)
    assert isinstance(config, study.Config)
    assert study.module == STUDIES[study_name].module and study.name == study_name


def test_default_is_budding_and_groups_overlay_the_study_defaults():
    cfg = _compose([])
    assert cfg.experiment.name == "budding"
    small = _compose(["tissue=small", "topology=merge", "dynamics=heun", "device=cpu32", "experiment.c=0.1"])
    _, config = study_config(small)
    assert (config.tissue.nx, config.tissue.ny, config.tissue.patch_radius) == (12, 13, 2.1)
    assert config.tissue.z_noise == cfg.experiment.tissue.z_noise  # untouched keys keep the study default
    assert config.topology.policy == "merge" and config.dynamics.integrator == "heun"
    assert config.dtype == "float32" and config.c == (0.1,)  # a scalar is a one-point list
    assert isinstance(config.T, tuple)


@pytest.mark.parametrize("override, key", [
    ("experiment.Tt=3", "experiment.Tt"),
    ("experiment.tissue.nxx=3", "experiment.tissue.nxx"),
    ("experiment.dynamics.tmax=3", "experiment.dynamics.tmax"),
    ("tisue=small", "tisue"),
])
def test_misspelt_key_is_an_error_naming_it(override, key):
    with pytest.raises(ConfigCompositionException, match=key.replace(".", r"\.")):
        _compose([override])


def test_appended_unknown_key_is_rejected_by_the_study_config():
    cfg = _compose(["+experiment.Tt=3"])
    with pytest.raises(ConfigError, match=r"experiment\.Tt"):
        study_config(cfg)


def test_wrong_type_is_an_error_naming_the_key():
    # f takes a value or a list, which OmegaConf cannot type: the study's config refuses it,
    # still before anything runs and naming the key
    with pytest.raises(ConfigError, match=r"experiment\.f must be a number or a list of numbers, got 'abc'"):
        study_config(_compose(["experiment.f=abc"]))
    with pytest.raises(ConfigCompositionException) as info:
        _compose(["experiment.n_seeds=1.5"])
    assert "experiment.n_seeds" in str(info.value.__cause__)


def test_study_checks_run_on_the_composed_values():
    with pytest.raises(ConfigError, match="n_seeds"):
        study_config(_compose(["experiment.n_seeds=0"]))


def test_group_unknown_to_a_study_is_rejected():
    pytest.importorskip(STUDIES["intercalation"].module)
    with pytest.raises(ConfigCompositionException, match="tissue"):
        _compose(["experiment=intercalation", "tissue=small"])


def test_dynamics_and_device_groups_apply_to_the_appendage():
    pytest.importorskip(STUDIES["appendage"].module)
    cfg = _compose(["experiment=appendage", "dynamics=heun", "device=cpu32"])
    _, config = study_config(cfg)
    assert config.dynamics.integrator == "heun" and config.dynamics.t_max == 60.0
    assert (config.device, config.dtype) == ("cpu", "float32")


@pytest.mark.parametrize("name", ["cable_buckling", "stiffness_buckling"])
def test_device_group_applies_to_the_buckling_scans_and_unknown_keys_stay_errors(name, tmp_path):
    pytest.importorskip(STUDIES[name].module)
    with pytest.raises(ConfigCompositionException, match="dynamics"):
        _compose([f"experiment={name}", "dynamics=heun"])  # a relaxation scan has no integrator
    with pytest.raises(ConfigCompositionException, match="Tt"):
        _compose([f"experiment={name}", "experiment.Tt=3"])
    with pytest.raises(ConfigError, match=r"experiment\.Tt"):
        study_config(_compose([f"experiment={name}", "+experiment.Tt=3"]))
    grid = "T_values" if name == "cable_buckling" else "f_values"
    cfg = _compose([f"experiment={name}", "device=cpu32", "experiment.nx=6", "experiment.ny=7",
                    "experiment.patch_radius=1.1", "experiment.stretches=[1.0]", "experiment.bendings=[0.0]",
                    f"experiment.{grid}=[0.5,1.0]", "experiment.n_bisect=0", "experiment.lambda_rtol=0",
                    "experiment.render=false", "experiment.max_steps=2000"])
    study, config = study_config(cfg)
    assert (config.device, config.dtype) == ("cpu", "float32")
    result = study.run(config, out_dir=tmp_path)
    assert result.buckled.dtype == torch.float32 and len(result.results) == 2
    results = pd.read_parquet(tmp_path / "results.parquet")
    assert list(results.columns[:2]) == ["tissue", "case"] and set(results["outcome"]) <= {"equilibrated", "max_steps"}
    assert (tmp_path / "config.json").is_file() and (tmp_path / "job_summary.json").is_file()


def test_cfg_job_prints_the_resolved_config():
    out = _app(["--cfg", "job", "tissue=small"])
    assert out.returncode == 0, out.stderr
    cfg = OmegaConf.create(out.stdout)
    assert cfg.experiment.name == "budding" and cfg.experiment.tissue.nx == 12


def test_cli_error_names_the_misspelt_key():
    out = _app(["experiment.Tt=3"])
    assert out.returncode != 0
    assert "experiment.Tt" in out.stderr


def test_threads_follow_the_launcher():
    assert job_threads(3) == 3
    assert job_threads(0, {"cpus_per_task": 4}, cpu_count=16) == 4
    assert job_threads(0, {"n_jobs": 2}, cpu_count=16) == 8
    assert job_threads(0, {"n_jobs": -1}, cpu_count=16) == 1
    assert job_threads(0, {"n_jobs": 32}, cpu_count=16) == 1
    assert job_threads(0, OmegaConf.create({"ray": {"remote": {"num_cpus": 2}}}), cpu_count=16) == 2
    assert job_threads(0, {}, cpu_count=6) == 6


def test_progress_is_quiet_in_ci(monkeypatch):
    monkeypatch.setenv("CI", "true")
    assert not show_progress()
    assert show_progress(True)
    monkeypatch.setenv("CI", "false")
    assert show_progress() == sys.stderr.isatty()


def test_a_job_writes_its_tables_geometry_and_config(tmp_path):
    out = _app([*QUICK, f"hydra.run.dir={tmp_path}"])
    assert out.returncode == 0, out.stderr
    for name in ("results.parquet", "timeseries.parquet", "events.parquet", "final_geometry.npz", "final.h5",
                 "config.json", "job_summary.json", "summary.png", ".hydra/config.yaml"):
        assert (tmp_path / name).is_file(), name
    assert "tissues per outcome" in out.stdout and "max_time" in out.stdout and str(tmp_path) in out.stdout
    results = pd.read_parquet(tmp_path / "results.parquet")
    assert len(results) == 1
    assert {"T", "seed", "c", "f", "outcome", "t_end", "energy", "height", "n_t1"} <= set(results.columns)
    ts = pd.read_parquet(tmp_path / "timeseries.parquet")
    assert {"tissue", "t", "energy", "force_norm", "height", "n_t1"} <= set(ts.columns) and len(ts) > 1


def test_killed_job_keeps_the_rows_and_events_of_finished_tissues(tmp_path):
    # tissue 0 (T = 7) makes hundreds of T1s (the paper's junction rule) and closes its ring
    # within ~1000 steps; tissue 1 (T = 2) buckles slowly and runs on until killed
    args = ["tissue=tiny", "experiment.topology.junctions=paper", "experiment.T=[7.0,2.0]", "experiment.n_seeds=1",
            "experiment.compare_2d=false", "experiment.dynamics.t_max=1e6", "experiment.dynamics.compile=false",
            "experiment.dynamics.check_every=20", "threads=1", "progress=false", f"hydra.run.dir={tmp_path}"]
    env = {**os.environ, "CI": "true"}
    proc = subprocess.Popen([sys.executable, "-m", "torchvertex", *args], cwd=ROOT, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    results = tmp_path / "results.parquet"
    try:
        deadline = time.time() + 120
        rows = pd.DataFrame()
        while time.time() < deadline and proc.poll() is None:
            time.sleep(0.5)
            if results.is_file():
                rows = pd.read_parquet(results)
                if len(rows):
                    break
        assert proc.poll() is None, "the job ended before it could be killed: " + proc.stderr.read().decode()
    finally:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    rows = pd.read_parquet(results)
    assert list(rows["tissue"]) == [0]
    assert rows["outcome"].iloc[0] in ("pinched", "closed_flat", "collapsed")
    events = pd.read_parquet(tmp_path / "events.parquet")
    n_t1 = int(rows["n_t1"].iloc[0])
    assert n_t1 > 50 and set(events["tissue"]) == {0}
    assert (events["kind"] == "t1").sum() == n_t1 and (events["kind"] == "t2").sum() == rows["n_t2"].iloc[0]
    ts = pd.read_parquet(tmp_path / "timeseries.parquet")
    assert set(ts["tissue"]) == {0} and ts["step"].max() == rows["step_end"].iloc[0]
    assert ts["n_t1"].iloc[-1] == n_t1
    assert (tmp_path / "final_geometry.npz").is_file() and (tmp_path / "config.json").is_file()
    assert not (tmp_path / "final.h5").exists() and not (tmp_path / "job_summary.json").exists()


@pytest.mark.parametrize("launcher, threads", [("slurm", 4), ("local", 1), ("joblib", 1), ("basic", 16)])
def test_launcher_configs_compose_and_set_the_threads(launcher, threads):
    # slurm.yaml asks for 4 cores per job, local.yaml for 1; joblib's n_jobs=-1 runs one job per core
    register_configs()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("config", overrides=[f"hydra/launcher={launcher}"], return_hydra_config=True)
    assert job_threads(0, cfg.hydra.launcher, cpu_count=16) == threads


def test_a_joblib_multirun_runs_two_studies_side_by_side(tmp_path):
    # two small buckling scans as extra experiment options (a sweep's overrides must fit
    # every study of the sweep, so each option carries its own sizes)
    small = ("nx: 6\nny: 7\npatch_radius: 1.1\nstretches: [1.0]\nbendings: [0.0]\nn_bisect: 0\nrender: false\n"
             "max_steps: 3000\n")
    extra = tmp_path / "conf" / "experiment"
    extra.mkdir(parents=True)
    for study in ("cable_buckling", "stiffness_buckling"):
        (extra / f"small_{study}.yaml").write_text(f"defaults:\n  - {study}_schema\n  - _self_\n{small}")
    out = _app(["-m", f"--config-dir={tmp_path / 'conf'}", "experiment=small_cable_buckling,small_stiffness_buckling",
                "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", f"hydra.sweep.dir={tmp_path / 'sweep'}",
                "threads=1", "progress=false"], timeout=300)
    assert out.returncode == 0, out.stderr
    cable = pd.read_csv(tmp_path / "sweep" / "0" / "cable_tissues.csv")
    stiffness = pd.read_csv(tmp_path / "sweep" / "1" / "stiffness_tissues.csv")
    assert "T" in cable and "f" in stiffness and len(cable) > 2 and len(stiffness) > 2
    assert "joblib" in (tmp_path / "sweep" / "multirun.yaml").read_text()
    # both scans write the standard results, so the sweep gathers them, keyed by the swept experiment
    gathered = pd.read_parquet(tmp_path / "sweep" / "sweep_results.parquet")
    assert set(gathered["experiment"]) == {"small_cable_buckling", "small_stiffness_buckling"}
    assert len(gathered) == len(cable) + len(stiffness)
    status = pd.read_csv(tmp_path / "sweep" / "job_status.csv")
    assert (status["status"] == "complete").all() and len(status) == 2
