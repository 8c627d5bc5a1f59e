"""Cost of the division step of the topology pass (issue #34's target: the division part
<= 10 % of the step on the growth study), in two modes:

* ``--mode study``: the growth study's own job (``experiment=growth``,
  conf/experiment/growth.yaml: a 14-cell proliferating patch in a non-growing 10 x 11 sheet,
  3D and 2D twins, ``g x c x seeds`` in one queued batch of 72 tissues, t <= 22: the
  committed job of experiments/growth_folding/, without its output files; about 80 s here),
  with Hydra overrides from ``--set`` (e.g. ``experiment.n_seeds=1``: 18 tissues);
* ``--mode sheet``: a 2D-confined sheet with a free boundary (``--nx`` x ``--ny`` hexagons,
  ``--batch`` tissues) that grows exponentially (``A0`` doubles in one mean cycle) and
  divides on gamma clocks (mean ``--cycle``, shape 8) along random directions, for
  ``--cycles`` mean cycles (100 -> 1,000 cells with the settings of
  tests/test_growth.py's 1,000-cell run: ``--batch 1 --cycle 30 --cycles 3.6
  --capacity-factor 11 --free-boundary``).

Both time the run as a whole and the pass's division step (:meth:`T1Pass._divide`: the due
cells, :func:`divide`, the daughters' clocks, the log) on its own, with one torch thread
(``--threads``). On CPU the step runs only when a cell is due (``skip_idle``); ``--always``
runs it every step, as on an accelerator. ``--divide-every k`` checks for due cells every
``k`` steps only (``T1Pass(divide_every=k)``; in the study ``experiment.divide_every``).

    python benchmarks/bench_growth.py --mode study --divide-every 1
    python benchmarks/bench_growth.py --mode sheet --cycle 3 --cycles 2 --dt-max 0.02 --divide-every 1
"""

from __future__ import annotations

import argparse
import math
import os
import time
from collections.abc import Callable
from typing import Any

import torch

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.growth import GrowthConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


def timing_division() -> tuple[list[float], Callable[[], None]]:
    """Wrap :meth:`T1Pass._divide` (every pass) so that its wall time and calls add up in the
    returned ``[seconds, calls]``; the second value puts the method back."""
    spent = [0.0, 0]
    inner = topo.T1Pass._divide

    def timed(self: topo.T1Pass, tissue: tv.Tissue, skip: bool) -> tv.Tissue:
        start = time.perf_counter()
        out = inner(self, tissue, skip)
        spent[0] += time.perf_counter() - start
        spent[1] += 1
        return out

    topo.T1Pass._divide = timed

    def restore() -> None:
        topo.T1Pass._divide = inner

    return spent, restore


def _every(k: int) -> dict[str, int]:
    """The ``divide_every`` setting, left out at 1 (its default) so that the benchmark also
    runs on a checkout from before the setting (the "before" figures)."""
    return {} if k == 1 else {"divide_every": k}


def sheet_run(args: argparse.Namespace) -> dict[str, Any]:
    """The free growing sheet's run; its sizes and counts."""
    n0 = args.nx * args.ny
    sheet, pattern = growing_sheet(args.nx, args.ny, args.batch, capacity=args.capacity_factor * n0,
                                   cycle=args.cycle)
    tp = topo.T1Pass("intercalate", t2_area=0.2, life=pattern.life, min_threshold=0.02,
                     skip_idle=False if args.always else None, free_boundary=args.free_boundary,
                     **_every(args.divide_every))
    t_max = args.cycles * args.cycle
    cfg = tv.DynamicsConfig(t_max=t_max, dt_max=args.dt_max, min_area=0.0,
                            **({"stall_fraction": None} if args.free_boundary else {}))
    start = time.perf_counter()
    r = tv.simulate(sheet, pattern, cfg, topology=tp)
    wall = time.perf_counter() - start
    return {"wall": wall, "steps": r.steps, "what": (
        f"free sheet, batch {args.batch}, {args.nx}x{args.ny} = {n0} cells -> {r.tissue.cell_alive.sum(1).tolist()} "
        f"cells at t = {t_max:g} (cycle {args.cycle:g}, dt_max {args.dt_max:g})\n"
        f"divisions {r.tissue.n_div.tolist()}, T1 {r.tissue.n_t1.tolist()}, T2 {r.tissue.n_t2.tolist()}, "
        f"outcomes {r.outcomes}")}


def study_run(args: argparse.Namespace) -> dict[str, Any]:
    """The growth study's job (``experiment=growth`` with ``--set``), without output files."""
    from hydra import compose, initialize_config_dir

    from torchvertex.app import study_config
    from torchvertex.config import register_configs

    register_configs()
    overrides = ["experiment=growth", *args.set, *[f"experiment.{k}={v}" for k, v in _every(args.divide_every).items()]]
    with initialize_config_dir(config_dir=os.path.join(ROOT, "conf"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    study, config = study_config(cfg)
    if args.always:
        config = _always(config)
    start = time.perf_counter()
    out = study.run(config)
    wall = time.perf_counter() - start
    res = out["results"]
    same = ""
    committed = os.path.join(ROOT, "experiments", "growth_folding", "results.parquet")
    if not args.set and os.path.exists(committed):  # the committed job's own settings
        import pandas as pd

        ref = pd.read_parquet(committed)
        counts = ["n_div", "n_t1", "n_t2"]
        other = (res[[*counts, "height", "energy", "t_end"]] != ref[[*counts, "height", "energy", "t_end"]]).any(axis=1)
        rel = ((res["energy"] - ref["energy"]).abs() / ref["energy"].abs()).max()
        same = (f"\nagainst the committed job: counts (n_div, n_t1, n_t2) equal {res[counts].equals(ref[counts])}, "
                f"tissues with other bits (counts, height, energy, t_end) {int(other.sum())}, largest relative "
                f"energy difference {rel:.1e}")
    return {"wall": wall, "steps": out["steps"], "what": (
        f"growth study ({' '.join(overrides)}): {len(res)} tissues, g {list(config.g)} x c {list(config.c)} x "
        f"{config.n_seeds} seeds x (3D, 2D), t_max {config.dynamics.t_max:g}\n"
        f"divisions per tissue {res['n_div'].min()}-{res['n_div'].max()} (sum {res['n_div'].sum()}), "
        f"patch cells at the end up to {res['n_patch_end'].max()}, outcomes {res['outcome'].value_counts().to_dict()}, "
        f"{out['tissue_steps']} tissue-steps{same}")}


def _always(config: Any) -> Any:
    """The study's config whose pass never skips (wraps its ``topology_pass``)."""
    from torchvertex.studies import growth as gs

    build = gs.topology_pass

    def no_skip(cfg: Any, pat: Any) -> Any:
        tp = build(cfg, pat)
        tp.skip_idle = False
        return tp

    gs.topology_pass = no_skip
    return config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mode", choices=("study", "sheet"), default="study")
    ap.add_argument("--set", nargs="*", default=[],
                    help="Hydra overrides of the study (mode study; none: the committed job, 72 tissues)")
    ap.add_argument("--nx", type=int, default=10)
    ap.add_argument("--ny", type=int, default=10)
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--capacity-factor", type=int, default=4, help="cell slots per initial cell (mode sheet)")
    ap.add_argument("--cycle", type=float, default=30.0, help="mean cycle (time)")
    ap.add_argument("--cycles", type=float, default=2.0, help="run length in mean cycles")
    ap.add_argument("--dt-max", type=float, default=0.1)
    ap.add_argument("--free-boundary", action="store_true",
                    help="T1s and T2s at the free edge, no stall test (the 100 -> 1,000 cell run's settings)")
    ap.add_argument("--divide-every", type=int, default=1, help="steps between division checks")
    ap.add_argument("--always", action="store_true", help="run the division step every call (no skip)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    spent, restore = timing_division()
    try:
        r = study_run(args) if args.mode == "study" else sheet_run(args)
    finally:
        restore()
    load = os.getloadavg()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), load {load[0]:.2f} {load[1]:.2f} "
          f"{load[2]:.2f} on {os.cpu_count()} cores; divide_every {args.divide_every}, "
          f"{'no skip' if args.always else 'skip_idle on CPU'}")
    print(r["what"])
    print(f"wall {r['wall']:.2f} s, {r['steps']} steps, {1e3 * r['wall'] / r['steps']:.2f} ms/step; division step "
          f"{spent[0]:.2f} s over {spent[1]} calls ({1e3 * spent[0] / max(spent[1], 1):.2f} ms/call) = "
          f"{100 * spent[0] / r['wall']:.1f} % of the run")


if __name__ == "__main__":
    main()
