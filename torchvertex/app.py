"""The Hydra app's runner: one composed config in, one study run in the job's output directory.

``python -m torchvertex experiment=<name> [overrides]`` composes ``conf/config.yaml``;
:func:`run_job` then

1. sets torch's thread count for this job (:func:`job_threads`), so jobs that a parallel
   launcher runs side by side do not oversubscribe the cores;
2. builds the study's frozen ``Config`` from ``cfg.experiment`` (:func:`study_config`);
3. takes the run directory for the job (:func:`claimed`): its lock, and a refusal of
   another job's directory before anything is written
   (:func:`~torchvertex.runner.check_run_dir`);
4. calls ``study.run(config, out_dir=<Hydra output dir>, progress=...)``;
5. prints the study's ``summarize(result)`` (when it has one) and where the files are.

**Hydra's record of the job** (``config.yaml``, ``hydra.yaml``, ``overrides.yaml``) is
written by Hydra before the job starts, into ``hydra.output_subdir``. ``conf/config.yaml``
points that at a staging directory of this job (:data:`HYDRA_STAGING`), which becomes the
run directory's ``.hydra/`` only once the job owns the directory: a job refused there
(another job's files, or another live job) drops its record and leaves the first job's
``.hydra/`` as it was (:func:`settle_record`).

A job ends on SIGINT (Ctrl-C) or SIGTERM with one line on stderr saying what it kept in its
run directory and how to resume, and exit status 130 / 143; a write that fails (disk full,
a file-size limit: SIGXFSZ is ignored so that the write fails with ``EFBIG`` instead of
killing the process) ends it with one line naming the file and exit status 1. Every file
written before stays complete (:mod:`torchvertex.results`).
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import logging
import os
import shutil
import signal
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from .config import build_config
from .errors import ForeignJobError, RunDirectoryBusyError
from .results import study_identity
from .runner import check_run_dir, job_files, locked
from .studies import load_study

log = logging.getLogger(__name__)


def _launcher_config() -> DictConfig | None:
    try:
        from hydra.core.hydra_config import HydraConfig

        return HydraConfig.get().launcher
    except (ValueError, ImportError):
        return None


def job_threads(requested: int = 0, launcher: Any = None, cpu_count: int | None = None) -> int:
    """Torch threads for one job.

    Args:
        requested: a positive number is used as it is; 0 means "from the launcher".
        launcher: the Hydra launcher node (``hydra.launcher``); default the running job's.
        cpu_count: cores of this machine (default ``os.sched_getaffinity`` / ``os.cpu_count``).
    Returns:
        ``requested`` if positive; else submitit's ``cpus_per_task`` (Ray's
        ``ray.remote.num_cpus``); else the cores divided
        by joblib's ``n_jobs`` (``-1`` = one job per core); else ``SLURM_CPUS_PER_TASK``;
        else all cores. At least 1.
    """
    if requested > 0:
        return requested
    if cpu_count is None:
        cpu_count = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    launcher = _launcher_config() if launcher is None else launcher
    get = (lambda k: OmegaConf.select(launcher, k)) if isinstance(launcher, DictConfig) else \
        (lambda k: (launcher or {}).get(k))
    cpus = get("cpus_per_task") or get("ray.remote.num_cpus")
    if cpus:
        return max(1, int(cpus))
    n_jobs = get("n_jobs")
    if n_jobs is not None:
        n_jobs = int(n_jobs)
        parallel = cpu_count + 1 + n_jobs if n_jobs < 0 else n_jobs
        return max(1, cpu_count // max(1, parallel))
    if os.environ.get("SLURM_CPUS_PER_TASK"):
        return max(1, int(os.environ["SLURM_CPUS_PER_TASK"]))
    return max(1, cpu_count)


def show_progress(requested: bool | None = None) -> bool:
    """Whether to draw a progress bar: ``requested`` if given, else only on a terminal outside CI."""
    if requested is not None:
        return bool(requested)
    ci = os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")
    return not ci and sys.stderr.isatty()


def study_config(cfg: DictConfig) -> tuple[Any, Any]:
    """The study module and its frozen ``Config`` built from ``cfg.experiment``."""
    data = OmegaConf.to_container(cfg.experiment, resolve=True)
    name = data.pop("name")
    study = load_study(name)
    return study, build_config(study.Config, data)


def output_dir() -> Path:
    """The running Hydra job's output directory (the working directory outside Hydra)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:
        return Path.cwd()


def compile_cache(environ: dict | None = None) -> Path:
    """Point torch's inductor and FX-graph caches at one per-user directory shared by every
    job and multirun worker (``$TORCHINDUCTOR_CACHE_DIR`` when set, else
    ``$XDG_CACHE_HOME/torchvertex/inductor``, default ``~/.cache/torchvertex/inductor``), so
    that a job compiles in seconds once another has compiled the same kernels; returns it."""
    env = os.environ if environ is None else environ
    base = Path(env.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    path = Path(env.setdefault("TORCHINDUCTOR_CACHE_DIR", str(base / "torchvertex" / "inductor")))
    env.setdefault("TORCHINDUCTOR_FX_GRAPH_CACHE", "1")
    env.setdefault("TORCHINDUCTOR_AUTOGRAD_CACHE", "1")
    return path


class JobTerminated(KeyboardInterrupt):
    """SIGTERM, raised in the job's main thread like SIGINT's ``KeyboardInterrupt``."""


class JobInterrupted(KeyboardInterrupt):
    """SIGINT, raised in the job's main thread in place of Python's own ``KeyboardInterrupt``.

    Not the plain class: when a ``KeyboardInterrupt`` of exactly that type ends an ``exec``
    of source text (as dataclasses, Hydra and torch's code generation run), CPython marks
    it unhandled, and a ``python -m`` process then kills itself with SIGINT at exit even
    after the job's ``SystemExit(130)`` (exit status −2 instead of 130)."""


def _terminate(signum: int, frame: object) -> None:
    raise JobTerminated


def _interrupt(signum: int, frame: object) -> None:
    raise JobInterrupted


def kept(out: Path) -> str:
    """What a stopped job left in ``out``: its finished runs (rows of every
    ``results.parquet`` under it, shards included) and whether a checkpoint holds the
    running ones."""
    import pyarrow.parquet as pq

    rows = 0
    for path in out.rglob("results.parquet"):
        try:
            rows += pq.read_metadata(path).num_rows
        except (OSError, ValueError):
            pass
    ckpt = any(out.rglob("checkpoint.json"))
    return f"{rows} finished run(s) in results.parquet" + (", a checkpoint of the running ones" if ckpt else "")


#: errno values and messages of a failed write: file-size limit, disk or quota full,
#: read-only file system, no permission, I/O error.
_WRITE_ERRNOS = (errno.EFBIG, errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EIO)
_WRITE_TEXTS = tuple(os.strerror(e) for e in _WRITE_ERRNOS)


def write_failure(exc: OSError) -> bool:
    """Whether ``exc`` is a failed write (by its errno, or its text where a library such as
    pyarrow or h5py drops the errno)."""
    return exc.errno in _WRITE_ERRNOS or any(text in str(exc) for text in _WRITE_TEXTS)


@contextlib.contextmanager
def job_guard(out: Path, resumable: bool) -> Iterator[None]:
    """End the job with one line and a non-zero exit on SIGINT, SIGTERM or a failed write
    (module docstring); ``resumable``: the study resumes in its run directory."""
    main = threading.current_thread() is threading.main_thread()
    saved = {}
    if main:
        saved = {sig: signal.signal(sig, handler) for sig, handler in
                 ((signal.SIGINT, _interrupt), (signal.SIGTERM, _terminate),
                  (signal.SIGXFSZ, signal.SIG_IGN))}
    try:
        yield
    except KeyboardInterrupt as exc:
        name, code = ("SIGTERM", 143) if isinstance(exc, JobTerminated) else ("SIGINT", 130)
        how = (f"run the same command with hydra.run.dir={out} to resume" if resumable
               else "run the command again to start it anew")
        print(f"torchvertex: stopped by {name}; kept in {out}: {kept(out)}; {how}", file=sys.stderr, flush=True)
        raise SystemExit(code) from None
    except OSError as exc:
        if not write_failure(exc):
            raise
        print(f"torchvertex: error: a write failed ({exc}); the files written before it in {out} are complete",
              file=sys.stderr, flush=True)
        raise SystemExit(1) from None
    finally:
        for sig, handler in saved.items():
            signal.signal(sig, handler)


#: The prefix of ``hydra.output_subdir`` in ``conf/config.yaml``: Hydra writes a job's
#: record there (one directory per job start), and :func:`settle_record` makes it ``.hydra``.
HYDRA_STAGING = ".hydra-new"
#: Where a run directory keeps Hydra's record of the job that owns it.
HYDRA_RECORD = ".hydra"


def staged_record(out: Path | str) -> Path | None:
    """The staging directory into which Hydra wrote this job's record in ``out`` (None:
    outside Hydra, or ``hydra.output_subdir`` is not a staging directory)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        subdir = HydraConfig.get().output_subdir
    except (ValueError, ImportError):
        return None
    if subdir is None or not str(subdir).startswith(HYDRA_STAGING):
        return None
    return Path(out) / str(subdir)


def settle_record(staged: Path | None, out: Path | str, owned: bool, refused: bool = False) -> None:
    """Put Hydra's record ``staged`` of this job in its place. It becomes ``out/.hydra``
    (replacing the old one) when the job owns ``out``, or when the job failed before it
    (a config refused) in a new directory (no ``.hydra`` and no job file there); it is
    removed, and the directory's ``.hydra`` stays as it was, when the job was ``refused``
    the directory (another job's files, another live job) or failed in an old one."""
    if staged is None or not staged.is_dir():
        return
    out = Path(out)
    record = out / HYDRA_RECORD
    if refused or not (owned or (not record.exists() and not job_files(out))):
        shutil.rmtree(staged, ignore_errors=True)
        return
    old = out / f"{HYDRA_RECORD}.{os.getpid()}.old"
    if record.exists():
        os.replace(record, old)
    os.replace(staged, record)
    shutil.rmtree(old, ignore_errors=True)


@contextlib.contextmanager
def claimed(out: Path, config: Any, staged: Path | None = None) -> Iterator[None]:
    """Take ``out`` for the job of the study ``config`` (as the study's files name it: a
    study module's ``job_config(config)`` where it has one) while the block runs: hold its lock
    (:func:`~torchvertex.runner.locked`), refuse another job's files there unless
    ``config.overwrite`` (:func:`~torchvertex.runner.check_run_dir`, nothing is touched),
    then settle Hydra's record ``staged`` (:func:`settle_record`: it is kept once the job
    owns the directory, dropped when the job is refused).

    Raises:
        ForeignJobError: ``out`` holds another job's files.
        RunDirectoryBusyError: another live job holds ``out``.
    """
    owned = refused = False
    try:
        with locked(out):
            check_run_dir(out, study_identity(config), overwrite=bool(getattr(config, "overwrite", False)))
            owned = True
            settle_record(staged, out, owned=True)
            yield
    except (ForeignJobError, RunDirectoryBusyError):
        refused = not owned
        raise
    finally:
        if not owned:
            settle_record(staged, out, owned=False, refused=refused)


def run_job(cfg: DictConfig, out_dir: Path | str | None = None) -> Any:
    """Run the study that ``cfg`` (the composed app config) names; returns what the study returns.

    Raises:
        ForeignJobError: the run directory holds another job's files (:func:`claimed`).
        RunDirectoryBusyError: another live job holds the run directory.
        SystemExit: 130 / 143 on SIGINT / SIGTERM, 1 on a failed write, after one line on
            stderr (:func:`job_guard`).
    """
    cache = compile_cache()
    threads = job_threads(int(cfg.threads))
    torch.set_num_threads(threads)
    out = Path(out_dir) if out_dir is not None else output_dir()
    staged = staged_record(out)
    try:
        study, config = study_config(cfg)
    except BaseException:
        settle_record(staged, out, owned=False)
        raise
    out.mkdir(parents=True, exist_ok=True)
    log.info("experiment %s, %d torch thread(s), output %s, compile cache %s", cfg.experiment.name, threads, out,
             cache)
    module = importlib.import_module(study.module)
    named = getattr(module, "job_config", None)  # the config whose hash the study's files carry
    with claimed(out, named(config) if named is not None else config, staged), \
            job_guard(out, bool(getattr(config, "resume", False))):
        result = study.run(config, out_dir=out, progress=show_progress(cfg.progress))
    summarize = getattr(module, "summarize", None)
    if summarize is not None:
        print(f"{summarize(result)}\nfiles: {out}")
    return result


__all__ = ["HYDRA_RECORD", "HYDRA_STAGING", "JobInterrupted", "JobTerminated", "claimed", "compile_cache", "job_guard",
           "job_threads", "kept", "output_dir", "run_job", "settle_record", "show_progress", "staged_record",
           "study_config", "write_failure"]
