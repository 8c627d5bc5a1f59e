"""Figures and movies of tissues with matplotlib (Agg backend, no display needed).

* :func:`plot_tissue_3d` — cells as filled polygons in 3D, coloured by type or by a
  per-cell quantity, edges coloured by tension, any view (``elev``, ``azim``).
* :func:`plot_top_view` — the same seen from +z, in the plane.
* :func:`plot_side_section` — the cut of the sheet by a vertical plane (``y = position``
  for ``axis="x"``, ``x = position`` for ``axis="y"``), each cell's cut coloured like it.
* :func:`plot_batch` — a grid of tissues of a batch side by side.
* :func:`render_movie` — an MP4 (imageio-ffmpeg's bundled ffmpeg, no download) or GIF of
  one tissue of a recorded run (:mod:`torchvertex.trajectory`).
* :func:`write_run_figures` — what an app writes into a run directory at the end.

Colouring (``color_by``): ``"type"`` (one colour per cell type, with a legend) or a
name of :func:`torchvertex.export.cell_quantities` (``area``, ``perimeter``, ``height``,
``sides``, ``energy``, ``energy_density``, ``normal_z``), or a tensor ``[B, C]``.
Edges (``edge_color``): ``"tension"`` (colour map over σ; black where unknown),
``"black"``/any matplotlib colour, or None for none.

Command line: ``python -m torchvertex.render <run dir or .h5> [options]`` (``--help``);
with ``--html``, one self-contained HTML page of the run in 3D instead
(:mod:`torchvertex.html_view`).
"""

from __future__ import annotations

import argparse
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import matplotlib
import numpy as np
import torch
from matplotlib import animation
from matplotlib.axes import Axes
from matplotlib.cm import ScalarMappable
from matplotlib.collections import LineCollection, PolyCollection
from matplotlib.colors import Normalize
from matplotlib.figure import Figure
from matplotlib.patches import Patch
from matplotlib.ticker import MaxNLocator
from mpl_toolkits.mplot3d.art3d import Line3DCollection, Poly3DCollection

from .errors import TorchvertexError  # noqa: E402
from .export import cell_quantities, edge_quantities  # noqa: E402
from .html_view import TYPE_COLOURS, write_html  # noqa: E402
from .tissue import STATUS_NAMES, Tissue  # noqa: E402
from .trajectory import Trajectory, drawable_runs  # noqa: E402

TENSION_CMAP = "plasma"
QUANTITY_CMAP = "viridis"


# --------------------------------------------------------------- preparation
def _polys(tissue: Tissue, b: int) -> list[np.ndarray]:
    """Vertex positions of each live cell of tissue ``b``: a list of ``(n_c, 3)`` arrays
    (cells removed by a T2 are left out; :func:`_live` selects the matching colours)."""
    x = tissue.x[b].detach().cpu().numpy()
    loops = tissue.loops[b].cpu().numpy()
    sides = tissue.sides[b].cpu().numpy()
    return [x[loop[:n]] for loop, n in zip(loops, sides, strict=True) if n >= 3]


def _live(tissue: Tissue, b: int, per_cell: np.ndarray) -> np.ndarray:
    """The rows of a per-cell array ``(C, ...)`` that belong to live cells."""
    return per_cell[tissue.cell_alive[b].cpu().numpy()]


def _widen(lo: float, hi: float) -> tuple[float, float]:
    """A colour range around ``[lo, hi]`` that is not degenerate (uniform data, rounding noise)."""
    scale = max(abs(lo), abs(hi))
    if hi - lo > 1e-9 * scale and hi > lo:
        return lo, hi
    half = 0.05 * scale if scale > 0 else 0.5
    centre = 0.5 * (lo + hi)
    return centre - half, centre + half


def _cell_colours(tissue: Tissue, b: int, source: Any, color_by: str | torch.Tensor,
                  vmin: float | None, vmax: float | None, cmap: str | None) -> tuple[np.ndarray, Any]:
    """RGBA ``(C, 4)`` face colours and a legend spec (("types", handles) or ("scalar", mappable))."""
    if isinstance(color_by, str) and color_by == "type":
        types = tissue.cell_type[b].cpu().numpy()
        colours = np.array([matplotlib.colors.to_rgba(TYPE_COLOURS[k % len(TYPE_COLOURS)]) for k in types])
        present = sorted(set(types.tolist()))
        handles = [Patch(facecolor=TYPE_COLOURS[k % len(TYPE_COLOURS)], edgecolor="k", linewidth=0.4,
                         label=tissue.type_names[k]) for k in present]
        return colours, ("types", handles)
    if isinstance(color_by, str):
        if color_by == "normal_z":
            values = cell_quantities(tissue)["normal"][b, :, 2]
        else:
            q = cell_quantities(tissue, source if color_by in ("energy", "energy_density") else None)
            if color_by not in q or color_by in ("normal", "cell_type"):
                names = sorted(set(q) - {"normal", "cell_type"} | {"type", "normal_z"})
                raise ValueError(f"unknown color_by {color_by!r}; choose one of {names} or pass a [B, C] tensor")
            values = q[color_by][b]
        label = color_by
    else:
        values = torch.as_tensor(color_by)
        values = values[b] if values.dim() == 2 else values
        label = "value"
    v = values.detach().cpu().double().numpy()
    finite = v[np.isfinite(v)]
    lo = vmin if vmin is not None else (float(finite.min()) if finite.size else 0.0)
    hi = vmax if vmax is not None else (float(finite.max()) if finite.size else 1.0)
    lo, hi = _widen(lo, hi)
    sm = ScalarMappable(norm=Normalize(lo, hi), cmap=cmap or QUANTITY_CMAP)
    colours = sm.to_rgba(np.where(np.isfinite(v), v, lo))
    colours[~np.isfinite(v)] = (0.8, 0.8, 0.8, 1.0)
    return colours, ("scalar", sm, label)


def _edges(tissue: Tissue, b: int, source: Any, tension: torch.Tensor | None, edge_color: str | None,
           tmin: float | None, tmax: float | None) -> tuple[np.ndarray, Any, Any]:
    """Segments ``(E', 2, 3)`` of the live edges, their colours and a colour-bar spec."""
    q = edge_quantities(tissue, source, None if tension is None else torch.as_tensor(tension))
    alive = q["alive"][b].cpu().numpy()
    ev = tissue.edge_vertices[b].long().cpu().numpy()[alive]
    x = tissue.x[b].detach().cpu().numpy()
    segs = x[ev]
    if edge_color != "tension":
        return segs, edge_color, None
    t = q["tension"][b].detach().cpu().double().numpy()[alive]
    if not np.isfinite(t).any():
        return segs, "k", None
    finite = t[np.isfinite(t)]
    lo = tmin if tmin is not None else float(finite.min())
    hi = tmax if tmax is not None else float(finite.max())
    lo, hi = _widen(lo, hi)
    sm = ScalarMappable(norm=Normalize(lo, hi), cmap=TENSION_CMAP)
    colours = sm.to_rgba(np.where(np.isfinite(t), t, lo))
    colours[~np.isfinite(t)] = (0, 0, 0, 1)
    return segs, colours, sm


def _title(tissue: Tissue, b: int) -> str:
    return (f"tissue {b}  t = {float(tissue.t[b]):.4g}  {STATUS_NAMES[int(tissue.status[b])]}  "
            f"T1s: {int(tissue.n_t1[b])}")


def _legend(ax: Axes, spec: Any, edge_sm: Any, colorbar: bool) -> None:
    if spec[0] == "types":
        ax.legend(handles=spec[1], loc="upper left", bbox_to_anchor=(1.0, 1.0), fontsize="small", framealpha=0.8)
    elif colorbar:
        ax.figure.colorbar(spec[1], ax=ax, shrink=0.5, fraction=0.04, pad=0.02, label=spec[2])
    if edge_sm is not None and colorbar:
        ax.figure.colorbar(edge_sm, ax=ax, shrink=0.5, fraction=0.04, pad=0.02, label="edge tension σ")


def _limits(tissue: Tissue, b: int | Sequence[int] | None = None) -> np.ndarray:
    """``[[xmin, ymin, zmin], [xmax, ymax, zmax]]`` of the live vertices of tissue(s) ``b``."""
    x = tissue.x.detach().cpu().numpy()
    alive = tissue.vertex_alive.cpu().numpy()
    idx = range(tissue.batch_size) if b is None else [b] if isinstance(b, int) else b
    pts = np.concatenate([x[i][alive[i]] for i in idx])
    return np.stack([pts.min(0), pts.max(0)])


# ------------------------------------------------------------------ figures
def plot_tissue_3d(
    tissue: Tissue,
    b: int = 0,
    source: Any = None,
    color_by: str | torch.Tensor = "type",
    edge_color: str | None = "tension",
    ax: Axes | None = None,
    elev: float = 35.0,
    azim: float = -60.0,
    tension: torch.Tensor | None = None,
    z_scale: float = 1.0,
    limits: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    tmin: float | None = None,
    tmax: float | None = None,
    cmap: str | None = None,
    colorbar: bool = True,
    title: str | None = None,
) -> Axes:
    """Draw tissue ``b`` of a batch in 3D.

    Args:
        tissue: the batch. b: which tissue.
        source: parameter source (:class:`Params`, :class:`Pattern` or callable) for the
            edge tensions and energies; optional.
        color_by: ``"type"``, a quantity name or a ``[B, C]`` tensor (module docstring).
        edge_color: ``"tension"``, a colour, or None.
        ax: a 3D axes to draw into (default: a new figure).
        elev, azim: view angles in degrees.
        tension: ``[B, E]`` tensions overriding the source's (e.g. recorded ones).
        z_scale: exaggeration of z in the box aspect.
        limits: ``(2, 3)`` fixed axis limits (default: the tissue's bounding box).
        vmin, vmax / tmin, tmax: colour ranges for cells / edges (default: data range).
        colorbar: add legends and colour bars.
        title: axes title (default: tissue index, time, status, number of T1s).
    Returns:
        the axes.
    """
    if ax is None:
        fig = Figure(figsize=(8, 6))
        ax = fig.add_subplot(projection="3d")
    polys = _polys(tissue, b)
    faces, spec = _cell_colours(tissue, b, source, color_by, vmin, vmax, cmap)
    faces = _live(tissue, b, faces)
    segs, colours, edge_sm = (None, None, None) if edge_color is None else \
        _edges(tissue, b, source, tension, edge_color, tmin, tmax)
    if edge_sm is None:
        # one colour for all edges: drawn as the polygons' outlines, which mplot3d sorts
        # by depth together with the faces
        outline = (0, 0, 0, 0.6) if colours is None else colours
        ax.add_collection3d(Poly3DCollection(polys, facecolors=faces, edgecolors=outline, linewidths=0.4))
    else:
        # edges coloured one by one (tension) are a separate collection drawn over the faces
        ax.add_collection3d(Poly3DCollection(polys, facecolors=faces, edgecolors=faces, linewidths=0.3))
        ax.add_collection3d(Line3DCollection(segs, colors=colours, linewidths=0.7))
    lim = _limits(tissue, b) if limits is None else np.asarray(limits)
    span = lim[1] - lim[0]
    # equal scale on all axes (z times z_scale); a flat sheet still gets a z-range of
    # 15 % of its width so that the box and its ticks stay legible
    ranges = np.array([span[0], span[1], max(span[2], 0.15 * span[:2].max() / z_scale)]) + 0.04 * span.max()
    for k, setter in enumerate((ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        centre = 0.5 * (lim[0, k] + lim[1, k])
        setter(centre - 0.5 * ranges[k], centre + 0.5 * ranges[k])
    ax.set_box_aspect((ranges[0], ranges[1], ranges[2] * z_scale))
    ax.zaxis.set_major_locator(MaxNLocator(3))
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_zlabel("z")
    ax.set_title(_title(tissue, b) if title is None else title, fontsize="medium")
    _legend(ax, spec, edge_sm, colorbar)
    return ax


def plot_top_view(
    tissue: Tissue,
    b: int = 0,
    source: Any = None,
    color_by: str | torch.Tensor = "type",
    edge_color: str | None = "tension",
    ax: Axes | None = None,
    tension: torch.Tensor | None = None,
    limits: np.ndarray | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    tmin: float | None = None,
    tmax: float | None = None,
    cmap: str | None = None,
    colorbar: bool = True,
    title: str | None = None,
) -> Axes:
    """Draw tissue ``b`` seen from +z (xy-plane); arguments as :func:`plot_tissue_3d`."""
    if ax is None:
        ax = Figure(figsize=(7, 6)).subplots()
    polys = [p[:, :2] for p in _polys(tissue, b)]
    faces, spec = _cell_colours(tissue, b, source, color_by, vmin, vmax, cmap)
    faces = _live(tissue, b, faces)
    edges_drawn = edge_color is not None
    ax.add_collection(PolyCollection(polys, facecolors=faces, edgecolors="face" if edges_drawn else "k",
                                     linewidths=0.3))
    edge_sm = None
    if edges_drawn:
        segs, colours, edge_sm = _edges(tissue, b, source, tension, edge_color, tmin, tmax)
        ax.add_collection(LineCollection(segs[..., :2], colors=colours, linewidths=0.8))
    lim = _limits(tissue, b) if limits is None else np.asarray(limits)
    pad = 0.02 * (lim[1] - lim[0])[:2].max()
    ax.set_xlim(lim[0, 0] - pad, lim[1, 0] + pad)
    ax.set_ylim(lim[0, 1] - pad, lim[1, 1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_title(_title(tissue, b) if title is None else title, fontsize="medium")
    _legend(ax, spec, edge_sm, colorbar)
    return ax


def section_segments(tissue: Tissue, b: int = 0, axis: str = "x",
                     position: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The cut of tissue ``b`` by a vertical plane, as segments in the (axis, z) plane.

    ``axis="x"`` cuts with ``y = position``, ``axis="y"`` with ``x = position``
    (default position: the centre of the sheet's bounding box). Returns segments
    ``(S, 2, 2)`` and the cell id of each ``(S,)``.
    """
    if axis not in ("x", "y"):
        raise ValueError(f"axis must be 'x' or 'y', got {axis!r}")
    along, across = (0, 1) if axis == "x" else (1, 0)
    x = tissue.x[b].detach().cpu().double().numpy()
    if position is None:
        lim = _limits(tissue, b)
        position = 0.5 * (lim[0, across] + lim[1, across])
    loops = tissue.loops[b].cpu().numpy()
    p0 = x[loops]                      # [C, K, 3]; padding repeats the first vertex
    p1 = np.roll(p0, -1, axis=1)
    s0, s1 = p0[..., across] - position, p1[..., across] - position
    cross = (s0 < 0) != (s1 < 0)       # half-open rule: a vertex on the plane counts once
    w = np.where(cross, s0 / np.where(cross, s0 - s1, 1.0), 0.0)[..., None]
    pts = (p0 + w * (p1 - p0))[..., [along, 2]]
    segs, cells = [], []
    for c in np.flatnonzero(cross.any(1)):
        q = pts[c][cross[c]]
        q = q[np.argsort(q[:, 0])]
        for i in range(0, len(q) - 1, 2):
            segs.append(q[i:i + 2])
            cells.append(c)
    return np.asarray(segs, dtype=np.float64).reshape(-1, 2, 2), np.asarray(cells, dtype=np.int64)


def plot_side_section(
    tissue: Tissue,
    b: int = 0,
    axis: str = "x",
    position: float | None = None,
    source: Any = None,
    color_by: str | torch.Tensor = "type",
    ax: Axes | None = None,
    vmin: float | None = None,
    vmax: float | None = None,
    cmap: str | None = None,
    colorbar: bool = True,
    title: str | None = None,
) -> Axes:
    """Draw the side section of tissue ``b`` (see :func:`section_segments`), z against
    ``axis``, each cell's piece in the cell's colour, on equal axes."""
    if ax is None:
        ax = Figure(figsize=(8, 3.5)).subplots()
    segs, cells = section_segments(tissue, b, axis, position)
    faces, spec = _cell_colours(tissue, b, source, color_by, vmin, vmax, cmap)
    if spec[0] == "types":
        faces = faces.copy()
        faces[:, :3] *= 0.8  # the lightest type colour must stay visible on white
    ax.add_collection(LineCollection(segs, colors=faces[cells] if len(cells) else "k", linewidths=2.5))
    if len(segs):
        ends = segs.reshape(-1, 2)
        ax.plot(ends[:, 0], ends[:, 1], "k.", markersize=2)
    lim = _limits(tissue, b)
    k = 0 if axis == "x" else 1
    zpad = 0.05 * (lim[1, k] - lim[0, k])
    ax.set_xlim(lim[0, k], lim[1, k])
    ax.set_ylim(lim[0, 2] - zpad, lim[1, 2] + zpad)
    ax.set_aspect("equal")
    ax.set_xlabel(axis)
    ax.set_ylabel("z")
    ax.set_title((_title(tissue, b) + f"  section {'y' if axis == 'x' else 'x'} = "
                  f"{position if position is not None else 'centre'}") if title is None else title,
                 fontsize="medium")
    _legend(ax, spec, None, colorbar)
    return ax


VIEWS = ("3d", "top", "side")


def plot_batch(
    tissue: Tissue,
    source: Any = None,
    indices: Sequence[int] | None = None,
    view: str = "3d",
    ncols: int = 4,
    panel_size: tuple[float, float] = (4.0, 3.5),
    color_by: str | torch.Tensor = "type",
    edge_color: str | None = "tension",
    tension: torch.Tensor | None = None,
    **kwargs: Any,
) -> Figure:
    """A grid of tissues of a batch side by side (an ensemble at a glance).

    Args:
        tissue: the batch. source: parameter source (optional).
        indices: which tissues (default all, at most 16).
        view: ``"3d"``, ``"top"`` or ``"side"``.
        ncols: panels per row. panel_size: inches per panel.
        kwargs: passed to the per-tissue plot function (``elev``, ``azim``, ``axis`` ...).
    Returns:
        the figure; shared axis and colour ranges across panels.
    """
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {VIEWS}")
    idx = list(range(min(tissue.batch_size, 16))) if indices is None else [int(i) for i in indices]
    if not idx or min(idx) < 0 or max(idx) >= tissue.batch_size:
        raise IndexError(f"indices {idx} out of range for a batch of {tissue.batch_size}")
    ncols = max(1, min(ncols, len(idx)))
    nrows = math.ceil(len(idx) / ncols)
    fig = Figure(figsize=(panel_size[0] * ncols, panel_size[1] * nrows), layout="constrained")
    lim = _limits(tissue, idx)
    tens = None
    if edge_color == "tension" and view != "side":
        q = edge_quantities(tissue, source, None if tension is None else torch.as_tensor(tension))
        t = q["tension"][idx][q["alive"][idx]].detach().cpu().double().numpy()
        t = t[np.isfinite(t)]
        tens = (float(t.min()), float(t.max())) if t.size else None
    for n, b in enumerate(idx):
        last = n == len(idx) - 1
        common = dict(source=source, color_by=color_by, colorbar=last, **kwargs)
        if view == "3d":
            ax = fig.add_subplot(nrows, ncols, n + 1, projection="3d")
            plot_tissue_3d(tissue, b, ax=ax, edge_color=edge_color, tension=tension, limits=lim,
                           tmin=tens and tens[0], tmax=tens and tens[1], **common)
        elif view == "top":
            ax = fig.add_subplot(nrows, ncols, n + 1)
            plot_top_view(tissue, b, ax=ax, edge_color=edge_color, tension=tension, limits=lim,
                          tmin=tens and tens[0], tmax=tens and tens[1], **common)
        else:
            ax = fig.add_subplot(nrows, ncols, n + 1)
            plot_side_section(tissue, b, ax=ax, **common)
        ax.set_title(_title(tissue, b), fontsize="small")
    return fig


def save_figure(fig: Figure, path: Path | str, dpi: int = 100) -> Path:
    """Save ``fig`` (PNG, or the format of the suffix) to ``path``, creating its folder;
    atomically (a temporary file renamed over it)."""
    from .results import _atomic

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fmt = path.suffix.lstrip(".").lower() or "png"
    return _atomic(path, lambda tmp: fig.savefig(tmp, dpi=dpi, format=fmt))


# -------------------------------------------------------------------- movies
def ffmpeg_path() -> str:
    """Path of the ffmpeg executable bundled in the imageio-ffmpeg wheel (no download)."""
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


def render_movie(
    trajectory: Trajectory | Path | str,
    path: Path | str,
    tissue: int = 0,
    view: str = "3d",
    fps: int = 10,
    frames: Sequence[int] | None = None,
    run: str | None = None,
    source: Any = None,
    color_by: str = "type",
    dpi: int = 100,
    figsize: tuple[float, float] = (8, 6),
    **kwargs: Any,
) -> Path:
    """A movie of tissue ``tissue`` of a recorded run, one movie frame per recorded frame.

    Args:
        trajectory: a :class:`Trajectory` or the HDF5 path.
        path: output; ``.mp4`` (H.264 through imageio-ffmpeg's bundled ffmpeg) or ``.gif``.
        view: ``"3d"``, ``"top"`` or ``"side"``.
        frames: which recorded frames (default all).
        source: parameter source for energies (default the run's stored one).
        kwargs: passed to the plot function (``elev``, ``azim``, ``edge_color`` ...).
    Returns:
        the path written. Axis limits and colour ranges are fixed over the movie.
    """
    tr = trajectory if isinstance(trajectory, Trajectory) else Trajectory(trajectory, run)
    if view not in VIEWS:
        raise ValueError(f"unknown view {view!r}; choose one of {VIEWS}")
    if not 0 <= tissue < tr.batch_size:
        raise IndexError(f"{tr.path}: tissue {tissue} out of range; the run has {tr.batch_size} tissues")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    source = tr.source() if source is None else source
    index = [tr._frame_index(i) for i in (range(tr.n_frames) if frames is None else frames)]
    if not index:
        raise ValueError(f"{tr.path}: no frames to render")
    states = [tr.tissue(i) for i in index]
    tensions = [tr.tension(i) for i in index]
    b = tissue
    lim = np.stack([np.min([_limits(s, b)[0] for s in states], 0), np.max([_limits(s, b)[1] for s in states], 0)])
    ranges: dict[str, float] = {}
    if view != "side":
        ts = [edge_quantities(s, source, t)["tension"][b].double().numpy()
              for s, t in zip(states, tensions, strict=True)]
        ts = np.concatenate([t[np.isfinite(t)] for t in ts])
        if ts.size:
            ranges.update(tmin=float(ts.min()), tmax=float(ts.max()))
    if color_by != "type":
        vals = [_cell_colours(s, b, source, color_by, None, None, None)[1][1].norm for s in states]
        ranges.update(vmin=min(n.vmin for n in vals), vmax=max(n.vmax for n in vals))
    if path.suffix.lower() == ".gif":
        writer: animation.AbstractMovieWriter = animation.PillowWriter(fps=fps)
    elif path.suffix.lower() in (".mp4", ".m4v", ".mov"):
        matplotlib.rcParams["animation.ffmpeg_path"] = ffmpeg_path()
        writer = animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])
    else:
        raise ValueError(f"{path}: movie format must be .mp4 or .gif")
    fig = Figure(figsize=figsize)
    with writer.saving(fig, str(path), dpi):
        for n, state in enumerate(states):
            fig.clear()
            if view == "3d":
                plot_tissue_3d(state, b, source, color_by, ax=fig.add_subplot(projection="3d"), tension=tensions[n],
                               limits=lim, colorbar=True, **ranges, **kwargs)
            elif view == "top":
                plot_top_view(state, b, source, color_by, ax=fig.add_subplot(), tension=tensions[n], limits=lim,
                              **ranges, **kwargs)
            else:
                plot_side_section(state, b, source=source, color_by=color_by, ax=fig.add_subplot(),
                                  **{k: v for k, v in ranges.items() if k in ("vmin", "vmax")}, **kwargs)
            fig.axes[0].set_title(f"tissue {b}  frame {index[n]}  t = {float(state.t[b]):.4g}  "
                                  f"{STATUS_NAMES[int(state.status[b])]}  T1s: {int(state.n_t1[b])}",
                                  fontsize="medium")
            writer.grab_frame()
    return path


# --------------------------------------------------------------- run outputs
def write_run_figures(
    run_dir: Path | str,
    tissue: Tissue,
    source: Any = None,
    trajectory_path: Path | str | None = None,
    movie: bool = False,
    indices: Sequence[int] | None = None,
    movie_format: str = "mp4",
    movie_tissue: int = 0,
    dpi: int = 100,
) -> list[Path]:
    """Write the figures of a finished run into ``run_dir`` (for the Hydra app).

    Files: ``final_3d.png`` (a grid of the first ≤ 4 tissues, or ``indices``, in 3D),
    ``final_top.png`` (the same from above), ``final_side.png`` (their side sections) and,
    when ``movie`` and ``trajectory_path`` are given, ``movie.mp4`` (or ``movie.gif``) of
    tissue ``movie_tissue`` of the recorded run.

    Args:
        run_dir: output folder (created).
        tissue: the final batch (e.g. ``SimResult.tissue``).
        source: its parameter source (:class:`Pattern`, :class:`Params` or callable).
        trajectory_path: the run's HDF5 trajectory, needed for the movie.
        movie: also write the movie. movie_format: ``"mp4"`` or ``"gif"``.
    Returns:
        the paths written.
    """
    if movie and trajectory_path is None:
        raise ValueError("a movie needs the run's trajectory_path (record one with TrajectoryWriter)")
    run_dir = Path(run_dir)
    idx = list(range(min(4, tissue.batch_size))) if indices is None else list(indices)
    out = []
    for view in VIEWS:
        fig = plot_batch(tissue, source, idx, view=view, ncols=min(len(idx), 2 if view != "side" else 1),
                         panel_size=(5.0, 4.0) if view != "side" else (9.0, 3.0))
        out.append(save_figure(fig, run_dir / f"final_{view}.png", dpi))
    if movie:
        out.append(render_movie(trajectory_path, run_dir / f"movie.{movie_format}", tissue=movie_tissue,
                                source=source, dpi=dpi))
    return out


# ----------------------------------------------------------------------- CLI
def find_trajectory(path: Path | str) -> Path:
    """The trajectory file of a run: ``path`` itself if a file, else ``path/trajectory.h5``,
    else the only ``*.h5`` under ``path``."""
    path = Path(path)
    if path.is_file():
        return path
    if not path.is_dir():
        raise FileNotFoundError(f"{path}: no such run directory or trajectory file")
    if (path / "trajectory.h5").is_file():
        return path / "trajectory.h5"
    found = sorted(path.rglob("*.h5"))
    if len(found) != 1:
        raise FileNotFoundError(f"{path}: expected one trajectory (*.h5), found {[str(f) for f in found]}")
    return found[0]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchvertex.render <run dir or .h5> [options]``: render a recorded run."""
    p = argparse.ArgumentParser(prog="python -m torchvertex.render",
                                description="Render a recorded torchvertex run to PNG figures and movies.")
    p.add_argument("path", help="run directory (with trajectory.h5 or one *.h5) or an .h5 trajectory file")
    p.add_argument("--run", default=None, help="run group in the file (default: its only one)")
    p.add_argument("--frame", type=int, default=-1, help="recorded frame for the figures (default: last)")
    p.add_argument("--tissues", type=int, nargs="+", default=None,
                   help="tissues to show (default: first 4; with --html first 16)")
    p.add_argument("--views", nargs="+", default=["3d", "top", "side"], choices=VIEWS)
    p.add_argument("--color-by", default="type", help="type, area, perimeter, height, sides, energy, "
                   "energy_density, normal_z")
    p.add_argument("--elev", type=float, default=35.0)
    p.add_argument("--azim", type=float, default=-60.0)
    p.add_argument("--movie", action="store_true", help="also write a movie of each chosen tissue")
    p.add_argument("--movie-view", default="3d", choices=VIEWS)
    p.add_argument("--format", default="mp4", choices=("mp4", "gif"), help="movie format")
    p.add_argument("--fps", type=int, default=10)
    p.add_argument("--dpi", type=int, default=100)
    p.add_argument("--out", default=None, help="output folder (default: <trajectory folder>/render)")
    p.add_argument("--html", action="store_true", help="write one self-contained HTML page of the run in 3D "
                   "(view.html: rotate, zoom, frames, colours) instead of the figures")
    p.add_argument("--max-frames", type=int, default=200, help="frames in the HTML page, evenly spread")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        written = _write_html(args) if args.html else _render_run(args)
    except (TorchvertexError, FileNotFoundError, IndexError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for w in written:
        print(w)
    return 0


def _write_html(args: argparse.Namespace) -> list[Path]:
    """The ``--html`` page of the run at ``args.path`` (its first 16 tissues unless ``--tissues``)."""
    out = None if args.out is None else Path(args.out) / "view.html"
    return [write_html(args.path, out, run=args.run, tissues=args.tissues, max_frames=args.max_frames)]


def _render_run(args: argparse.Namespace) -> list[Path]:
    h5 = find_trajectory(args.path)
    runs = drawable_runs(h5, args.run)
    out = Path(args.out) if args.out else h5.parent / "render"
    written: list[Path] = []
    for run in runs:
        tr = Trajectory(h5, run)
        frame = tr._frame_index(args.frame)
        state, source = tr.tissue(frame), tr.source()
        idx = list(range(min(4, tr.batch_size))) if args.tissues is None else args.tissues
        prefix = f"{run}_frame{frame:06d}" if len(runs) == 1 else f"{run}/{run}_frame{frame:06d}"
        for view in args.views:
            extra = dict(elev=args.elev, azim=args.azim) if view == "3d" else {}
            fig = plot_batch(state, source, idx, view=view, ncols=min(len(idx), 2 if view != "side" else 1),
                             panel_size=(5.0, 4.0) if view != "side" else (9.0, 3.0), color_by=args.color_by,
                             tension=tr.tension(frame), **extra)
            written.append(save_figure(fig, out / f"{prefix}_{view}.png", args.dpi))
        if args.movie:
            for b in idx:
                extra = dict(elev=args.elev, azim=args.azim) if args.movie_view == "3d" else {}
                written.append(render_movie(tr, out / f"{run}_tissue{b}.{args.format}", tissue=b,
                                            view=args.movie_view, fps=args.fps, color_by=args.color_by,
                                            dpi=args.dpi, **extra))
    return written


if __name__ == "__main__":
    sys.exit(main())
