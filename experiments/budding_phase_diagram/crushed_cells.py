"""Which cell was crushed in each ``collapsed`` budding run of a sweep.

Usage: ``python experiments/budding_phase_diagram/crushed_cells.py multirun/budding_phase_diagram``

For every job directory below the sweep with ``final_geometry.npz`` it takes the final
state of each collapsed tissue, finds the cell of smallest area and prints the count of
those cells by type and number of sides.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd


def smallest_cells(sweep: Path) -> pd.DataFrame:
    """One row per collapsed tissue: ``job, tissue, type, sides, area`` of its smallest cell."""
    rows = []
    for path in sorted(sweep.rglob("final_geometry.npz")):
        g = np.load(path)
        results = pd.read_parquet(path.parent / "results.parquet").set_index("tissue")
        names = [str(n) for n in g["type_names"]]
        for b in results.index[results["outcome"] == "collapsed"]:
            mask, pts = g["loop_mask"][b], g["x"][b][g["loops"][b]]  # [C, K], [C, K, 3]
            area = np.full(len(mask), np.inf)
            for c in range(len(mask)):
                p = pts[c, mask[c]] - pts[c, mask[c]].mean(0)
                if len(p):
                    area[c] = 0.5 * np.linalg.norm(np.cross(p, np.roll(p, -1, 0)).sum(0))
            n = mask.sum(1)
            k = int(np.argmin(area))
            rows.append((str(path.parent.relative_to(sweep)), int(b), names[g["cell_type"][b, k]], int(n[k]),
                         float(area[k])))
    return pd.DataFrame(rows, columns=["job", "tissue", "type", "sides", "area"])


if __name__ == "__main__":
    cells = smallest_cells(Path(sys.argv[1]))
    print(f"{len(cells)} collapsed tissues; their smallest cell by type and number of sides:")
    print(pd.crosstab(cells["type"], cells["sides"]).to_string())
