"""Trajectories: a batch's geometry and topology at chosen steps, in HDF5.

File layout (one HDF5 file may hold several runs, one top-level group each)::

    /<run>                      attrs: format = "torchvertex-trajectory", version,
                                       type_names (JSON list), dtype, batch_size,
                                       n_vertices, n_edges, n_cells, max_sides,
                                       n_frames (complete frames), metadata (JSON)
    /<run>/frames/step          [F] int64 global step of each frame
    /<run>/frames/wall_time     [F] float64 seconds since the writer was created
    /<run>/frames/<field>       [F, B, ...] one dataset per tensor field of Tissue
                                (x, origin, next, face, face_start, loops, loop_he, free,
                                cell_type, vertex_alive, edge_alive, edge_noise,
                                edge_t1_count, edge_t1_time, n_t1, n_t2, seed, rng_counter,
                                t, dt, status, reason), in the tensor's own dtype
    /<run>/frames/tension       [F, B, E] edge tension σ the parameters gave at the frame
                                (only when the writer knows the parameter source)
    /<run>/frames/controller_<name>  [F, B] the step controller's state at the frame
                                (``RunState.controller``: stiffness, t_mark, stop_step;
                                only when the run's writer was given it)
    /<run>/source               the parameter source: attrs kind = "pattern" | "params"
                                | "opaque"; a Pattern's tables [B, T] / [B, T, T],
                                ramps and profiles, or a Params' values

Fixed-size topology (slots are rewired, never renumbered) makes every frame a plain
array. Datasets are chunked one frame per chunk and grow along the frame axis; the
``n_frames`` attribute is updated after a frame's data and the file is flushed, so a
job killed mid-run leaves every frame written before the kill readable.

Checksums (format version 2): every dataset carries HDF5's Fletcher-32 checksum filter,
one checksum per chunk, i.e. per frame and field, and the file's own structures (object
headers, attributes) are written in the HDF5 1.8 format, which checksums them too. A
corrupt chunk is a :class:`~torchvertex.errors.FileFormatError` naming the file, the
dataset and the frame, never different data. Version 1 files (no checksums, written
before ``Tissue.n_t2`` existed) are still read: their missing ``frames/n_t2`` reads as
zeros; they cannot be appended to.

Every dataclass field of :class:`~torchvertex.Tissue` is stored, and with it the step
controller's state (:class:`~torchvertex.dynamics.RunState`), so a frame read back
continues bit for bit as the uninterrupted run would (:func:`torchvertex.runner.state_at`).
Recording and resuming::

    rec = TrajectoryWriter(run_dir / "trajectory.h5", every=100, source=pattern)
    rec.write(tissue, 0)                                   # the initial state
    result = simulate(tissue, pattern, cfg, on_check=rec)  # frames carry the controller
    rec.close()

    tr = Trajectory(run_dir / "trajectory.h5")
    state = state_at(tr, 3)                                # any recorded frame
    rest = simulate(state.tissue, tr.source(), cfg, state=state)   # global step numbers
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import re
import time
import weakref
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import torch

from .errors import FileFormatError
from .params import Params, resolve_params
from .patterning import MidlineProfile, Pattern, Ramp
from .tissue import RUNNING, STATUS_NAMES, Tissue

FORMAT = "torchvertex-trajectory"
VERSION = 2
#: Oldest format version the reader understands.
MIN_VERSION = 1
#: Tissue fields a file may lack (written before the field existed) and how to fill them,
#: from the batch size: ``n_t2`` (T2 extrusions, added in version 2) is zero; the living
#: state (``cell_birth`` … ``n_apoptosis``, added with growth and division) is left to
#: :class:`Tissue`, which fills it as for a sheet that neither grows nor divides.
_LIVING_FIELDS = ("cell_birth", "cell_growth", "cell_division", "cell_apoptosis", "n_div", "n_apoptosis")
_OPTIONAL_FIELDS = {"n_t2": lambda batch: np.zeros(batch, dtype=np.int64),
                    **{name: lambda batch: None for name in _LIVING_FIELDS}}
#: HDF5 structure versions of written files (1.8: checksummed object headers).
_LIBVER = ("v108", "latest")
#: Tensor fields of :class:`Tissue`, in declaration order; each is one dataset per frame.
TISSUE_FIELDS = tuple(f.name for f in dataclasses.fields(Tissue) if f.name != "type_names")
_CONTROLLER = "controller_"
_SIZE_ATTRS = ("batch_size", "n_vertices", "n_edges", "n_cells", "max_sides")
_PATTERN_TABLES = ("a", "b", "A0", "sigma", "boundary_sigma", "c", "noise")
_PARAM_NAMES = ("a", "b", "sigma", "A0", "c")
_DTYPES = {"torch.float64": torch.float64, "torch.float32": torch.float32, "torch.float16": torch.float16,
           "torch.bfloat16": torch.bfloat16}


# --------------------------------------------------------------------- helpers
def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def _fail(path: Path | str, what: str) -> FileFormatError:
    return FileFormatError(f"{path}: {what}")


#: What h5py raises on corrupt data or structures (a failed checksum is an OSError; a
#: garbled name or header can surface as any of these).
_CORRUPT = (OSError, KeyError, RuntimeError, TypeError, UnicodeDecodeError, json.JSONDecodeError)


class _DiskFile(io.FileIO):
    """The writer's file, handed to h5py as a Python file object. A write the disk refuses
    (``EFBIG`` under a file-size limit, ``ENOSPC``) is dropped and remembered in
    :attr:`failed`, never reported to HDF5: a failed write leaves the HDF5 library in a
    state in which it crashes the process when it flushes the file again at exit. The
    writer checks :attr:`failed` after each frame and raises."""

    failed: OSError | None = None

    def write(self, data: Any) -> int:
        try:
            return super().write(data)
        except OSError as exc:
            if self.failed is None:
                self.failed = exc
            return len(memoryview(data))

    def truncate(self, size: int | None = None) -> int:
        try:
            return super().truncate(size)
        except OSError as exc:  # HDF5 extends the file to its end of allocation at a flush
            if self.failed is None:
                self.failed = exc
            return self.tell() if size is None else size


def _close_files(file: h5py.File, disk: io.FileIO | None) -> None:
    """Close a writer's HDF5 file, then the file object under it (if any)."""
    try:
        file.close()
    finally:
        if disk is not None:
            disk.close()


def _open_for_writing(path: Path, mode: str) -> tuple[h5py.File, _DiskFile]:
    """``path`` opened for a writer (``"w"`` or ``"a"``) through a :class:`_DiskFile`."""
    existing = mode == "a" and path.exists()
    fh = _DiskFile(path, "r+b" if existing else "w+b")
    try:
        return h5py.File(fh, "r+" if existing else "w", libver=_LIBVER), fh
    except OSError as exc:
        fh.close()
        raise _fail(path, f"not a readable HDF5 file (truncated or corrupt?): {exc}") from None


def _open(path: Path | str, mode: str = "r") -> h5py.File:
    """Open an HDF5 file for reading, turning h5py's low-level errors into
    :class:`FileFormatError`.

    A file cut short by a failed write (a full disk, a file-size limit: HDF5 says
    "truncated file") is read from memory, padded to the size its superblock records: its
    complete frames read as before, the frame being written fails its checksum.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such trajectory file")
    try:
        # readers do not take the HDF5 file lock, so a run can be inspected while a job
        # still writes it (the writer flushes after every frame); a file this process
        # already holds open must be reopened with the lock setting it has
        try:
            return h5py.File(path, mode, locking=False)
        except OSError as exc:
            cut = re.search(r"truncated file: eof = (\d+).*stored_eof = (\d+)", str(exc))
            if cut is not None:
                data = path.read_bytes()
                padded = h5py.File(io.BytesIO(data + bytes(max(0, int(cut.group(2)) - len(data)))), "r")
                padded.truncated = (len(data), int(cut.group(2)))
                return padded
            if "locking flag" not in str(exc):
                raise
        return h5py.File(path, mode)
    except OSError as exc:
        raise _fail(path, f"not a readable HDF5 file (truncated or corrupt?): {exc}") from None


#: What h5py raises when the disk refuses a write (a failed flush is a RuntimeError).
_WRITE_FAILED = (OSError, RuntimeError)


def _write_error(exc: BaseException, message: str) -> OSError:
    """An ``OSError`` with ``exc``'s errno (parsed from HDF5's message when h5py drops it)
    and a message naming the file."""
    err = OSError(message)
    code = getattr(exc, "errno", None)
    if code is None:
        found = re.search(r"errno = (\d+)", str(exc))
        code = int(found.group(1)) if found else None
    err.errno = code
    return err


def _in_memory(path: Path, mode: str) -> tuple[h5py.File, io.BytesIO]:
    """An HDF5 file held in memory for an atomic write: empty for ``mode="w"``, a copy of
    ``path`` (when it exists) for ``mode="a"``. A failed write then never reaches the disk
    through HDF5 (whose library state a failed disk write can leave broken)."""
    buffer = io.BytesIO()
    if mode == "a" and path.exists():
        buffer.write(path.read_bytes())
        buffer.seek(0)
        try:
            return h5py.File(buffer, "r+", libver=_LIBVER), buffer
        except OSError as exc:
            raise _fail(path, f"not a readable HDF5 file (truncated or corrupt?): {exc}") from None
    return h5py.File(buffer, "w", libver=_LIBVER), buffer


def edge_tension(tissue: Tissue, source: Any) -> torch.Tensor:
    """``[B, E]`` edge tensions σ that a parameter source gives for ``tissue`` now.

    ``source`` is a :class:`Params`, anything with ``resolve(tissue) -> Params`` (a
    :class:`Pattern`) or a callable ``tissue -> Params``.
    """
    sigma = resolve_params(source, tissue).sigma
    shape = (tissue.batch_size, tissue.n_edges)
    if isinstance(sigma, torch.Tensor):
        return sigma.to(tissue.dtype).expand(shape)
    return torch.full(shape, float(sigma), dtype=tissue.dtype, device=tissue.device)


# ------------------------------------------------------------ parameter source
def _write_source(group: h5py.Group, source: Any) -> None:
    if isinstance(source, Pattern):
        group.attrs["kind"] = "pattern"
        group.attrs["type_names"] = json.dumps(list(source.type_names))
        for name in _PATTERN_TABLES:
            group.create_dataset(name, data=_numpy(getattr(source, name)), fletcher32=True)
        for kind, objs in (("ramps", source.ramps), ("profiles", source.profiles)):
            sub = group.create_group(kind)
            for i, obj in enumerate(objs):
                g = sub.create_group(str(i))
                g.attrs["pair"] = np.asarray(obj.pair, dtype=np.int64)
                for f in dataclasses.fields(obj):
                    if f.name != "pair":
                        g.create_dataset(f.name, data=_numpy(getattr(obj, f.name)), fletcher32=True)
    elif isinstance(source, Params):
        group.attrs["kind"] = "params"
        for name in _PARAM_NAMES:
            v = getattr(source, name)
            if isinstance(v, torch.Tensor):
                group.create_dataset(name, data=_numpy(v), fletcher32=True)
            else:
                group.attrs[name] = float(v)
    else:
        group.attrs["kind"] = "opaque"
        group.attrs["repr"] = repr(source)[:2000]


def _read_source(path: Path, group: h5py.Group, device: torch.device | str | None) -> Pattern | Params | None:
    kind = group.attrs.get("kind")

    def tensor(g: h5py.Group, name: str) -> torch.Tensor:
        if name not in g:
            raise _fail(path, f"parameter source {g.name} lacks dataset {name!r}")
        return torch.as_tensor(g[name][()], device=device)

    if kind == "pattern":
        tables = {name: tensor(group, name) for name in _PATTERN_TABLES}
        parts: dict[str, list] = {}
        for sub, cls in (("ramps", Ramp), ("profiles", MidlineProfile)):
            objs = []
            for key in sorted(group.get(sub, {}), key=int):
                g = group[sub][key]
                values = {f.name: tensor(g, f.name) for f in dataclasses.fields(cls) if f.name != "pair"}
                objs.append(cls(pair=tuple(int(p) for p in g.attrs["pair"]), **values))
            parts[sub] = objs
        names = tuple(json.loads(group.attrs["type_names"]))
        return Pattern(names, **tables, ramps=tuple(parts["ramps"]), profiles=tuple(parts["profiles"]))
    if kind == "params":
        values = {n: tensor(group, n) if n in group else float(group.attrs[n]) for n in _PARAM_NAMES}
        return Params(**values)
    if kind == "opaque":
        return None
    raise _fail(path, f"parameter source {group.name} has unknown kind {kind!r}")


# ---------------------------------------------------------------------- writer
class TrajectoryWriter:
    """Record frames of a batch into ``path`` (HDF5), usable as ``simulate``'s ``on_check``.

    ``rec = TrajectoryWriter("run/trajectory.h5", every=100, source=pattern)`` then
    ``simulate(tissue, pattern, cfg, on_check=rec)``. ``simulate`` calls the hook every
    ``cfg.check_every`` steps; a frame is written at the first call at or after each
    multiple of ``every`` steps, when the earliest clock of the running tissues passes
    each of ``times``, and (``final=True``) once when every tissue has stopped. Call
    :meth:`write` directly for frames outside the schedule (e.g. the initial state at
    step 0), and :meth:`close` (or use ``with``) at the end.

    Args:
        path: the HDF5 file; created if missing.
        every: record every this many steps (None: no periodic frames).
        times: simulated times at which to record (per the earliest running clock).
        final: record the state once all tissues have stopped.
        source: the parameter source of the run (:class:`Pattern`, :class:`Params` or a
            callable); stored with the run, and each frame then also records the edge
            tensions ``[B, E]`` it gives.
        run: name of the run's group in the file.
        mode: ``"w"`` replace the file; ``"a"`` add the run to an existing file, or append
            frames to it if the group already exists (resuming; sizes must agree).
        step_offset: added to the step numbers passed to the hook (default: 0 for a new
            run, the last recorded step when appending). A run continued from a frame's
            ``RunState`` (``simulate(..., state=...)``) counts global steps: pass 0; a run
            restarted at step 0 from a frame's tissue passes that frame's step.
        metadata: JSON-serialisable mapping stored with the run (e.g. the config).
        compression: h5py compression filter for the frame data (None, "lzf", "gzip").
        atomic: write into a temporary file beside ``path`` (a copy of it with ``mode="a"``)
            and rename it over ``path`` at :meth:`close`, so ``path`` is only ever the old
            file or the complete new one (``final.h5``); a failed write or an exception in
            the ``with`` block removes the temporary file. Off for a growing trajectory,
            whose complete frames a reader (or a killed job) must see as they come.
    Raises:
        OSError: a frame cannot be written (disk full, file-size limit): the message names
            the file; the frames written before stay readable (a non-atomic file) or the
            old file is kept (atomic).
    """

    def __init__(
        self,
        path: Path | str,
        every: int | None = 100,
        times: Sequence[float] = (),
        final: bool = True,
        source: Any = None,
        run: str = "run",
        mode: str = "a",
        step_offset: int | None = None,
        metadata: Mapping[str, Any] | None = None,
        compression: str | None = None,
        atomic: bool = False,
    ) -> None:
        if every is not None and every < 1:
            raise ValueError(f"every must be a positive number of steps or None, got {every}")
        if mode not in ("w", "a"):
            raise ValueError(f"mode must be 'w' or 'a', got {mode!r}")
        if not run or "/" in run:
            raise ValueError(f"run must be a non-empty group name without '/', got {run!r}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.every, self.final, self.source, self.run = every, final, source, run
        self.times = sorted(float(t) for t in times)
        self.compression = compression
        self.metadata = dict(metadata or {})
        self._buffer: io.BytesIO | None = None
        self._disk: _DiskFile | None = None
        if atomic:
            self._file, self._buffer = _in_memory(self.path, mode)
        else:
            self._file, self._disk = _open_for_writing(self.path, mode)
        # an HDF5 file on a Python file object must be closed before the interpreter tears
        # the object down (else HDF5 crashes at exit): a writer left open is closed at exit
        self._closer = weakref.finalize(self, _close_files, self._file, self._disk)
        self._t0 = time.perf_counter()
        self._group = self._file.get(run)
        self._datasets: dict[str, h5py.Dataset] | None = None
        self._n_frames: int | None = None
        if self._group is not None and self._group.attrs.get("format") != FORMAT:
            raise _fail(self.path, f"group {run!r} exists and is not a torchvertex trajectory")
        last = int(self._group["frames/step"][self.n_frames - 1]) if self._group is not None and self.n_frames else 0
        self.step_offset = last if step_offset is None else int(step_offset)
        self._next_step = self.step_offset + every if every is not None else math.inf
        self._time_index = 0
        self._final_written = False
        self._last_step: int | None = last if self._group is not None and self.n_frames else None

    # ------------------------------------------------------------- properties
    @property
    def n_frames(self) -> int:
        """Number of complete frames in the run so far."""
        if self._n_frames is None:
            self._n_frames = 0 if self._group is None else int(self._group.attrs["n_frames"])
        return self._n_frames

    #: :func:`~torchvertex.simulate` passes the controller state to hooks that say so.
    takes_controller = True

    # --------------------------------------------------------------- schedule
    def __call__(self, tissue: Tissue, step: int, controller: Mapping[str, torch.Tensor] | None = None) -> None:
        """The ``on_check`` hook: write a frame if the schedule asks for one at ``step``."""
        step = self.step_offset + int(step)
        due = step >= self._next_step
        if due:
            self._next_step = (step // self.every + 1) * self.every
        if self._time_index < len(self.times):
            running = tissue.status == RUNNING
            clock = float(tissue.t[running].min()) if bool(running.any()) else float(tissue.t.max())
            while self._time_index < len(self.times) and clock >= self.times[self._time_index]:
                self._time_index += 1
                due = True
        if self.final and not self._final_written and not bool((tissue.status == RUNNING).any()):
            self._final_written = True
            due = True
        if due:
            self.write(tissue, step - self.step_offset, controller)

    # ------------------------------------------------------------------ write
    def _create(self, tissue: Tissue, controller: Mapping[str, torch.Tensor] | None) -> h5py.Group:
        g = self._file.create_group(self.run)
        g.attrs["format"] = FORMAT
        g.attrs["version"] = VERSION
        g.attrs["type_names"] = json.dumps(list(tissue.type_names))
        g.attrs["dtype"] = str(tissue.dtype)
        for name in _SIZE_ATTRS:
            g.attrs[name] = int(getattr(tissue, name))
        g.attrs["metadata"] = json.dumps(self.metadata, default=str)
        g.attrs["created"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        frames = g.create_group("frames")
        frames.create_dataset("step", shape=(0,), maxshape=(None,), dtype=np.int64, chunks=(1024,), fletcher32=True)
        frames.create_dataset("wall_time", shape=(0,), maxshape=(None,), dtype=np.float64, chunks=(1024,),
                              fletcher32=True)
        fields = {name: getattr(tissue, name) for name in TISSUE_FIELDS}
        if self.source is not None:
            fields["tension"] = edge_tension(tissue, self.source)
        fields.update({f"{_CONTROLLER}{k}": v for k, v in (controller or {}).items()})
        for name, v in fields.items():
            a = _numpy(v)
            frames.create_dataset(name, shape=(0, *a.shape), maxshape=(None, *a.shape), dtype=a.dtype,
                                  chunks=(1, *a.shape), compression=self.compression, fletcher32=True)
        if self.source is not None:
            _write_source(g.create_group("source"), self.source)
        g.attrs["n_frames"] = 0
        return g

    def _check_sizes(self, tissue: Tissue) -> None:
        g = self._group
        if int(g.attrs.get("version", 0)) != VERSION:
            raise _fail(self.path, f"run {self.run!r} has format version {g.attrs.get('version')}; only version "
                                   f"{VERSION} runs can be appended to (write to a new run with run=...)")
        have = tuple(int(g.attrs[n]) for n in _SIZE_ATTRS)
        want = tuple(int(getattr(tissue, n)) for n in _SIZE_ATTRS)
        if have != want or json.loads(g.attrs["type_names"]) != list(tissue.type_names):
            raise ValueError(f"{self.path}: run {self.run!r} holds tissues of sizes (B, V, E, C, K) = {have} "
                             f"and types {json.loads(g.attrs['type_names'])}; this tissue has {want} and "
                             f"{list(tissue.type_names)}")

    def write(self, tissue: Tissue, step: int, controller: Mapping[str, torch.Tensor] | None = None) -> None:
        """Append the batch as a frame (``step`` before ``step_offset``) and flush.

        ``controller``: the step controller's ``[B]`` tensors by name
        (``RunState.controller``), stored with the frame (a frame written without them
        stores "unknown": NaN, or -1 for integers). A second frame at the same global step as the previous
        one is skipped.
        """
        if self._file is None:
            raise ValueError(f"{self.path}: the trajectory writer is closed")
        if self._disk is not None and self._disk.failed is not None:
            raise _write_error(self._disk.failed, f"{self.path}: an earlier write failed ({self._disk.failed})")
        step = self.step_offset + int(step)
        if self._last_step == step:
            return
        if self._group is None:
            self._group = self._create(tissue, controller)
        else:
            self._check_sizes(tissue)
        if self._datasets is None:
            self._datasets = {name: ds for name, ds in self._group["frames"].items()}
        n = self.n_frames
        data = {name: _numpy(getattr(tissue, name)) for name in TISSUE_FIELDS}
        if "tension" in self._datasets:
            data["tension"] = _numpy(edge_tension(tissue, self.source)) if self.source is not None else \
                np.full((tissue.batch_size, tissue.n_edges), np.nan)
        data.update({f"{_CONTROLLER}{k}": _numpy(v) for k, v in (controller or {}).items()})
        self._match_controller(data, n)
        data["step"] = np.int64(step)
        data["wall_time"] = np.float64(time.perf_counter() - self._t0)
        try:
            for name, v in data.items():
                ds = self._datasets[name]
                ds.resize(n + 1, axis=0)
                ds[n] = v
            self._group.attrs["n_frames"] = n + 1
            self._file.flush()
        except _WRITE_FAILED as exc:
            raise _write_error(exc, f"{self.path}: cannot write frame {n} (step {step}): {exc}") from None
        if self._disk is not None and self._disk.failed is not None:
            self._group.attrs["n_frames"] = n  # the frame is not counted: part of it is lost
            self._closer()
            self._file = None
            raise _write_error(self._disk.failed, f"{self.path}: cannot write frame {n} (step {step}): "
                                                  f"{self._disk.failed}; the {n} frame(s) before it are kept")
        self._n_frames = n + 1
        self._last_step = step

    def _match_controller(self, data: dict[str, np.ndarray], n: int) -> None:
        """Controller datasets this frame brings are created (earlier frames: unknown), those
        it lacks are filled with "unknown" (NaN; -1 for integers)."""
        frames = self._group["frames"]
        for name, a in data.items():
            if name.startswith(_CONTROLLER) and name not in self._datasets:
                fill = -1 if np.issubdtype(a.dtype, np.integer) else np.nan
                self._datasets[name] = frames.create_dataset(
                    name, shape=(n, *a.shape), maxshape=(None, *a.shape), dtype=a.dtype, chunks=(1, *a.shape),
                    compression=self.compression, fletcher32=True, fillvalue=fill)
        for name, ds in self._datasets.items():
            if name.startswith(_CONTROLLER) and name not in data:
                data[name] = np.full(ds.shape[1:], -1 if np.issubdtype(ds.dtype, np.integer) else np.nan, ds.dtype)

    def close(self) -> None:
        """Flush and close the file (idempotent); an atomic writer then writes its
        in-memory file to :attr:`path` atomically (:func:`torchvertex.results._atomic`)."""
        if self._file is None:
            return
        self._file = None
        try:
            self._closer()
        except _WRITE_FAILED as exc:
            raise _write_error(exc, f"{self.path}: cannot write the file: {exc}") from None
        if self._disk is not None and self._disk.failed is not None:
            raise _write_error(self._disk.failed, f"{self.path}: cannot write the file: {self._disk.failed}")
        if self._buffer is not None:
            from .results import _atomic

            data, self._buffer = self._buffer.getvalue(), None
            try:
                _atomic(self.path, lambda tmp: tmp.write_bytes(data))
            except OSError as exc:
                raise _write_error(exc, f"{self.path}: cannot write the file: {exc}") from None

    def _drop_run(self) -> None:
        """Delete this writer's run from its file (before writing it anew)."""
        if self._group is not None:
            del self._file[self.run]
        self._group, self._datasets, self._n_frames, self._last_step = None, None, None, None

    def _discard(self) -> None:
        """Close an atomic writer without writing anything (its file is in memory)."""
        if self._file is not None:
            try:
                self._closer()
            except _WRITE_FAILED:
                pass
            self._file, self._buffer = None, None

    def __enter__(self) -> TrajectoryWriter:
        return self

    def __exit__(self, kind: type | None, exc: BaseException | None, tb: object) -> None:
        if exc is not None and self._buffer is not None:
            self._discard()
        else:
            self.close()


# ---------------------------------------------------------------------- reader
def list_runs(path: Path | str) -> list[str]:
    """Names of the torchvertex runs (top-level groups) in an HDF5 file."""
    with _open(path) as f:
        return [k for k, v in f.items() if isinstance(v, h5py.Group) and v.attrs.get("format") == FORMAT]


def drawable_runs(path: Path | str, run: str | None = None) -> list[str]:
    """The runs of ``path`` a renderer can draw: ``[run]``, or every run of the file.

    Raises:
        FileFormatError: the file holds no torchvertex run (e.g. an HDF5 file of something
            else, or of a job killed before it wrote its run), or a run holds no complete
            frame; the message names the file (and run).
    """
    runs = list_runs(path) if run is None else [run]
    if not runs:
        raise _fail(path, f"holds no torchvertex run (no group with attribute format={FORMAT!r}): nothing to draw")
    for name in runs:
        if not len(Trajectory(path, name)):
            raise _fail(path, f"run {name!r} holds no complete frame (a job stopped before its first frame?): "
                              "nothing to draw")
    return runs


class Trajectory:
    """Read access to one recorded run; every access opens the file anew (no lingering handle).

    Args:
        path: the HDF5 file.
        run: the run's group; None picks the file's only run.
    Raises:
        FileFormatError: the file is not HDF5, truncated, or lacks a torchvertex run or one
            of its datasets; the message names the file and what is missing.
    """

    def __init__(self, path: Path | str, run: str | None = None) -> None:
        self.path = Path(path)
        with _open(self.path) as f:
            try:
                self._structure(f, run)
            except FileFormatError as exc:
                cut = getattr(f, "truncated", None)
                if cut is None:
                    raise
                raise FileFormatError(f"{exc} (the file is truncated, {cut[0]} of {cut[1]} bytes: a write was cut "
                                      "short)") from None

    def _structure(self, f: h5py.File, run: str | None) -> None:
        """Find the run (``None``: the file's only one) and check its structure."""
        with self._guard("the run's structure"):
            runs = [k for k, v in f.items() if isinstance(v, h5py.Group) and v.attrs.get("format") == FORMAT]
            if run is None:
                if not runs:
                    raise _fail(self.path, f"no torchvertex trajectory in this HDF5 file (no group with attribute "
                                           f"format={FORMAT!r}; top-level entries: {sorted(f.keys())})")
                if len(runs) > 1:
                    raise ValueError(f"{self.path}: holds several runs {runs}; choose one with run=")
                run = runs[0]
            elif run not in runs:
                raise _fail(self.path, f"no torchvertex run {run!r}; runs in the file: {runs}")
            self.run = run
            self._validate(f[run])

    def _guard(self, what: str) -> Any:
        """A context turning h5py's errors on corrupt data into :class:`FileFormatError`
        naming the file and ``what`` (a dataset and frame)."""
        return _CorruptGuard(self.path, what)

    def _validate(self, g: h5py.Group) -> None:
        for name in ("version", "type_names", "dtype", "n_frames", *_SIZE_ATTRS):
            if name not in g.attrs:
                raise _fail(self.path, f"run {self.run!r} lacks attribute {name!r}")
        self.version = int(g.attrs["version"])
        if not MIN_VERSION <= self.version <= VERSION:
            raise _fail(self.path, f"run {self.run!r} has format version {self.version}; this reader reads "
                                   f"versions {MIN_VERSION} to {VERSION}")
        if "frames" not in g:
            raise _fail(self.path, f"run {self.run!r} lacks group 'frames'")
        self.type_names = tuple(json.loads(g.attrs["type_names"]))
        self.sizes = {n: int(g.attrs[n]) for n in _SIZE_ATTRS}
        self.metadata = json.loads(g.attrs.get("metadata", "{}"))
        B, V, E, C, K = (self.sizes[n] for n in _SIZE_ATTRS)
        shapes = dict(x=(B, V, 3), origin=(B, 2 * E), next=(B, 2 * E), face=(B, 2 * E), face_start=(B, C),
                      loops=(B, C, K), loop_he=(B, C, K), free=(B, V, 3), cell_type=(B, C), vertex_alive=(B, V),
                      edge_alive=(B, E), edge_noise=(B, E), edge_t1_count=(B, E), edge_t1_time=(B, E),
                      cell_birth=(B, C), cell_growth=(B, C), cell_division=(B, C), cell_apoptosis=(B, C))
        frames = g["frames"]
        n = int(g.attrs["n_frames"])
        self.missing_fields = tuple(n for n in _OPTIONAL_FIELDS if n not in frames)
        for name in ("step", *TISSUE_FIELDS):
            if name in self.missing_fields:
                continue
            if name not in frames:
                raise _fail(self.path, f"run {self.run!r} lacks dataset frames/{name}")
            ds = frames[name]
            want = () if name == "step" else shapes.get(name, (B,))
            if ds.shape[1:] != want:
                raise _fail(self.path, f"dataset frames/{name} has frame shape {ds.shape[1:]}, expected {want}")
            if ds.shape[0] < n:
                raise _fail(self.path, f"dataset frames/{name} holds {ds.shape[0]} frames, the run claims {n} "
                                       "(truncated write)")
        self.n_frames = n
        self.has_tension = "tension" in frames
        self.has_source = "source" in g

    @property
    def batch_size(self) -> int:
        return self.sizes["batch_size"]

    def _frame_index(self, frame: int) -> int:
        if not -self.n_frames <= frame < self.n_frames:
            raise IndexError(f"{self.path}: frame {frame} out of range; run {self.run!r} has {self.n_frames} frames")
        return frame % self.n_frames

    def _read(self, name: str, frame: int | slice) -> np.ndarray:
        """``frames/<name>`` at one frame or a slice; a corrupt chunk raises naming its frame."""
        with _open(self.path) as f:
            with self._guard(f"frames/{name} of run {self.run!r}"):
                ds = f[self.run]["frames"][name]
            try:
                return ds[frame]
            except _CORRUPT:
                pass
            for i in range(*frame.indices(ds.shape[0])) if isinstance(frame, slice) else (frame,):
                with self._guard(f"frame {i}, dataset frames/{name} of run {self.run!r}"):
                    ds[i]
            raise _fail(self.path, f"cannot read frames/{name}[{frame}] of run {self.run!r} (corrupt data?)")

    @property
    def steps(self) -> np.ndarray:
        """``[F]`` global step of each frame."""
        return self._read("step", slice(0, self.n_frames))

    @property
    def times(self) -> np.ndarray:
        """``[F, B]`` simulated time of each tissue at each frame."""
        return self._read("t", slice(0, self.n_frames))

    def tissue(self, frame: int = -1, device: torch.device | str | None = None, check: bool = True) -> Tissue:
        """The batch at ``frame`` (negative counts from the end) as a :class:`Tissue`.

        Raises:
            FileFormatError: (``check``) the frame's state is not finite (a field other than
                ``x`` of a tissue that failed on a non-finite state; ``edge_t1_time`` may be
                -inf) or its half-edge mesh breaks an invariant
                (:func:`torchvertex.topology.invariants.topology_problems`), as in a file
                rewritten with valid checksums; the message names the field or tissue and
                the frame.
        """
        i = self._frame_index(frame)
        fields = {}
        with _open(self.path) as f:
            with self._guard(f"frame {i} of run {self.run!r}"):
                frames = f[self.run]["frames"]
            for name in TISSUE_FIELDS:
                if name in self.missing_fields:
                    value = _OPTIONAL_FIELDS[name](self.batch_size)
                    if value is None:
                        continue
                else:
                    with self._guard(f"frame {i}, dataset frames/{name} of run {self.run!r}"):
                        value = frames[name][i]
                fields[name] = torch.as_tensor(value, device=device)
        try:
            tissue = Tissue(**fields, type_names=self.type_names)
        except (ValueError, IndexError, RuntimeError) as exc:
            raise _fail(self.path, f"frame {i} of run {self.run!r} is not a valid tissue: {exc}") from None
        if check:
            problems = state_problems(tissue)
            if problems:
                raise _fail(self.path, f"frame {i} (step {int(self.steps[i])}) of run {self.run!r}: "
                                       + "; ".join(problems[:5]))
        return tissue

    def __iter__(self) -> Iterator[Tissue]:
        for i in range(self.n_frames):
            yield self.tissue(i)

    def __len__(self) -> int:
        return self.n_frames

    def tension(self, frame: int = -1) -> torch.Tensor | None:
        """``[B, E]`` recorded edge tensions at ``frame`` (None if none were recorded)."""
        if not self.has_tension:
            return None
        return torch.as_tensor(self._read("tension", self._frame_index(frame)))

    def controller(self, frame: int = -1, device: torch.device | str | None = None
                   ) -> dict[str, torch.Tensor] | None:
        """The step controller's state ``{name: [B]}`` at ``frame``, or None when the run
        stored none (the frame then resumes with the controller restarted)."""
        i = self._frame_index(frame)
        with _open(self.path) as f, self._guard(f"frame {i} of run {self.run!r}"):
            names = [k for k in f[self.run]["frames"] if k.startswith(_CONTROLLER)]
        if not names:
            return None
        return {k.removeprefix(_CONTROLLER): torch.as_tensor(self._read(k, i), device=device) for k in names}

    def source(self, device: torch.device | str | None = None) -> Pattern | Params | None:
        """The run's parameter source (:class:`Pattern` or :class:`Params`), or None if
        none was stored or it was a callable (``kind = "opaque"``)."""
        if not self.has_source:
            return None
        with _open(self.path) as f, self._guard(f"the parameter source of run {self.run!r}"):
            return _read_source(self.path, f[self.run]["source"], device)


#: Float fields of :class:`Tissue` that may hold an infinity, and the one they may hold.
_INFINITE_OK = {"edge_t1_time": -math.inf, "cell_division": math.inf, "cell_apoptosis": math.inf}


def state_problems(tissue: Tissue) -> list[str]:
    """What makes a loaded batch unfit to draw or resume, as messages (empty: none).

    Non-finite values are named by field and tissue (a tissue that failed on a non-finite
    state, status ``failed`` with reason "non-finite state", may hold them: its run ended
    there); then the topology invariants of :func:`~torchvertex.topology.invariants.topology_problems`.
    """
    from .tissue import FAILED, REASON_NAN
    from .topology.invariants import topology_problems

    ended = (tissue.status == FAILED) & (tissue.reason == REASON_NAN)
    problems = []
    for name in TISSUE_FIELDS:
        value = getattr(tissue, name)
        if not value.is_floating_point():
            continue
        bad = ~torch.isfinite(value)
        if name in _INFINITE_OK:
            bad &= value != _INFINITE_OK[name]
        bad = bad.reshape(bad.shape[0], -1).any(1) & ~ended
        for b in torch.nonzero(bad).flatten()[:5].tolist():
            problems.append(f"field {name} holds non-finite values in tissue {b} "
                            f"(status {STATUS_NAMES[int(tissue.status[b])]})")
    if problems:
        return problems
    mesh = topology_problems(tissue)
    return [f"broken half-edge mesh: {p}" for p in mesh]


def check_resumes(state: Tissue, ensemble: Tissue, what: str = "the state to resume") -> None:
    """Check that ``state`` (e.g. a trajectory frame) continues the runs of ``ensemble``.

    The sizes (B, V, E, C, K), type names and dtype, and the sheet: each tissue's seed,
    cell types, free-vertex mask and fixed (boundary) vertex positions, must be those of
    ``ensemble``'s tissues; ``state`` itself must be finite and a valid mesh (:func:`state_problems`).

    Raises:
        FileFormatError: naming the first difference (a trajectory of another sheet would
            otherwise run on silently under this job's labels).
    """
    have = tuple(int(getattr(state, n)) for n in _SIZE_ATTRS)
    want = tuple(int(getattr(ensemble, n)) for n in _SIZE_ATTRS)
    if have != want:
        raise FileFormatError(f"{what} has sizes (B, V, E, C, K) = {have}; the ensemble it resumes has {want}")
    if tuple(state.type_names) != tuple(ensemble.type_names) or state.dtype != ensemble.dtype:
        raise FileFormatError(f"{what} has cell types {list(state.type_names)} in {state.dtype}; the ensemble "
                              f"has {list(ensemble.type_names)} in {ensemble.dtype}")
    ref = ensemble.to(state.device)
    fixed = state.free == 0
    checks = (("seed", state.seed != ref.seed), ("cell types", state.cell_type != ref.cell_type),
              ("free-vertex mask", (state.free != ref.free).flatten(1)),
              ("fixed vertex positions", (fixed & (state.x != ref.x)).flatten(1)))
    for name, differs in checks:
        rows = differs.reshape(differs.shape[0], -1).any(1)
        if bool(rows.any()):
            b = int(torch.nonzero(rows)[0])
            raise FileFormatError(f"{what} is of another sheet: its {name} differ from the ensemble's in "
                                  f"tissue {b} (of {int(rows.sum())} tissue(s)); resume only from a "
                                  "trajectory of this job")
    problems = state_problems(state)
    if problems:
        raise FileFormatError(f"{what}: " + "; ".join(problems[:5]))


class _CorruptGuard:
    """Context manager: h5py errors on corrupt data become :class:`FileFormatError`."""

    def __init__(self, path: Path, what: str) -> None:
        self.path, self.what = path, what

    def __enter__(self) -> None:
        return None

    def __exit__(self, kind: type | None, exc: BaseException | None, tb: object) -> bool:
        if exc is not None and isinstance(exc, _CORRUPT) and not isinstance(exc, FileFormatError):
            raise _fail(self.path, f"cannot read {self.what}: corrupt data (checksum or structure): {exc}") from None
        return False


def read_tissue(path: Path | str, frame: int = -1, run: str | None = None,
                device: torch.device | str | None = None, check: bool = True) -> Tissue:
    """The batch at ``frame`` of a recorded run (see :class:`Trajectory` and its
    :meth:`~Trajectory.tissue` for ``check``)."""
    return Trajectory(path, run).tissue(frame, device, check)


def write_tissue(path: Path | str, tissue: Tissue, source: Any = None, run: str = "run", step: int = 0,
                 metadata: Mapping[str, Any] | None = None, overwrite: bool = True) -> None:
    """Write one batch as a single-frame run ``run`` (e.g. a final state) to ``path``.

    Other runs in the file are kept; an existing run of the same name is replaced
    (``overwrite``) or, if not, appended to (its sizes must agree). The file is written
    atomically (a copy of it, renamed over it once complete).
    """
    path = Path(path)
    with TrajectoryWriter(path, every=None, final=False, source=source, run=run, mode="a",
                          step_offset=0, metadata=metadata, atomic=True) as rec:
        if overwrite:
            rec._drop_run()
        rec.write(tissue, step)


__all__ = ["TISSUE_FIELDS", "Trajectory", "TrajectoryWriter", "check_resumes", "drawable_runs", "edge_tension",
           "list_runs",
           "read_tissue", "state_problems", "write_tissue"]
