"""torchvertex against tyssue 1.1.0 on the same mesh: geometry + energy + gradient (issue 12).

A ≈ 300-cell 3D sheet is made by tyssue's own generator (``Sheet.planar_sheet_3d``,
sanitised, vertices perturbed in 3D with a fixed seed) in a subprocess of tyssue's venv,
which also times ``SheetGeometry.update_all`` + ``model.compute_energy`` +
``compute_gradient`` (best of several blocks) of tyssue's planar vertex model (effectors
``LineTension``, ``FaceContractility``, ``FaceAreaElasticity``). The same vertices and faces are loaded into
torchvertex with ``Tissue.from_polygons``, with parameters set so that both energies are
the same function (``a = K_A / 2``, ``b = Γ / 2``, ``σ`` = the half-edge tensions summed
over an edge; no bending, which that model lacks), and timed at batch 1 and
256. The energies of both are compared on the flat sheet (tyssue triangulates faces about
their centroid, exact only for planar faces).

    /work/shared/tools/install_tyssue.sh /work/tyssue-env      # once, about 3 minutes
    python benchmarks/bench_tyssue.py --tyssue-python /work/tyssue-env/venv/bin/python
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import time

import torch

import torchvertex as tv

TYSSUE_SCRIPT = r"""
import json, sys, time, warnings
warnings.filterwarnings("ignore")
import numpy as np
from tyssue import Sheet, SheetGeometry
from tyssue.dynamics import effectors, model_factory

model = model_factory([effectors.LineTension, effectors.FaceContractility, effectors.FaceAreaElasticity])

nx, ny, amp, flat, blocks = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]), sys.argv[4] == "1", int(sys.argv[5])
sheet = Sheet.planar_sheet_3d("bench", nx, ny, 1.0, 1.0)
sheet.sanitize()
sheet.update_specs(model.specs, reset=True)
sheet.get_opposite()
rng = np.random.default_rng(0)
d = rng.uniform(-amp, amp, (sheet.Nv, 3))
if flat:
    d[:, 2] = 0.0
sheet.vert_df[["x", "y", "z"]] += d
SheetGeometry.update_all(sheet)
sheet.face_df["area_elasticity"] = 2.0
sheet.face_df["prefered_area"] = float(sheet.face_df["area"].mean())
sheet.face_df["contractility"] = 0.2
sheet.edge_df["line_tension"] = np.where(sheet.edge_df["opposite"] >= 0, 1.0, 2.0)  # energy: Λ l / 2

def once():
    SheetGeometry.update_all(sheet)
    e = model.compute_energy(sheet)
    g = model.compute_gradient(sheet)
    return e, g

e, g = once()
best = float("inf")
for _ in range(blocks):
    n, t0 = 0, time.perf_counter()
    while n < 3 or time.perf_counter() - t0 < 0.4:
        once()
        n += 1
    best = min(best, (time.perf_counter() - t0) / n)
ed = sheet.edge_df
faces = []
for f, grp in ed.groupby("face"):
    nxt = dict(zip(grp["srce"].to_numpy().tolist(), grp["trgt"].to_numpy().tolist()))
    start = next(iter(nxt))
    loop, v = [start], nxt[start]
    while v != start:
        loop.append(v)
        v = nxt[v]
    faces.append(loop)
verts = sheet.vert_df[["x", "y", "z"]].to_numpy()
index = {v: i for i, v in enumerate(sheet.vert_df.index.tolist())}
faces = [[index[v] for v in loop] for loop in faces]
print(json.dumps({"energy": float(e), "seconds": best, "vertices": verts.tolist(), "faces": faces,
                  "A0": float(sheet.face_df["prefered_area"].iloc[0]), "Nf": int(sheet.Nf), "Nv": int(sheet.Nv)}))
"""


def tyssue_run(python: str, nx: int, ny: int, amp: float, flat: bool, blocks: int) -> dict:
    out = subprocess.run([python, "-c", TYSSUE_SCRIPT, str(nx), str(ny), str(amp), "1" if flat else "0", str(blocks)],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def to_torchvertex(mesh: dict, batch: int) -> tuple[tv.Tissue, tv.Params]:
    t = tv.Tissue.from_polygons(mesh["vertices"], mesh["faces"], batch_size=batch)
    return t, tv.Params(a=1.0, b=0.1, sigma=1.0, A0=mesh["A0"], c=0.0)


def best_time(fn, blocks: int = 5, block_time: float = 0.4) -> float:
    fn()
    fn()
    best = float("inf")
    for _ in range(blocks):
        n, t0 = 0, time.perf_counter()
        while n < 2 or time.perf_counter() - t0 < block_time:
            fn()
            n += 1
        best = min(best, (time.perf_counter() - t0) / n)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tyssue-python", default=os.environ.get("TYSSUE_PYTHON", "/work/tyssue-env/venv/bin/python"))
    ap.add_argument("--nx", type=int, default=18)
    ap.add_argument("--ny", type=int, default=18)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--blocks", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    flat = tyssue_run(args.tyssue_python, args.nx, args.ny, 0.1, True, 1)
    t, p = to_torchvertex(flat, 1)
    e_tv = float(tv.energy(t, p))
    print(f"flat perturbed sheet, {flat['Nf']} cells, {flat['Nv']} vertices: energy tyssue {flat['energy']:.10g}, "
          f"torchvertex {e_tv:.10g}, relative difference {abs(e_tv - flat['energy']) / abs(flat['energy']):.1e}")
    mesh = tyssue_run(args.tyssue_python, args.nx, args.ny, 0.1, False, args.blocks)
    rows = {"tyssue (batch 1)": mesh["seconds"]}
    for B in (1, args.batch):
        t, p = to_torchvertex(mesh, B)
        rows[f"torchvertex eager, batch {B}"] = best_time(lambda t=t, p=p: tv.energy_and_forces(t, p)) / B
        rows[f"torchvertex compile=True, batch {B}"] = best_time(
            lambda t=t, p=p: tv.energy_and_forces(t, p, compile=True)) / B
    print(f"\n3D sheet from tyssue's generator: {mesh['Nf']} cells, {mesh['Nv']} vertices, threads "
          f"{torch.get_num_threads()} (tyssue: numpy/pandas, one process)")
    print("\n| evaluation (geometry + energy + gradient) | ms per tissue | tyssue / this |")
    print("|---|---|---|")
    for k, sec in rows.items():
        print(f"| {k} | {sec * 1e3:.4g} | {mesh['seconds'] / sec:.0f}x |")


if __name__ == "__main__":
    main()
