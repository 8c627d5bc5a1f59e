"""Benchmark: the cost of the three kinds of gradient (docs/gradients.md).

On the Fig. 2 cable sheet (16 × 19, 14-cell patch, c = 0.03, T = 3), batch ``--batch``:

* equilibrium gradient ``dh/dT`` at the buckled 3D state, dense solve against CG
  (wall time, Hessian assemblies, HVPs), and against one force evaluation;
* eigenvalue gradient ``dλ_m/dT`` at the flat state;
* gradient through ``--steps`` Euler steps, without and with checkpointing: wall time
  and the peak resident memory of a fresh process for each (``resource.ru_maxrss``).

    python benchmarks/bench_gradients.py [--batch 4] [--steps 200] [--every 20]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import torch

from torchvertex import hex_sheet
from torchvertex import sensitivity as sens
from torchvertex.dynamics import FireConfig, relax
from torchvertex.energy import energy_and_forces
from torchvertex.patterning import Pattern
from torchvertex.stability import add_z_noise
from torchvertex.studies.buckling import cable_pattern
from torchvertex.tissue import RUNNING

FIRE = FireConfig(force_tol=1e-6, max_steps=30_000, dt_max=0.2)


def setup(batch: int):
    base = Pattern.stack([cable_pattern(1.0, 0.03)] * batch)

    def source(T: torch.Tensor) -> Pattern:
        return sens.with_pair_value(base, "sigma", ("outside", "patch"), T)

    T = torch.full((batch,), 3.0, dtype=torch.float64)
    sheet = hex_sheet(16, 19, patch_radius=2.1, batch_size=batch, seed=list(range(batch)))
    flat, _ = sens.flat_state(sheet, source(T), fire=FIRE)
    return source, T, flat


def timed(fn, *args, **kw):
    t0 = time.perf_counter()
    out = fn(*args, **kw)
    return out, time.perf_counter() - t0


def run_child(batch: int, steps: int, every: int | None) -> None:
    """One gradient through a run, in this process; prints JSON with the time and peak memory."""
    torch.set_num_threads(1)
    source, T, flat = setup(batch)
    start = add_z_noise(flat, 0.05)
    height = sens.vertex_height(start.vertices_of(start.cell_type == 1))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    (value, grad, _), t = timed(sens.run_gradient, start, source, T, height, steps, 0.05, every)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(json.dumps(dict(seconds=t, setup_mb=before, maxrss_mb=peak, grad=grad.tolist())))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--every", type=int, default=20)
    parser.add_argument("--child", choices=("plain", "checkpoint"), default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        run_child(args.batch, args.steps, None if args.child == "plain" else args.every)
        return
    torch.set_num_threads(1)
    source, T, flat = setup(args.batch)
    seeded = add_z_noise(flat.replace(status=torch.full_like(flat.status, RUNNING)), 1e-2)
    state, _ = sens.refine_equilibrium(relax(seeded, source(T), FIRE), source(T))
    height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
    n_dof = int(state.free.sum() / args.batch)
    print(f"sheet 16x19, batch {args.batch}, {n_dof} free DOFs per tissue (3D state)")
    _, t_force = timed(energy_and_forces, state, source(T))
    print(f"  one energy + force evaluation:          {t_force * 1e3:8.1f} ms")
    for solver in ("dense", "cg"):
        g, t = timed(sens.equilibrium_gradient, state, source, T, height, sens.SolveConfig(solver))
        print(f"  equilibrium gradient dh/dT, {solver:5s}:      {t:8.2f} s  ({g.work.hessians} Hessian, "
              f"{g.work.hvps} HVPs)  dh/dT = {[round(v, 8) for v in g.grad.tolist()]}")
    e, t = timed(sens.eigenvalue_gradient, flat, source, T)
    print(f"  eigenvalue gradient dλ_m/dT (flat):     {t:8.2f} s  ({e.work.hessians} Hessians, {e.work.hvps} HVPs)")
    for mode in ("plain", "checkpoint"):
        cmd = [sys.executable, __file__, "--child", mode, "--batch", str(args.batch), "--steps", str(args.steps),
               "--every", str(args.every)]
        out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        res = json.loads(out.strip().splitlines()[-1])
        print(f"  through {args.steps} Euler steps, {mode:10s}: {res['seconds']:8.2f} s, peak RSS "
              f"{res['maxrss_mb']:7.0f} MB (after the setup: {res['setup_mb']:.0f} MB), "
              f"dh/dT = {[round(v, 8) for v in res['grad']]}")


if __name__ == "__main__":
    main()
