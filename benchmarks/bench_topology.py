"""Share of the step time spent in topology handling, batch of 256 tissues with T1s happening.

Eight 16 x 19 sheets (304 cells), each with a different random third of its cells *hot*
(tension 4 on edges between two hot cells, 1 elsewhere), run together until their hot
edges shrink to the T1 threshold; each is copied 32 times (different seeds, jittered
positions) into a batch of 256 and :func:`torchvertex.simulate` runs a few steps with a
timed :class:`T1Pass`, once skipping idle steps (the CPU default) and once running the
fixed-shape kernel every step (what a GPU does). Prints the step time, the time in the
pass, their ratio (target <= 20 %) and the T1s per step.

Run: ``python benchmarks/bench_topology.py [--batch 256] [--steps 20]``.
"""

from __future__ import annotations

import argparse
import time

import torch

import torchvertex as tv
from torchvertex.topology import T1Pass


class TimedPass:
    """Wraps a topology pass and accumulates its wall time."""

    def __init__(self, inner: T1Pass) -> None:
        self.inner, self.seconds, self.calls = inner, 0.0, 0

    def __call__(self, tissue: tv.Tissue, params: tv.Params) -> tv.Tissue:
        start = time.perf_counter()
        out = self.inner(tissue, params)
        self.seconds += time.perf_counter() - start
        self.calls += 1
        return out


def hot_sheets(n: int, fraction: float, hot: float, t_warm: float, seed: int = 0) -> tuple[tv.Tissue, tv.Pattern]:
    """``n`` 304-cell sheets, each with a random ``fraction`` of *hot* cells; an edge between
    two hot cells has tension ``hot``. Run together until their hot edges start to flip."""
    sheet = tv.hex_sheet(16, 19, batch_size=n, type_names=("cell", "hot"), seed=list(range(n)))
    gen = torch.Generator().manual_seed(seed)
    types = (torch.rand(n, sheet.n_cells, generator=gen) < fraction).long()
    sheet = sheet.replace(cell_type=types)
    pattern = tv.uniform_pattern(("cell", "hot"), tension={("hot", "hot"): hot})
    cfg = tv.DynamicsConfig(integrator="euler", dt_max=0.005, max_step=0.01, t_max=t_warm)
    res = tv.simulate(sheet, pattern.expand(n), cfg, topology=T1Pass("intercalate"))
    return res.tissue.replace(status=torch.zeros_like(res.tissue.status)), pattern


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--hot", type=float, default=4.0, help="tension between two hot cells")
    parser.add_argument("--fraction", type=float, default=0.33, help="fraction of hot cells")
    parser.add_argument("--warm", type=float, default=0.3, help="time of the warm-up run of the 8 sheets")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    eight, pattern = hot_sheets(8, args.fraction, args.hot, args.warm)
    reps = -(-args.batch // 8)
    index = torch.arange(8).repeat(reps)[: args.batch]
    batch = eight.select(index).replace(seed=torch.arange(args.batch))
    pattern = pattern.expand(args.batch)
    jitter = 1e-4 * (torch.rand(batch.x.shape, generator=torch.Generator().manual_seed(0), dtype=batch.dtype) - 0.5)
    batch = batch.replace(x=batch.x + jitter * batch.free)
    cfg = tv.DynamicsConfig(integrator="euler", dt_max=0.01, max_step=0.01, t_max=1e9, max_steps=args.steps,
                            check_every=args.steps)
    print(f"batch {args.batch} tissues x {eight.n_cells} cells, {args.steps} steps, after a warm-up to t = "
          f"{args.warm} with {int(eight.n_t1.sum())} T1s in the 8 sheets")
    for skip in (None, False):
        tp = TimedPass(T1Pass("intercalate", skip_idle=skip))
        n0 = int(batch.n_t1.sum())
        start = time.perf_counter()
        res = tv.simulate(batch, pattern, cfg, topology=tp)
        total = time.perf_counter() - start
        n_t1 = int(res.tissue.n_t1.sum()) - n0
        label = "skip idle on CPU (default)" if skip is None else "fixed-shape kernel every step"
        print(f"{label}: step {1e3 * total / res.steps:.1f} ms, topology {1e3 * tp.seconds / tp.calls:.1f} ms "
              f"per step -> {100 * tp.seconds / total:.1f} % of the step time; "
              f"{n_t1 / res.steps:.1f} T1s per step over the batch ({len(tp.inner.events())} logged)")


if __name__ == "__main__":
    main()
