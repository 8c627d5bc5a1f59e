"""Crash-safe result files of a job: tables and arrays rewritten atomically as results come in.

A job appends rows as soon as they are known (a tissue finished, a T1 happened) and each
append rewrites the whole file under a temporary name and renames it over the old one
(``os.replace`` is atomic on POSIX). A reader, or a job killed mid-write, therefore always
sees either the previous complete file or the new complete file, never a truncated one.

**Job identity.** Every table a job writes carries, in its parquet key-value metadata under
:data:`IDENTITY_KEY`, the job's :class:`JobIdentity` (also in ``job_summary.json`` and
``checkpoint.json``) and the table's kind (``results``, ``timeseries``, ``events``):

* ``config_hash``: the first 16 hex digits of the SHA-256 of the study config that decides
  the results, as canonical JSON (keys sorted, the run-control keys of
  :data:`RUN_CONTROL` left out: they choose how, where and in how many pieces a job runs,
  not its rows); for a bare :func:`~torchvertex.runner.run_ensemble` call without a study
  config, of the dynamics config (``scope = "dynamics"``);
* ``ensemble_hash``: :func:`table_fingerprint` of the ensemble table (the runs' ids,
  parameters and metadata);
* ``job_hash``: of the two together; ``runs``: the number of runs, whose ids (the
  ``tissue`` column) are ``0 .. runs - 1``.

:func:`read_table` checks a table's schema and identity on reading.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, is_dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from .errors import FileFormatError, ForeignJobError

#: File names of a job's tables.
TABLE_FILES = {"results": "results.parquet", "events": "events.parquet", "timeseries": "timeseries.parquet"}
#: Columns the runner adds to every results row, after the study's ensemble table and before its measures
#: (``n_div``, ``n_apoptosis``: the tissue's division and apoptosis counters; ``n_cells``: its live cells at the end).
STANDARD_COLUMNS = ["outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "n_t2", "n_div",
                    "n_apoptosis", "n_cells"]
#: Columns of a job's ``timeseries.parquet``.
TIMESERIES_COLUMNS = ["tissue", "step", "t", "dt", "energy", "force_norm", "height", "n_t1", "n_t2"]


def _atomic(path: Path | str, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it over ``path``.

    A failed write (disk full, file-size limit, read-only directory, an interrupt) removes
    the temporary file and re-raises: ``path`` keeps its previous complete content and no
    ``.tmp`` file is left behind."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            tmp.unlink(missing_ok=True)
        except OSError:
            pass
        raise
    return path


def write_parquet(df: pd.DataFrame, path: Path | str, metadata: Mapping[str, Any] | None = None) -> Path:
    """Write ``df`` to ``path`` (parquet) atomically, with ``metadata`` (JSON) under
    :data:`IDENTITY_KEY` in the file's key-value metadata when given; returns the path."""
    if metadata is None:
        return _atomic(path, lambda tmp: df.to_parquet(tmp, index=False))
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.Table.from_pandas(df, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           IDENTITY_KEY.encode(): json.dumps(dict(metadata)).encode()})
    return _atomic(path, lambda tmp: pq.write_table(table, tmp))


def write_figure(fig: Any, path: Path | str, dpi: int = 100, **savefig: Any) -> Path:
    """Save a matplotlib figure to ``path`` (the format of its suffix, PNG by default)
    atomically; ``savefig`` goes to :meth:`~matplotlib.figure.Figure.savefig`; returns the path."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    return _atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt, **savefig))


def write_csv(df: pd.DataFrame, path: Path | str) -> Path:
    """Write ``df`` to ``path`` (CSV, no index) atomically; returns the path."""
    return _atomic(path, lambda tmp: df.to_csv(tmp, index=False))


def write_text(text: str, path: Path | str) -> Path:
    """Write ``text`` to ``path`` atomically (e.g. a job's ``config.json``); returns the path."""
    return _atomic(path, lambda tmp: tmp.write_text(text))


def write_npz(arrays: Mapping[str, np.ndarray], path: Path | str) -> Path:
    """Write a dict of arrays to ``path`` (``.npz``, compressed) atomically; returns the path."""
    def save(tmp: Path) -> None:
        with open(tmp, "wb") as fh:
            np.savez_compressed(fh, **arrays)

    return _atomic(path, save)


class TableFile:
    """A parquet table that grows by :meth:`append`, rewritten atomically each time.

    Args:
        path: the parquet file.
        columns: column order of an empty table (written by :meth:`touch`).
        metadata: written with every rewrite under :data:`IDENTITY_KEY` (the job's
            identity and the table's kind; None: none).
    """

    def __init__(self, path: Path | str, columns: list[str] | None = None,
                 metadata: Mapping[str, Any] | None = None) -> None:
        self.path = Path(path)
        self.columns = list(columns or [])
        self.metadata = metadata
        self._parts: list[pd.DataFrame] = []

    def __len__(self) -> int:
        return sum(len(p) for p in self._parts)

    @property
    def frame(self) -> pd.DataFrame:
        """All rows appended so far."""
        live = [p for p in self._parts if len(p)]
        if not live:
            return pd.DataFrame(columns=self.columns)
        return pd.concat(live, ignore_index=True)

    def touch(self) -> None:
        """Write the (possibly empty) table, so the file exists from the start."""
        write_parquet(self.frame, self.path, self.metadata)

    def append(self, rows: pd.DataFrame) -> None:
        """Add ``rows`` and rewrite the file (nothing is written for no rows)."""
        if len(rows) == 0:
            return
        self._parts.append(rows.reset_index(drop=True))
        write_parquet(self.frame, self.path, self.metadata)

    def replace(self, rows: pd.DataFrame) -> None:
        """Replace the whole table by ``rows`` and rewrite the file."""
        self._parts = [rows.reset_index(drop=True)]
        write_parquet(self.frame, self.path, self.metadata)


#: Key of a table's identity in its parquet key-value metadata.
IDENTITY_KEY = "torchvertex"
#: Top-level study-config keys that decide how a job runs, not its results: left out of
#: its ``config_hash`` (a job resumed with another batch size or checkpoint period is the same job).
RUN_CONTROL = ("run_dir", "resume", "overwrite", "batch_size", "workers", "checkpoint_every", "compact_every",
               "trajectory_every", "save_geometry", "progress")
#: Columns each table must have (its schema, checked by :func:`read_table`).
REQUIRED_COLUMNS = {"results": ("outcome",), "timeseries": ("tissue", "step", "t"),
                    "events": ("tissue", "time")}


def table_fingerprint(table: pd.DataFrame) -> str:
    """A short hash of an ensemble table (its columns and values), naming the job's runs."""
    text = table.to_csv(index=False, float_format="%.17g")
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _digest(obj: Any) -> str:
    """16 hex digits of the SHA-256 of ``obj`` as canonical JSON (sorted keys)."""
    plain = json.loads(json.dumps(obj, default=str))  # tuples -> lists, objects -> str: as config.json holds them
    return hashlib.sha256(json.dumps(plain, sort_keys=True).encode()).hexdigest()[:16]


def config_hash(config: Any) -> str:
    """The ``config_hash`` of a study config (a dataclass, or the mapping ``config.json``
    holds): its canonical JSON without the :data:`RUN_CONTROL` keys."""
    data = asdict(config) if is_dataclass(config) else dict(config)
    return _digest({k: v for k, v in data.items() if k not in RUN_CONTROL})


@dataclass(frozen=True)
class JobIdentity:
    """Who a job is (module docstring): ``job_hash``, ``config_hash``, ``ensemble_hash``,
    ``runs`` (ids ``0 .. runs - 1``) and ``scope`` (``study``: the config hash is the study
    config's; ``dynamics``: a bare ensemble run, of its dynamics config)."""

    job_hash: str
    config_hash: str
    ensemble_hash: str
    runs: int
    scope: str = "study"

    def same_job(self, other: Mapping[str, Any]) -> bool:
        """Whether the identity ``other`` (a mapping, as a file holds it) is of this job: the
        same study config (its ensemble may have grown, as a refinement round's does), or,
        for a bare ensemble run, the same dynamics and ensemble."""
        if other.get("config_hash") != self.config_hash or other.get("scope", "study") != self.scope:
            return False
        return self.scope == "study" or other.get("ensemble_hash") == self.ensemble_hash

    def metadata(self, kind: str | None = None) -> dict[str, Any]:
        """The identity as a JSON-able mapping (with the table ``kind`` when given)."""
        return {**asdict(self), **({"table": kind} if kind else {})}


def job_identity(table: pd.DataFrame, config: Any = None, dynamics: Any = None) -> JobIdentity:
    """The :class:`JobIdentity` of a job of the ensemble ``table`` run under the study
    ``config`` (a dataclass), or without one under the ``dynamics`` config."""
    ensemble = table_fingerprint(table)
    scope = "study" if config is not None else "dynamics"
    cfg = config_hash(config) if config is not None else _digest(asdict(dynamics) if is_dataclass(dynamics) else {})
    job = hashlib.sha256(f"{cfg}:{ensemble}".encode()).hexdigest()[:16]
    return JobIdentity(job, cfg, ensemble, len(table), scope)


def study_identity(config: Any) -> JobIdentity:
    """The identity that tells a study job from others before its ensemble is built (the
    app's check of its run directory, a job over worker processes): the hash of the study
    ``config`` alone, which is all :meth:`JobIdentity.same_job` compares for a study."""
    cfg = config_hash(config)
    return JobIdentity(cfg, cfg, "", 0)


def table_identity(path: Path | str) -> dict[str, Any] | None:
    """The identity a parquet file carries (None: it carries none, e.g. a study's own table).

    Raises:
        FileFormatError: the file is not a readable parquet file.
    """
    import pyarrow.parquet as pq

    path = Path(path)
    try:
        meta = pq.read_schema(path).metadata or {}
    except (OSError, ValueError) as err:
        raise FileFormatError(f"{path}: not a readable parquet table ({err})") from err
    raw = meta.get(IDENTITY_KEY.encode())
    if raw is None:
        return None
    try:
        return json.loads(raw)
    except ValueError as err:
        raise FileFormatError(f"{path}: its {IDENTITY_KEY!r} metadata is not JSON ({err})") from err


def read_table(path: Path | str, kind: str, identity: Mapping[str, Any] | None = None
               ) -> tuple[pd.DataFrame, dict[str, Any] | None]:
    """Read the job table ``path`` of ``kind`` (``results``, ``timeseries``, ``events``),
    checking its schema and identity. Returns the table and the identity it carries.

    Raises:
        FileFormatError: unreadable, or not a ``kind`` table (its own metadata names
            another kind, or it lacks a column of :data:`REQUIRED_COLUMNS`).
        ForeignJobError: it carries an identity and ``identity`` (the job's: from its
            ``job_summary.json``, its results table or the hash of its ``config.json``) has
            another ``job_hash`` (where both have one) or ``config_hash``.
    """
    path = Path(path)
    own = table_identity(path)
    if own is not None and own.get("table") not in (None, kind):
        raise FileFormatError(f"{path}: a {own.get('table')} table where the {kind} table belongs")
    try:
        df = pd.read_parquet(path)
    except (OSError, ValueError) as err:
        raise FileFormatError(f"{path}: not a readable parquet table ({err})") from err
    missing = [c for c in REQUIRED_COLUMNS.get(kind, ()) if c not in df.columns]
    if missing:
        raise FileFormatError(f"{path}: not a {kind} table: it lacks column(s) {missing} (it has "
                              f"{list(df.columns)[:8]})")
    if own is not None and identity is not None:
        key = "job_hash" if "job_hash" in own and "job_hash" in identity else "config_hash"
        if identity.get(key) is not None and own.get(key) != identity.get(key):
            raise ForeignJobError(f"{path}: a table of another job (its {key} is {own.get(key)}, this job's is "
                                  f"{identity.get(key)})")
    return df, own


__all__ = ["IDENTITY_KEY", "REQUIRED_COLUMNS", "RUN_CONTROL", "STANDARD_COLUMNS", "TABLE_FILES",
           "TIMESERIES_COLUMNS", "JobIdentity", "TableFile", "config_hash", "job_identity", "read_table",
           "study_identity", "table_fingerprint", "table_identity", "write_csv", "write_npz", "write_parquet",
           "write_text"]
