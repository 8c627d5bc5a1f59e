"""The Ray launchers (optional extra ``.[ray]``): a local Ray sweep and the documented cluster commands.

Slow, and skipped where Ray or hydra-ray-launcher is not installed (the default install).
"""

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd
import pytest

pytest.importorskip("ray")
pytest.importorskip("hydra_plugins.hydra_ray_launcher")

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parent.parent
RAY = Path(sys.executable).parent / "ray"
#: A tiny budding sweep: 2 outer points, 2 tensions, 1 seed each.
TINY = ["experiment=budding", "tissue=tiny", "experiment.T=[1.0,8.0]", "experiment.n_seeds=1",
        "experiment.compare_2d=false", "experiment.save_geometry=false", "experiment.dynamics.t_max=2",
        "experiment.c=0,0.05", "threads=1", "progress=false"]


def _env(home: Path) -> dict[str, str]:
    home.mkdir(parents=True, exist_ok=True)  # Ray keeps its token in ~/.ray: a home of the test's own
    return {**os.environ, "HOME": str(home), "CI": "true", "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}


def _sweep(launcher: str, sweep_dir: Path, env: dict[str, str]) -> None:
    out = subprocess.run([sys.executable, "-m", "torchvertex", "-m", f"hydra/launcher={launcher}", *TINY,
                          f"hydra.sweep.dir={sweep_dir}"], cwd=ROOT, env=env, capture_output=True, text=True,
                         timeout=600)
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    results = pd.read_parquet(sweep_dir / "sweep_results.parquet")
    assert len(results) == 2 * 2 and sorted(results["c"].unique()) == [0.0, 0.05]
    assert (pd.read_csv(sweep_dir / "job_status.csv")["status"] == "complete").all()
    assert (sweep_dir / "tcrit.csv").is_file()


def test_a_local_ray_sweep(tmp_path):
    _sweep("ray_local", tmp_path / "sweep", _env(tmp_path / "home"))


def test_the_documented_cluster_commands(tmp_path):
    env = _env(tmp_path / "home")
    subprocess.run([str(RAY), "get-auth-token", "--generate"], env=env, check=True, capture_output=True, timeout=120)
    log = tmp_path / "head.log"
    short = tempfile.mkdtemp(prefix="tvray")  # Ray's socket paths must stay under 108 bytes
    with open(log, "w") as out:
        head = subprocess.Popen([str(RAY), "start", "--head", "--num-cpus=2", "--disable-usage-stats", "--block",
                                 f"--temp-dir={short}"], env=env, stdout=out, stderr=subprocess.STDOUT,
                                start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while subprocess.run([str(RAY), "status"], env=env, capture_output=True, timeout=60).returncode:
            assert head.poll() is None and time.monotonic() < deadline, log.read_text()[-3000:]
            time.sleep(2)
        _sweep("ray_cluster", tmp_path / "sweep", env)
    finally:
        for sig, wait in ((signal.SIGTERM, 20), (signal.SIGKILL, 0)):  # the head's process group: its cluster
            with contextlib.suppress(ProcessLookupError):
                os.killpg(head.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                head.wait(timeout=wait or None)
        shutil.rmtree(short, ignore_errors=True)
