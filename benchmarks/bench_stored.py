"""The compiled energy kernel with its gathered loop positions stored once or inlined.

Inductor inlines the gather ``x -> loop positions`` into each consumer, so every use of a
position in the forward and backward becomes a lane-by-lane indirect load from the
vertices; ``kernels.stored`` makes it write the positions once into a buffer instead
(twelfth round, README "Speed and memory"). Both compiled kernels run here in one process,
taking turns in timed blocks (best of each), on the budding job's own state (the
benchmark's budding config run for ``--budding-steps`` compiled steps, its last kernel
call captured) and on the energy benchmark's 304-cell sheet. A last line times the stored
kernel on the budding state at its full width and with the loops cut to 7 entries (6
sides; the forces of the wider cells are then wrong): what the widest cell's padding costs.
``_grad_inlined`` is ``energy._energy_grad`` written out without ``stored`` (a module
global patched at trace time would be guarded on and retraced).

    python benchmarks/bench_stored.py --threads 1
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from pathlib import Path

import torch

import torchvertex as tv
from torchvertex.kernels import gather_rows, sum_incident

energy_module = importlib.import_module("torchvertex.energy")


def _grad_inlined(x: torch.Tensor, *args: object) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``energy._energy_grad`` (with the vertex incidence) without ``stored``: the gather
    left for inductor to inline into its consumers."""
    loops, vinc = args[0], args[1]
    B, K1, C = loops.shape

    def total_on_loops(xl: torch.Tensor) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        e, min_area = energy_module._kernel_on_loops(xl.view(B, 3, K1, C), *args[2:])
        return e.sum(), (e, min_area)

    xl = gather_rows(x.transpose(1, 2), loops.view(B, K1 * C), columns=True)
    g, (e, min_area) = torch.func.grad(total_on_loops, has_aux=True)(xl)
    forces = -sum_incident(g, vinc, columns=True).transpose(1, 2)
    return e, forces if torch.finfo(x.dtype).bits < 64 else forces.contiguous(), min_area


def budding_state(steps: int) -> tuple[torch.Tensor, tuple]:
    """Positions and kernel arguments of the budding benchmark's last compiled kernel call
    after ``steps`` steps (32 tissues, their last chunk)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_budding import job

    from torchvertex.studies import budding

    seen = {}
    run = energy_module._run_compiled

    def spy(fn, x, args):
        if fn.__name__ == "_energy_grad_any_width":
            seen["call"] = (x, args)
        return run(fn, x, args)

    energy_module._run_compiled = spy
    try:
        budding.run(job(steps, 16, True))
    finally:
        energy_module._run_compiled = run
    return seen["call"]


def cut(args: tuple, entries: int) -> tuple:
    """The dynamic-width kernel arguments with the loops cut to ``entries`` closed entries."""
    loops, vinc, mask, wsig, a, b, A0, c, hface, finc, interior = args
    k = entries - 1
    C = loops.shape[2]
    vinc = torch.where(vinc >= entries * C, entries * C, vinc)
    out = (loops[:, :entries], vinc, mask[:, :k], wsig[:, :k], a, b, A0, c, hface, finc[:, :k], interior)
    return energy_module._mark_dynamic(out, True)


def compare(x: torch.Tensor, cases: dict, blocks: int, block_time: float) -> dict[str, float]:
    """Best ms per call of each ``name -> (compiled function, args)``, taking turns."""
    x = x.detach()
    torch._dynamo.maybe_mark_dynamic(x, 0)
    for f, a in cases.values():
        f(x, *a)
    best = dict.fromkeys(cases, float("inf"))
    for _ in range(blocks):
        for name, (f, a) in cases.items():
            t0, n = time.perf_counter(), 0
            while time.perf_counter() - t0 < block_time:
                f(x, *a)
                n += 1
            best[name] = min(best[name], (time.perf_counter() - t0) / n * 1e3)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--blocks", type=int, default=10, help="timed blocks per function (best of)")
    ap.add_argument("--block-time", type=float, default=0.3, help="seconds per block")
    ap.add_argument("--budding-steps", type=int, default=600)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    opts = energy_module.COMPILE_OPTIONS
    stored = torch.compile(energy_module._energy_grad, dynamic=None, options=opts)
    inlined = torch.compile(_grad_inlined, dynamic=None, options=opts)
    print(f"torch {torch.__version__}, {args.threads} thread(s), float64, bending on\n")
    print("| state | loops `[B, K + 1, C]` | stored, ms | inlined, ms | inlined / stored | same bits |")
    print("|---|---|---|---|---|---|")
    sheet = tv.hex_sheet(16, 19, batch_size=48, z_noise=0.02, seed=list(range(48)))
    p = tv.Params(c=0.03)
    states = [("304-cell sheet", sheet.x, energy_module._kernel_args(sheet, p.resolve(sheet), with_incidence=True))]
    x, kargs = budding_state(args.budding_steps)
    states.append((f"budding, {args.budding_steps} steps", x, kargs))
    for name, x, kargs in states:
        same = all(torch.equal(u, v) for u, v in zip(stored(x, *kargs), inlined(x, *kargs)))
        r = compare(x, {"stored": (stored, kargs), "inlined": (inlined, kargs)}, args.blocks, args.block_time)
        shape = "x".join(str(s) for s in kargs[0].shape)
        print(f"| {name} | {shape} | {r['stored']:.3f} | {r['inlined']:.3f} | {r['inlined'] / r['stored']:.2f}x "
              f"| {same} |", flush=True)
    x, kargs = states[-1][1:]
    narrow = cut(kargs, 7)
    r = compare(x, {"full width": (stored, kargs), "cut to 7": (stored, narrow)}, args.blocks, args.block_time)
    print(f"\nbudding state, stored kernel: loops as wide as the widest cell ({kargs[0].shape[1]} entries) "
          f"{r['full width']:.3f} ms, cut to 7 entries {r['cut to 7']:.3f} ms "
          f"({r['full width'] / r['cut to 7']:.2f}x; timing only, wide cells' forces wrong)")


if __name__ == "__main__":
    main()
