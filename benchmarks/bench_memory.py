"""Bytes per tissue of the budding state and of its step's peak, and the batch that fits a GPU (issue 30).

The budding batch of the phase diagram's sheet (docs/physics.md §8) (``tissue=budding``: 20 x 23 hexagons, 460 cells,
patch radius 3.1, ``max_sides = 16``; :func:`torchvertex.studies.budding._default_sheet`) at
f = 0.5, T = 5.5, built as the runner builds it (:func:`~torchvertex.studies.budding.ensemble_of`,
:meth:`~torchvertex.dynamics.RunState.start`), eager, the T1 pass on its GPU path
(``skip_idle=False``: its kernel at every step). Two batch sizes ``B1 < B2``; every figure
is a line ``bytes(B) = fixed + B * per_tissue`` through the two, so that what the batch
shares (the CUDA context is not counted; on CPU, torch's own buffers) is apart from what
each tissue adds.

* **state**: the storages of the :class:`~torchvertex.Tissue`'s tensors, of the stacked
  :class:`~torchvertex.Pattern`'s tensors and of the run state's controller
  (``stiffness, t_mark, stop_step``), each storage once.
* **step peak**: the most bytes of live tensors at any moment of one step (``--steps``) of
  :func:`~torchvertex.dynamics.integrate` after ``--warm`` steps, everything the process
  allocated since before the build included (state, the evaluation the run state keeps,
  the energy's topology tables, autograd's saved tensors, the pass's event buffer). On
  CUDA ``torch.cuda.max_memory_allocated`` (the caching allocator's own count); on CPU the
  allocator's running total that ``torch.profiler.profile(profile_memory=True)`` reports
  with every allocation and free. Measured over several steps, the CPU peak grows with
  their number (16 tissues, float32: 20.9 MB over one step, 34.1 MB over six), which a
  single step leaves out: memory held from one step to the next that this count cannot
  name (unreleased reference cycles, caches); one step's peak is linear in the batch
  (1.31 and 1.28 MB per tissue at 16 and 64).
* **fits in 80 GB**: ``(80e9 * (1 - margin) - fixed) / per_tissue`` of the step peak
  (``--margin``, default 10 %: the caching allocator's fragmentation and rounding of
  blocks, not in the live count).

    python benchmarks/bench_memory.py                      # CPU, float64 and float32, ~40 s
    python benchmarks/bench_memory.py --device cuda
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import tempfile
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

import torch
from torch.profiler import ProfilerActivity, profile, record_function

from torchvertex.dynamics import RunState, integrate
from torchvertex.studies import budding

GPU_BYTES = 80e9


def job(batch: int, dtype: str, device: str) -> budding.Config:
    """The budding job of ``batch`` tissues on the phase diagram's sheet (docs/physics.md §8) (3D only)."""
    return budding.Config(T=(5.5,), n_seeds=batch, f=0.5, compare_2d=False, device=device, dtype=dtype,
                          save_geometry=False)


def storage_bytes(tensors: Iterable[torch.Tensor]) -> int:
    """Bytes of the storages behind ``tensors``, each storage once (views and expanded
    tensors count their storage, not their shape)."""
    seen: dict[tuple, int] = {}
    for t in tensors:
        st = t.untyped_storage()
        seen[(t.device, st.data_ptr())] = st.nbytes()
    return sum(seen.values())


def _tensors(obj: Any) -> list[torch.Tensor]:
    """The tensor fields of a dataclass ``obj``."""
    return [v for f in dataclasses.fields(obj) if isinstance(v := getattr(obj, f.name), torch.Tensor)]


def state_bytes(state: RunState, pattern: Any) -> dict[str, int]:
    """Bytes of the tissue, the pattern and the controller of ``state``."""
    return {"tissue": storage_bytes(_tensors(state.tissue)), "pattern": storage_bytes(_tensors(pattern)),
            "controller": storage_bytes(state.controller.values())}


class _PeakCPU:
    """The CPU allocator's live bytes, from the memory events of ``torch.profiler``."""

    def __enter__(self) -> _PeakCPU:
        self.prof = profile(activities=[ProfilerActivity.CPU], profile_memory=True)
        self.prof.__enter__()
        return self

    def window(self) -> record_function:
        """The stretch whose peak (:attr:`peak`, after the block) is taken."""
        return record_function("bench_memory.window")

    def __exit__(self, *exc: object) -> None:
        self.prof.__exit__(*exc)
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / "trace.json"
            self.prof.export_chrome_trace(str(path))
            events = json.loads(path.read_text())["traceEvents"]
        span = next(e for e in events if e.get("name") == "bench_memory.window" and "dur" in e)
        lo, hi = span["ts"], span["ts"] + span["dur"]
        mem = sorted((e["ts"], e["args"]["Total Allocated"]) for e in events if e.get("name") == "[memory]")
        self.peak = max(total for ts, total in mem if lo <= ts <= hi)


class _PeakCUDA:
    """``torch.cuda``'s count of allocated bytes since the block began."""

    def __enter__(self) -> _PeakCUDA:
        torch.cuda.synchronize()
        self.base = torch.cuda.memory_allocated()
        return self

    @contextlib.contextmanager
    def window(self) -> Iterator[None]:
        """The stretch whose peak (:attr:`peak`, after the block) is taken."""
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        yield
        torch.cuda.synchronize()

    def __exit__(self, *exc: object) -> None:
        self.peak = torch.cuda.max_memory_allocated() - self.base


def measure(batch: int, dtype: str, device: str, warm: int, steps: int) -> dict[str, int]:
    """State bytes (by part) and the step peak of a budding batch of ``batch`` tissues."""
    config = job(batch, dtype, device)
    cfg = config.dynamics
    with (_PeakCUDA() if device.startswith("cuda") else _PeakCPU()) as meter:
        ens = budding.ensemble_of(config)
        ens.topology.skip_idle = False
        state = RunState.start(ens.tissue, cfg)
        state = integrate(state, ens.source, cfg, ens.ext, ens.topology, until=warm)
        with meter.window():
            state = integrate(state, ens.source, cfg, ens.ext, ens.topology, until=warm + steps)
        parts = state_bytes(state, ens.source)
    return {**parts, "state": sum(parts.values()), "peak": int(meter.peak), "cells": state.tissue.n_cells}


def line(b1: int, v1: float, b2: int, v2: float) -> tuple[float, float]:
    """``(fixed, per_tissue)`` of the line through ``(b1, v1)`` and ``(b2, v2)``."""
    per = (v2 - v1) / (b2 - b1)
    return v1 - per * b1, per


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batches", type=int, nargs=2, default=(8, 32), metavar=("B1", "B2"))
    ap.add_argument("--dtypes", nargs="+", default=("float64", "float32"))
    ap.add_argument("--warm", type=int, default=5, help="steps before the measured ones")
    ap.add_argument("--steps", type=int, default=1, help="steps whose peak is taken")
    ap.add_argument("--margin", type=float, default=0.1, help="fraction of the 80 GB left free")
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    b1, b2 = args.batches
    name = torch.cuda.get_device_name(0) if args.device.startswith("cuda") else "cpu"
    t0 = time.perf_counter()
    print(f"budding state and step peak, phase-diagram sheet, device {name}, batches {b1} and {b2}, eager, "
          f"peak of {'one step' if args.steps == 1 else f'{args.steps} steps'} after {args.warm}")
    head = (f"{'dtype':8} {'cells':>5} {'tissue':>9} {'pattern':>9} {'control':>8} {'state':>9} {'peak':>10} "
            f"{'fixed':>9} {'fits 80 GB':>11}")
    print(head)
    print("-" * len(head))
    for dtype in args.dtypes:
        m1, m2 = (measure(b, dtype, args.device, args.warm, args.steps) for b in (b1, b2))
        per = {k: line(b1, m1[k], b2, m2[k])[1] for k in ("tissue", "pattern", "controller", "state", "peak")}
        fixed = line(b1, m1["peak"], b2, m2["peak"])[0]
        fits = int((GPU_BYTES * (1 - args.margin) - max(fixed, 0.0)) // per["peak"])
        print(f"{dtype:8} {m1['cells']:>5} {per['tissue'] / 1e3:>7.1f}kB {per['pattern'] / 1e3:>7.1f}kB "
              f"{per['controller']:>7.0f}B {per['state'] / 1e3:>7.1f}kB {per['peak'] / 1e6:>8.2f}MB "
              f"{fixed / 1e6:>7.1f}MB {fits:>11,}")
    print(f"per tissue (the slope between the two batches) except 'fixed' (the step peak's intercept); "
          f"'fits 80 GB' leaves {args.margin:.0%} free; {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
