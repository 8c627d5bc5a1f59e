"""Checksummed trajectories: corruption is an error naming the file and frame, never other data."""

import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex import trajectory
from torchvertex.errors import FileFormatError
from torchvertex.trajectory import Trajectory, TrajectoryWriter

TYPES = ("outside", "patch")


def _recorded(path: Path, frames: int = 3, nx: int = 6) -> list[tv.Tissue]:
    """A run of ``frames`` distinct frames (B = 2) written to ``path``; returns the frames."""
    tissue = tv.hex_sheet(nx, nx, patch_radius=1.1, z_noise=0.05, batch_size=2, seed=[1, 2])
    pattern = tv.Pattern.build(TYPES, tension={("outside", "patch"): 2.0})
    states = [tissue.replace(x=tissue.x * (1 + 0.01 * i), t=tissue.t + i) for i in range(frames)]
    with TrajectoryWriter(path, every=None, final=False, source=pattern, mode="w") as rec:
        for i, state in enumerate(states):
            rec.write(state, i)
    return states


def _overwrite(path: Path, offset: int, size: int, seed: int = 0) -> None:
    with open(path, "r+b") as f:
        f.seek(offset)
        f.write(np.random.default_rng(seed).bytes(size))


def _chunk_offset(path: Path, dataset: str, frame: int) -> tuple[int, int]:
    with h5py.File(path, "r") as f:
        info = f[dataset].id.get_chunk_info(frame)
    return info.byte_offset, info.size


def test_frames_are_checksummed(tmp_path: Path) -> None:
    path = tmp_path / "tr.h5"
    _recorded(path)
    with h5py.File(path, "r") as f:
        assert f["run"].attrs["version"] == trajectory.VERSION == 2
        for name, ds in f["run/frames"].items():
            assert ds.fletcher32, name
        assert all(ds.fletcher32 for ds in (f["run/source/sigma"], f["run/source/a"]))


def test_corrupt_frame_is_an_error_naming_file_and_frame(tmp_path: Path) -> None:
    path = tmp_path / "tr.h5"
    states = _recorded(path, nx=12)
    offset, size = _chunk_offset(path, "run/frames/x", 1)
    assert size > 4096
    _overwrite(path, offset + 64, 4096)  # 4 KiB of garbage inside frame 1's positions
    tr = Trajectory(path)
    with pytest.raises(FileFormatError, match=r"tr\.h5: cannot read frame 1, dataset frames/x .*corrupt"):
        tr.tissue(1)
    assert torch.equal(tr.tissue(0).x, states[0].x) and torch.equal(tr.tissue(2).x, states[2].x)
    t_offset, _ = _chunk_offset(path, "run/frames/t", 2)
    _overwrite(path, t_offset, 8, seed=1)
    with pytest.raises(FileFormatError, match=r"tr\.h5: cannot read frame 2, dataset frames/t"):
        _ = tr.times


def test_garbage_anywhere_never_returns_different_data(tmp_path: Path) -> None:
    """1 KiB of garbage at every KiB of the file: each read either raises FileFormatError or
    returns exactly the frames written."""
    path = tmp_path / "tr.h5"
    _recorded(path, frames=2, nx=4)

    def everything(p: Path) -> list:
        tr = Trajectory(p)
        source = tr.source()
        return [tr.steps, tr.times, *[tr.tissue(i) for i in range(tr.n_frames)],
                *[tr.tension(i) for i in range(tr.n_frames)], *[getattr(source, n) for n in ("a", "sigma", "c")]]

    want = everything(path)
    size = path.stat().st_size
    errors = 0
    for k, offset in enumerate(range(0, size, 1024)):
        bad = tmp_path / "bad.h5"
        shutil.copy(path, bad)
        _overwrite(bad, offset, min(1024, size - offset), seed=k)
        try:
            got = everything(bad)
        except FileFormatError:
            errors += 1
            continue
        assert len(got) == len(want), offset
        for u, v in zip(got, want):
            if isinstance(v, tv.Tissue):
                assert all(torch.equal(getattr(u, n), getattr(v, n)) for n in trajectory.TISSUE_FIELDS), offset
            else:
                assert np.array_equal(np.asarray(u), np.asarray(v)), offset
    assert errors > 0


def test_version_1_file_without_n_t2_reads_zeros(tmp_path: Path) -> None:
    path = tmp_path / "old.h5"
    states = _recorded(path, frames=2)
    with h5py.File(path, "a") as f:  # what a writer of format version 1 left
        del f["run/frames/n_t2"]
        f["run"].attrs["version"] = 1
    tr = Trajectory(path)
    assert tr.version == 1 and tr.missing_fields == ("n_t2",)
    back = tr.tissue(1)
    assert back.n_t2.dtype == torch.int64 and back.n_t2.tolist() == [0, 0]
    assert torch.equal(back.x, states[1].x)
    with pytest.raises(FileFormatError, match=r"old\.h5: run 'run' has format version 1"), \
            TrajectoryWriter(path, every=None, mode="a") as rec:
        rec.write(states[0], 5)


def test_newer_version_is_refused_by_name(tmp_path: Path) -> None:
    path = tmp_path / "new.h5"
    _recorded(path, frames=1)
    with h5py.File(path, "a") as f:
        f["run"].attrs["version"] = 99
    with pytest.raises(FileFormatError, match=r"new\.h5: run 'run' has format version 99"):
        Trajectory(path)
