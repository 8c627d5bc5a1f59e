"""The committed f = 0.5 row of the pinch-off phase diagram, both ways, in one sitting.

* **per-point jobs**, as the old bash driver ran them: one ``python -m torchvertex`` process
  per (c, T) point of 4 seeds, eager, one torch thread, ``--jobs`` (2) side by side, under
  the paper's junction rule that the committed diagram used (the app's ``budding``
  experiment, which these jobs start from, now takes ``resolve``);
* **one queued job**: ``python -m torchvertex experiment=pinchoff`` restricted to the same
  points (``experiment.points=null experiment.f=0.5 experiment.c=[...] experiment.T=[...]``),
  with its defaults: the compile choice by job size, every core, the work queue.

Both use the committed diagram's sheet, step (dt <= 0.01, max_step 0.02) and window
(``--t-max``, default 120). Each wall is measured from the start of the first process to
the end of the last, so the queued job's includes its start-up and compilation. With
``--cold`` the queued job compiles into an empty inductor cache (a first job on a new
machine); otherwise it uses the per-user cache (a job after the first).

    python benchmarks/bench_sweep.py                 # the full row: about an hour per-point here
    python benchmarks/bench_sweep.py --t-max 20      # a shorter window, minutes

Prints both walls, their ratio and the tissue-steps/s of each way, and writes them (with
the outcome counts of both ways) to ``<out>/bench_sweep.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pandas as pd

ROOT = Path(__file__).resolve().parent.parent
C = (0.0, 0.05, 0.1, 0.15, 0.2)
T = (3.5, 4.5, 5.5, 6.5, 7.5)
#: the committed diagram's junction rule (the app's ``budding`` experiment takes ``resolve``)
RULE = "experiment.topology.junctions=paper"
STEP = ["experiment.dynamics.dt_max=0.01", "experiment.dynamics.max_step=0.02", "experiment.dynamics.max_steps=40000",
        "experiment.dynamics.check_every=50", "experiment.dynamics.record_every=50"]


def _lst(values: tuple[float, ...]) -> str:
    return "[" + ",".join(f"{v:g}" for v in values) + "]"


def _app(args: list[str], env: dict[str, str]) -> None:
    subprocess.run([sys.executable, "-m", "torchvertex", *args], cwd=ROOT, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def per_point(out: Path, t_max: float, jobs: int, env: dict[str, str]) -> float:
    """The old driver: one eager one-thread job per (c, T) point, ``jobs`` at a time; wall seconds."""
    def one(point: tuple[float, float]) -> None:
        c, tension = point
        _app(["tissue=budding", f"experiment.T=[{tension:g}]", "experiment.n_seeds=4", "experiment.compare_2d=false",
              "experiment.f=0.5", f"experiment.c={c:g}", f"experiment.dynamics.t_max={t_max:g}", *STEP,
              RULE, "experiment.dynamics.compile=false", "threads=1", "progress=false",
              f"hydra.run.dir={out / f'c{c:g}_T{tension:g}'}"], env)

    start = time.perf_counter()
    with ThreadPoolExecutor(jobs) as pool:
        list(pool.map(one, [(c, tension) for c in C for tension in T]))
    return time.perf_counter() - start


def queued(out: Path, t_max: float, env: dict[str, str]) -> float:
    """The one queued job of the app's defaults on the same points; wall seconds."""
    start = time.perf_counter()
    _app(["experiment=pinchoff", "experiment.points=null", "experiment.f=0.5", f"experiment.c={_lst(C)}",
          f"experiment.T={_lst(T)}", f"experiment.dynamics.t_max={t_max:g}", RULE, "progress=false",
          f"hydra.run.dir={out}"], env)
    return time.perf_counter() - start


def _results(path: Path) -> pd.DataFrame:
    return pd.concat([pd.read_parquet(p) for p in sorted(path.rglob("results.parquet"))], ignore_index=True)


def _steps(path: Path) -> int:
    """Tissue-steps of the jobs below ``path`` (a job split over workers counted once, by its shards)."""
    return sum(json.loads(p.read_text())["tissue_steps"] for p in path.rglob("job_summary.json")
               if (p.parent / "results.parquet").exists())


def main() -> None:
    """Run both ways (``--first`` chooses the order) and print the walls and their ratio."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--t-max", type=float, default=120.0, help="window t_max of every run")
    parser.add_argument("--jobs", type=int, default=2, help="per-point jobs side by side")
    parser.add_argument("--first", choices=("per-point", "queued"), default="per-point")
    parser.add_argument("--cold", action="store_true", help="the queued job compiles into an empty cache")
    parser.add_argument("--out", type=Path, default=None, help="where the runs go (default: a temporary dir)")
    args = parser.parse_args()
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_sweep_"))
    env = {**os.environ, "CI": "true"}
    if args.cold:
        env["TORCHINDUCTOR_CACHE_DIR"] = str(out / "inductor-cache")
    walls = {}
    for way in ((args.first, "queued" if args.first == "per-point" else "per-point")):
        print(f"{way} ...", flush=True)
        walls[way] = per_point(out / "per_point", args.t_max, args.jobs, env) if way == "per-point" \
            else queued(out / "queued", args.t_max, env)
        print(f"{way}: {walls[way]:.1f} s", flush=True)
    steps = {way: _steps(out / way.replace("-", "_")) for way in walls}
    outcomes = {way: _results(out / way.replace("-", "_"))["outcome"].value_counts().to_dict() for way in walls}
    ratio = walls["per-point"] / walls["queued"]
    report = {"t_max": args.t_max, "jobs": args.jobs, "cold_cache": args.cold, "walls_s": walls,
              "ratio": ratio, "tissue_steps": steps,
              "tissue_steps_per_second": {w: steps[w] / walls[w] for w in walls}, "outcomes": outcomes,
              "cpu_count": os.cpu_count()}
    (out / "bench_sweep.json").write_text(json.dumps(report, indent=2))
    print(f"per-point jobs ({args.jobs} side by side, eager, 1 thread): {walls['per-point']:.1f} s, "
          f"{report['tissue_steps_per_second']['per-point']:.0f} tissue-steps/s")
    print(f"one queued job (app defaults): {walls['queued']:.1f} s, "
          f"{report['tissue_steps_per_second']['queued']:.0f} tissue-steps/s")
    print(f"ratio {ratio:.2f}x (target >= 4x); outcomes per-point {outcomes['per-point']}, queued "
          f"{outcomes['queued']}; files in {out}")


if __name__ == "__main__":
    main()
