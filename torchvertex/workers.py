"""A job's cores as worker processes: one shard of the job's runs per process.

On a CPU the compiled budding step is made of many small kernels, and a second torch
thread in one process gains less than a second process does (``bench_sweep.py``; the
figures are in ``docs/performance.md``). :func:`run_shards` therefore runs a study's job
as ``n`` processes of ``threads`` torch threads each, process ``k`` running the runs
``i`` with ``i % (shards · n) == shard + shards · k`` (so the job's own ``shard`` of
``shards`` is split further) into ``out_dir/shard-<k>/``: each is a full job of its own,
with its queue, checkpoints, lock and tables, so a re-run of the same command resumes
every shard, and ``python -m torchvertex.sweep out_dir`` reads the shards as one sweep.

A worker dies with its parent (``PR_SET_PDEATHSIG``), so a killed job leaves no
orphaned process writing into its directory. The job's own directory is claimed for the
job first (:func:`torchvertex.runner.claim_run_dir`: another job's files there are refused,
or cleared with the config's ``overwrite``; ``workers.json`` names the job there, so a killed
job's shards are resumed), and its merged ``job_summary.json`` carries the
job's config hash and its ``shards``, so that a sweep reads the shards as the jobs.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import logging
import multiprocessing as mp
import os
import signal
import sys
import time
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

#: Name of worker ``k``'s directory inside the job's.
SHARD_DIR = "shard-{k}"
#: The job's identity in its own directory while its workers run (``config_hash``, ``shards``).
WORKERS_FILE = "workers.json"


def _die_with_parent() -> None:
    """Ask Linux to SIGKILL this process when its parent dies (no-op elsewhere)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _worker(module: str, function: str, config: Any, out: str, threads: int) -> None:
    """Entry of one worker process: ``module.function(config, out_dir=out)``."""
    _die_with_parent()
    import torch

    torch.set_num_threads(threads)
    logging.basicConfig(level=logging.INFO, format=f"[%(asctime)s][{Path(out).name}][%(levelname)s] - %(message)s")
    getattr(importlib.import_module(module), function)(config, out_dir=out)


def shard_config(config: Any, k: int, n: int) -> Any:
    """The config of worker ``k`` of ``n``: its part of the job's own shard, one worker."""
    return dataclasses.replace(config, shard=config.shard + config.shards * k, shards=config.shards * n, workers=1)


def run_shards(module: str, function: str, config: Any, out_dir: Path | str, n: int, threads: int) -> dict[str, Any]:
    """Run ``module.function`` on the ``n`` shard configs (:func:`shard_config`) in ``n``
    worker processes of ``threads`` torch threads, into ``out_dir/shard-<k>``; wait for all.

    Returns the merged figures of their ``job_summary.json`` files: ``tissues`` and
    ``tissue_steps`` summed, ``steps`` the largest, ``wall_time`` this call's,
    ``tissue_steps_per_second`` over it, ``workers``, ``threads_per_worker``, ``shards``
    (the directories) and the first worker's compile choice.

    Raises:
        ForeignJobError: ``out_dir`` holds another job's files (:func:`~torchvertex.runner.claim_run_dir`).
        RuntimeError: a worker failed (its exit code; its own log says why).
    """
    from .results import JobIdentity, config_hash
    from .runner import claim_run_dir

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg_hash = config_hash(config)
    identity = JobIdentity(cfg_hash, cfg_hash, "", 0)
    claim_run_dir(out, identity, resume=getattr(config, "resume", True), overwrite=getattr(config, "overwrite", False))
    (out / "job_summary.json").unlink(missing_ok=True)  # running now: not finished
    from .results import write_text

    write_text(json.dumps({"config_hash": cfg_hash, "scope": "study", "shards": n}), out / WORKERS_FILE)
    ctx = mp.get_context("spawn")
    start = time.perf_counter()
    dirs = [out / SHARD_DIR.format(k=k) for k in range(n)]
    procs = [ctx.Process(target=_worker, args=(module, function, shard_config(config, k, n), str(d), threads),
                         name=d.name) for k, d in enumerate(dirs)]
    for p in procs:
        p.start()
    try:
        for p in procs:
            p.join()
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()
    failed = [f"{p.name} (exit {p.exitcode})" for p in procs if p.exitcode != 0]
    if failed:
        raise RuntimeError(f"{out}: worker(s) failed: {', '.join(failed)}; run the same command again to resume")
    wall = time.perf_counter() - start
    parts = [json.loads((d / "job_summary.json").read_text()) for d in dirs]
    steps = sum(p["tissue_steps"] for p in parts)
    return {"tissues": sum(p["tissues"] for p in parts), "steps": max(p["steps"] for p in parts),
            "tissue_steps": steps, "wall_time": wall, "tissue_steps_per_second": steps / max(wall, 1e-12),
            "workers": n, "threads_per_worker": threads, "shards": [d.name for d in dirs],
            "resumed_runs": sum(p.get("resumed_runs", 0) for p in parts),
            "compile": parts[0].get("compile"), "compile_reason": parts[0].get("compile_reason"),
            "pid": os.getpid(), "config_hash": cfg_hash, "scope": "study", "job_hash": cfg_hash,
            "runs": sum(p["tissues"] for p in parts)}


__all__ = ["SHARD_DIR", "WORKERS_FILE", "run_shards", "shard_config"]
