"""A movie of one budding run of the Fig. 6C–E case: f = 0.5, T = 5.5, c = 0, seed ``SEED``.

``python experiments/budding_fig6/movie.py [OUT_DIR]`` runs that tissue with its 2D twin
(the job's configuration for that seed), recording ``trajectory.h5`` every 100 steps, and
renders ``fig6_pinch.gif`` (3D view) and ``fig6_pinch_side.gif`` (side section) of the 3D
tissue. It is its own run: in a batch of two its T1 storm does not follow the same
trajectory as in the sweep's batch of eight (see the README), so its outcome is printed.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import torch

from torchvertex.config import SheetConfig
from torchvertex.render import render_movie
from torchvertex.studies import budding

SEED = 3


def main(out: Path) -> None:
    torch.set_num_threads(1)
    base = budding.Config()
    cfg = budding.Config(T=(5.5,), seed=SEED, n_seeds=1, c=0.0, f=0.5, compare_2d=True,
                         tissue=SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16),
                         dynamics=dataclasses.replace(base.dynamics, t_max=40.0, max_steps=12000, check_every=50),
                         trajectory_every=100)
    with tempfile.TemporaryDirectory() as tmp:
        res = budding.run(cfg, out_dir=tmp)
        print(res["results"][["dim", "seed", "outcome", "t_end", "n_t1", "n_t2", "bud_height"]].to_string(index=False))
        render_movie(Path(tmp) / "trajectory.h5", out / "fig6_pinch.gif", tissue=0, view="3d", fps=8, elev=20)
        render_movie(Path(tmp) / "trajectory.h5", out / "fig6_pinch_side.gif", tissue=0, view="side", fps=8)


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
