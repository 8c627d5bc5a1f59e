"""A run's tissues in 3D in one self-contained HTML file, to open in any browser.

:func:`write_html` reads a run directory (or an ``.h5`` file) and writes a single HTML page
with its frames embedded as JSON and a small canvas-2D viewer written inline: no network,
no CDN, nothing to install. The viewer draws each cell as a filled polygon under an
orthographic projection, far cells first (painter's algorithm), shaded by how squarely it
faces the viewer. Drag to rotate, shift-drag (or right-drag) to pan, wheel to zoom; a
slider (and the ← → keys, and a play button) steps through the frames; selectors pick
the tissue and the colouring: by cell type, or by a per-cell quantity (``area``,
``perimeter``, ``height`` = centroid z, ``sides``, and ``energy`` where the run's parameter
source is stored), on one colour scale over all frames of the tissue. The address may
choose the start: ``view.html#tissue=1&colour=height&frame=0`` (``tissue`` is the index in
the batch, ``frame`` counts the page's frames from 0).

What is read, in order of preference: ``trajectory.h5`` (every recorded frame, thinned to
``max_frames``), else ``final.h5`` (the final batch, one frame), else
``final_geometry.npz`` (one frame, no times or statuses), else the only ``*.h5`` in the
directory. The page holds the first :data:`MAX_TISSUES` tissues of the batch unless told
which (``tissues``, ``--tissues``). Positions are stored to 4 decimals in the units of the
run (the equilibrium hexagon side is 1), quantities to 4 significant digits.

Command line: ``python -m torchvertex.render RUN_DIR --html [--out DIR]`` writes
``RUN_DIR/render/view.html`` (see :func:`torchvertex.render.main`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .export import cell_quantities
from .geometry import geometry
from .results import _atomic
from .tissue import STATUS_NAMES
from .trajectory import Trajectory, drawable_runs

#: The colour of each cell type (index modulo its length), shared with the matplotlib figures.
TYPE_COLOURS = ("#c9d6df", "#e4572e", "#29335c", "#f3a712", "#669bbc", "#a8c686", "#8e5572", "#3d5a80")
#: Per-cell quantities the viewer can colour by (``energy`` only with a stored parameter source).
QUANTITIES = ("area", "perimeter", "height", "sides")
#: Tissues a page shows unless told which (``tissues``): the page holds every frame of each.
MAX_TISSUES = 16


def find_source(path: Path | str) -> Path:
    """The file :func:`write_html` reads for ``path``: the file itself, or in a run directory
    ``trajectory.h5``, ``final.h5``, ``final_geometry.npz`` or its only ``*.h5``, in that order."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such run directory or file")
    for name in ("trajectory.h5", "final.h5", "final_geometry.npz"):
        if (path / name).is_file():
            return path / name
    found = sorted(path.rglob("*.h5"))
    if len(found) != 1:
        raise FileNotFoundError(f"{path}: no trajectory.h5, final.h5 or final_geometry.npz, and "
                                f"{len(found)} other *.h5 files (expected one)")
    return found[0]


def _thin(n: int, most: int) -> list[int]:
    """At most ``most`` frame indices out of ``n``, evenly spread, the first and last kept."""
    if n <= most:
        return list(range(n))
    return sorted({round(i * (n - 1) / (most - 1)) for i in range(most)})


def _round(a: np.ndarray, decimals: int) -> list:
    """``a`` as nested lists of floats rounded to ``decimals`` (non-finite → ``None``)."""
    r = np.round(np.asarray(a, dtype=np.float64), decimals)
    return [None if not math.isfinite(v) else (int(v) if v == int(v) else v) for v in r.tolist()]


def _significant(a: np.ndarray, digits: int = 4) -> list:
    """``a`` (1D) as floats with ``digits`` significant digits (non-finite → ``None``)."""
    return [float(f"{v:.{digits}g}") if math.isfinite(v) else None for v in np.asarray(a, dtype=np.float64).tolist()]


def _frame(x: np.ndarray, loops: np.ndarray, mask: np.ndarray, types: np.ndarray, quantities: dict[str, np.ndarray],
           meta: dict[str, Any], previous: dict | None) -> dict:
    """One tissue at one frame for the viewer: the positions ``x`` ``[n, 3]`` of the vertices
    its live cells use, those cells as loops of indices into them, their types and
    quantities, and ``meta`` (step, t, status). The loops and types are a frame number
    instead where they equal ``previous``'s (no topology change between the frames).

    ``x [V, 3]``, ``loops, mask [C, K]``, ``types [C]``, each quantity ``[C]``.
    """
    sides = mask.sum(-1)
    live = sides >= 3
    cells = [loop[:n] for loop, n, ok in zip(loops, sides, live) if ok]
    used = np.unique(np.concatenate(cells)) if cells else np.zeros(0, dtype=np.int64)
    key = (loops[live].tobytes(), mask[live].tobytes(), types[live].tobytes())
    out = dict(meta)
    out["x"] = _round(x[used].reshape(-1), 4)
    if previous is not None and previous["_key"] == key:
        out["cells"] = out["types"] = previous["_first"]
        out["_first"] = previous["_first"]
    else:
        remap = np.full(len(x), -1, dtype=np.int64)
        remap[used] = np.arange(len(used))
        out["cells"] = [remap[c].tolist() for c in cells]
        out["types"] = types[live].tolist()
        out["_first"] = meta["frame"]
    out["_key"] = key
    out["q"] = {name: _significant(v[live]) for name, v in quantities.items()}
    return out


def _geometry_quantities(x: np.ndarray, loops: np.ndarray, mask: np.ndarray) -> dict[str, np.ndarray]:
    """``area``, ``perimeter``, ``height`` (centroid z) and ``sides`` ``[B, C]`` of positions
    ``x [B, V, 3]`` and loops ``[B, C, K]`` (:func:`torchvertex.geometry.geometry`)."""
    xt, lt, mt = torch.as_tensor(np.nan_to_num(x)), torch.as_tensor(loops).long(), torch.as_tensor(mask)
    g = geometry(xt, lt.clamp_min(0), mt)
    return {"area": g.area.numpy(), "perimeter": g.perimeter.numpy(), "height": g.centroids(mt)[..., 2].numpy(),
            "sides": mt.sum(-1).numpy()}


def _tissue_frames(path: Path, run: str | None, max_frames: int) -> tuple[list[dict], list[str], list[str]]:
    """Each kept frame of the trajectory at ``path`` as plain arrays ``{x, loops, mask,
    types, q, step, t, status}`` (batch first), its type names and quantity names."""
    runs = drawable_runs(path, run)
    if run is None and len(runs) != 1:
        raise ValueError(f"{path} holds runs {runs}: choose one with --run")
    tr = Trajectory(path, run or runs[0])
    source = tr.source()
    names = list(QUANTITIES) + (["energy"] if source is not None else [])
    frames = []
    steps = tr.steps
    for f in _thin(len(tr), max_frames):
        tissue = tr.tissue(f)
        q = cell_quantities(tissue, source)
        frames.append({
            "x": tissue.x.detach().cpu().numpy(), "loops": tissue.loops.cpu().numpy(),
            "mask": tissue.loop_mask.cpu().numpy() & tissue.cell_alive.cpu().numpy()[..., None],
            "types": tissue.cell_type.cpu().numpy(), "q": {n: q[n].detach().cpu().double().numpy() for n in names},
            "step": int(steps[f]), "t": tissue.t.cpu().numpy().tolist(),
            "status": [STATUS_NAMES[int(s)] for s in tissue.status.cpu().tolist()],
        })
    return frames, list(tissue.type_names), names


def _npz_frames(path: Path) -> tuple[list[dict], list[str], list[str]]:
    """The one frame of a ``final_geometry.npz`` (:class:`torchvertex.runner`'s), as
    :func:`_tissue_frames` gives them; tissues that did not finish are left out."""
    with np.load(path) as z:
        data = {k: z[k] for k in z.files}
    mask = data["loop_mask"] & data.get("finished", np.ones(len(data["x"]), dtype=bool))[:, None, None]
    q = _geometry_quantities(data["x"], data["loops"], mask)
    frame = {"x": data["x"], "loops": data["loops"], "mask": mask, "types": data["cell_type"], "q": q,
             "step": None, "t": [None] * len(data["x"]), "status": [None] * len(data["x"])}
    return [frame], [str(n) for n in data["type_names"]], list(QUANTITIES)


def view_data(path: Path | str, run: str | None = None, tissues: Sequence[int] | None = None,
              max_frames: int = 200) -> dict:
    """What the viewer shows, as JSON-ready lists: ``{"source", "type_names", "palette",
    "quantities", "frames" (the step of each), "tissues": [{"index", "frames": [{"x"
    [3n] positions, "cells" loops of indices into them (or the number of an earlier frame
    with the same loops), "types" (likewise), "q" {name: [cells]}, "step", "t",
    "status"}]}]}``.

    Args:
        path: a run directory or a file (see :func:`find_source`).
        run: the run group of an ``.h5`` file holding several.
        tissues: the tissues of the batch to include (default: the first :data:`MAX_TISSUES`).
        max_frames: frames kept, evenly spread over the recorded ones (first and last kept).
    """
    src = find_source(path)
    if src.suffix == ".npz":
        frames, type_names, names = _npz_frames(src)
    else:
        frames, type_names, names = _tissue_frames(src, run, max_frames)
    batch = len(frames[0]["x"])
    idx = list(range(min(batch, MAX_TISSUES))) if tissues is None else [int(b) for b in tissues]
    bad = [b for b in idx if not 0 <= b < batch]
    if bad:
        raise IndexError(f"tissues {bad} out of range: the run has {batch}")
    out_tissues = []
    for b in idx:
        previous, kept = None, []
        for k, fr in enumerate(frames):
            meta = {"frame": k, "step": fr["step"], "t": fr["t"][b], "status": fr["status"][b]}
            previous = _frame(fr["x"][b], fr["loops"][b], fr["mask"][b], fr["types"][b],
                              {n: v[b] for n, v in fr["q"].items()}, meta, previous)
            kept.append(previous)
        for fr in kept:
            del fr["_key"], fr["_first"]
        if any(fr["cells"] for fr in kept if isinstance(fr["cells"], list)):
            out_tissues.append({"index": b, "frames": kept})
    if not out_tissues:
        raise ValueError(f"{src}: no live cells to show in tissues {idx}")
    return {"source": str(src), "type_names": type_names, "palette": list(TYPE_COLOURS), "quantities": names,
            "frames": [fr["step"] for fr in frames], "tissues": out_tissues}


def write_html(path: Path | str, out: Path | str | None = None, run: str | None = None,
               tissues: Sequence[int] | None = None, max_frames: int = 200, title: str | None = None) -> Path:
    """Write the run at ``path`` as one self-contained HTML page and return its path.

    Args:
        path: a run directory or a file (see :func:`find_source`).
        out: the HTML file (default: ``<run dir>/render/view.html``).
        run, tissues, max_frames: as :func:`view_data`.
        title: the page title (default: the run directory's name).
    """
    src = find_source(path)
    data = view_data(src, run, tissues, max_frames)
    out = Path(out) if out is not None else src.parent / "render" / "view.html"
    out.parent.mkdir(parents=True, exist_ok=True)
    title = title or f"torchvertex — {src.parent.name}"
    payload = json.dumps(data, separators=(",", ":"), allow_nan=False).replace("</", "<\\/")
    html = _PAGE.replace("__TITLE__", _escape(title)).replace("__DATA__", payload).replace("__SCRIPT__", _SCRIPT)
    return _atomic(out, lambda tmp: tmp.write_text(html, encoding="utf-8"))


def _escape(text: str) -> str:
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


_PAGE = """<!DOCTYPE html>
<html lang="en">
<head>
<meta charset="utf-8">
<title>__TITLE__</title>
<style>
  html, body { margin: 0; height: 100%; overflow: hidden; font: 13px system-ui, sans-serif; background: #fbfbfd; }
  #bar { position: absolute; top: 0; left: 0; right: 0; padding: 6px 10px; background: rgba(255,255,255,0.92);
         border-bottom: 1px solid #ddd; display: flex; gap: 12px; align-items: center; flex-wrap: wrap; z-index: 1; }
  #bar label { display: flex; gap: 4px; align-items: center; }
  #frame { width: 220px; }
  #info { color: #444; }
  #legend { position: absolute; right: 10px; bottom: 10px; background: rgba(255,255,255,0.9); padding: 6px 8px;
            border: 1px solid #ddd; border-radius: 4px; }
  #legend .sw { display: inline-block; width: 12px; height: 12px; border: 1px solid #555; margin-right: 4px;
                vertical-align: middle; }
  #help { position: absolute; left: 10px; bottom: 10px; color: #777; }
  canvas { display: block; }
</style>
</head>
<body>
<div id="bar">
  <strong>__TITLE__</strong>
  <label>tissue <select id="tissue"></select></label>
  <label>colour <select id="colour"></select></label>
  <label>frame <input id="frame" type="range" min="0" max="0" value="0"></label>
  <button id="play" type="button">play</button>
  <label><input id="edges" type="checkbox" checked> edges</label>
  <button id="reset" type="button">reset view</button>
  <span id="info"></span>
</div>
<canvas id="view"></canvas>
<div id="legend"></div>
<div id="help">drag: rotate &middot; shift-drag: pan &middot; wheel: zoom &middot; &larr; &rarr;: frames</div>
<script id="tv-data" type="application/json">__DATA__</script>
<script>
__SCRIPT__
</script>
</body>
</html>
"""

_SCRIPT = r"""
"use strict";
const DATA = JSON.parse(document.getElementById("tv-data").textContent);
const VIRIDIS = [[68, 1, 84], [72, 40, 120], [62, 74, 137], [49, 104, 142], [38, 130, 142],
                 [31, 158, 137], [53, 183, 121], [109, 205, 89], [180, 222, 44], [253, 231, 37]];
const canvas = document.getElementById("view");
const ctx = canvas.getContext("2d");
const el = id => document.getElementById(id);
const view = {yaw: -0.5, pitch: -0.9, zoom: 1, panX: 0, panY: 0};
let tissue = DATA.tissues[0], frame = tissue.frames.length - 1, colour = "type", playing = null;

function hexRgb(h) { return [1, 3, 5].map(i => parseInt(h.slice(i, i + 2), 16)); }
const PALETTE = DATA.palette.map(hexRgb);

function cellsOf(fr) { return typeof fr.cells === "number" ? tissue.frames[fr.cells].cells : fr.cells; }
function typesOf(fr) { return typeof fr.types === "number" ? tissue.frames[fr.types].types : fr.types; }

function bounds(t) {  // over every frame, so the view does not jump along the slider
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const fr of t.frames) {
    const x = fr.x;
    for (let i = 0; i < x.length; i += 3) for (let k = 0; k < 3; k++) {
      const v = x[i + k]; if (v === null) continue;
      if (v < lo[k]) lo[k] = v; if (v > hi[k]) hi[k] = v;
    }
  }
  return {centre: lo.map((v, k) => 0.5 * (v + hi[k])), size: Math.max(...lo.map((v, k) => hi[k] - v), 1e-9)};
}

function range(t, name) {  // one colour scale over all frames of the tissue
  let lo = Infinity, hi = -Infinity;
  for (const fr of t.frames) for (const v of fr.q[name]) if (v !== null) { lo = Math.min(lo, v); hi = Math.max(hi, v); }
  if (!(hi > lo)) { const c = isFinite(lo) ? lo : 0, h = Math.abs(c) * 0.05 || 0.5; lo = c - h; hi = c + h; }
  return [lo, hi];
}

function viridis(s) {
  s = Math.min(Math.max(s, 0), 1) * (VIRIDIS.length - 1);
  const i = Math.min(Math.floor(s), VIRIDIS.length - 2), f = s - i;
  return VIRIDIS[i].map((v, k) => v + f * (VIRIDIS[i + 1][k] - v));
}

function rotation() {  // yaw about z, then pitch about the screen's x axis
  const cy = Math.cos(view.yaw), sy = Math.sin(view.yaw), cp = Math.cos(view.pitch), sp = Math.sin(view.pitch);
  return [[cy, -sy, 0], [cp * sy, cp * cy, -sp], [sp * sy, sp * cy, cp]];
}

let box = bounds(tissue);
function draw() {
  const w = canvas.width = window.innerWidth, h = canvas.height = window.innerHeight;
  ctx.fillStyle = "#fbfbfd"; ctx.fillRect(0, 0, w, h);
  const fr = tissue.frames[frame], x = fr.x, cells = cellsOf(fr), types = typesOf(fr);
  const top = el("bar").offsetHeight;  // the sheet is centred in the canvas below the controls
  const R = rotation(), c = box.centre, s = 0.8 * Math.min(w, h - top) / box.size * view.zoom;
  const ox = w / 2 + view.panX, oy = (h + top) / 2 + view.panY;
  const n = x.length / 3, px = new Float64Array(n), py = new Float64Array(n), pz = new Float64Array(n);
  for (let i = 0; i < n; i++) {
    const a = x[3 * i] - c[0], b = x[3 * i + 1] - c[1], d = x[3 * i + 2] - c[2];
    px[i] = ox + s * (R[0][0] * a + R[0][1] * b + R[0][2] * d);
    py[i] = oy - s * (R[1][0] * a + R[1][1] * b + R[1][2] * d);
    pz[i] = R[2][0] * a + R[2][1] * b + R[2][2] * d;
  }
  const q = colour === "type" ? null : fr.q[colour], lim = q ? range(tissue, colour) : null;
  const order = cells.map((cell, k) => {
    let z = 0; for (const v of cell) z += pz[v];
    return [z / cell.length, k];
  }).sort((u, v) => u[0] - v[0]);  // far first: painter's algorithm
  ctx.lineWidth = 0.6; ctx.lineJoin = "round";
  for (const [, k] of order) {
    const cell = cells[k];
    let nz = 0;  // the screen-facing part of the projected polygon's area: its shade
    for (let j = 0; j < cell.length; j++) {
      const a = cell[j], b = cell[(j + 1) % cell.length];
      nz += (px[a] - px[b]) * (py[a] + py[b]);
    }
    let rgb;
    if (q) rgb = q[k] === null ? [200, 200, 200] : viridis((q[k] - lim[0]) / (lim[1] - lim[0]));
    else rgb = PALETTE[types[k] % PALETTE.length];
    let area3 = 0;  // the polygon's own area in 3D (about its first vertex), to normalise nz
    for (let j = 1; j + 1 < cell.length; j++) {
      const a = cell[0], b = cell[j], e = cell[j + 1];
      const u = [px[b] - px[a], py[b] - py[a], s * (pz[b] - pz[a])];
      const v = [px[e] - px[a], py[e] - py[a], s * (pz[e] - pz[a])];
      area3 += Math.hypot(u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]);
    }
    const shade = 0.6 + 0.4 * Math.min(1, Math.abs(nz) / Math.max(area3, 1e-12));
    ctx.fillStyle = `rgb(${rgb.map(v => Math.round(v * shade)).join(",")})`;
    ctx.beginPath();
    ctx.moveTo(px[cell[0]], py[cell[0]]);
    for (let j = 1; j < cell.length; j++) ctx.lineTo(px[cell[j]], py[cell[j]]);
    ctx.closePath(); ctx.fill();
    if (el("edges").checked) { ctx.strokeStyle = "rgba(20,20,30,0.75)"; ctx.stroke(); }
  }
  const bits = [`frame ${frame + 1}/${tissue.frames.length}`];
  if (fr.step !== null) bits.push(`step ${fr.step}`);
  if (fr.t !== null) bits.push(`t = ${fr.t.toPrecision(4)}`);
  if (fr.status !== null) bits.push(fr.status);
  bits.push(`${cells.length} cells`);
  el("info").textContent = bits.join("  \u00b7  ");
  legend(types, lim);
}

function legend(types, lim) {
  const div = el("legend");
  if (!lim) {
    const present = [...new Set(types)].sort((a, b) => a - b);
    const swatch = k => `<span class="sw" style="background:${DATA.palette[k % DATA.palette.length]}"></span>`;
    div.innerHTML = present.map(k => `<div>${swatch(k)}${DATA.type_names[k] ?? "type " + k}</div>`).join("");
    return;
  }
  const stops = VIRIDIS.map((c, i) => `rgb(${c.join(",")}) ${(100 * i / (VIRIDIS.length - 1)).toFixed(0)}%`);
  const bar = `<div style="width:160px;height:10px;background:linear-gradient(90deg,${stops.join(",")})"></div>`;
  const ends = `<span>${lim[0].toPrecision(4)}</span><span>${lim[1].toPrecision(4)}</span>`;
  div.innerHTML = `<div>${colour}</div>${bar}<div style="display:flex;justify-content:space-between">${ends}</div>`;
}

function setTissue(i) {
  tissue = DATA.tissues[i]; box = bounds(tissue);
  frame = Math.min(frame, tissue.frames.length - 1);
  el("frame").max = tissue.frames.length - 1; el("frame").value = frame;
  draw();
}

DATA.tissues.forEach((t, i) => el("tissue").add(new Option(`tissue ${t.index}`, i)));
["type", ...DATA.quantities].forEach(n => el("colour").add(new Option(n === "type" ? "cell type" : n, n)));
el("tissue").onchange = e => setTissue(+e.target.value);
el("colour").onchange = e => { colour = e.target.value; draw(); };
el("frame").oninput = e => { frame = +e.target.value; draw(); };
el("edges").onchange = draw;
el("reset").onclick = () => { Object.assign(view, {yaw: -0.5, pitch: -0.9, zoom: 1, panX: 0, panY: 0}); draw(); };
el("play").onclick = () => {
  if (playing) { clearInterval(playing); playing = null; el("play").textContent = "play"; return; }
  el("play").textContent = "pause";
  playing = setInterval(() => { frame = (frame + 1) % tissue.frames.length; el("frame").value = frame; draw(); }, 120);
};
let drag = null;
canvas.addEventListener("contextmenu", e => e.preventDefault());
canvas.addEventListener("pointerdown", e => {
  drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; canvas.setPointerCapture(e.pointerId);
});
canvas.addEventListener("pointermove", e => {
  if (!drag) return;
  const dx = e.clientX - drag.x, dy = e.clientY - drag.y; drag.x = e.clientX; drag.y = e.clientY;
  if (drag.pan) { view.panX += dx; view.panY += dy; }
  else { view.yaw += 0.01 * dx; view.pitch = Math.min(Math.max(view.pitch + 0.01 * dy, -Math.PI), Math.PI); }
  draw();
});
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("wheel", e => {
  e.preventDefault(); view.zoom *= Math.exp(-0.0015 * e.deltaY); draw();
}, {passive: false});
window.addEventListener("keydown", e => {
  if (e.key === "ArrowRight" || e.key === "ArrowLeft") {
    frame = Math.min(Math.max(frame + (e.key === "ArrowRight" ? 1 : -1), 0), tissue.frames.length - 1);
    el("frame").value = frame; draw();
  }
});
window.addEventListener("resize", draw);
// a start given in the address, e.g. view.html#tissue=1&colour=height&frame=0
const start = new URLSearchParams(location.hash.slice(1));
if (DATA.quantities.includes(start.get("colour"))) { colour = start.get("colour"); el("colour").value = colour; }
const first = Math.max(0, DATA.tissues.findIndex(t => String(t.index) === start.get("tissue")));
el("tissue").value = first;
if (start.has("frame")) frame = Math.max(0, Math.min(+start.get("frame") || 0, DATA.tissues[first].frames.length - 1));
setTissue(first);
"""
