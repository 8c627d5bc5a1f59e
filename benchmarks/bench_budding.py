"""The budding job's tissue-steps/s, this code against a base checkout, back to back (issue 12).

Runs the Fig. 6 budding job (docs/physics.md §8 sheet, 20 x 23 hexagons, 34-cell patch, f = 0.5,
T = 5.5, c = 0, ``--seeds`` seeds with their 2D twins, T1 storms and T2s) for ``--steps``
steps through :func:`torchvertex.studies.budding.run`, alternately with the code of
``--base`` (a checkout of the base commit, imported through ``PYTHONPATH`` in a subprocess)
and with this checkout, ``--repeats`` times each, ``--threads`` torch threads (one by
default). ``--compile`` runs this checkout with ``dynamics.compile=true`` (the energy
kernel with dynamic widths and its tables, the fused step code, the compiled T1 pass with
its T2 candidates and pinch measures; their compile or cache load counts in the job's
time) and the base with the study's default, eager: the base's compiled kernel recompiled
at every loop width (5x slower); with ``--base-compile`` the base runs compiled too (an
earlier compiled commit against this one). ``--warm`` times a second run of the job in
the same process (both codes), i.e. without the one-off compile. It prints the tissue-steps/s
of every run, the ratio of the best runs (of wall time, and of the process's CPU time, which a loaded
machine disturbs less), whether the two codes give bit-identical final
positions, clocks, counters and event logs, and the profile of this code's job (the share of
the topology pass, and the top ops by self time).

``--junctions paper|resolve`` runs every job under that ``topology.junctions`` (default
``paper``, as ``budding.Config()``; code without the setting, e.g. an old base, ignores
it). ``--junctions both`` (this checkout only, no ``--base``) runs the two policies back to
back in one sitting, alternately, with the same seeds and step budget, and prints for each
its tissue-steps per second of wall and of CPU time, its tissue-steps per tissue and unit
of simulated time (the mean step size's inverse, from the tissues' ``t_end``), the CPU
seconds per tissue and unit of simulated time (the cost of the same physics), its T1s, and
the ratios resolve / paper. The compile choice is the study's default (``dynamics.compile
= None``: by the job's size) unless ``--compile``; it is printed.

    git worktree add /tmp/base 41e3ee5
    python benchmarks/bench_budding.py --base /tmp/base                # 8 tissues, 600 steps
    python benchmarks/bench_budding.py --base /tmp/base --steps 2000   # with T2s
    python benchmarks/bench_budding.py --base /tmp/base --steps 3000 --compile --no-profile
    python benchmarks/bench_budding.py --base /tmp/prev --steps 1000 --compile --base-compile --warm --seeds 16
    PYTHONPATH=/tmp/base python benchmarks/bench_budding.py --repeats 0   # the base code's profile
    python benchmarks/bench_budding.py --junctions both --seeds 8 --steps 2000 --repeats 1 --no-profile
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def job(steps: int, seeds: int, compile: bool, topology_compile: str = "follow", junctions: str = "paper"):
    """The budding config of the benchmark (``max_steps = steps``); ``topology_compile``
    ``on``/``off`` sets ``topology.compile`` (``follow``: the study's default, which follows
    ``dynamics.compile``); ``junctions`` sets ``topology.junctions``. Code without one of
    these settings, e.g. the base, ignores it."""
    from torchvertex.config import SheetConfig
    from torchvertex.studies import budding

    base = budding.Config()
    dyn = dataclasses.replace(base.dynamics, t_max=40.0, max_steps=steps, check_every=50)
    if compile:
        dyn = dataclasses.replace(dyn, compile=True)
    topo = base.topology
    fields = {f.name for f in dataclasses.fields(topo)}
    if topology_compile != "follow" and "compile" in fields:
        topo = dataclasses.replace(topo, compile=topology_compile == "on")
    if "junctions" in fields:
        topo = dataclasses.replace(topo, junctions=junctions)
    return budding.Config(T=(5.5,), seed=0, n_seeds=seeds, c=0.0, f=0.5, compare_2d=True, save_geometry=False,
                          tissue=SheetConfig(nx=20, ny=23, patch_radius=3.1, z_noise=0.1, max_sides=16),
                          dynamics=dyn, topology=topo)


def fingerprint(out: dict) -> dict:
    """Digests of the final state and the event log (equal digests: bit-identical runs)."""
    import numpy as np

    tissue, events = out["tissue"], out["events"]
    digest = {}
    for name in ("x", "t", "n_t1", "n_t2", "status", "origin", "next", "face"):
        digest[name] = hashlib.sha1(np.ascontiguousarray(getattr(tissue, name).cpu().numpy()).tobytes()).hexdigest()
    ev = events.drop(columns=[c for c in ("wall_time",) if c in events.columns])
    digest["events"] = hashlib.sha1(ev.to_csv(index=False).encode()).hexdigest()
    digest["n_events"] = int(len(events))
    digest["kinds"] = {str(k): int(v) for k, v in events["kind"].value_counts().items()}
    return digest


def worker(args: argparse.Namespace) -> None:
    """One job in this process; prints one JSON line (with the number of compile/eager
    timings the process made, :func:`torchvertex.energy.compile_decisions`)."""
    import importlib

    import torch

    torch.set_num_threads(args.threads)
    from torchvertex.studies import budding

    cfg = job(args.steps, args.seeds, args.compile, args.topology_compile, args.junctions)
    resolved = getattr(budding, "resolved", None)  # the study's compile choice (absent in older code)
    decided = None if resolved is None else resolved(cfg)
    choice = "" if decided is None else f"{decided[0].dynamics.compile} ({decided[1]})"
    if args.warm:  # the same job once before, untimed: compiles (or cache loads) and first calls done
        budding.run(cfg)
    t0, c0 = time.perf_counter(), time.process_time()
    out = budding.run(cfg)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    decisions = getattr(importlib.import_module("torchvertex.energy"), "compile_decisions", dict)()
    res = out["results"]
    sim = float(res["t_end"].sum())
    print(json.dumps({"wall": wall, "cpu": cpu, "tissue_steps": int(out["tissue_steps"]), "timings": len(decisions),
                      "tissue_steps_per_second": out["tissue_steps"] / wall,
                      "tissue_steps_per_cpu_second": out["tissue_steps"] / cpu, "steps": int(out["steps"]),
                      "simulated_time": sim, "t_end_median": float(res["t_end"].median()),
                      "n_t1_3d_median": float(res.loc[res["dim"] == 3, "n_t1"].median()),
                      "compile": choice, "digest": fingerprint(out)}))


def _phases(compiled: bool = False):
    """(label, owner, attribute) of the timed parts of a step: the dynamics phases, the
    topology pass and, inside it, its parts (``compiled``: of the compiled step)."""
    import importlib

    from torchvertex import dynamics, outcomes, tissue, topology

    try:  # the energy's engine (inside energy.py in older code)
        energy = importlib.import_module("torchvertex.engine")
    except ImportError:
        energy = importlib.import_module("torchvertex.energy")
    run_compiled = "run_compiled" if hasattr(energy, "run_compiled") else "_run_compiled"

    try:  # the pass's own module (a plain topology.py in older code, with ``_resolve``)
        t1pass = importlib.import_module("torchvertex.topology.t1pass")
    except ImportError:
        t1pass = topology
    kernel = "resolve" if hasattr(t1pass, "resolve") else "_resolve"

    owners = [("evaluate (energy + forces)", dynamics, "evaluate"), ("integrator step", dynamics, "step"),
              ("check_status", dynamics, "check_status"), ("resolve_params", dynamics, "resolve_params"),
              ("stiffness_estimate", dynamics, "stiffness_estimate"), ("_topology_changed", dynamics,
                                                                       "_topology_changed"),
              ("_record", dynamics, "_record"), ("topology pass (all)", topology.T1Pass, "__call__"),
              ("  pass: T1 kernel (resolve)", t1pass, kernel), ("  pass: eligible_edges", t1pass,
                                                                   "eligible_edges"),
              ("  pass: edge_lengths", t1pass, "edge_lengths"), ("  pass: thresholds", topology.T1Pass, "thresholds"),
              ("  pass: detection (compiled)", t1pass, "detect_compiled"),
              ("  pass: T1 kernel (compiled)", t1pass, "resolve_compiled"),
              ("  pass: rows taken (Tissue.select)", tissue.Tissue, "select"),
              ("  pass: rows put back (Tissue.put)", tissue.Tissue, "put"),
              ("  pass: T2 (_extrude)", topology.T1Pass, "_extrude"),
              ("  pass: pinch detection", outcomes.PinchCriterion, "apply"),
              ("  pass: pinch detection (compiled)", t1pass, "pinch_compiled"),
              ("  evaluate: topology tables (_fitted_topology)", energy, "_fitted_topology"),
              ("  evaluate: table comparisons (same_tables)", energy, "same_tables"),
              ("  evaluate: changed rows rebuilt (_update_rows)", energy, "_update_rows"),
              ("    rows compared (_changed_rows)", energy, "_changed_rows"),
              ("    tables of the rows (_tables_call)", energy, "_tables_call"),
              ("  evaluate: arguments built (_build_kernel_args)", energy, "_build_kernel_args"),
              ("  evaluate: chunks cut and narrowed (_chunks)", energy, "_chunks"),
              ("  evaluate: kernel choice (_pick_kernel)", energy, "_pick_kernel"),
              ("  evaluate: compiled kernel calls (run_compiled)", energy, run_compiled)]
    if compiled:  # the fused step (dynamics._fused) calls these inside compiled code: time the calls instead
        owners = [o for o in owners if o[2] not in ("step", "check_status", "stiffness_estimate")]
        owners.insert(1, ("fused step code (euler, settle)", dynamics, "_fused"))
    return [(label, owner, name) for label, owner, name in owners if hasattr(owner, name)]


def profile_job(args: argparse.Namespace) -> None:
    """The phases and top ops of this code's job (shorter: ``--profile-steps``)."""
    import torch
    from torch.profiler import profile

    torch.set_num_threads(args.threads)
    from torchvertex.studies import budding

    cfg = job(args.profile_steps, args.seeds, args.compile, args.topology_compile, args.junctions)
    compiled = args.compile or args.topology_compile == "on"  # warm-up: compile every kernel the job runs
    budding.run(job(args.profile_steps if compiled else 20, args.seeds, args.compile, args.topology_compile,
                    args.junctions))
    spent: dict[str, float] = {}
    calls: dict[str, int] = {}
    saved = []
    from torchvertex import dynamics

    for label, owner, name in _phases(args.compile and hasattr(dynamics, "_fused")):
        fn = getattr(owner, name)
        saved.append((owner, name, fn))
        spent[label], calls[label] = 0.0, 0

        def timed(*a, _fn=fn, _label=label, **k):
            t0 = time.perf_counter()
            out = _fn(*a, **k)
            spent[_label] += time.perf_counter() - t0
            calls[_label] += 1
            return out

        setattr(owner, name, timed)
    t0 = time.perf_counter()
    out = budding.run(cfg)
    wall = time.perf_counter() - t0
    for owner, name, fn in saved:
        setattr(owner, name, fn)
    n = int(out["steps"])
    print(f"\nprofile of this code: {args.profile_steps} steps, {out['tissue_steps']} tissue-steps, {wall:.2f} s, "
          f"{out['tissue_steps'] / wall:.0f} tissue-steps/s (timers on)")
    print("\n| phase | ms / step | calls / step | share of the job |\n|---|---|---|---|")
    for label, sec in spent.items():
        print(f"| {label} | {sec / n * 1e3:.3f} | {calls[label] / n:.2f} | {100 * sec / wall:.1f} % |")
    top = sum(v for k, v in spent.items() if not k.startswith("  "))
    print(f"| rest (loop, runner, outputs) | {(wall - top) / n * 1e3:.3f} | | {100 * (wall - top) / wall:.1f} % |")
    with profile() as p:
        budding.run(cfg)
    print("\ntop ops by self time:")
    print(p.key_averages().table(sort_by="self_cpu_time_total", row_limit=18, max_name_column_width=44))


def spawn(path: Path, args: argparse.Namespace, compile: bool, junctions: str) -> dict:
    """One job in a subprocess: the base code (``path``) runs the study's default config
    (eager: its compiled kernel recompiled at every loop width), this code with ``--compile``
    if given; both under ``topology.junctions = junctions``."""
    threads = str(args.threads)
    env = dict(os.environ, OMP_NUM_THREADS=threads, MKL_NUM_THREADS=threads, PYTHONPATH=str(path))
    cmd = [sys.executable, str(HERE / "bench_budding.py"), "--worker", "--steps", str(args.steps), "--seeds",
           str(args.seeds), "--threads", threads, "--topology-compile", args.topology_compile,
           "--junctions", junctions] + (["--compile"] if compile else []) + (["--warm"] if args.warm else [])
    done = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True, cwd="/")
    return json.loads(done.stdout.strip().splitlines()[-1])


def _line(name: str, r: dict) -> str:
    """One run's figures, for the log."""
    return (f"  {name}: {r['tissue_steps_per_second']:.0f} tissue-steps/s of wall time, "
            f"{r['tissue_steps_per_cpu_second']:.0f} per CPU second ({r['wall']:.1f} s wall, {r['cpu']:.1f} s CPU, "
            f"{r['steps']} steps, {r['tissue_steps']} tissue-steps, simulated time {r['simulated_time']:.1f} "
            f"(median t_end {r['t_end_median']:.2f}), median 3D T1s {r['n_t1_3d_median']:.0f}, events "
            f"{r['digest']['kinds']}, load {os.getloadavg()[0]:.1f})")


def compare_policies(args: argparse.Namespace) -> None:
    """``--junctions both``: ``paper`` and ``resolve`` alternately on this checkout,
    ``args.repeats`` times each (at least once); the table of their best runs and the ratios."""
    runs: dict[str, list[dict]] = {"paper": [], "resolve": []}
    for _ in range(max(args.repeats, 1)):
        for policy in runs:
            r = spawn(HERE.parent, args, args.compile, policy)
            runs[policy].append(r)
            print(_line(policy, r), flush=True)
    print(f"  compile: {runs['paper'][0]['compile'] or 'unknown'}")
    best = {k: max(v, key=lambda r: r["tissue_steps_per_cpu_second"]) for k, v in runs.items()}
    rows = [("tissue-steps / s (wall)", "tissue_steps_per_second", "{:.0f}"),
            ("tissue-steps / CPU s", "tissue_steps_per_cpu_second", "{:.0f}"),
            ("steps of the job", "steps", "{:.0f}"), ("tissue-steps", "tissue_steps", "{:.0f}"),
            ("simulated time, all tissues", "simulated_time", "{:.1f}"),
            ("tissue-steps per tissue and unit time", "steps_per_time", "{:.1f}"),
            ("CPU s per tissue and unit time", "cpu_per_time", "{:.3f}"),
            ("median T1s of a 3D tissue", "n_t1_3d_median", "{:.0f}")]
    for r in best.values():
        r["steps_per_time"] = r["tissue_steps"] / r["simulated_time"]
        r["cpu_per_time"] = r["cpu"] / r["simulated_time"]
    print("\n| (best run by CPU rate) | paper | resolve | resolve / paper |\n|---|---|---|---|")
    for label, key, fmt in rows:
        a, b = best["paper"][key], best["resolve"][key]
        print(f"| {label} | {fmt.format(a)} | {fmt.format(b)} | {b / a:.2f} |" if a else
              f"| {label} | {fmt.format(a)} | {fmt.format(b)} | — |")
    print(f"(load average now {os.getloadavg()[0]:.2f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, required=False, help="checkout of the base commit")
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--profile-steps", type=int, default=300)
    ap.add_argument("--compile", action="store_true",
                    help="dynamics.compile for this code (the energy; the pass follows it); the base runs eager")
    ap.add_argument("--base-compile", action="store_true",
                    help="with --compile, the base runs compiled too: this compiled code against an earlier "
                         "compiled commit")
    ap.add_argument("--threads", type=int, default=1, help="torch threads of each job")
    ap.add_argument("--warm", action="store_true",
                    help="time a second run of the job in its process (both codes): the rate after the one-off "
                         "compile and first calls, as later jobs of a sweep run in one process see it")
    ap.add_argument("--topology-compile", choices=("follow", "on", "off"), default="follow",
                    help="topology.compile: on/off, or follow dynamics.compile (default)")
    ap.add_argument("--junctions", choices=("paper", "resolve", "both"), default="paper",
                    help="topology.junctions of every job; both: the two policies back to back (this checkout "
                         "only)")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        worker(args)
        return
    if args.junctions == "both":
        if args.base is not None:
            ap.error("--junctions both compares the two policies on this checkout; it takes no --base")
        compare_policies(args)
        return
    print(f"budding job: 20 x 23 sheet, f = 0.5, T = 5.5, c = 0, {args.seeds} seeds + 2D twins, {args.steps} steps, "
          f"{args.threads} thread(s); load average {os.getloadavg()[0]:.2f}")
    runs: dict[str, list[dict]] = {"base": [], "this": []}
    for _ in range(args.repeats):
        for name, path in (("base", args.base), ("this", HERE.parent)):
            if name == "base" and path is None:
                continue
            r = spawn(path, args, args.compile and (name == "this" or args.base_compile), args.junctions)
            runs[name].append(r)
            print(f"  {name}: {r['tissue_steps_per_second']:.0f} tissue-steps/s of wall time, "
                  f"{r['tissue_steps_per_cpu_second']:.0f} per CPU second ({r['wall']:.1f} s wall, {r['cpu']:.1f} s "
                  f"CPU, {r['steps']} steps, events {r['digest']['kinds']}, {r['timings']} compile/eager timings in "
                  f"the process, load {os.getloadavg()[0]:.1f})",
                  flush=True)
    best = {k: max(r["tissue_steps_per_second"] for r in v) for k, v in runs.items() if v}
    best_cpu = {k: max(r["tissue_steps_per_cpu_second"] for r in v) for k, v in runs.items() if v}
    print("\n| code | best tissue-steps/s (wall) | best tissue-steps per CPU second |\n|---|---|---|")
    for k, v in best.items():
        print(f"| {k} | {v:.0f} | {best_cpu[k]:.0f} |")
    if runs["base"]:
        print(f"this / base: {best['this'] / best['base']:.2f}x (wall), {best_cpu['this'] / best_cpu['base']:.2f}x "
              f"(CPU time; load average now {os.getloadavg()[0]:.2f})")
        a, b = runs["base"][0]["digest"], runs["this"][0]["digest"]
        same = [k for k in a if a[k] == b[k]]
        differ = [k for k in a if a[k] != b[k]]
        print(f"bit-identical to base: {'yes' if not differ else 'NO'} (equal: {', '.join(same)}"
              + (f"; differ: {', '.join(differ)})" if differ else ")"))
    if not args.no_profile:
        profile_job(args)


if __name__ == "__main__":
    main()
