"""Cost of the outputs: recording a trajectory during a run, and rendering a large sheet.

    python benchmarks/bench_outputs.py [--steps 600] [--batch 4] [--repeats 3]

1. Slowdown of :func:`torchvertex.simulate` on a 16 x 19 sheet (304 cells, a cable
   around a 14-cell patch) from recording one frame every 100 steps with
   :class:`torchvertex.trajectory.TrajectoryWriter` (target: at most 10 %). Runs with
   and without the writer alternate; the minimum of each is compared, and the time spent
   inside the writer is reported too (less sensitive to a shared machine).
2. Time to render a ~1000-cell buckled 3D sheet to an 800 x 600 PNG with
   :func:`torchvertex.render.plot_tissue_3d` (target: under 5 s).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch

import torchvertex as tv
from torchvertex import render
from torchvertex.trajectory import TrajectoryWriter


class _TimedWriter:
    """Wraps a writer and adds up the wall time spent in it."""

    def __init__(self, writer: TrajectoryWriter) -> None:
        self.writer, self.seconds, self.frames = writer, 0.0, 0

    def __call__(self, tissue: tv.Tissue, step: int) -> None:
        t0 = time.perf_counter()
        n = self.writer.n_frames
        self.writer(tissue, step)
        self.frames += self.writer.n_frames - n
        self.seconds += time.perf_counter() - t0


def bench_recording(steps: int, batch: int, repeats: int) -> None:
    tissue = tv.hex_sheet(16, 19, patch_radius=2.1, z_noise=0.01, batch_size=batch, seed=list(range(batch)))
    pattern = tv.Pattern.build(("outside", "patch"), tension={("outside", "patch"): 2.5}).expand(batch)
    cfg = tv.DynamicsConfig(t_max=1e9, force_tol=1e-14, max_steps=steps, check_every=100)
    tv.simulate(tissue, pattern, tv.DynamicsConfig(max_steps=20, check_every=10))  # warm-up
    base, rec, base_cpu, rec_cpu, inside, frames = [], [], [], [], [], 0
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            t0, c0 = time.perf_counter(), time.process_time()
            tv.simulate(tissue, pattern, cfg)
            base.append(time.perf_counter() - t0)
            base_cpu.append(time.process_time() - c0)
            path = Path(tmp) / f"run{r}.h5"
            with TrajectoryWriter(path, every=100, source=pattern, mode="w") as writer:
                hook = _TimedWriter(writer)
                t0, c0 = time.perf_counter(), time.process_time()
                tv.simulate(tissue, pattern, cfg, on_check=hook)
                rec.append(time.perf_counter() - t0)
                rec_cpu.append(time.process_time() - c0)
            inside.append(hook.seconds)
            frames = hook.frames
            size = path.stat().st_size
    b, w = min(base), min(rec)
    bc, wc = min(base_cpu), min(rec_cpu)
    print(f"recording: {tissue.n_cells} cells x batch {batch}, {steps} steps, {frames} frames "
          f"({size / 1e6:.2f} MB file)")
    print(f"  run without writer: {b:.3f} s wall, {bc:.3f} s CPU   with writer: {w:.3f} s wall, {wc:.3f} s CPU"
          f"   (min of {repeats})")
    print(f"  slowdown: {100 * (w - b) / b:+.1f} % wall, {100 * (wc - bc) / bc:+.1f} % CPU time "
          "(wall time is noisy on a shared machine)")
    print(f"  time inside the writer: {min(inside) * 1e3:.1f} ms = {100 * min(inside) / b:.2f} % of the run "
          f"({min(inside) / max(frames, 1) * 1e3:.2f} ms per frame)   target <= 10 %")


def bench_render(repeats: int) -> None:
    tissue = tv.hex_sheet(30, 34, patch_radius=4.0)
    x = tissue.x.clone()
    x[..., 2] = 3.0 * torch.exp(-(x[..., 0] ** 2 + x[..., 1] ** 2) / 25.0)
    tissue = tissue.replace(x=x)
    pattern = tv.Pattern.build(("outside", "patch"), tension={("outside", "patch"): 2.0})
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            t0 = time.perf_counter()
            ax = render.plot_tissue_3d(tissue, 0, pattern)
            render.save_figure(ax.figure, Path(tmp) / f"sheet{r}.png", dpi=100)
            times.append(time.perf_counter() - t0)
    print(f"render: {tissue.n_cells}-cell 3D sheet to an 800 x 600 PNG: first {times[0]:.2f} s, "
          f"best {min(times):.2f} s (of {repeats})   target < 5 s")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--steps", type=int, default=600)
    p.add_argument("--batch", type=int, default=4)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    torch.set_num_threads(1)
    bench_recording(args.steps, args.batch, args.repeats)
    bench_render(args.repeats)


if __name__ == "__main__":
    main()
