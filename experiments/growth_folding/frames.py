"""Re-draw movie.gif and frames.png of a finished growth job from its trajectory.h5.

``python experiments/growth_folding/frames.py outputs/growth_folding experiments/growth_folding``
(the run directory, then where the two files go; the job's own are drawn by the same
function, :func:`torchvertex.studies.growth.write_movie`, at the end of the job).
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pandas as pd

from torchvertex.config import build_config
from torchvertex.studies import growth as gs


def main(run_dir: str, out: str) -> None:
    run, dest = Path(run_dir), Path(out)
    config = build_config(gs.Config, json.loads((run / "growth_config.json").read_text()))
    results = pd.read_parquet(run / "results.parquet")
    for path in gs.write_movie(config, results, run):
        if run.resolve() != dest.resolve():
            shutil.copyfile(path, dest / path.name)


if __name__ == "__main__":
    main(*sys.argv[1:3])
