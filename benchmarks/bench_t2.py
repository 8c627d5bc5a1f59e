"""Cost of the T2 check in the budding job: step time with extrusion on against off.

The budding study's batch (docs/physics.md §8 sheet: 20 × 23 hexagons, 34-cell patch; f = 0.5,
c = 0; T ∈ {4, 6, 8} × seeds, 3D) runs ``--steps`` steps from t = 0 with the study's
topology pass, once with ``topology.t2_area = 0.05`` and once with T2 off, alternating
``--repeats`` times in one process so that both see the same machine. Prints the time
per step of each, their ratio, the share of the step time spent inside the T2 part of
the pass (measured directly, so it does not depend on the two runs seeing the same load;
target ≤ 10 %) and the T2s made.

Run: ``python benchmarks/bench_t2.py [--seeds 8] [--steps 300] [--repeats 3] [--threads 2]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from torchvertex.dynamics import simulate
from torchvertex.studies import budding


class _Clock:
    """Wraps a pass's ``_extrude`` and accumulates its wall time."""

    def __init__(self, topo: object) -> None:
        self.seconds, self.inner = 0.0, topo._extrude
        topo._extrude = self

    def __call__(self, *args: object) -> object:
        start = time.perf_counter()
        out = self.inner(*args)
        self.seconds += time.perf_counter() - start
        return out


def timed(t2: bool, seeds: int, steps: int) -> tuple[float, int, float]:
    base = budding.Config(T=(4.0, 6.0, 8.0), n_seeds=seeds, compare_2d=False)
    cfg = dataclasses.replace(base, dynamics=dataclasses.replace(base.dynamics, max_steps=steps),
                              topology=dataclasses.replace(base.topology, t2_area=0.05 if t2 else None))
    tissue, pat, _ = budding.build(cfg)
    topo = cfg.topology.build(cfg.dynamics.mobility, pat, patch="patch")
    clock = _Clock(topo)
    start = time.perf_counter()
    res = simulate(tissue, pat, cfg.dynamics, topology=topo)
    wall = time.perf_counter() - start
    return wall / res.steps, int(res.tissue.n_t2.sum()), clock.seconds / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--steps", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    on, off, share, n_t2 = [], [], [], 0
    for _ in range(args.repeats):
        t, n, f = timed(True, args.seeds, args.steps)
        on.append(t)
        share.append(f)
        n_t2 += n
        off.append(timed(False, args.seeds, args.steps)[0])
    b = 3 * args.seeds
    best_on, best_off = min(on), min(off)
    print(f"budding batch of {b} tissues, {args.steps} steps, {args.threads} threads, best of {args.repeats}")
    print(f"  T2 off: {1e3 * best_off:.2f} ms/step   T2 on: {1e3 * best_on:.2f} ms/step   "
          f"T2 check adds {100 * (best_on / best_off - 1):+.1f} % (target <= 10 %)   T2s made: {n_t2}")
    print(f"  time inside the T2 part of the pass (check + extrusions), share of the T2-on step time: "
          f"{100 * min(share):.1f}-{100 * max(share):.1f} % over {args.repeats} runs (target <= 10 %)")
    print("  all runs (ms/step): on " + ", ".join(f"{1e3 * t:.2f}" for t in on)
          + " | off " + ", ".join(f"{1e3 * t:.2f}" for t in off))


if __name__ == "__main__":
    main()
