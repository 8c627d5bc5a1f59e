"""The compiled energy kernel with a graph per loop width against one graph with dynamic
widths, and the rebuild of its tables after a topology change (issue 12, fourth round).

On the 304-cell sheet at ``--batch`` tissues it times, interleaved and by CPU time (best of
``--blocks``), the compiled kernel over its automatic chunks with a graph per width
(static, the default at a fixed topology) and, where this code has them, with dynamic
widths (the default of runs with a topology pass); then the rebuild of the compiled
kernel's arguments (tables and incidence) on the budding sheet (20 x 23 hexagons, 8
tissues, a few T1s). Run it under ``PYTHONPATH=<checkout>`` for another commit's static
timing and rebuild (before/after on one machine):

    python benchmarks/bench_widths.py
    PYTHONPATH=/tmp/base python benchmarks/bench_widths.py      # e.g. 9d9919a: static only
"""

from __future__ import annotations

import argparse
import importlib
import time

import torch
from bench_energy import sheet

import torchvertex as tv

energy_module = importlib.import_module("torchvertex.energy")


def best_cpu(fn, blocks: int) -> float:
    """Best CPU time of ``fn()`` over ``blocks`` calls, in ms."""
    best = float("inf")
    for _ in range(blocks):
        t0 = time.process_time()
        fn()
        best = min(best, time.process_time() - t0)
    return 1e3 * best


def kernels(dtype: torch.dtype, batch: int) -> dict:
    """``{name: callable}`` one compiled evaluation of the batch per call, per variant."""
    t, p = sheet(batch, dtype, "cpu")
    p = p.resolve(t)
    out = {}
    variants = [("static", {}, energy_module._compiled_energy_and_forces)]
    if hasattr(energy_module, "_compiled_any_width"):
        variants.append(("dynamic", {"dynamic_widths": True}, energy_module._compiled_any_width))
    for name, kw, fn in variants:
        args = energy_module._kernel_args(t, p, True, **kw)
        chunk = energy_module.auto_chunk_size(batch, t.n_cells, args[2].shape[1], dtype, t.device, True)
        chunks = energy_module._chunks(args, batch, chunk, **({"widths": True} if kw else {}))

        def run(fn=fn, chunks=chunks):
            for sl, a in chunks:
                fn(t.x[sl], *a)

        run()
        out[name] = run
    return out


def rebuild_ms(blocks: int) -> float:
    """CPU ms of building the compiled kernel's arguments on the budding sheet, caches cleared."""
    from torchvertex import topology as topo

    t = tv.hex_sheet(20, 23, batch_size=8, seed=list(range(8)), z_noise=0.1)
    for k in (40, 80, 120):
        edges = torch.stack([torch.nonzero(topo.eligible_edges(t)[b]).flatten()[k] for b in range(8)])
        t, _ = topo.transition(t, edges)
    p = tv.Params(c=0.05)

    def build():
        energy_module._TOPOLOGY_CACHE.clear()
        energy_module._ARGS_CACHE.clear()
        energy_module._kernel_args(t, p, True)

    build()
    return best_cpu(build, blocks)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--blocks", type=int, default=8)
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} thread(s), batch {args.batch}, CPU ms, best of {args.blocks}")
    print("| dtype | graph per width (static) | dynamic widths | dynamic / static |\n|---|---|---|---|")
    for name in args.dtypes:
        runs = kernels(getattr(torch, name), args.batch)
        best = {k: float("inf") for k in runs}
        for _ in range(args.blocks):  # interleaved: both variants see the same load
            for k, fn in runs.items():
                best[k] = min(best[k], best_cpu(fn, 1))
        dyn, static = best.get("dynamic"), best["static"]
        cols = ("-", "-") if dyn is None else (f"{dyn:.1f}", f"{dyn / static:.2f}")
        print(f"| {name} | {static:.1f} | {cols[0]} | {cols[1]} |")
    print(f"rebuild of the compiled arguments, budding sheet (8 x 1,006 vertices): {rebuild_ms(args.blocks):.2f} ms")


if __name__ == "__main__":
    main()
