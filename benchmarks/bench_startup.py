"""The start-up of a compiled budding job in a fresh process (issue 12, fifth round).

Runs the budding job of ``bench_budding.py`` (``dynamics.compile=true``, ``--steps`` steps,
8 tissues) twice in this process and prints both wall times: the first includes dynamo's
tracing, the loading of inductor's cached graphs and the first calls, the second does not.
Then dynamo's compile-time totals and inductor's cache counters (every graph a cache hit
means the first run paid no compilation, only the start-up). For the time of each traced
function run it under ``TORCH_LOGS=dynamo`` (timestamps of "start tracing" / "done
tracing"); for another commit, under ``PYTHONPATH=<checkout>``.

    python benchmarks/bench_startup.py
    TORCH_LOGS=dynamo python benchmarks/bench_startup.py
    PYTHONPATH=/tmp/prev python benchmarks/bench_startup.py
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    import torch

    torch.set_num_threads(args.threads)
    from bench_budding import job
    from torch._dynamo.utils import compile_times, counters

    from torchvertex.studies import budding

    walls = []
    for _ in range(2):
        t0 = time.perf_counter()
        budding.run(job(args.steps, 4, True))
        walls.append(time.perf_counter() - t0)
    print(f"{args.steps}-step compiled budding job, {args.threads} thread(s): first run {walls[0]:.2f} s, "
          f"second {walls[1]:.2f} s, start-up {walls[0] - walls[1]:.2f} s")
    totals = dict(line.split(", ") for line in compile_times(repr="str", aggregate=True).splitlines()[2:]
                  if line.count(", ") == 1)
    for name in ("bytecode_tracing", "get_fake_value", "AOTAutogradCache.inductor_load", "build_guards"):
        if name in totals:
            print(f"  {name}: {float(totals[name]):.2f} s")
    print("  caches:", {k: dict(v) for k, v in counters.items() if k in ("inductor", "aot_autograd")})


if __name__ == "__main__":
    main()
