"""Where the time of a dynamics step goes (issue 12): energy, update, status checks, topology.

Runs :func:`torchvertex.simulate` on the default budding job's batch (the ``python -m
torchvertex`` config: 10 x 11 sheet, 24 tissues, T1 pass on) for a fixed number of steps,
with every phase of the loop wrapped in a timer, and prints ms per step and the share of
each phase, the tissue-steps/s, and the top ops by self time of the whole step.

    python benchmarks/bench_step.py                       # 2 threads, 400 steps
    python benchmarks/bench_step.py --steps 200 --compile # with the compiled energy
    python benchmarks/bench_step.py --device cuda
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections import defaultdict

import torch
from torch.profiler import profile

from torchvertex import dynamics
from torchvertex.config import SheetConfig
from torchvertex.studies import budding

PHASES = ("evaluate", "step", "check_status", "stiffness_estimate", "resolve_params", "_topology_changed",
          "record_row")


def default_job(device: str, steps: int, compile: bool) -> budding.Config:
    """The default budding job of ``conf/experiment/budding.yaml`` (steps capped)."""
    dyn = dataclasses.replace(budding._default_dynamics(), t_max=40.0, max_step=0.03, dt_max=0.03,
                              max_steps=steps, compile=compile)
    return budding.Config(T=(1.0, 2.0, 4.5, 8.0), n_seeds=3, c=0.0, f=0.5, device=device,
                          tissue=SheetConfig(nx=10, ny=11, patch_radius=2.1, z_noise=0.3), dynamics=dyn)


def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed_phases(device: str) -> tuple[dict[str, float], list]:
    """Wrap the phases of :mod:`torchvertex.dynamics` in timers; returns the totals and a list
    of (name, original) to restore."""
    totals: dict[str, float] = defaultdict(float)
    saved = []
    for name in PHASES:
        fn = getattr(dynamics, name)
        saved.append((name, fn))

        def wrapped(*a, _fn=fn, _name=name, **k):
            _sync(device)
            t0 = time.perf_counter()
            out = _fn(*a, **k)
            _sync(device)
            totals[_name] += time.perf_counter() - t0
            return out

        setattr(dynamics, name, wrapped)
    return totals, saved


def run(cfg: budding.Config, device: str, prof: bool) -> None:
    tissue, pat, _ = budding.build(cfg)
    topo = cfg.topology.build(cfg.dynamics.mobility, pat, patch="patch")
    warm = dataclasses.replace(cfg.dynamics, max_steps=20)
    dynamics.simulate(tissue, pat, warm, topology=cfg.topology.build(cfg.dynamics.mobility, pat, patch="patch"))
    totals, saved = timed_phases(device)
    topo_time = [0.0]

    def topology(t, p):
        _sync(device)
        t0 = time.perf_counter()
        out = topo(t, p)
        _sync(device)
        topo_time[0] += time.perf_counter() - t0
        return out

    t0 = time.perf_counter()
    res = dynamics.simulate(tissue, pat, cfg.dynamics, topology=topology)
    wall = time.perf_counter() - t0
    for name, fn in saved:
        setattr(dynamics, name, fn)
    totals["topology pass"] = topo_time[0]
    n = res.steps
    print(f"batch {tissue.batch_size} x {tissue.n_cells} cells, {n} steps, {wall:.2f} s wall, "
          f"{n * tissue.batch_size / wall:.0f} tissue-steps/s (batch kept whole, no compaction)")
    print("\n| phase | ms / step | share of the step |")
    print("|---|---|---|")
    for name, sec in sorted(totals.items(), key=lambda kv: -kv[1]):
        print(f"| {name} | {sec / n * 1e3:.3f} | {100 * sec / wall:.1f} % |")
    rest = wall - sum(totals.values())
    print(f"| rest of the loop | {rest / n * 1e3:.3f} | {100 * rest / wall:.1f} % |")
    if prof:
        short = dataclasses.replace(cfg.dynamics, max_steps=50)
        with profile() as p:
            dynamics.simulate(tissue, pat, short, topology=cfg.topology.build(cfg.dynamics.mobility, pat,
                                                                              patch="patch"))
        print("\nprofile of 50 steps (top ops by self time):")
        print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=15, max_name_column_width=48))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--no-profile", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}, "
          f"compile {args.compile}")
    run(default_job(args.device, args.steps, args.compile), args.device, not args.no_profile)


if __name__ == "__main__":
    main()
