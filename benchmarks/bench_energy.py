"""Energy + force evaluation speed and memory (issue 2's speed targets).

Prints, for a 304-cell sheet (16 x 19 hexagons, 678 vertices, loops padded to 10 slots),
energy+force evaluations per second and vertex-evaluations per second at several batch
sizes, eager and ``torch.compile``-d (both in chunks of 64 tissues above batch 64), next to a Python loop over
single tissues; then the state size and the peak memory of one evaluation per tissue.

    python benchmarks/bench_energy.py                  # CPU, float64 and float32
    python benchmarks/bench_energy.py --device cuda    # on a GPU
    python benchmarks/bench_energy.py --batches 1 64 --no-compile   # quick look
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import torch

import torchvertex as tv


def timed(fn, min_time: float = 1.0, max_reps: int = 200) -> float:
    """Seconds per call (after two warm-up calls), repeated for about ``min_time``."""
    fn()
    fn()
    sync = torch.cuda.synchronize if torch.cuda.is_available() else (lambda: None)
    sync()
    reps, t0 = 0, time.perf_counter()
    while reps < max_reps and (reps < 3 or time.perf_counter() - t0 < min_time):
        fn()
        reps += 1
    sync()
    return (time.perf_counter() - t0) / reps


def sheet(batch: int, dtype: torch.dtype, device: str) -> tuple[tv.Tissue, tv.Params]:
    t = tv.hex_sheet(16, 19, batch_size=batch, z_noise=0.02, seed=list(range(batch)), dtype=dtype, device=device)
    return t, tv.Params(c=0.03)


def state_bytes(t: tv.Tissue) -> float:
    """Bytes of every tensor of the state, per tissue."""
    total = sum(v.numel() * v.element_size() for v in vars(t).values() if isinstance(v, torch.Tensor))
    return total / t.batch_size


def peak_eval_bytes(batch: int, dtype: str, chunk: int | None) -> float:
    """Peak resident memory of one evaluation per tissue above the state, in a fresh process
    (Linux: VmHWM after resetting it through /proc/self/clear_refs)."""
    code = f"""
import torch, torchvertex as tv
torch.set_num_threads(1)
t = tv.hex_sheet(16, 19, batch_size={batch}, z_noise=0.02, dtype=torch.{dtype})
p = tv.Params(c=0.03)
tv.energy_and_forces(t.select([0]), p)

def rss(field):
    with open('/proc/self/status') as fh:
        return next(int(l.split()[1]) for l in fh if l.startswith(field))

with open('/proc/self/clear_refs', 'w') as fh:  # reset the peak (VmHWM) to the current RSS
    fh.write('5')
base = rss('VmRSS:')
tv.energy_and_forces(t, p, chunk_size={chunk})
print((rss('VmHWM:') - base) * 1024 / {batch})
"""
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256, 1024])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--chunk", type=int, default=64, help="evaluate batches above this size in chunks of it")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}")
    rows = []
    for dname in args.dtypes:
        dtype = getattr(torch, dname)
        single, p = sheet(1, dtype, args.device)
        nv = single.n_vertices
        for B in args.batches:
            t, p = sheet(B, dtype, args.device)
            row = {"dtype": dname, "batch": B}
            chunk = args.chunk if B > args.chunk else None
            eager = timed(lambda t=t, p=p, c=chunk: tv.energy_and_forces(t, p, chunk_size=c))
            row["eager_ms"] = eager * 1e3
            row["eager_vps"] = B * nv / eager
            if not args.no_compile:
                comp = timed(lambda t=t, p=p, c=chunk: tv.energy_and_forces(t, p, compile=True, chunk_size=c))
                row["compiled_ms"] = comp * 1e3
                row["compiled_vps"] = B * nv / comp
            singles = [t.select([k]) for k in range(min(B, 64))]
            loop = timed(lambda s=singles, p=p: [tv.energy_and_forces(x, p) for x in s], min_time=0.5, max_reps=20)
            row["loop_vps"] = len(singles) * nv / loop
            best = max(row.get("compiled_vps", 0.0), row["eager_vps"])
            row["speedup_vs_loop"] = best / row["loop_vps"]
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    print()
    print("| dtype | batch | eager ms/eval | eager vertex-evals/s | compiled ms/eval | compiled vertex-evals/s "
          "| Python loop vertex-evals/s | best / loop |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dtype']} | {r['batch']} | {r['eager_ms']:.3g} | {r['eager_vps']:.3g} | "
              f"{r.get('compiled_ms', float('nan')):.3g} | {r.get('compiled_vps', float('nan')):.3g} | "
              f"{r['loop_vps']:.3g} | {r['speedup_vs_loop']:.1f}x |")
    t, _ = sheet(4, torch.float64, "cpu")
    print(f"\nstate per tissue (positions, topology, masks, clocks; float64): {state_bytes(t) / 1e3:.1f} kB")
    if args.device == "cpu":
        for chunk in (None, args.chunk):
            peak = peak_eval_bytes(256, "float64", chunk)
            print(f"peak memory of one energy+force evaluation, batch 256, chunk {chunk}: "
                  f"{peak / 1e3:.0f} kB per tissue")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
