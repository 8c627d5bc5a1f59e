"""Export tissues to polygon meshes ParaView opens (VTK ``.vtu`` via meshio), and back.

One tissue at one frame becomes two unstructured-grid files:

* ``<name>.vtu`` — the cells as polygon cells. meshio groups polygons by vertex count
  (triangles, quads, then one ``polygon`` block per side count), so the order of cells in
  the file is not the tissue's; the cell data ``cell_id`` carries each polygon's original
  cell id. Cell data: ``cell_id``, ``cell_type`` (index into the type names), ``sides``,
  ``area``, ``perimeter``, ``energy`` (the cell's share of the total energy: its area
  and perimeter terms, half the tension of each interior edge and all of each boundary
  edge, half the bending of each adjacent pair), ``energy_density`` (energy / area),
  ``normal`` (3 components), ``height`` (centroid z). Point data: ``vertex_id``,
  ``free`` (3 components, 1 where the coordinate may move), ``alive``.
* ``<name>_edges.vtu`` — the live edges as line cells, cell data ``edge_id``,
  ``tension`` (σ, NaN when no parameter source is known), ``length``, ``boundary``
  (1 on the outer boundary), ``t1_count``, ``cells`` (2 components, the cell ids on
  either side, -1 outside).
* ``<name>.json`` — what VTU cannot hold (meshio drops field data): type names, the
  tissue's index in its batch, time, step, status, seed, number of T1s.

All vertices are written (also those a merge removed), so point ids are the tissue's
vertex ids. A time series is a pair of ``.pvd`` collections (``cells.pvd``,
``edges.pvd``) indexing one file pair per frame; open ``cells.pvd`` in ParaView.

:func:`read_mesh` imports such a file, or any polygon mesh meshio reads, into a new
:class:`Tissue` (the half-edge ids are derived anew; for exact resumption use
:mod:`torchvertex.trajectory`).
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import meshio
import numpy as np
import torch

from .energy import area_elasticity_energy, bending_energy, perimeter_elasticity_energy
from .errors import FileFormatError
from .geometry import edge_lengths, tissue_geometry
from .params import Params, loop_tension, resolve_params
from .results import _atomic, write_text
from .tissue import STATUS_NAMES, Tissue
from .trajectory import Trajectory, edge_tension

POLYGON_BLOCKS = ("triangle", "quad", "polygon")


# ------------------------------------------------------------------ quantities
def _params(tissue: Tissue, source: Any) -> Params | None:
    return None if source is None else resolve_params(source, tissue)


def cell_quantities(tissue: Tissue, source: Any = None) -> dict[str, torch.Tensor]:
    """Per-cell quantities of a batch, ``{name: [B, C]}`` (``normal``: ``[B, C, 3]``).

    Names: ``cell_type``, ``sides``, ``area``, ``perimeter``, ``height`` (centroid z),
    ``normal``, and, when a parameter source (:class:`Params`, :class:`Pattern` or a
    callable) is given, ``energy`` (each cell's share; they sum to the tissue's energy
    of docs/physics.md §1) and ``energy_density`` (energy / area). Without a source these two
    are NaN.
    """
    g = tissue_geometry(tissue)
    mask = tissue.loop_mask
    out = {
        "cell_type": tissue.cell_type, "sides": tissue.sides, "area": g.area, "perimeter": g.perimeter,
        "height": g.centroids(mask)[..., 2], "normal": g.normal,
    }
    params = _params(tissue, source)
    if params is None:
        nan = torch.full_like(g.area, math.nan)
        out["energy"], out["energy_density"] = nan, nan.clone()
        return out
    e = area_elasticity_energy(g.area, params.a, params.A0) + perimeter_elasticity_energy(g.perimeter, params.b)
    e = e * tissue.cell_alive + (loop_tension(tissue, params.sigma) * g.edge_length).sum(-1)
    bend = bending_energy(g.normal, tissue, params.c)  # [B, E], zero on boundary edges
    faces = tissue.edge_faces.long().clamp_min(0)
    half = (0.5 * bend).unsqueeze(-1).expand_as(faces)
    e = e.expand_as(g.area).scatter_add(1, faces.flatten(1), half.flatten(1).to(e.dtype))
    out["energy"] = e
    out["energy_density"] = e / g.area.clamp_min(torch.finfo(g.area.dtype).tiny)
    return out


def edge_quantities(tissue: Tissue, source: Any = None, tension: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
    """Per-edge quantities ``{name: [B, E]}`` (``cells``: ``[B, E, 2]``).

    Names: ``tension`` (from ``tension`` if given, else from ``source``, else NaN),
    ``length``, ``boundary`` (bool), ``alive`` (bool), ``t1_count``, ``cells``.
    """
    if tension is None:
        tension = edge_tension(tissue, source) if source is not None else \
            torch.full((tissue.batch_size, tissue.n_edges), math.nan, dtype=tissue.dtype, device=tissue.device)
    faces = tissue.edge_faces
    return {"tension": tension.to(tissue.dtype), "length": edge_lengths(tissue), "boundary": (faces < 0).any(-1),
            "alive": tissue.edge_alive, "t1_count": tissue.edge_t1_count, "cells": faces}


# ---------------------------------------------------------------------- meshes
def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy()


def tissue_mesh(tissue: Tissue, b: int = 0, source: Any = None) -> meshio.Mesh:
    """Tissue ``b`` of the batch as a meshio polygon mesh with the cell and point data of
    the module docstring (cells grouped into blocks by side count; ``cell_id`` says which)."""
    q = {k: _np(v[b]) for k, v in cell_quantities(tissue, source).items()}
    polys = tissue.polygons(b)
    sides = np.array([len(p) for p in polys])
    blocks, data = [], {k: [] for k in ("cell_id", *q)}
    for n in np.unique(sides[sides >= 3]):  # cells removed by a T2 have no sides and are left out
        ids = np.flatnonzero(sides == n)
        kind = {3: "triangle", 4: "quad"}.get(int(n), "polygon")
        blocks.append(meshio.CellBlock(kind, np.array([polys[i] for i in ids], dtype=np.int64)))
        data["cell_id"].append(ids.astype(np.int64))
        for k, v in q.items():
            data[k].append(np.ascontiguousarray(v[ids]))
    point_data = {"vertex_id": np.arange(tissue.n_vertices, dtype=np.int64),
                  "free": _np(tissue.free[b]).astype(np.int8), "alive": _np(tissue.vertex_alive[b]).astype(np.int8)}
    return meshio.Mesh(_np(tissue.x[b]).astype(np.float64), blocks, point_data=point_data, cell_data=data)


def edge_mesh(tissue: Tissue, b: int = 0, source: Any = None, tension: torch.Tensor | None = None) -> meshio.Mesh:
    """The live edges of tissue ``b`` as line cells with per-edge data (``tension`` ...).

    ``tension``: optional ``[B, E]`` tensions (e.g. recorded in a trajectory) overriding
    those the ``source`` gives.
    """
    q = {k: _np(v[b]) for k, v in edge_quantities(tissue, source, tension).items()}
    alive = q.pop("alive")
    ids = np.flatnonzero(alive)
    lines = _np(tissue.edge_vertices[b]).astype(np.int64)[ids]
    data = {"edge_id": [ids.astype(np.int64)]}
    for k, v in q.items():
        v = v[ids]
        data[k] = [v.astype(np.int8) if v.dtype == bool else np.ascontiguousarray(v)]
    return meshio.Mesh(_np(tissue.x[b]).astype(np.float64), [meshio.CellBlock("line", lines)], cell_data=data)


def write_vtu(path: Path | str, tissue: Tissue, b: int = 0, source: Any = None, edges: bool = True,
              tension: torch.Tensor | None = None, step: int | None = None) -> list[Path]:
    """Write tissue ``b`` to ``path`` (``.vtu``), ``<stem>_edges.vtu`` and ``<stem>.json``,
    each atomically (a temporary file renamed over it: a failed write leaves the old file).

    Args:
        path: the cells file; its folder is created.
        tissue: the batch. b: which tissue.
        source: parameter source for energies and tensions (optional).
        edges: also write the edges file.
        tension: ``[B, E]`` tensions overriding the source's (optional).
        step: the step number to note in the JSON sidecar.
    Returns:
        the paths written.
    """
    path = Path(path)
    if path.suffix != ".vtu":
        raise ValueError(f"{path}: the cells file must end in .vtu")
    path.parent.mkdir(parents=True, exist_ok=True)
    mesh = tissue_mesh(tissue, b, source)
    _atomic(path, lambda tmp: mesh.write(tmp, file_format="vtu"))
    written = [path]
    if edges:
        epath = path.with_name(path.stem + "_edges.vtu")
        lines = edge_mesh(tissue, b, source, tension)
        _atomic(epath, lambda tmp: lines.write(tmp, file_format="vtu"))
        written.append(epath)
    meta = {"format": "torchvertex-vtu", "type_names": list(tissue.type_names), "tissue": b,
            "t": float(tissue.t[b]), "step": step, "status": STATUS_NAMES[int(tissue.status[b])],
            "seed": int(tissue.seed[b]), "n_t1": int(tissue.n_t1[b])}
    jpath = path.with_suffix(".json")
    write_text(json.dumps(meta, indent=1), jpath)
    written.append(jpath)
    return written


def write_pvd(path: Path | str, datasets: Sequence[tuple[float, str]]) -> Path:
    """Write a ParaView collection ``path`` (``.pvd``) of ``(time, file)`` pairs (files
    relative to the collection's folder)."""
    root = ET.Element("VTKFile", type="Collection", version="0.1", byte_order="LittleEndian")
    coll = ET.SubElement(root, "Collection")
    for t, name in datasets:
        ET.SubElement(coll, "DataSet", timestep=repr(float(t)), group="", part="0", file=str(name))
    ET.indent(root)
    data = ET.tostring(root, xml_declaration=True, encoding="utf-8")
    return _atomic(path, lambda tmp: tmp.write_bytes(data))


def export_trajectory(trajectory: Trajectory | Path | str, out_dir: Path | str, tissue: int = 0,
                      frames: Sequence[int] | None = None, run: str | None = None, source: Any = None) -> Path:
    """Export tissue ``tissue`` of a recorded run as a ParaView time series.

    Writes ``out_dir/frame_NNNNNN.vtu`` (+ ``_edges.vtu``, ``.json``) per frame and the
    collections ``out_dir/cells.pvd`` and ``out_dir/edges.pvd`` (time = the tissue's
    clock). Tensions come from the trajectory when recorded, energies from ``source`` or
    the run's stored source. Returns the path of ``cells.pvd``.
    """
    tr = trajectory if isinstance(trajectory, Trajectory) else Trajectory(trajectory, run)
    if not 0 <= tissue < tr.batch_size:
        raise IndexError(f"{tr.path}: tissue {tissue} out of range; the run has {tr.batch_size} tissues")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    source = tr.source() if source is None else source
    steps = tr.steps
    cells, edges = [], []
    for i in range(tr.n_frames) if frames is None else frames:
        i = tr._frame_index(i)
        state = tr.tissue(i)
        name = f"frame_{i:06d}"
        write_vtu(out / f"{name}.vtu", state, tissue, source, tension=tr.tension(i), step=int(steps[i]))
        cells.append((float(state.t[tissue]), f"{name}.vtu"))
        edges.append((float(state.t[tissue]), f"{name}_edges.vtu"))
    write_pvd(out / "edges.pvd", edges)
    return write_pvd(out / "cells.pvd", cells)


# ---------------------------------------------------------------------- import
def read_mesh(
    mesh: meshio.Mesh | Path | str,
    batch_size: int = 1,
    type_names: Sequence[str] | None = None,
    **kwargs: Any,
) -> Tissue:
    """A :class:`Tissue` from a polygon mesh (a meshio Mesh or any file meshio reads).

    Polygon blocks (triangles, quads, polygons) become cells, in the order of the cell
    data ``cell_id`` when present (as :func:`write_vtu` writes it), else in file order.
    Cell types come from the cell data ``cell_type`` when present; type names from
    ``type_names``, else the ``.json`` sidecar of :func:`write_vtu`, else ``type0``,
    ``type1``, .... Points that belong to no polygon are dropped and the others keep
    their order. A point-data ``free`` array ``(V, 3)`` restores the constraints;
    otherwise the outer boundary is fixed. ``kwargs`` go to :meth:`Tissue.from_polygons`
    (``seed``, ``max_sides``, ``dtype``, ``device``, ...).

    Raises:
        FileFormatError: the file cannot be read or holds no polygon cells.
        MeshError: the polygons do not form a valid sheet.
    """
    path = None
    if not isinstance(mesh, meshio.Mesh):
        path = Path(mesh)
        if not path.exists():
            raise FileNotFoundError(f"{path}: no such mesh file")
        log = io.StringIO()
        try:
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                mesh = meshio.read(path)
        except (Exception, SystemExit) as exc:  # meshio raises many types, and exits on a failed read
            why = log.getvalue().strip().replace("\n", " ") or f"{type(exc).__name__}: {exc}"
            raise FileFormatError(f"{path}: not a mesh meshio can read ({why})") from None
    where = path if path is not None else "mesh"
    blocks = [i for i, c in enumerate(mesh.cells) if c.type in POLYGON_BLOCKS or c.type.startswith("polygon")]
    if not blocks:
        raise FileFormatError(f"{where}: no polygon cells (found cell blocks {[c.type for c in mesh.cells]})")
    polys = [list(map(int, row)) for i in blocks for row in np.asarray(mesh.cells[i].data)]

    def block_data(name: str) -> np.ndarray | None:
        if name not in mesh.cell_data:
            return None
        arrays = mesh.cell_data[name]
        return np.concatenate([np.asarray(arrays[i]).reshape(len(mesh.cells[i].data), -1)[:, 0] for i in blocks])

    ids = block_data("cell_id")
    if ids is not None:
        ids = ids.astype(np.int64)
        if sorted(ids.tolist()) != list(range(len(polys))):
            raise FileFormatError(f"{where}: cell data 'cell_id' is not a permutation of 0..{len(polys) - 1}")
        order = np.argsort(ids)
        polys = [polys[i] for i in order]
    types = block_data("cell_type")
    if types is not None:
        types = types.astype(np.int64)
        types = types[order] if ids is not None else types
    if type_names is None and path is not None and path.with_suffix(".json").exists():
        try:
            type_names = json.loads(path.with_suffix(".json").read_text()).get("type_names")
        except (OSError, ValueError):
            type_names = None
    if type_names is None:
        type_names = ("cell",) if types is None else tuple(f"type{i}" for i in range(int(types.max()) + 1))

    points = np.asarray(mesh.points, dtype=np.float64)
    used = np.zeros(len(points), dtype=bool)
    used[[v for p in polys for v in p if 0 <= v < len(points)]] = True
    remap = np.cumsum(used) - 1
    polys = [[int(remap[v]) if 0 <= v < len(points) else v for v in p] for p in polys]
    tissue = Tissue.from_polygons(points[used], polys, batch_size=batch_size, cell_types=types,
                                  type_names=tuple(type_names), **kwargs)
    if "free" in mesh.point_data:
        free = np.asarray(mesh.point_data["free"]).reshape(len(points), -1)
        if free.shape[1] == 3:
            f = torch.as_tensor(free[used] != 0, device=tissue.device)
            tissue = tissue.replace(free=f.unsqueeze(0).expand(batch_size, -1, -1).clone())
    return tissue


__all__ = ["cell_quantities", "edge_mesh", "edge_quantities", "export_trajectory", "read_mesh", "tissue_mesh",
           "write_pvd", "write_vtu"]
