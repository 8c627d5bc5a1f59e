"""The budding step's small eager reductions: ``torch.any`` against ``kernels.any_true``
(a max over the bytes), and the force mask as a bool against a float factor (issue 12).

On the budding job's shapes (32 tissues of 1,006 vertices, 1,465 edges, 460 cells, loops 10
slots wide), both variants of each operation take turns in one process, ``--blocks``
blocks of ``--reps`` calls each, and the table gives the best block of each (µs per call),
their ratio and whether the results are equal.

    python benchmarks/bench_reductions.py
    python benchmarks/bench_reductions.py --threads 1 --blocks 20
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import torch

from torchvertex.kernels import any_true


def best_us(fns: dict[str, Callable[[], object]], blocks: int, reps: int) -> dict[str, float]:
    """The best block of ``reps`` calls of each function, in µs per call, the functions taking turns."""
    best = dict.fromkeys(fns, float("inf"))
    for fn in fns.values():
        fn()
    for _ in range(blocks):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(reps):
                fn()
            best[name] = min(best[name], (time.perf_counter() - t0) / reps * 1e6)
    return best


def cases(B: int = 32, V: int = 1006, E: int = 1465, C: int = 460, K: int = 10) -> list[tuple]:
    """(operation, torch's way, the new way) on the budding job's shapes."""
    g = torch.Generator().manual_seed(0)
    short = torch.rand(B, E, generator=g) < 0.002  # a few short edges
    sides = torch.randint(4, K, (B, 1, C), generator=g)
    mask = torch.arange(K).view(1, K, 1) < sides  # [B, K, C] slot-major loop mask
    rows = torch.randint(0, 1000, (B, K * C), dtype=torch.int32, generator=g)
    other = rows.clone()
    other[3, 7] += 1
    a, b = rows.view(torch.int64), other.view(torch.int64)
    free = torch.rand(B, V, 3, generator=g) < 0.9
    factor = free.to(torch.float64)
    f = torch.randn(B, V, 3, dtype=torch.float64, generator=g)
    return [
        ("short edges anywhere, `short.any()` [32, 1465]", lambda: short.any(), lambda: any_true(short)),
        ("tissues with a short edge, `short.any(1)`", lambda: short.any(1), lambda: any_true(short, 1)),
        ("each tissue's widest cell, `mask.any(2)` [32, 10, 460]", lambda: mask.any(2), lambda: any_true(mask, 2)),
        ("changed table rows, `(a != b).any(1)` [32, 2300] int64", lambda: (a != b).any(1),
         lambda: any_true(a != b, 1)),
        ("forces masked, `f * free` [32, 1006, 3]: bool against float", lambda: f * free, lambda: f * factor),
    ]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--blocks", type=int, default=10)
    ap.add_argument("--reps", type=int, default=200)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"{args.threads} thread(s), best of {args.blocks} blocks of {args.reps} calls\n")
    print("| operation | torch, µs | new, µs | torch / new | equal |\n|---|---|---|---|---|")
    for name, old, new in cases():
        t = best_us({"old": old, "new": new}, args.blocks, args.reps)
        same = torch.equal(old(), new())
        print(f"| {name} | {t['old']:.1f} | {t['new']:.1f} | {t['old'] / t['new']:.1f}× | {same} |")


if __name__ == "__main__":
    main()
