"""Where does a budding tissue's trajectory start to depend on its batch? (issue 12, item 4)

``python benchmarks/locate_batch_dependence.py [N] [--runner-finish]`` steps the budding job of
``check_batch_invariance.py`` (DESIGN.md §8 sheet, f = 0.5, T = 5.5, c = 0) in two batches
side by side, seed 1 with its 2D twin (batch of 2) and seeds 0–3 with their twins (batch of
8), one step at a time through the phases of :func:`torchvertex.dynamics.integrate` (without
the runner), and compares seed 1's 3D tissue after every phase. It prints the first step and
phase at which the two differ, with the status of every tissue of the larger batch at that
moment (and when each of them stopped). ``--runner-finish`` also repeats, when a tissue of
the larger batch stops, what the runner does for a finished tissue (an evaluation of the
finished sub-batch), to see whether that is what touches the others.
"""

from __future__ import annotations

import argparse
import dataclasses

import torch

from torchvertex import dynamics
from torchvertex.config import SheetConfig
from torchvertex.dynamics import RunState
from torchvertex.studies import budding
from torchvertex.tissue import RUNNING


def job(n_seeds: int, seed0: int, steps: int):
    base = budding.Config()
    cfg = budding.Config(T=(5.5,), seed=seed0, n_seeds=n_seeds, c=0.0, f=0.5, compare_2d=True,
                         tissue=SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16),
                         dynamics=dataclasses.replace(base.dynamics, t_max=40.0, max_steps=steps, check_every=50))
    ens = budding.ensemble_of(cfg)
    return cfg, ens


class Side:
    """One batch stepping through the phases of ``dynamics._advance``."""

    def __init__(self, cfg, ens) -> None:
        self.cfg, self.source, self.topo = cfg.dynamics, ens.source, ens.topology
        state = RunState.start(ens.tissue, self.cfg)
        self.tissue, self.stiffness = state.tissue, state.stiffness
        self.params = dynamics.resolve_params(self.source, self.tissue)
        self.e, self.f, self.v, amin = dynamics.evaluate(self.tissue, self.params, self.cfg)
        self.tissue = dynamics.check_status(self.tissue, self.e, self.f, self.cfg, amin)
        self.topo.sync(0)

    def phases(self, n: int):
        """Generator: one step ``n``, yielding (phase name, tissue) after each phase."""
        cfg = self.cfg
        x_old, v_old = self.tissue.x, self.v
        self.tissue, accept, params = dynamics.step(self.tissue, self.source, cfg,
                                                    state=(self.params, self.e, self.f, self.v),
                                                    stiffness=torch.nan_to_num(self.stiffness, nan=0.0))
        yield "integrator step", self.tissue
        stepped = self.tissue
        self.tissue = self.topo(self.tissue, params)
        smooth = accept & ~dynamics._topology_changed(stepped, self.tissue)
        yield "topology pass", self.tissue
        self.params = dynamics.resolve_params(self.source, self.tissue)
        self.e, self.f, self.v, amin = dynamics.evaluate(self.tissue, self.params, cfg)
        yield "evaluate (forces)", self.f
        lam = dynamics.stiffness_estimate(x_old, v_old, self.tissue.x, self.v)
        self.stiffness = torch.where(smooth | torch.isnan(self.stiffness), lam, self.stiffness)
        yield "stiffness estimate", self.stiffness
        self.tissue = dynamics.check_status(self.tissue, self.e, self.f, cfg, amin)
        yield "check_status", self.tissue


def describe(a, b, ra: int, rb: int, ta, tb) -> str:
    """Where two per-tissue results differ: the largest difference, NaNs, the vertices."""
    if not isinstance(a, torch.Tensor):
        names = [k for k in ("x", "t", "dt", "next", "status", "n_t1") if not torch.equal(getattr(a, k)[ra],
                                                                                        getattr(b, k)[rb])]
        return f"fields {names}"
    u, v = a[ra], b[rb]
    nan = int(torch.isnan(u).sum()), int(torch.isnan(v).sum())
    diff = (u - v).abs()
    if u.dim() < 2:
        return f"{float(u):.17g} against {float(v):.17g}"
    rows = torch.nonzero((diff > 0).any(-1) | (torch.isnan(u) != torch.isnan(v)).any(-1)).flatten().tolist()
    alive = ta.vertex_alive[ra][rows].tolist() if len(rows) else []
    return (f"largest |difference| {float(diff.nan_to_num(0).max()):.3g}, NaNs {nan}, vertices {rows[:8]} "
            f"(alive {alive[:8]}), loop widths {ta.sides.max().item()} / {tb.sides.max().item()}")


def same(a, b) -> bool:
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("x", "t", "dt", "next", "status", "n_t1"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("steps", type=int, nargs="?", default=4800)
    ap.add_argument("--runner-finish", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    small, big = Side(*job(1, 1, args.steps)), Side(*job(4, 0, args.steps))
    row_small, row_big = 0, 1  # seed 1, 3D, in either batch
    stopped_at: dict[int, int] = {}
    for n in range(1, args.steps + 1):
        for (phase, a), (_, b) in zip(small.phases(n), big.phases(n)):
            if isinstance(a, torch.Tensor):
                ok = torch.equal(a[row_small], b[row_big])
            else:
                ok = same(a.select([row_small]), b.select([row_big]))
            if not ok:
                status = big.tissue.status.tolist()
                print(f"difference at step {n}, after the {phase}; t = {float(big.tissue.t[row_big]):.4f}; "
                      f"statuses of the batch of 8: {status}; stop steps so far: {stopped_at}; "
                      f"{describe(a, b, row_small, row_big, small.tissue, big.tissue)}", flush=True)
                if phase in ("integrator step", "topology pass"):
                    return
        for k in range(big.tissue.batch_size):
            if k not in stopped_at and int(big.tissue.status[k]) != RUNNING:
                stopped_at[k] = n
                print(f"step {n}: tissue {k} of the batch of 8 stopped (status {int(big.tissue.status[k])}, "
                      f"t = {float(big.tissue.t[k]):.4f})", flush=True)
                if args.runner_finish:
                    sub = big.tissue.select([k])
                    p = dynamics.resolve_params(big.source.select([k]), sub)
                    dynamics.evaluate(sub, p, big.cfg)
        if int((small.tissue.status == RUNNING).sum()) == 0:
            break
        if n % 500 == 0:
            print(f"step {n}: equal so far (t = {float(big.tissue.t[row_big]):.3f}, "
                  f"T1s {int(big.tissue.n_t1[row_big])})", flush=True)
    print(f"no difference in {n} steps; stop steps of the batch of 8: {stopped_at}")


if __name__ == "__main__":
    main()
