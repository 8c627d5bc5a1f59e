"""Does the one-job diagram read as the per-point diagram it replaces?

``python experiments/pinchoff_phase_diagram/compare.py [HERE]`` reads this directory's
``runs.csv``, ``tcrit_closure.csv`` and ``tcrit.csv`` (the one-job diagram, written by
``summarize.py``) and the same tables of the diagram it replaces under ``previous/`` (122
per-point jobs of 4 seeds, eager), and writes:

* ``agreement_onsets.csv``: per (f, c) and onset (ring closure, pinch-off), both estimates
  with their 95 % intervals, and whether each estimate lies inside the union of the two
  intervals;
* ``agreement_points.csv``: per (f, c, T), the closures and pinch-offs out of 4 seeds in
  each diagram and the two-sided p-values of Fisher's exact test on each 2 x 2 table.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pandas as pd
from scipy.stats import fisher_exact

CLOSED = ("pinched", "closed_flat", "collapsed")
ONSETS = {"closure": "tcrit_closure.csv", "pinch": "tcrit.csv"}


def onsets(here: Path) -> pd.DataFrame:
    """Both diagrams' onsets per (f, c), and whether each lies in the union of both intervals."""
    rows = []
    for name, file in ONSETS.items():
        new, old = (pd.read_csv(d / file).set_index(["f", "c"]) for d in (here, here / "previous"))
        for key in sorted(set(new.index) | set(old.index), reverse=True):
            n, o = new.loc[key] if key in new.index else None, old.loc[key] if key in old.index else None
            row = {"f": key[0], "c": key[1], "onset": name}
            for tag, src in (("new", n), ("old", o)):
                for col in ("T_crit", "T_crit_lo", "T_crit_hi"):
                    row[f"{col}_{tag}"] = float(src[col]) if src is not None else float("nan")
            lo = min(row["T_crit_lo_new"], row["T_crit_lo_old"])
            hi = max(row["T_crit_hi_new"], row["T_crit_hi_old"])
            for tag in ("new", "old"):
                row[f"{tag}_in_union"] = bool(lo <= row[f"T_crit_{tag}"] <= hi)
            rows.append(row)
    return pd.DataFrame(rows)


def points(here: Path) -> pd.DataFrame:
    """Closures and pinch-offs per (f, c, T) in both diagrams, with Fisher's exact p-values."""
    new, old = (pd.read_csv(d / "runs.csv") for d in (here, here / "previous"))
    rows = []
    keys = ["f", "c", "T"]
    for key, a in new.groupby(keys):
        b = old.set_index(keys).loc[[key]] if key in set(map(tuple, old[keys].to_numpy())) else None
        if b is None:
            continue
        row = dict(zip(keys, key, strict=True), n_new=len(a), n_old=len(b))
        for name, event in (("closed", CLOSED), ("pinched", ("pinched",))):
            x, y = int(a["outcome"].isin(event).sum()), int(b["outcome"].isin(event).sum())
            row[f"{name}_new"], row[f"{name}_old"] = x, y
            row[f"p_{name}"] = float(fisher_exact([[x, len(a) - x], [y, len(b) - y]])[1])
        rows.append(row)
    return pd.DataFrame(rows).sort_values(keys, ascending=[False, True, True])


def main(here: Path) -> None:
    on, pts = onsets(here), points(here)
    on.to_csv(here / "agreement_onsets.csv", index=False)
    pts.to_csv(here / "agreement_points.csv", index=False)
    inside = on["new_in_union"] & on["old_in_union"]
    print(f"onsets inside the union of both 95 % intervals: {int(inside.sum())} of {len(on)}")
    print(on[~inside].to_string(index=False) if (~inside).any() else "(all)")
    for name in ("closed", "pinched"):
        p = pts[f"p_{name}"]
        print(f"Fisher's exact test, {name}: {len(p)} points, min p = {p.min():.3g}, "
              f"{int((p < 0.05).sum())} with p < 0.05 (about {0.05 * len(p):.1f} expected by chance if all agree)")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(__file__).parent)
