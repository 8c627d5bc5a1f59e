"""Crash-safe result files of a job: tables and arrays rewritten atomically as results come in.

A job appends rows as soon as they are known (a tissue finished, a T1 happened) and each
append rewrites the whole file under a temporary name and renames it over the old one
(``os.replace`` is atomic on POSIX). A reader, or a job killed mid-write, therefore always
sees either the previous complete file or the new complete file, never a truncated one.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np
import pandas as pd

#: File names of a job's tables.
TABLE_FILES = {"results": "results.parquet", "events": "events.parquet", "timeseries": "timeseries.parquet"}
#: Columns the runner adds to every results row, after the study's ensemble table and before its measures.
STANDARD_COLUMNS = ["outcome", "reason", "t_end", "step_end", "energy", "height", "n_t1", "n_t2"]
#: Columns of a job's ``timeseries.parquet``.
TIMESERIES_COLUMNS = ["tissue", "step", "t", "dt", "energy", "force_norm", "height", "n_t1", "n_t2"]


def _atomic(path: Path | str, write: Callable[[Path], object]) -> Path:
    """Call ``write(tmp)`` on a temporary file beside ``path``, then rename it over ``path``."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    write(tmp)
    os.replace(tmp, path)
    return path


def write_parquet(df: pd.DataFrame, path: Path | str) -> Path:
    """Write ``df`` to ``path`` (parquet) atomically; returns the path."""
    return _atomic(path, lambda tmp: df.to_parquet(tmp, index=False))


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
    """

    def __init__(self, path: Path | str, columns: list[str] | None = None) -> None:
        self.path = Path(path)
        self.columns = list(columns or [])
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
        write_parquet(self.frame, self.path)

    def append(self, rows: pd.DataFrame) -> None:
        """Add ``rows`` and rewrite the file (nothing is written for no rows)."""
        if len(rows) == 0:
            return
        self._parts.append(rows.reset_index(drop=True))
        write_parquet(self.frame, self.path)

    def replace(self, rows: pd.DataFrame) -> None:
        """Replace the whole table by ``rows`` and rewrite the file."""
        self._parts = [rows.reset_index(drop=True)]
        write_parquet(self.frame, self.path)


__all__ = ["STANDARD_COLUMNS", "TABLE_FILES", "TIMESERIES_COLUMNS", "TableFile", "write_csv", "write_npz",
           "write_parquet", "write_text"]
