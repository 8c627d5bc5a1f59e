"""A movie of one pinch-off of the Fig. 6C–E case: f = 0.5, T = 5.5, c = 0, seed 1.

``python experiments/budding_fig6/movie.py [OUT_DIR]`` re-runs that tissue alone the way
the budding job runs it — in rounds of ``compact_every`` steps, each with a fresh step
controller and topology pass (a batch equals its single runs bit for bit, so this repeats
the sweep's tissue exactly; a single uninterrupted ``simulate`` would not, because the
rounds restart the controller) — records a trajectory frame after every round and
renders ``fig6_pinch.gif`` (3D view) and ``fig6_pinch_side.gif`` (side section) from it,
plus ``fig6_pinch.h5`` (the trajectory).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch

from torchvertex.config import SheetConfig
from torchvertex.dynamics import simulate
from torchvertex.render import render_movie
from torchvertex.studies import budding
from torchvertex.trajectory import TrajectoryWriter


def main(out: Path) -> None:
    torch.set_num_threads(1)
    base = budding.Config()
    cfg = budding.Config(T=(5.5,), seed=1, n_seeds=1, c=0.0, f=0.5, compare_2d=False,
                         tissue=SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16),
                         dynamics=dataclasses.replace(base.dynamics, t_max=40.0, max_steps=12000, check_every=50))
    tissue, pat, _ = budding.build(cfg)
    topo = cfg.topology.build(cfg.dynamics.mobility, pat, patch="patch")
    path = out / "fig6_pinch.h5"
    path.unlink(missing_ok=True)
    steps = 0
    with TrajectoryWriter(path, every=None, source=pat) as rec:
        rec.write(tissue, 0)
        while steps < cfg.dynamics.max_steps and bool(tissue.running.all()):
            topo = cfg.topology.build(cfg.dynamics.mobility, pat, patch="patch")
            rnd = dataclasses.replace(cfg.dynamics, max_steps=min(cfg.compact_every, cfg.dynamics.max_steps - steps))
            res = simulate(tissue, pat, rnd, topology=topo)
            tissue, steps = res.tissue, steps + res.steps
            rec.write(tissue, steps)
    print(f"outcome {res.outcomes[0]} at t = {float(tissue.t[0]):.2f} after {steps} steps, "
          f"{int(tissue.n_t1[0])} T1s, {int(tissue.n_t2[0])} T2s")
    render_movie(path, out / "fig6_pinch.gif", view="3d", fps=8, elev=20)
    render_movie(path, out / "fig6_pinch_side.gif", view="side", fps=8)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
