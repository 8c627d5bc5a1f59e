"""Checkpoints of a queued job: the running rows of the batch, so that a re-run continues them.

:func:`torchvertex.runner.run_ensemble` with ``checkpoint_every`` writes, every so many
steps, the state of the runs in the batch that are still running, and what the job knows
of them that is not yet on disk (their time series and events so far), into ``out_dir``:

* ``checkpoint/<step>/state.h5``: one trajectory frame (:mod:`torchvertex.trajectory`) of
  those rows, with the step controller's state, so :func:`load` gives back the exact
  :class:`~torchvertex.dynamics.RunState` (bit for bit, as :func:`~torchvertex.runner.state_at`);
* ``checkpoint/<step>/series.parquet`` and ``events.parquet``: their records so far;
* ``checkpoint.json``: written last and atomically, it names the complete checkpoint
  (``dir``) and holds the rows' ensemble ids (``ids``), the global step each run started
  at (``offsets``), the global step (``step``), a fingerprint of the ensemble table
  (``table``), so that a checkpoint of another job is refused, not resumed, and the job's
  identity (:class:`~torchvertex.results.JobIdentity`: ``job_hash``, ``config_hash``, ...).

A job killed at any moment leaves the previous complete checkpoint (the directory that
``checkpoint.json`` names is removed only after the next one is named).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from .dynamics import RunState
from .errors import FileFormatError
from .results import JobIdentity, table_fingerprint, write_parquet, write_text

POINTER = "checkpoint.json"


@dataclass
class Checkpoint:
    """What a checkpoint holds.

    Attributes:
        ids: ``[n]`` ensemble ids of its rows. offsets: ``[n]`` global step each started at.
        state: the rows' run state at global step ``state.step``.
        series, events: their time series and events so far (ensemble ids, run-local steps).
    """

    ids: np.ndarray
    offsets: np.ndarray
    state: RunState
    series: pd.DataFrame
    events: pd.DataFrame


#: A short hash of an ensemble table (its columns and values), naming the job's runs.
fingerprint = table_fingerprint


def save(out: Path, ckpt: Checkpoint, table: pd.DataFrame, identity: JobIdentity | None = None) -> None:
    """Write ``ckpt`` under ``out/checkpoint/<step>/``, then name it in ``out/checkpoint.json``
    (with the job's ``identity`` when given)."""
    from .trajectory import TrajectoryWriter

    step = int(ckpt.state.step)
    where = out / "checkpoint" / f"{step:012d}"
    if where.exists():
        shutil.rmtree(where)
    where.mkdir(parents=True)
    with TrajectoryWriter(where / "state.h5", every=None, final=False, run="checkpoint", mode="w") as rec:
        rec.write(ckpt.state.tissue, step, ckpt.state.controller)
    write_parquet(ckpt.series.reset_index(drop=True), where / "series.parquet")
    write_parquet(ckpt.events.reset_index(drop=True), where / "events.parquet")
    previous = _pointer(out)
    meta = {"dir": str(where.relative_to(out)), "step": step, "ids": [int(i) for i in ckpt.ids],
            "offsets": [int(o) for o in ckpt.offsets], "table": fingerprint(table),
            **(identity.metadata() if identity is not None else {})}
    write_text(json.dumps(meta), out / POINTER)
    if previous is not None and previous.get("dir") != meta["dir"]:
        shutil.rmtree(out / previous["dir"], ignore_errors=True)


def _pointer(out: Path) -> dict | None:
    path = out / POINTER
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise FileFormatError(f"{path}: not a checkpoint pointer ({err})") from err


def load(out: Path, table: pd.DataFrame, device: torch.device | str | None = None) -> Checkpoint | None:
    """The checkpoint in ``out`` (None if there is none).

    Raises:
        FileFormatError: the checkpoint is of another ensemble (its table fingerprint
            differs from ``table``'s) or its files are unreadable.
    """
    from .trajectory import Trajectory

    meta = _pointer(out)
    if meta is None:
        return None
    if meta.get("table") != fingerprint(table):
        raise FileFormatError(f"{out / POINTER}: the checkpoint is of another job (its ensemble table differs "
                              "from this job's); use another run directory or remove the old one")
    where = out / meta["dir"]
    tr = Trajectory(where / "state.h5", run="checkpoint")
    tissue = tr.tissue(-1, device=device)
    ids = np.asarray(meta["ids"], dtype=np.int64)
    if tissue.batch_size != len(ids):
        raise FileFormatError(f"{where / 'state.h5'}: {tissue.batch_size} rows, the pointer names {len(ids)}")
    state = RunState.restore(tissue, int(meta["step"]), tr.controller(-1, device=device))
    return Checkpoint(ids, np.asarray(meta["offsets"], dtype=np.int64), state,
                      pd.read_parquet(where / "series.parquet"), pd.read_parquet(where / "events.parquet"))


def clear(out: Path) -> None:
    """Remove the checkpoint of ``out`` (the job finished: every run is on disk)."""
    (out / POINTER).unlink(missing_ok=True)
    shutil.rmtree(out / "checkpoint", ignore_errors=True)


__all__ = ["Checkpoint", "POINTER", "clear", "fingerprint", "load", "save"]
