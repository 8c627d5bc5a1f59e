"""A flat proliferating sheet grown to >= 10x its cell count (issue #34, item 7).

A 2D-confined sheet of ``--nx`` x ``--ny`` regular hexagons with a free boundary grows
uniformly (``A0`` doubles in one mean cycle, exponential law) and divides on gamma clocks
(mean ``--cycle``, 30 by default, shape 8) along random directions in the cell's plane, one batch of ``--seeds``
tissues; each tissue runs until it holds ``--factor`` times its initial cells (its clock
stops there: ``t_max`` is per-run, so the batch runs to the time the slowest needs, and
every tissue's state is taken at the first record where it reached the count). T1s and
T2s act at the free edge too (``free_boundary``: without them the sheet's run ends at about
5x, docs/physics.md §3.1).

Written here: ``sides.csv`` (per side number ``n``: the fraction of interior cells with
``n`` sides and the mean area over the mean area of the interior cells, each the mean over
seeds with a 95 % t interval, over the seeds that reached ``--factor``: a tissue that
failed before is listed in ``runs.csv`` with ``counted`` false and left out of the table),
``runs.csv`` (per seed: cells, time, divisions, T1s, T2s, degenerate cells, outcome,
``counted``) and ``command.txt``.

    python experiments/proliferating_sheet/run.py --seeds 8 --nx 10 --ny 10 --factor 10
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from scipy import stats

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.geometry import tissue_geometry
from torchvertex.growth import GrowthConfig

HERE = Path(__file__).resolve().parent


def sheet_and_pattern(nx: int, ny: int, seeds: int, capacity: int, cycle: float, direction: str = "random"
                      ) -> tuple[tv.Tissue, tv.Pattern]:
    t = tv.hex_sheet(nx, ny, batch_size=seeds, seed=list(range(seeds)), max_sides=16)
    free = torch.ones_like(t.free)
    free[..., 2] = False
    t = t.replace(free=free).with_capacity(capacity)
    g = math.log(2) / cycle
    cfg = GrowthConfig(growth_rate={n: g for n in t.type_names}, trigger="clock",
                       cycle_mean={n: cycle for n in t.type_names}, cycle_distribution="gamma", cycle_shape=8,
                       direction=direction)
    pattern = tv.uniform_pattern(t.type_names, sigma=0.2, b=0.05).with_life(cfg)
    return pattern.life.start(t), pattern


def grow(nx: int, ny: int, seeds: int, factor: float, chunk: float, cycle: float, direction: str = "random"
         ) -> tuple[tv.Tissue, list[float]]:
    """Run until every tissue holds ``factor`` times its cells; returns each tissue's state
    at the first chunk end where it did (the chunks continue one run: the state is resumed)."""
    n0 = nx * ny
    sheet, pattern = sheet_and_pattern(nx, ny, seeds, capacity=int(1.3 * factor * n0), cycle=cycle,
                                       direction=direction)
    tp = topo.T1Pass("intercalate", t2_area=0.2, life=pattern.life, min_threshold=0.02, free_boundary=True)
    done: dict[int, tv.Tissue] = {}
    state, t_end = None, chunk
    while len(done) < seeds:
        cfg = tv.DynamicsConfig(t_max=t_end, dt_max=0.1, min_area=0.0, stall_fraction=None)
        r = tv.simulate(sheet, pattern, cfg, topology=tp, state=state)
        state = r.extra["state"]
        cells = r.tissue.cell_alive.sum(1)
        for b in range(seeds):
            if b not in done and (int(cells[b]) >= factor * n0 or r.outcomes[b] not in ("max_time", "running")):
                done[b] = r.tissue.select([b])
        print(f"t = {t_end:.1f}: cells {cells.tolist()} outcomes {set(r.outcomes)}", file=sys.stderr, flush=True)
        running = state.tissue.replace(status=torch.where(state.tissue.status == tv.tissue.MAX_TIME, 0,
                                                          state.tissue.status))
        state = state.replace(tissue=running)
        t_end += chunk
    return tv.Tissue.stack([done[b] for b in range(seeds)]), [float(done[b].t[0]) for b in range(seeds)]


def side_table(t: tv.Tissue, n_range: range) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Per seed, the side-number fractions and normalised mean areas of interior cells."""
    g = tissue_geometry(t)
    boundary = (t.face.view(t.batch_size, -1, 2) < 0).any(-1)  # [B, E]
    edge_of = (t.loop_he.clamp_min(0) >> 1).long()
    on_boundary = (boundary.gather(1, edge_of.flatten(1)).view_as(edge_of) & t.loop_mask).any(-1)
    interior = t.cell_alive & ~on_boundary
    frac, area = [], []
    for b in range(t.batch_size):
        n = t.sides[b][interior[b]].numpy()
        a = g.area[b][interior[b]].numpy()
        frac.append([np.mean(n == k) for k in n_range])
        area.append([a[n == k].mean() / a.mean() if np.any(n == k) else np.nan for k in n_range])
    return pd.DataFrame(frac, columns=list(n_range)), pd.DataFrame(area, columns=list(n_range))


def ci(values: pd.Series) -> tuple[float, float, int]:
    v = values.dropna().to_numpy()
    if len(v) < 2:
        return (float(v.mean()) if len(v) else math.nan), math.nan, len(v)
    return float(v.mean()), float(stats.t.ppf(0.975, len(v) - 1) * v.std(ddof=1) / math.sqrt(len(v))), len(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--nx", type=int, default=10)
    ap.add_argument("--ny", type=int, default=10)
    ap.add_argument("--factor", type=float, default=10.0)
    ap.add_argument("--cycle", type=float, default=30.0, help="mean cycle duration (time)")
    ap.add_argument("--chunk", type=float, default=5.0, help="time between checks of the cell counts")
    ap.add_argument("--out", type=Path, default=HERE)
    ap.add_argument("--direction", default="random", choices=("random", "long"), help="division direction")
    ap.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    args = ap.parse_args()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    start = time.perf_counter()
    t, times = grow(args.nx, args.ny, args.seeds, args.factor, args.chunk, args.cycle, args.direction)
    wall = time.perf_counter() - start
    n_range = range(3, 11)
    grown = (t.cell_alive.sum(1) >= args.factor * args.nx * args.ny).numpy()  # a failed tissue is not counted
    frac, area = side_table(t, n_range)
    frac, area = frac[grown], area[grown]
    rows = []
    for k in n_range:
        f, fe, nf = ci(frac[k])
        a, ae, na = ci(area[k])
        rows.append(dict(sides=k, fraction=f, fraction_ci95=fe, area_over_mean=a, area_ci95=ae, seeds_with_n=na,
                         seeds=int(grown.sum()), lewis=(k - 2) / 4))
    table = pd.DataFrame(rows)
    g = tissue_geometry(t)
    runs = pd.DataFrame(dict(seed=range(args.seeds), t=times, cells=t.cell_alive.sum(1).tolist(),
                             n_div=t.n_div.tolist(), n_t1=t.n_t1.tolist(), n_t2=t.n_t2.tolist(),
                             degenerate=((g.area < 1e-3) & t.cell_alive).sum(1).tolist(),
                             outcome=[tv.tissue.STATUS_NAMES[int(s)] for s in t.status], counted=grown))
    args.out.mkdir(parents=True, exist_ok=True)
    table.to_csv(args.out / "sides.csv", index=False, float_format="%.4f")
    runs.to_csv(args.out / "runs.csv", index=False, float_format="%.4f")
    (args.out / "command.txt").write_text("python experiments/proliferating_sheet/run.py " + " ".join(sys.argv[1:])
                                          + f"\n# wall {wall:.0f} s, torch {torch.__version__}, "
                                            f"{torch.get_num_threads()} threads\n")
    print(table.to_string(index=False))
    print(runs.to_string(index=False))


if __name__ == "__main__":
    main()
