"""Issue 32, items 4, 5 and 7: files checked on load, outputs written atomically, a failed
write or a signal ends a job with one line, one status vocabulary, the crawl guard on."""

import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
import torch

import torchvertex as tv
from torchvertex import render, results, trajectory
from torchvertex.errors import FileFormatError
from torchvertex.runner import Ensemble, refill_period, run_ensemble, state_at
from torchvertex.tissue import MAX_STEPS, MAX_TIME, STALLED
from torchvertex.trajectory import Trajectory, TrajectoryWriter, check_resumes, drawable_runs

ROOT = Path(__file__).resolve().parent.parent
TYPES = ("outside", "patch")
#: A budding job of seconds on the tiny sheet (tests/test_app.py's QUICK).
QUICK = ["tissue=tiny", "experiment.T=[2.0]", "experiment.n_seeds=1", "experiment.dynamics.t_max=0.5",
         "experiment.dynamics.record_every=5", "experiment.compare_2d=false", "threads=1", "progress=false"]


def _sheets(batch: int = 2, seed: int = 0, nx: int = 5) -> tv.Tissue:
    return tv.hex_sheet(nx, nx, patch_radius=1.1, z_noise=0.05, batch_size=batch,
                        seed=list(range(seed, seed + batch)))


def _pattern(tensions) -> tv.Pattern:
    return tv.Pattern.stack([tv.Pattern.build(TYPES, tension={("outside", "patch"): T}) for T in tensions])


def _recorded(path: Path, tissue: tv.Tissue | None = None, frames: int = 2) -> Path:
    """``frames`` frames of a short run (B = 2) in ``path``."""
    tissue = _sheets() if tissue is None else tissue
    pattern = _pattern([1.0, 1.5])
    cfg = tv.DynamicsConfig(t_max=1e9, force_tol=1e-14, max_steps=10 * (frames - 1), check_every=10)
    with TrajectoryWriter(path, every=10, final=False, source=pattern, mode="w") as rec:
        rec.write(tissue, 0)
        tv.simulate(tissue, pattern, cfg, on_check=rec)
    return path


def _rewrite(path: Path, field: str, frame: int, change) -> Path:
    """Rewrite one dataset's frame through h5py (its checksum stays valid)."""
    with h5py.File(path, "r+") as f:
        ds = f["run/frames"][field]
        ds[frame] = change(ds[frame])
    return path


def _nan_x(a):
    a = a.copy()
    a[0, 3, 2] = np.nan
    return a


def _broken_next(a):
    a = a.copy()
    a[1, [0, 2]] = a[1, [2, 0]]  # two half-edges of tissue 1 swap their successors
    return a


def _no_run(path: Path) -> Path:
    with h5py.File(path, "w") as f:
        f.create_group("something").attrs["x"] = 1
    return path


def _zero_frames(path: Path) -> Path:
    _recorded(path)
    with h5py.File(path, "r+") as f:
        f["run"].attrs["n_frames"] = 0
    return path


def _load(path: Path) -> None:
    Trajectory(path).tissue(1)


def _resume_into(path: Path, ensemble_tissue: tv.Tissue) -> None:
    """Resume a whole-ensemble run of ``ensemble_tissue`` from the last frame of ``path``."""
    ens = Ensemble(ensemble_tissue, _pattern([1.0, 1.5]), pd.DataFrame({"tissue": [0, 1]}))
    run_ensemble(ens, tv.DynamicsConfig(t_max=1e9, max_steps=20, check_every=10), state=state_at(Trajectory(path)))


# one row per bad file: (id, make the file in tmp_path, what reads it, error type, message)
BAD_FILES = [
    ("nan positions", lambda p: _rewrite(_recorded(p), "x", 1, _nan_x), _load, FileFormatError,
     r"frame 1 \(step 10\) of run 'run': field x holds non-finite values in tissue 0 \(status max_steps\)"),
    ("nan clock", lambda p: _rewrite(_recorded(p), "t", 1, lambda a: np.array([a[0], np.nan])), _load,
     FileFormatError, r"frame 1 .*field t holds non-finite values in tissue 1"),
    ("broken next, valid checksums", lambda p: _rewrite(_recorded(p), "next", 1, _broken_next), _load,
     FileFormatError, r"frame 1 .*broken half-edge mesh: tissue 1: "),
    ("another sheet's trajectory", lambda p: _recorded(p, _sheets(seed=7)), lambda p: _resume_into(p, _sheets()),
     FileFormatError, r"is of another sheet: its seed differ from the ensemble's in tissue 0"),
    ("another size of sheet", lambda p: _recorded(p, _sheets(nx=6)), lambda p: _resume_into(p, _sheets()),
     FileFormatError, r"sizes \(B, V, E, C, K\) = \(2, .*the ensemble it resumes has"),
    ("render: HDF5 file without a run", _no_run, drawable_runs, FileFormatError,
     r"holds no torchvertex run .*nothing to draw"),
    ("render: a run without a frame", _zero_frames, drawable_runs, FileFormatError,
     r"run 'run' holds no complete frame"),
]


@pytest.mark.parametrize("make, read, error, message", [r[1:] for r in BAD_FILES], ids=[r[0] for r in BAD_FILES])
def test_a_bad_file_is_refused_naming_the_problem(tmp_path, make, read, error, message):
    path = make(tmp_path / "run.h5")
    with pytest.raises(error, match=message):
        read(path)


def test_a_failed_tissue_may_hold_its_non_finite_state_and_a_good_frame_loads(tmp_path):
    path = _recorded(tmp_path / "run.h5")
    Trajectory(path).tissue(1)  # the unchanged file loads
    with h5py.File(path, "r+") as f:
        f["run/frames/x"][1] = _nan_x(f["run/frames/x"][1])
        f["run/frames/status"][1] = np.array([tv.tissue.FAILED, 0])
        f["run/frames/reason"][1] = np.array([tv.tissue.REASON_NAN, 0])
    assert torch.isnan(Trajectory(path).tissue(1).x[0]).any()


@pytest.mark.parametrize("make", [_no_run, _zero_frames], ids=["no run", "no frame"])
def test_render_cli_refuses_what_it_cannot_draw(tmp_path, make, capsys):
    path = make(tmp_path / "run.h5")
    assert render.main([str(path), "--out", str(tmp_path / "out")]) == 2
    assert "nothing to draw" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_a_resume_of_this_jobs_own_trajectory_passes_the_checks(tmp_path):
    path = _recorded(tmp_path / "run.h5")
    check_resumes(Trajectory(path).tissue(-1), _sheets())


# ------------------------------------------------------------------ atomic writes
def _fails_after_writing(tmp: Path) -> None:
    tmp.write_bytes(b"partial")
    raise OSError(30, "Read-only file system")


def _replace_onto_a_directory(path: Path) -> None:
    path.mkdir()
    results.write_text("new", path)


def _atomic_h5_with_an_error(path: Path) -> None:
    with TrajectoryWriter(path, every=None, final=False, run="final", mode="w", atomic=True) as rec:
        rec.write(_sheets(), 0)
        raise OSError(28, "No space left on device")


# one row per failing write: (id, the write, error, message)
FAILED_WRITES = [
    ("write fails after creating its temporary file", lambda p: results._atomic(p, _fails_after_writing), OSError,
     "Read-only file system"),
    ("rename onto a directory", _replace_onto_a_directory, OSError, "directory"),
    ("atomic HDF5, an error in the block", _atomic_h5_with_an_error, OSError, "No space left"),
]


@pytest.mark.parametrize("write, error, message", [r[1:] for r in FAILED_WRITES], ids=[r[0] for r in FAILED_WRITES])
def test_a_failed_write_leaves_no_temporary_file(tmp_path, write, error, message):
    path = tmp_path / "out" / "final.h5"
    path.parent.mkdir()
    with pytest.raises(error, match=message):
        write(path)
    assert not [p.name for p in path.parent.iterdir() if p.name.endswith(".tmp")]
    assert not path.is_file()


def test_an_atomic_hdf5_file_is_the_old_one_until_the_new_one_is_complete(tmp_path):
    path = tmp_path / "final.h5"
    trajectory.write_tissue(path, _sheets(), run="final")
    with pytest.raises(OSError):
        _atomic_h5_with_an_error(path)
    assert Trajectory(path, "final").n_frames == 1 and not list(tmp_path.glob("*.tmp"))


def _app(args: list[str], limit_kib: int | None = None, **kw) -> subprocess.Popen:
    env = {**os.environ, "CI": "true", "HYDRA_FULL_ERROR": "0"}

    def limit() -> None:
        if limit_kib is not None:
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit_kib * 1024, limit_kib * 1024))

    return subprocess.Popen([sys.executable, "-m", "torchvertex", *args], cwd=ROOT, env=env, preexec_fn=limit,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)


@pytest.mark.parametrize("extra, limit_kib, failed, frames", [
    ([], 40, "final.h5", None),
    (["experiment.dynamics.check_every=5", "experiment.trajectory_every=5"], 250, "trajectory.h5", 2),
], ids=["final.h5", "trajectory.h5"])
def test_a_file_size_limit_ends_the_job_with_one_line_and_keeps_what_was_written(tmp_path, extra, limit_kib,
                                                                                 failed, frames):
    proc = _app([*QUICK, *extra, f"hydra.run.dir={tmp_path}"], limit_kib=limit_kib)
    out, err = proc.communicate(timeout=300)
    assert proc.returncode == 1, err  # not -SIGXFSZ, not a segfault
    last = err.strip().splitlines()[-1]
    assert last.startswith("torchvertex: error: a write failed") and failed in last and "File too large" in last
    assert "Traceback" not in err
    assert not list(tmp_path.glob(".*.tmp")) and not (tmp_path / "final.h5").exists()
    assert {"tissue", "outcome"} <= set(pd.read_parquet(tmp_path / "results.parquet").columns)
    if frames is not None:
        tr = Trajectory(tmp_path / "trajectory.h5")
        assert tr.n_frames == frames and tr.tissue(-1).batch_size == 1


# ----------------------------------------------------------------------- signals
@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_a_signal_ends_the_job_with_one_line_saying_what_was_kept_and_how_to_resume(tmp_path, sig, code):
    args = ["tissue=tiny", "experiment.T=[2.0]", "experiment.n_seeds=1", "experiment.compare_2d=false",
            "experiment.dynamics.t_max=1e6", "threads=1", "progress=false", f"hydra.run.dir={tmp_path}"]
    proc = _app(args, start_new_session=True)
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None and not (tmp_path / "results.parquet").is_file():
            time.sleep(0.2)
        time.sleep(0.5)
        assert proc.poll() is None, proc.communicate()[1]
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == code, err  # 128 + n from the app's SystemExit, not -n
    name = signal.Signals(sig).name
    assert err.strip().splitlines()[-1] == (f"torchvertex: stopped by {name}; kept in {tmp_path}: 0 finished run(s) "
                                            f"in results.parquet; run the same command with hydra.run.dir={tmp_path} "
                                            "to resume")
    assert "Traceback" not in err


def test_sigint_inside_an_exec_of_source_text_still_ends_the_job_with_130(tmp_path):
    """CPython marks a plain KeyboardInterrupt that ends an ``exec`` of source text (dataclasses,
    Hydra and torch's code generation run them) unhandled, and a ``python -m`` process then
    kills itself with SIGINT at exit despite the guard's SystemExit(130): the job's own
    SIGINT exception (:class:`~torchvertex.app.JobInterrupted`) is not marked."""
    (tmp_path / "sleeper.py").write_text(
        "import sys\nfrom pathlib import Path\nfrom torchvertex.app import job_guard\n"
        "with job_guard(Path(sys.argv[1]), resumable=True):\n"
        "    Path(sys.argv[1], 'ready').touch()\n"
        "    exec('import time\\nwhile True: time.sleep(0.01)')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    proc = subprocess.Popen([sys.executable, "-m", "sleeper", str(tmp_path)], cwd=tmp_path, env=env,
                            stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None and not (tmp_path / "ready").exists():
            time.sleep(0.05)
        assert (tmp_path / "ready").exists(), proc.communicate()[1]
        time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("torchvertex: stopped by SIGINT")


# ------------------------------------------------------------ statuses and guards
def test_simulate_and_the_runner_say_max_steps_when_the_step_budget_runs_out():
    tissue, pattern = _sheets(), _pattern([1.0, 1.5])
    cfg = tv.DynamicsConfig(t_max=1e9, force_tol=1e-14, max_steps=30, check_every=10)
    alone = tv.simulate(tissue, pattern, cfg)
    assert alone.outcomes == ["max_steps", "max_steps"] and alone.tissue.status.tolist() == [MAX_STEPS] * 2
    sol = run_ensemble(Ensemble(tissue, pattern, pd.DataFrame({"tissue": [0, 1]})), cfg)
    assert list(sol.results["outcome"]) == alone.outcomes


def test_the_default_crawl_guard_stops_a_collapsing_tissue_alone_as_stalled():
    """T = −200 collapses one tissue's step (about 3e-5, 0.3 % of dt_max): without the guard
    it holds the batch to max_steps; by default it stops as ``stalled`` at the first judged window
    (steps 51-100; the first window is not judged) and the other tissues run exactly as without it."""
    tissue, pattern = _sheets(3), _pattern([1.0, -200.0, 1.5])
    base = dict(t_max=2.0, force_tol=1e-4, max_steps=400, check_every=100)
    held = tv.simulate(tissue, pattern, tv.DynamicsConfig(**base, stall_fraction=None))
    assert held.steps == 400 and held.tissue.status.tolist() == [MAX_TIME, MAX_STEPS, MAX_TIME]
    run = tv.simulate(tissue, pattern, tv.DynamicsConfig(**base))
    assert run.tissue.status.tolist() == [MAX_TIME, STALLED, MAX_TIME] and run.steps == 200
    assert float(run.tissue.t[1]) < 0.01 * 0.01 * 50
    assert torch.equal(run.tissue.x[[0, 2]], held.tissue.x[[0, 2]])
    assert torch.equal(run.tissue.t[[0, 2]], held.tissue.t[[0, 2]])


def test_the_default_crawl_guard_leaves_normal_tissues_alone():
    tissue, pattern = _sheets(2), _pattern([1.0, 1.5])
    cfg = dict(t_max=1.0, force_tol=1e-4, max_steps=2000)
    guarded = tv.simulate(tissue, pattern, tv.DynamicsConfig(**cfg))
    plain = tv.simulate(tissue, pattern, tv.DynamicsConfig(**cfg, stall_fraction=None))
    assert guarded.outcomes == plain.outcomes and "stalled" not in guarded.outcomes
    assert torch.equal(guarded.tissue.x, plain.tissue.x)


def test_the_crawl_guard_threshold():
    assert tv.DynamicsConfig().stall_threshold == pytest.approx(1e-4)
    assert tv.DynamicsConfig(dt_max=0.5).stall_threshold == pytest.approx(5e-3)
    assert tv.DynamicsConfig(min_progress=1e-3).stall_threshold == 1e-3
    assert tv.DynamicsConfig(stall_fraction=None).stall_threshold is None
    with pytest.raises(tv.errors.ConfigError, match=r"dynamics\.stall_fraction"):
        tv.DynamicsConfig(stall_fraction=1.5)
    assert tv.DynamicsConfig().progress_window == 50
    # the window divides the committed jobs' check and record periods: their refill periods stay
    for check, record in ((100, 20), (100, 50), (50, 50)):
        assert refill_period(tv.DynamicsConfig(check_every=check, record_every=record)) == check


def test_the_default_crawl_guard_would_not_have_stopped_any_run_of_the_committed_diagram():
    # the committed phase diagram ran without the guard; its time series (one row per
    # 50 steps, the guard's window) give every window's mean step: the default threshold
    # must lie below all of them, else turning the guard on would change those outcomes
    from omegaconf import OmegaConf

    from torchvertex.dynamics import DynamicsConfig

    exp = ROOT / "experiments" / "pinchoff_phase_diagram"
    spec = OmegaConf.load(ROOT / "conf" / "experiment" / "pinchoff.yaml")
    cfg = DynamicsConfig(dt_max=float(spec.dynamics.dt_max), record_every=int(spec.dynamics.record_every))
    assert cfg.record_every == cfg.progress_window
    series = pd.concat([pd.read_parquet(p, columns=["tissue", "step", "t"]).assign(shard=k)
                        for k, p in enumerate(sorted((exp / "run").glob("shard-*/timeseries.parquet")))])
    series = series.sort_values(["shard", "tissue", "step"], kind="stable")
    grouped = series.groupby(["shard", "tissue"])
    mean_step = (grouped["t"].diff() / grouped["step"].diff()).dropna()
    assert len(mean_step) > 40_000
    assert mean_step.min() > 10 * cfg.stall_threshold
