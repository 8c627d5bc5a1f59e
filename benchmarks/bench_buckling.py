"""Benchmark: a full cable-buckling scan (4 cases × 24 T values, 16 × 19 = 304-cell sheet).

Runs flat equilibria, λ_m (dense out-of-plane Hessian by coloured HVPs + batched eigvalsh),
3D equilibria from a z seed and the bisection of the onset of h, all cases in one batch,
and prints the wall time of each stage, the time in the eigensolver and the critical T.
``--study stiffness`` runs the stiffness scan (4 cases × 24 f values) the same way.

    python benchmarks/bench_buckling.py [--study cable|stiffness] [--out DIR] [--threads 1]

Target (issue 4): the whole scan under 5 minutes on the 2-core development CPU.
"""

from __future__ import annotations

import argparse
import time

import torch

from torchvertex.studies.buckling import CableConfig, StiffnessConfig, run_cable, run_stiffness


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", choices=("cable", "stiffness"), default="cable")
    parser.add_argument("--out", default=None, help="write tables and figures here")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--n-bisect", type=int, default=CableConfig.n_bisect)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    if args.study == "cable":
        cfg, run = CableConfig(n_bisect=args.n_bisect), run_cable
    else:
        cfg, run = StiffnessConfig(n_bisect=args.n_bisect), run_stiffness
    t0, c0 = time.perf_counter(), time.process_time()
    res = run(cfg, out_dir=args.out, progress=True)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    n = len(res.tissues)
    print(f"\nsheet {cfg.nx}x{cfg.ny} ({res.flat.n_cells} cells, {res.flat.n_vertices} vertices), "
          f"{n} tissues in one batch, torch threads {torch.get_num_threads()}")
    for key, value in res.timings.items():
        print(f"  {key:12s} {value:8.1f} s")
    print(f"  {'wall':12s} {wall:8.1f} s   (eigensolver: {res.timings['eigensolver']:.1f} s)")
    print(f"  {'cpu':12s} {cpu:8.1f} s   (process time; less than wall when the CPU is shared)")
    print(f"  converged: flat {int(res.tissues.flat_converged.sum())}/{n}, "
          f"3D {int(res.tissues.buckled_converged.sum())}/{n}")
    print(res.critical.to_string(index=False))


if __name__ == "__main__":
    main()
