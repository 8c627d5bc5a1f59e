"""Where the compiled energy kernel makes its ``[B, V, 3]`` forces: in the graph or after it.

The kernel's last step sums each vertex's loop-slot gradients into ``[B, 3, V]``. Copied to
``[B, V, 3]`` inside the compiled graph, inductor fuses the copy into the sums and
vectorises them along the 3 coordinates (3 lanes of 4 in float64, of 8 in float32);
copied after the graph, the sums vectorise along the vertices and the copy is one more
pass. Both compiled functions run here in one process, taking turns in timed blocks (best
of each), on the energy benchmark's 304-cell sheet; the forces are the same bits.
``energy._energy_grad`` keeps the copy in the graph for float64 and leaves it out for
float32, from this benchmark's figures (README, "Speed and memory").

    python benchmarks/bench_layouts.py --batch 48 --threads 2
"""

from __future__ import annotations

import argparse
import importlib
import time

import torch

import torchvertex as tv

energy_module = importlib.import_module("torchvertex.energy")


def _in_graph(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    e, f, m = energy_module._energy_grad(x, *args)
    return e, f.contiguous(), m


def _after_graph(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return energy_module._energy_grad(x, *args)


def compare(dtype: torch.dtype, batch: int, blocks: int, block_time: float) -> dict[str, float]:
    """Best ms per call of each placement of the copy, and whether the forces are the same bits."""
    t = tv.hex_sheet(16, 19, batch_size=batch, z_noise=0.02, seed=list(range(batch)), dtype=dtype)
    p = tv.Params(c=0.03)
    args = energy_module._kernel_args(t, p.resolve(t), with_incidence=True)
    opts = energy_module.COMPILE_OPTIONS
    graph_copy = torch.compile(_in_graph, dynamic=None, options=opts)
    graph = torch.compile(_after_graph, dynamic=None, options=opts)
    fns = {"copy in the graph": graph_copy,
           "copy after the graph": lambda x, *a: tuple(v.contiguous() for v in graph(x, *a))}
    x = t.x.detach()
    torch._dynamo.maybe_mark_dynamic(x, 0)
    out = {k: f(x, *args) for k, f in fns.items()}
    same = all(torch.equal(a, b) for a, b in zip(*out.values()))
    best = dict.fromkeys(fns, float("inf"))
    for _ in range(blocks):
        for name, f in fns.items():
            t0, n = time.perf_counter(), 0
            while time.perf_counter() - t0 < block_time:
                f(x, *args)
                n += 1
            best[name] = min(best[name], (time.perf_counter() - t0) / n * 1e3)
    return {**best, "same bits": same}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=48, help="tissues per call (a compiled chunk: 35-51)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--blocks", type=int, default=8, help="timed blocks per function (best of)")
    ap.add_argument("--block-time", type=float, default=0.4, help="seconds per block")
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {args.threads} threads, batch {args.batch}, 304-cell sheet, bending on\n")
    print("| dtype | copy in the graph, ms | copy after the graph, ms | in / after | same bits |")
    print("|---|---|---|---|---|")
    for name in args.dtypes:
        r = compare(getattr(torch, name), args.batch, args.blocks, args.block_time)
        a, b = r["copy in the graph"], r["copy after the graph"]
        print(f"| {name} | {a:.3f} | {b:.3f} | {a / b:.2f}x | {r['same bits']} |", flush=True)


if __name__ == "__main__":
    main()
