"""Energy + force evaluation speed against a naive eager baseline, with a profile (issue 12).

For the 304-cell sheet (16 x 19 hexagons, 678 vertices, bending on) it prints, at several
batch sizes and per dtype, the time of one energy+force evaluation of

* ``naive``: the same energy written the plain way in this file (positions gathered onto
  half-edges, vector areas and perimeters summed into cells with ``index_add_``, bending
  gathered per edge, one autograd call);
* ``eager``: ``torchvertex.energy_and_forces`` (fitted loops, incidence-gather backward,
  automatic chunks);
* ``compiled``: the same with ``compile=True`` (the ``torch.compile``-d kernel where the
  measured per-device decision takes it);

timed interleaved in one run (best of several blocks, so that all three see the same load),
then the top ops by self time of one evaluation at batch 256 (``torch.profiler``), the
state bytes per tissue and the peak memory of an evaluation.

    python benchmarks/bench_energy.py                      # CPU, 2 threads, float64 and float32
    python benchmarks/bench_energy.py --device cuda        # on a GPU
    python benchmarks/bench_energy.py --batches 1 64 --dtypes float64 --no-compile   # quick look
"""

from __future__ import annotations

import argparse
import importlib
import json
import subprocess
import sys
import time

import torch
from torch.profiler import ProfilerActivity, profile

import torchvertex as tv

energy_module = importlib.import_module("torchvertex.energy")


# ------------------------------------------------------------------ naive baseline
def naive_setup(t: tv.Tissue, p: tv.Params) -> dict:
    """Index tables of the naive baseline (half-edge form, no padded loops)."""
    origin, face = t.origin.long(), t.face.long()
    H = origin.shape[1]
    twin = torch.arange(H, device=origin.device) ^ 1
    ef = t.edge_faces.long()
    return dict(origin=origin, trgt=origin[:, twin], face=face.clamp_min(0)[0], inner=face >= 0,
                ef=ef, interior=(ef >= 0).all(-1), C=t.n_cells, a=p.a, b=p.b, A0=p.A0, sigma=p.sigma, c=p.c)


def naive_energy(x: torch.Tensor, s: dict) -> torch.Tensor:
    """``[B]`` E of docs/physics.md §1 by half-edge gathers and ``index_add_`` (every tissue shares
    one topology, as in the benchmark sheet)."""
    B, C = x.shape[0], s["C"]
    xs = x.gather(1, s["origin"].unsqueeze(-1).expand(-1, -1, 3))
    xt = x.gather(1, s["trgt"].unsqueeze(-1).expand(-1, -1, 3))
    m = s["inner"].to(x.dtype)
    va = x.new_zeros(B, C, 3).index_add_(1, s["face"], 0.5 * torch.linalg.cross(xs, xt) * m.unsqueeze(-1))
    length = torch.linalg.vector_norm(xt - xs, dim=-1)
    perimeter = x.new_zeros(B, C).index_add_(1, s["face"], length * m)
    area = torch.linalg.vector_norm(va, dim=-1)
    normal = va / area.unsqueeze(-1)
    e = (s["a"] * (area - s["A0"]) ** 2 + s["b"] * perimeter**2).sum(-1) + (s["sigma"] * length[:, ::2]).sum(-1)
    ef = s["ef"].clamp_min(0)
    na = normal.gather(1, ef[..., 0].unsqueeze(-1).expand(-1, -1, 3))
    nb = normal.gather(1, ef[..., 1].unsqueeze(-1).expand(-1, -1, 3))
    return e + (s["c"] * (1 - (na * nb).sum(-1)) * s["interior"]).sum(-1)


def naive_energy_and_forces(x: torch.Tensor, s: dict) -> tuple[torch.Tensor, torch.Tensor]:
    x = x.detach().requires_grad_(True)
    e = naive_energy(x, s)
    (g,) = torch.autograd.grad(e.sum(), x)
    return e.detach(), -g


# ------------------------------------------------------------------ timing
def _sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def interleaved(fns: dict, device: str, blocks: int = 10, block_time: float = 0.15) -> dict[str, float]:
    """Seconds per call of each function: best of ``blocks`` blocks, the functions taking turns
    block by block so that all of them see the same machine load."""
    for fn in fns.values():
        fn()
    best = {k: float("inf") for k in fns}
    for _ in range(blocks):
        for k, fn in fns.items():
            _sync(device)
            n, t0 = 0, time.perf_counter()
            while n < 2 or time.perf_counter() - t0 < block_time:
                fn()
                n += 1
            _sync(device)
            best[k] = min(best[k], (time.perf_counter() - t0) / n)
    return best


def sheet(batch: int, dtype: torch.dtype, device: str) -> tuple[tv.Tissue, tv.Params]:
    t = tv.hex_sheet(16, 19, batch_size=batch, z_noise=0.02, seed=list(range(batch)), dtype=dtype, device=device)
    return t, tv.Params(c=0.03)


def check_agreement(dtype: torch.dtype, device: str) -> float:
    """Largest force difference between torchvertex and the naive baseline (batch 4)."""
    t, p = sheet(4, dtype, device)
    _, f0 = tv.energy_and_forces(t, p)
    _, f1 = naive_energy_and_forces(t.x, naive_setup(t, p))
    return float((f0 - f1).abs().max())


# ------------------------------------------------------------------ profile
def profile_table(batch: int, device: str, compile: bool, rows: int = 12) -> str:
    """Top ops by self time of a few evaluations at ``batch`` (float64)."""
    t, p = sheet(batch, torch.float64, device)
    for _ in range(2):
        tv.energy_and_forces(t, p, compile=compile)
    acts = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.startswith("cuda") else [])
    with profile(activities=acts) as prof:
        for _ in range(3):
            tv.energy_and_forces(t, p, compile=compile)
        _sync(device)
    key = "self_cuda_time_total" if device.startswith("cuda") else "self_cpu_time_total"
    return prof.key_averages().table(sort_by=key, row_limit=rows, max_name_column_width=48)


def naive_profile_table(batch: int, device: str, rows: int = 8) -> str:
    t, p = sheet(batch, torch.float64, device)
    s = naive_setup(t, p)
    naive_energy_and_forces(t.x, s)
    with profile() as prof:
        for _ in range(3):
            naive_energy_and_forces(t.x, s)
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows, max_name_column_width=48)


# ------------------------------------------------------------------ memory
def state_bytes(t: tv.Tissue) -> float:
    """Bytes of every tensor of the state, per tissue."""
    total = sum(v.numel() * v.element_size() for v in vars(t).values() if isinstance(v, torch.Tensor))
    return total / t.batch_size


def peak_eval_bytes(batch: int, dtype: str, chunk: str) -> float:
    """Peak resident memory of one evaluation per tissue above the state, in a fresh process
    (Linux: VmHWM after resetting it through /proc/self/clear_refs)."""
    code = f"""
import torch, torchvertex as tv
torch.set_num_threads(1)
t = tv.hex_sheet(16, 19, batch_size={batch}, z_noise=0.02, dtype=torch.{dtype})
p = tv.Params(c=0.03)
tv.energy_and_forces(t.select([0]), p)
tv.energy_and_forces(t, p, chunk_size={chunk})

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


def memory_report(device: str) -> None:
    t, _ = sheet(4, torch.float64, "cpu")
    per = state_bytes(t)
    print(f"\nstate per tissue (positions, half-edges, padded loops, masks, clocks, T1 counters; float64, "
          f"{t.n_cells} cells): {per / 1e3:.1f} kB")
    big = tv.hex_sheet(15, 20, batch_size=2)
    per300 = state_bytes(big)
    n = 100_000
    print(f"300-cell sheet ({big.n_cells} cells, {big.n_vertices} vertices): {per300 / 1e3:.1f} kB per tissue; "
          f"10^5 tissues: {per300 * n / 1e9:.1f} GB of state")
    if device == "cpu":
        for chunk in ("None", "256"):
            peak = peak_eval_bytes(256, "float64", chunk)
            print(f"peak memory of one energy+force evaluation above the state, batch 256, chunk_size={chunk}: "
                  f"{peak / 1e3:.0f} kB per tissue")
        print("(10^5 tissues on an 80 GB GPU: the state above plus one chunk of intermediates; chunk_size=None "
              "bounds a chunk's loop array by energy.CHUNK_BYTES['cuda'])")


# ------------------------------------------------------------------ main
def run_table(args: argparse.Namespace) -> list[dict]:
    rows = []
    for dname in args.dtypes:
        dtype = getattr(torch, dname)
        print(f"{dname}: largest |f_torchvertex - f_naive| = {check_agreement(dtype, args.device):.2e}", flush=True)
        for B in args.batches:
            t, p = sheet(B, dtype, args.device)
            s = naive_setup(t, p)
            fns = {"naive": lambda t=t, s=s: naive_energy_and_forces(t.x, s),
                   "eager": lambda t=t, p=p: tv.energy_and_forces(t, p)}
            if not args.no_compile:
                fns["compiled"] = lambda t=t, p=p: tv.energy_and_forces(t, p, compile=True)
            sec = interleaved(fns, args.device, blocks=args.blocks)
            row = {"dtype": dname, "batch": B, **{f"{k}_ms": v * 1e3 for k, v in sec.items()}}
            best = min(v for k, v in sec.items() if k != "naive")
            row["speedup"] = sec["naive"] / best
            row["vertex_evals_per_s"] = B * t.n_vertices / best
            rows.append(row)
            print(json.dumps({k: (round(v, 4) if isinstance(v, float) else v) for k, v in row.items()}), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64, 256, 1024])
    ap.add_argument("--dtypes", nargs="+", default=["float64", "float32"])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--blocks", type=int, default=10, help="timing blocks per function (best of)")
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument("--no-profile", action="store_true")
    ap.add_argument("--json", default=None, help="also write the rows to this JSON file")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, device {args.device}, threads {torch.get_num_threads()}")
    if not args.no_profile:
        print("\nprofile, naive baseline, batch 256 (top ops by self time):")
        print(naive_profile_table(256, args.device))
        print("profile, torchvertex eager, batch 256:")
        print(profile_table(256, args.device, compile=False))
        if not args.no_compile:
            print("profile, torchvertex compile=True, batch 256:")
            print(profile_table(256, args.device, compile=True))
    rows = run_table(args)
    print("\n| dtype | batch | naive ms | eager ms | compiled ms | naive / best | vertex-evals/s (best) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['dtype']} | {r['batch']} | {r['naive_ms']:.3g} | {r['eager_ms']:.3g} | "
              f"{r.get('compiled_ms', float('nan')):.3g} | {r['speedup']:.1f}x | {r['vertex_evals_per_s']:.3g} |")
    print("\nmeasured compile decisions (device, dtype, chunk, shapes -> compiled faster):")
    for k, v in energy_module.compile_decisions().items():
        print(f"  {k[0]} {k[1]} chunk {k[2]}: {'compiled' if v else 'eager'}")
    memory_report(args.device)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)


if __name__ == "__main__":
    main()
