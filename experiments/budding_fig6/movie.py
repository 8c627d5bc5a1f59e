"""A movie of one budding run of the Fig. 6C–E case: f = 0.5, T = 5.5, c = 0.1, seed 0.

``experiments/budding_fig6/movie.sh [JOB_DIR]`` runs that tissue through the app, recording
``trajectory.h5`` every 100 steps, then ``python experiments/budding_fig6/movie.py
JOB_DIR [OUT_DIR]`` renders ``fig6_pinch.gif`` (3D view) and ``fig6_pinch_side.gif`` (side
section) of the 3D tissue into OUT_DIR (default: this directory) and prints the run's outcomes.
Its outcome is printed: the T1 storms are chaotic, so one seed's fate is not a property of
the case (that case pinched in 4 of 4 seeds in the phase diagram's batch).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd

from torchvertex.render import render_movie


def main(job: Path, out: Path) -> None:
    res = pd.read_parquet(job / "results.parquet")
    print(res[["dim", "seed", "outcome", "t_end", "n_t1", "n_t2", "bud_height"]].to_string(index=False))
    render_movie(job / "trajectory.h5", out / "fig6_pinch.gif", tissue=0, view="3d", fps=8, elev=20)
    render_movie(job / "trajectory.h5", out / "fig6_pinch_side.gif", tissue=0, view="side", fps=8)


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]) if len(sys.argv) > 2 else Path(__file__).parent)
