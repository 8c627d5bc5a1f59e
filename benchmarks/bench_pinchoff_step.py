"""Where the compiled step of the phase-diagram job spends its time, at a given batch.

Builds ``experiment=pinchoff``'s sheet and step (20 x 23 hexagons, 34-cell patch, z-noise
0.1, dt <= 0.01, max_step 0.02, threshold floor 0.05, T2 at 0.05 A0, stochastic T1
resolution) for f = 0.5, c in {0, 0.1, 0.2}, T in {4.5, 5.5, 6.5} (or the points ``--f``,
``--T``, ``--c``) and ``--seeds`` seeds (9 tissues per seed by default), compiled (energy,
step and topology pass, as the job runs them), one thread. It integrates ``--pre`` steps
(compilation, and into the T1 storms of the cable), then times ``--window`` steps with a
timer around each phase of the loop: the energy and forces (``evaluate``), the topology
pass, the fused step code (``_fused``) and the parameter resolution. The batch is kept
whole (no compaction), so every tissue counts.

    python benchmarks/bench_pinchoff_step.py --seeds 4        # batch 36
    python benchmarks/bench_pinchoff_step.py --seeds 1        # batch 9
    python benchmarks/bench_pinchoff_step.py --junctions resolve
    python benchmarks/bench_pinchoff_step.py --seeds 4 --T 4.5 --c 0 0.05 --pre 6000 --window 500   # 8 storm tissues
    python benchmarks/bench_pinchoff_step.py --seeds 1 --T 4.5 --c 0 0.05 --pre 6000 --window 500 --profile 40

``--profile N`` also runs the window under cProfile and prints its N entries of most
cumulative time (torchvertex's functions and the compiled kernels); two batch sizes give
each part's cost per tissue.

Two batch sizes give the step's fixed cost and its cost per tissue (a straight line
through the two ms-per-step figures).
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import pstats
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import torch

from torchvertex import dynamics
from torchvertex.config import SheetConfig, TopologyConfig
from torchvertex.dynamics import RUNNING
from torchvertex.studies import budding

PHASES = ("evaluate", "resolve_params", "_fused")


def job(seeds: int, junctions: str, f: float = 0.5, T: tuple[float, ...] = (4.5, 5.5, 6.5),
        c: tuple[float, ...] = (0.0, 0.1, 0.2)) -> budding.Config:
    """The pinch-off job's settings on the points ``T x c`` at ``f`` (default: the 9 points of
    the Fig. 6 neighbourhood)."""
    dyn = dataclasses.replace(budding._default_dynamics(), dt_max=0.01, max_step=0.02, t_max=120.0,
                              max_steps=10**6, check_every=50, record_every=50, compile=True)
    topo = TopologyConfig(min_threshold=0.05, t2_area=0.05, junctions=junctions)
    return budding.Config(T=T, c=c, f=f, n_seeds=seeds, compare_2d=False,
                          tissue=SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16),
                          topology=topo, dynamics=dyn)


def _timed(name: str, fn: Callable[..., Any], totals: dict[str, float]) -> Callable[..., Any]:
    def wrapped(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        out = fn(*args, **kwargs)
        totals[name] += time.perf_counter() - start
        return out

    return wrapped


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=4, help="seeds per point (9 points)")
    ap.add_argument("--pre", type=int, default=1500, help="steps before the timed window")
    ap.add_argument("--window", type=int, default=500, help="steps timed")
    ap.add_argument("--junctions", default="paper", choices=("paper", "resolve"))
    ap.add_argument("--f", type=float, default=0.5, help="stiffness ratio f of every point")
    ap.add_argument("--T", type=float, nargs="+", default=[4.5, 5.5, 6.5], help="cable tensions")
    ap.add_argument("--c", type=float, nargs="+", default=[0.0, 0.1, 0.2], help="bending stiffnesses")
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="print the window's N costliest entries")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = job(args.seeds, args.junctions, args.f, tuple(args.T), tuple(args.c))
    tissue, pattern, _ = budding.build(cfg)
    topology = cfg.topology.build(cfg.dynamics.mobility, pattern, patch="patch", compile=True)
    state = dynamics.RunState.start(tissue, cfg.dynamics)
    check = cfg.dynamics.check_every
    for until in range(check, args.pre + 1, check):
        state = dynamics.integrate(state, pattern, cfg.dynamics, topology=topology, until=until)
    totals: dict[str, float] = defaultdict(float)
    saved = {name: getattr(dynamics, name) for name in PHASES}
    for name, fn in saved.items():
        setattr(dynamics, name, _timed(name, fn, totals))
    timed_pass = _timed("topology pass", topology, totals)
    profile = cProfile.Profile() if args.profile else None
    start, t1_before = time.perf_counter(), int(state.tissue.n_t1.sum())
    if profile is not None:
        profile.enable()
    for until in range(args.pre + check, args.pre + args.window + 1, check):
        state = dynamics.integrate(state, pattern, cfg.dynamics, topology=timed_pass, until=until)
        int((state.tissue.status == RUNNING).sum())  # the runner's check
    wall = time.perf_counter() - start
    if profile is not None:
        profile.disable()
    for name, fn in saved.items():
        setattr(dynamics, name, fn)
    B, running = state.tissue.batch_size, int((state.tissue.status == RUNNING).sum())
    print(f"torch {torch.__version__}, 1 thread, junctions {args.junctions}: batch {B} x {tissue.n_cells} cells, "
          f"steps {args.pre}-{args.pre + args.window}, {running} running at the end, "
          f"{int(state.tissue.n_t1.sum()) - t1_before} T1s in the window, "
          f"widest cell {int(state.tissue.loop_mask.sum(-1).amax())} sides")
    print(f"{wall:.2f} s, {wall / args.window * 1e3:.2f} ms per step, {args.window * B / wall:.0f} tissue-steps/s")
    print("\n| phase | ms / step | share |\n|---|---|---|")
    for name, sec in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {sec / args.window * 1e3:.2f} | {100 * sec / wall:.1f} % |")
    rest = wall - sum(totals.values())
    print(f"| rest of the loop | {rest / args.window * 1e3:.2f} | {100 * rest / wall:.1f} % |")
    if profile is not None:
        print(f"\ncProfile of the window (seconds over {args.window} steps):")
        pstats.Stats(profile).sort_stats("cumulative").print_stats(r"torchvertex|kernel\.kernel", args.profile)


if __name__ == "__main__":
    main()
