"""A wheel carries every config; a non-editable install runs the app from anywhere."""

import subprocess
import sys
import sysconfig
import venv
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(out)],
                   check=True, capture_output=True)
    return next(out.glob("torchvertex-*.whl"))


def test_the_wheel_holds_every_config_file(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    configs = sorted(p.relative_to(ROOT / "conf").as_posix() for p in (ROOT / "conf").rglob("*.yaml"))
    assert len(configs) > 15
    missing = [c for c in configs if f"torchvertex/conf/{c}" not in names]
    assert not missing, missing



def test_the_wheel_holds_every_module(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    modules = sorted(p.relative_to(ROOT).as_posix() for p in (ROOT / "torchvertex").rglob("*.py"))
    assert len(modules) > 30
    missing = [m for m in modules if m not in names]
    assert not missing, missing

def test_a_non_editable_install_runs_the_app_from_another_directory(wheel, tmp_path):
    # a fresh environment that borrows this one's dependencies (torch, hydra, ...) through a
    # .pth line, but not its editable torchvertex (site-packages' .pth files are not read there)
    env_dir = tmp_path / "env"
    venv.create(env_dir, with_pip=False)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                             check=True, capture_output=True, text=True).stdout.strip()
    (Path(purelib) / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "-q", str(wheel)],
                   check=True, capture_output=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([str(py), "-c", "import torchvertex; print(torchvertex.__file__)"], cwd=elsewhere,
                           check=True, capture_output=True, text=True).stdout
    assert str(env_dir) in where, where
    job = subprocess.run([str(py), "-m", "torchvertex", "--cfg", "job"], cwd=elsewhere, capture_output=True,
                         text=True)
    assert job.returncode == 0, job.stderr
    assert "name: budding" in job.stdout and "dynamics:" in job.stdout
    appendage = subprocess.run([str(py), "-m", "torchvertex", "experiment=appendage", "--cfg", "job"],
                               cwd=elsewhere, capture_output=True, text=True)
    assert appendage.returncode == 0 and "name: appendage" in appendage.stdout, appendage.stderr
