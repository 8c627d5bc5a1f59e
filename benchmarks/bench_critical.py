"""Benchmark: the Fig. 2 buckling thresholds by batched Newton on λ_m against bisection.

The four cases of the buckling studies (16 × 19 sheet, stretch {1, 1.04} × c {0, 0.03})
in one batch. Newton (:func:`torchvertex.sensitivity.critical_parameter`) starts every
case from one guess (no scan); the bisection
(:func:`torchvertex.stability.bisect_crossing`) starts from the grid bracket of the
committed scan table (``experiments/buckling/<study>/<study>_tissues.csv``, 24 grid
values per case) and runs to ``--rtol``. Both evaluate λ_m at flat states relaxed by
FIRE (force 1e-6, from a fresh sheet, bisection only) and refined by Newton to a force
of 1e-11, so that the two agree to far below 1e-6. Counts every dense Hessian
assembly (the out-of-plane eigenproblems, the in-plane Newton refinements and solves)
and every Hessian-vector product, and the wall time of each method in this process.

    python benchmarks/bench_critical.py [--study cable|stiffness] [--rtol 1e-9] [--out CSV]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from torchvertex import sensitivity as sens
from torchvertex.dynamics import FireConfig
from torchvertex.patterning import Pattern
from torchvertex.stability import bisect_crossing, grid_bracket, leading_eigenvalue
from torchvertex.studies.buckling import CableConfig, cable_pattern, case_label, stiffness_pattern
from torchvertex.tissue import Tissue, hex_sheet

ROOT = Path(__file__).resolve().parents[1]


def build(study: str, cfg: CableConfig) -> tuple[list[tuple[float, float]], object, bool, float]:
    """Cases, ``source_fn(θ [n], which [n])``, ``unstable_above`` and the Newton start."""
    cases = [(s, c) for s in cfg.stretches for c in cfg.bendings]

    def source(theta: torch.Tensor, which: list[int]) -> Pattern:
        if study == "cable":
            base = Pattern.stack([cable_pattern(1.0, cases[i][1]) for i in which])
            return sens.with_pair_value(base, "sigma", ("outside", "patch"), theta)
        base = Pattern.stack([stiffness_pattern(1.0, cases[i][1]) for i in which])
        f = theta.view(-1, 1)
        one = torch.ones_like(f)
        sigma = base.sigma * torch.stack([torch.cat([f, one], 1), torch.cat([one, one], 1)], 1)
        return Pattern(base.type_names, base.a * torch.cat([f, one], 1), base.b * torch.cat([f, one], 1), base.A0,
                       sigma, base.boundary_sigma * torch.cat([f, one], 1), base.c, base.noise,
                       has_bending=base.has_bending)

    return cases, source, study == "cable", 2.5 if study == "cable" else 0.5


def sheets(cfg: CableConfig, cases: list[tuple[float, float]], which: list[int]) -> Tissue:
    return Tissue.stack([hex_sheet(cfg.nx, cfg.ny, patch_radius=cfg.patch_radius, stretch=cases[i][0],
                                   seed=cfg.seed) for i in which])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--study", choices=("cable", "stiffness"), default="cable")
    parser.add_argument("--rtol", type=float, default=1e-9, help="bisection tolerance (relative bracket width)")
    parser.add_argument("--out", default=None, help="write the per-case table (CSV) here")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = CableConfig()
    cases, source, unstable_above, theta0 = build(args.study, cfg)
    fire = FireConfig(force_tol=cfg.flat_force_tol, max_steps=cfg.max_steps, dt_max=cfg.fire_dt_max)
    idx = list(range(len(cases)))

    t0 = time.perf_counter()
    newton = sens.critical_parameter(sheets(cfg, cases, idx), lambda th: source(th, idx),
                                     torch.full((len(cases),), theta0, dtype=torch.float64), fire=fire)
    t_newton = time.perf_counter() - t0
    print(f"Newton: {newton.iterations} iterations, {newton.work.hessians} Hessians, {newton.work.hvps} HVPs, "
          f"{t_newton:.1f} s; history per case:\n{np.round(newton.history.T.numpy(), 6)}")

    table = pd.read_csv(ROOT / "experiments" / "buckling" / args.study / f"{args.study}_tissues.csv")
    col = "T" if args.study == "cable" else "f"
    brackets = np.array([grid_bracket(g[col].to_numpy(), g["lambda_m"].to_numpy(), unstable_above)
                         for _, g in table.groupby("case", sort=False)])
    n_grid = int(table.groupby("case").size().iloc[0])
    work = sens.Counter()

    def lam_at(mid: np.ndarray, which: np.ndarray) -> np.ndarray:
        which = [int(i) for i in which]
        src = source(torch.as_tensor(mid, dtype=torch.float64), which)
        flat, _ = sens.flat_state(sheets(cfg, cases, which), src, fire=fire, work=work)
        res = leading_eigenvalue(flat, src, "dense", "z")
        work.hessians += 1
        work.hvps += res.n_hvp
        return res.lambda_max.numpy()

    t0 = time.perf_counter()
    lo, hi, n_eval = bisect_crossing(lam_at, brackets[:, 0], brackets[:, 1], unstable_above, args.rtol, max_iter=60)
    t_bisect = time.perf_counter() - t0
    mid = 0.5 * (lo + hi)
    rows = []
    for i, (s, c) in enumerate(cases):
        rows.append(dict(case=case_label(s, c), newton=float(newton.theta[i]), bisection=mid[i],
                         bracket=hi[i] - lo[i], rel_diff=abs(float(newton.theta[i]) - mid[i]) / mid[i],
                         lambda_at_newton=float(newton.lambda_max[i]), converged=bool(newton.converged[i])))
    out = pd.DataFrame(rows)
    print(out.to_string(index=False))
    print(f"\nNewton:    {newton.iterations} batched iterations, {newton.work.hessians} Hessian assemblies, "
          f"{newton.work.hvps} HVPs, {newton.fire_steps} FIRE relaxation(s), {t_newton:.1f} s")
    print(f"bisection: {n_eval} batched λ_m evaluations, {work.hessians} Hessian assemblies "
          f"({n_eval} eigenproblems + {work.hessians - n_eval} Newton refinements), {work.hvps} HVPs, "
          f"{n_eval} FIRE relaxations, {t_bisect:.1f} s (from the scan's grid bracket)")
    print(f"scan:      {n_grid} grid values per case = {n_grid} eigenproblem Hessians per batch of cases "
          f"(not re-run here); scan + bisection: {n_grid + work.hessians} Hessians")
    print(f"largest |Newton − bisection| / bisection: {out.rel_diff.max():.2e}")
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        out.assign(newton_iterations=newton.iterations, newton_hessians=newton.work.hessians,
                   newton_hvps=newton.work.hvps, newton_seconds=t_newton, bisection_evaluations=n_eval,
                   bisection_hessians=work.hessians, bisection_hvps=work.hvps, bisection_seconds=t_bisect,
                   scan_hessians=n_grid).to_csv(args.out, index=False)


if __name__ == "__main__":
    main()
