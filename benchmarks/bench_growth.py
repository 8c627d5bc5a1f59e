"""Cost of the division step of the topology pass on a growing sheet (issue #34's target:
the division part <= 10 % of the step).

A 2D-confined sheet with a free boundary (``--nx`` x ``--ny`` hexagons, ``--batch`` tissues)
grows exponentially (``A0`` doubles in one mean cycle) and divides on gamma clocks (mean
``--cycle``, shape 8) along random directions, for ``--cycles`` mean cycles; the run is
timed as a whole and the pass's division step (:meth:`T1Pass._divide`: the due cells,
:func:`divide`, the daughters' clocks, the log) on its own. On CPU the step runs only
when a cell is due (``skip_idle``); ``--always`` runs it every step, as on an accelerator.

    python benchmarks/bench_growth.py --nx 10 --ny 10 --batch 4 --cycle 30 --cycles 2
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.growth import GrowthConfig


def growing_sheet(nx: int, ny: int, batch: int, capacity: int, cycle: float = 3.0) -> tuple[tv.Tissue, tv.Pattern]:
    """The sheet (clocks started) and its pattern with the life cycle."""
    t = tv.hex_sheet(nx, ny, batch_size=batch, seed=list(range(batch)), max_sides=16)
    free = torch.ones_like(t.free)
    free[..., 2] = False
    t = t.replace(free=free).with_capacity(capacity)
    g = math.log(2) / cycle
    cfg = GrowthConfig(growth_rate={n: g for n in t.type_names}, trigger="clock",
                       cycle_mean={n: cycle for n in t.type_names}, direction="random")
    pattern = tv.uniform_pattern(t.type_names, sigma=0.2, b=0.05).with_life(cfg)
    return pattern.life.start(t), pattern


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nx", type=int, default=10)
    ap.add_argument("--ny", type=int, default=10)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--cycle", type=float, default=30.0, help="mean cycle (time)")
    ap.add_argument("--cycles", type=float, default=2.0, help="run length in mean cycles")
    ap.add_argument("--dt-max", type=float, default=0.1)
    ap.add_argument("--always", action="store_true", help="run the division step every call (no skip)")
    args = ap.parse_args()
    n0 = args.nx * args.ny
    sheet, pattern = growing_sheet(args.nx, args.ny, args.batch, capacity=4 * n0, cycle=args.cycle)
    tp = topo.T1Pass("intercalate", t2_area=0.2, life=pattern.life, min_threshold=0.02,
                     skip_idle=False if args.always else None)
    spent = [0.0, 0]
    inner = tp._divide

    def timed(tissue: tv.Tissue, skip: bool) -> tv.Tissue:
        start = time.perf_counter()
        out = inner(tissue, skip)
        spent[0] += time.perf_counter() - start
        spent[1] += 1
        return out

    tp._divide = timed
    t_max = args.cycles * args.cycle
    cfg = tv.DynamicsConfig(t_max=t_max, dt_max=args.dt_max, min_area=0.0)
    start = time.perf_counter()
    r = tv.simulate(sheet, pattern, cfg, topology=tp)
    wall = time.perf_counter() - start
    cells = r.tissue.cell_alive.sum(1).tolist()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, batch {args.batch}, "
          f"{args.nx}x{args.ny} = {n0} cells -> {cells} cells at t = {t_max} (cycle {args.cycle}, "
          f"dt_max {args.dt_max})")
    print(f"steps {r.steps}, divisions {r.tissue.n_div.tolist()}, T1 {r.tissue.n_t1.tolist()}, "
          f"T2 {r.tissue.n_t2.tolist()}, outcomes {r.outcomes} "
          f"{[tv.tissue.REASON_NAMES[int(i)] for i in r.tissue.reason]}")
    print(f"wall {wall:.2f} s, {1e3 * wall / r.steps:.2f} ms/step; division step {spent[0]:.2f} s over "
          f"{spent[1]} calls = {100 * spent[0] / wall:.1f} % of the run")


if __name__ == "__main__":
    main()
