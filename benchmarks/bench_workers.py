"""Threads or processes: the compiled budding step's steady rate on this machine's cores.

The phase diagram's 460-cell sheet (f = 0.5, c in {0, 0.1}, T in {4.5, 6.5}), ``--batch``
tissues per process, compiled. After a warm-up of 100 steps (compilation, or loading the
cached code) the next ``--steps`` steps are timed, in each arrangement in turn:

* one process with ``--cores`` torch threads;
* ``--cores`` processes of one thread each, side by side (the rates are summed).

    python benchmarks/bench_workers.py              # 2 cores, batch 64, 300 steps

Prints the tissue-steps/s of each arrangement and their ratio: what ``experiment.workers``
(default: one process per thread for a compiled CPU job) gains over threads.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import time


def measure(batch: int, threads: int, steps: int) -> float:
    """Tissue-steps/s of ``steps`` compiled budding steps of ``batch`` tissues after a warm-up."""
    import torch

    torch.set_num_threads(threads)
    from torchvertex.app import compile_cache
    from torchvertex.dynamics import RunState, integrate
    from torchvertex.studies import budding

    compile_cache()
    cfg = budding.Config(points=[{"f": 0.5, "c": [0.0, 0.1], "T": [4.5, 6.5]}], n_seeds=max(1, batch // 4),
                         compare_2d=False)
    cfg = dataclasses.replace(cfg, dynamics=dataclasses.replace(cfg.dynamics, compile=True, check_every=50))
    ens = budding.ensemble_of(cfg)
    state = integrate(RunState.start(ens.tissue, cfg.dynamics), ens.source, cfg.dynamics, None, ens.topology, 100)
    t0 = time.perf_counter()
    integrate(state, ens.source, cfg.dynamics, None, ens.topology, 100 + steps)
    return ens.tissue.batch_size * steps / (time.perf_counter() - t0)


def _child(batch: int, threads: int, steps: int) -> subprocess.Popen:
    code = f"from benchmarks.bench_workers import measure; print(measure({batch}, {threads}, {steps}))"
    return subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                            cwd=str(__import__("pathlib").Path(__file__).resolve().parent.parent))


def main() -> None:
    """Both arrangements, one after the other, and their ratio."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--cores", type=int, default=2)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--steps", type=int, default=300)
    args = parser.parse_args()
    threads = float(_child(args.batch, args.cores, args.steps).communicate()[0])
    procs = [_child(args.batch, 1, args.steps) for _ in range(args.cores)]
    rates = [float(p.communicate()[0]) for p in procs]
    print(f"one process, {args.cores} threads: {threads:.0f} tissue-steps/s")
    print(f"{args.cores} processes, 1 thread each: {sum(rates):.0f} tissue-steps/s "
          f"({', '.join(f'{r:.0f}' for r in rates)})")
    print(f"processes / threads: {sum(rates) / threads:.2f}x")


if __name__ == "__main__":
    main()
