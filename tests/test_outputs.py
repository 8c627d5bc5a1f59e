"""Outputs people open: HDF5 trajectories, VTU/PVD export and import, figures and movies."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import h5py
import meshio
import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex import export, render, trajectory
from torchvertex.errors import FileFormatError
from torchvertex.trajectory import Trajectory, TrajectoryWriter

TYPES = ("outside", "patch")


def _pattern(batch: int) -> tv.Pattern:
    pat = tv.Pattern.build(TYPES, tension={("outside", "patch"): 2.0}, noise={("outside", "patch"): 0.15},
                           default_bending=0.02,
                           ramps=[{"pair": ("patch", "patch"), "t0": 0.0, "t1": 0.5, "start": 1.0, "end": 1.3}])
    return pat.expand(batch)


def _sheet(batch: int = 3) -> tuple[tv.Tissue, tv.Pattern]:
    pat = _pattern(batch)
    tissue = tv.hex_sheet(6, 7, patch_radius=1.2, z_noise=0.05, batch_size=batch, seed=[11, 12, 13][:batch])
    return pat.draw_noise(tissue), pat


def _redraw_noise(pat: tv.Pattern):
    """A stand-in topology pass that consumes the random stream every step (so that the
    counter, the noise and the T1 bookkeeping fields all have to round-trip)."""
    def topology(tissue: tv.Tissue, params: tv.Params) -> tv.Tissue:
        t = pat.draw_noise(tissue, mask=tissue.edge_faces[..., 0] == 0)
        return t.replace(edge_t1_count=t.edge_t1_count + 1, n_t1=t.n_t1 + 2, edge_t1_time=t.t.unsqueeze(1).expand(
            -1, t.n_edges).clone())
    return topology


CFG = tv.DynamicsConfig(t_max=1e9, force_tol=1e-14, max_steps=150, check_every=25)


def _assert_same(a: tv.Tissue, b: tv.Tissue) -> None:
    for f in dataclasses.fields(tv.Tissue):
        u, v = getattr(a, f.name), getattr(b, f.name)
        if isinstance(u, torch.Tensor):
            assert u.dtype == v.dtype and u.shape == v.shape, f.name
            assert torch.equal(u, v), f.name
        else:
            assert u == v, f.name


def _bump(nx: int = 10, ny: int = 11, height: float = 2.0) -> tv.Tissue:
    """A sheet with a smooth 3D bud in its centre (the shape of a buckled patch)."""
    tissue = tv.hex_sheet(nx, ny, patch_radius=1.5)
    x = tissue.x.clone()
    x[..., 2] = height * torch.exp(-(x[..., 0] ** 2 + x[..., 1] ** 2) / 6.0)
    return tissue.replace(x=x)


# ---------------------------------------------------------------- trajectories
def test_every_field_round_trips_at_every_frame(tmp_path: Path) -> None:
    tissue, pat = _sheet()
    snaps: dict[int, tv.Tissue] = {0: tissue}
    rec = TrajectoryWriter(tmp_path / "tr.h5", every=50, source=pat, mode="w", metadata={"study": "test"})
    rec.write(tissue, 0)

    def hook(t: tv.Tissue, step: int) -> None:
        snaps[step] = t
        rec(t, step)

    res = tv.simulate(tissue, pat, CFG, topology=_redraw_noise(pat), on_check=hook)
    rec.close()
    tr = Trajectory(tmp_path / "tr.h5")
    assert tr.steps.tolist() == [0, 50, 100, 150]
    assert tr.type_names == TYPES and tr.metadata == {"study": "test"} and tr.batch_size == 3
    for i, step in enumerate(tr.steps):
        _assert_same(tr.tissue(i), snaps[int(step)])
    _assert_same(tr.tissue(-1), res.tissue)
    assert torch.equal(tr.tension(1), trajectory.edge_tension(snaps[50], pat))
    np.testing.assert_array_equal(tr.times[:, 0], [float(snaps[int(s)].t[0]) for s in tr.steps])


def test_float32_and_merged_state_round_trip(tmp_path: Path) -> None:
    tissue = tv.hex_sheet(4, 4, batch_size=2, dtype=torch.float32)
    alive = tissue.vertex_alive.clone()
    alive[1, 3] = False
    tissue = tissue.replace(vertex_alive=alive, status=torch.tensor([tv.tissue.PINCHED, tv.tissue.FAILED]),
                            reason=torch.tensor([0, tv.tissue.REASON_AREA]))
    path = tmp_path / "one.h5"
    trajectory.write_tissue(path, tv.hex_sheet(3, 3), run="final")
    trajectory.write_tissue(path, tissue, source=tv.Params(sigma=torch.ones(2, tissue.n_edges)), run="final")
    trajectory.write_tissue(path, tissue, run="other")
    assert sorted(trajectory.list_runs(path)) == ["final", "other"]
    # a vertex marked dead alone (its half-edges live) is no valid mesh: the load check refuses it
    with pytest.raises(FileFormatError, match="live half-edge starts at a dead vertex"):
        trajectory.read_tissue(path, run="final")
    _assert_same(trajectory.read_tissue(path, run="final", check=False), tissue)
    assert Trajectory(path, "final").n_frames == 1


def test_resumed_run_equals_uninterrupted(tmp_path: Path) -> None:
    tissue, pat = _sheet()
    topology = _redraw_noise(pat)
    path = tmp_path / "run.h5"
    with TrajectoryWriter(path, every=50, source=pat, mode="w") as rec:
        full = tv.simulate(tissue, pat, CFG, topology=topology, on_check=rec)
    tr = Trajectory(path)
    middle = tr.tissue(list(tr.steps).index(50))
    # continue from the frame at step 50, with the parameter source read from the file
    with TrajectoryWriter(path, every=50, source=pat, mode="a", step_offset=50, run="resumed") as rec:
        rest = tv.simulate(middle, tr.source(), dataclasses.replace(CFG, max_steps=100), topology=topology,
                           on_check=rec)
    _assert_same(rest.tissue, full.tissue)
    assert sorted(trajectory.list_runs(path)) == ["resumed", "run"]
    assert Trajectory(path, "resumed").steps.tolist() == [100, 150]


def test_resumed_run_with_t1_transitions_equals_uninterrupted(tmp_path: Path) -> None:
    topology = pytest.importorskip("torchvertex.topology")
    tissue = tv.hex_sheet(6, 7, batch_size=2, seed=[3, 4])
    mid = tv.edge_midpoints(tissue)[0, :, :2].norm(dim=-1)
    central = int(torch.where((tissue.edge_faces[0] >= 0).all(-1), mid, torch.inf).argmin())
    sigma = torch.ones(2, tissue.n_edges, dtype=torch.float64)
    sigma[:, central] = 8.0  # the junction flips back and forth: many T1s, random resolutions
    params = tv.Params(sigma=sigma)
    cfg = tv.DynamicsConfig(t_max=1e9, force_tol=1e-14, max_steps=160, check_every=40)
    path = tmp_path / "t1.h5"
    with TrajectoryWriter(path, every=40, source=params, mode="w") as rec:
        full = tv.simulate(tissue, params, cfg, topology=topology.T1Pass("stochastic"), on_check=rec)
    tr = Trajectory(path)
    middle = tr.tissue(0)
    assert tr.steps.tolist() == [40, 80, 120, 160] and int(middle.n_t1.min()) > 0
    rest = tv.simulate(middle, tr.source(), dataclasses.replace(cfg, max_steps=120),
                       topology=topology.T1Pass("stochastic"))
    assert int(full.tissue.n_t1.min()) > int(middle.n_t1.max())
    _assert_same(rest.tissue, full.tissue)

def test_writer_schedule_times_final_and_append(tmp_path: Path) -> None:
    tissue, pat = _sheet(2)
    path = tmp_path / "s.h5"
    cfg = tv.DynamicsConfig(t_max=0.08, force_tol=1e-14, max_steps=10_000, check_every=10, dt_max=1e-3)
    with TrajectoryWriter(path, every=None, times=[0.02, 0.05], source=pat, mode="w") as rec:
        res = tv.simulate(tissue, pat, cfg, on_check=rec)
    tr = Trajectory(path)
    assert tr.n_frames == 3  # two chosen times and the final state
    t = tr.times.min(1)
    assert 0.02 <= t[0] < 0.02 + 10 * 1e-3 + 1e-12 and 0.05 <= t[1] < 0.05 + 10 * 1e-3 + 1e-12
    _assert_same(tr.tissue(-1), res.tissue)
    # appending to the existing run continues its step count
    with TrajectoryWriter(path, every=5, final=False, mode="a") as rec:
        rec(res.tissue, 5)
    assert Trajectory(path).steps[-1] == tr.steps[-1] + 5
    with pytest.raises(ValueError, match="sizes"), TrajectoryWriter(path, mode="a") as rec:
        rec.write(tv.hex_sheet(3, 3, batch_size=2), 1)


def test_killed_job_keeps_written_frames(tmp_path: Path) -> None:
    path = tmp_path / "killed.h5"
    script = f"""
import os, signal, torch
torch.set_num_threads(1)
import torchvertex as tv
from torchvertex.trajectory import TrajectoryWriter
t = tv.hex_sheet(4, 4, batch_size=2)
rec = TrajectoryWriter({str(path)!r}, every=1, source=tv.Params(), mode="w")
for step in range(1, 4):
    rec(t.replace(t=t.t + step), step)
os.kill(os.getpid(), signal.SIGKILL)
"""
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert proc.returncode == -9, proc.stderr
    tr = Trajectory(path)
    assert tr.steps.tolist() == [1, 2, 3]
    assert tr.tissue(2).t.tolist() == [3.0, 3.0]


def test_parameter_sources_round_trip(tmp_path: Path) -> None:
    tissue, _ = _sheet(2)
    pat = tv.Pattern.build(TYPES, tension={("outside", "patch"): 2.0},
                           profiles=[{"pair": ("outside", "patch"), "centre": (0.1, 0.2)}],
                           ramps=[{"pair": ("outside", "outside"), "t0": 0, "t1": 1, "start": 1, "end": 2}])
    params = tv.Params(a=torch.rand(2, tissue.n_cells, dtype=torch.float64), b=0.2, c=0.01)
    for i, source in enumerate((pat, params)):
        trajectory.write_tissue(tmp_path / f"p{i}.h5", tissue, source=source)
        back = Trajectory(tmp_path / f"p{i}.h5").source()
        p0, p1 = tv.dynamics.resolve_params(source, tissue), tv.dynamics.resolve_params(back, tissue)
        for name in ("a", "b", "sigma", "A0", "c"):
            u, v = torch.as_tensor(getattr(p0, name)), torch.as_tensor(getattr(p1, name))
            assert torch.equal(u, v), name
    trajectory.write_tissue(tmp_path / "c.h5", tissue, source=lambda t: tv.Params())
    tr = Trajectory(tmp_path / "c.h5")
    assert tr.source() is None and torch.equal(tr.tension(0), torch.ones(2, tissue.n_edges, dtype=torch.float64))


def test_bad_trajectory_files_give_clear_errors(tmp_path: Path) -> None:
    tissue, pat = _sheet(1)
    good = tmp_path / "good.h5"
    trajectory.write_tissue(good, tissue, source=pat)
    data = good.read_bytes()
    truncated = tmp_path / "truncated.h5"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(FileFormatError, match="truncated.h5.*(truncated|corrupt)"):
        trajectory.read_tissue(truncated)
    text = tmp_path / "notes.h5"
    text.write_text("this is not HDF5\n")
    with pytest.raises(FileFormatError, match="notes.h5.*not a readable HDF5 file"):
        Trajectory(text)
    foreign = tmp_path / "foreign.h5"
    with h5py.File(foreign, "w") as f:
        f.create_dataset("images", data=np.zeros((2, 3)))
    with pytest.raises(FileFormatError, match=r"foreign.h5: no torchvertex trajectory.*\['images'\]"):
        Trajectory(foreign)
    with pytest.raises(FileFormatError, match="good.h5: no torchvertex run 'other'"):
        Trajectory(good, run="other")
    missing = tmp_path / "missing.h5"
    missing.write_bytes(data)
    with h5py.File(missing, "a") as f:
        del f["run/frames/loops"]
    with pytest.raises(FileFormatError, match="missing.h5: run 'run' lacks dataset frames/loops"):
        Trajectory(missing)
    short = tmp_path / "short.h5"
    short.write_bytes(data)
    with h5py.File(short, "a") as f:
        f["run"].attrs["n_frames"] = 4
    with pytest.raises(FileFormatError, match="short.h5: dataset frames/step holds 1 frames, the run claims 4"):
        Trajectory(short)
    with pytest.raises(IndexError, match="frame 5 out of range"):
        Trajectory(good).tissue(5)
    with pytest.raises(FileNotFoundError, match="nowhere.h5"):
        Trajectory(tmp_path / "nowhere.h5")


# ---------------------------------------------------------------------- export
def _mixed_tissue() -> tv.Tissue:
    """A small sheet of a triangle pair, quads, a pentagon and a hexagon, two cell types."""
    pts = [(i, j, 0.0) for j in range(3) for i in range(4)] + [(3.0, 1.5, 0.3)]

    def v(i: int, j: int) -> int:
        return 4 * j + i

    polys = [[v(0, 0), v(1, 0), v(2, 0), v(2, 1), v(1, 1), v(0, 1)], [v(2, 0), v(3, 0), v(3, 1), v(2, 1)],
             [v(0, 1), v(1, 1), v(1, 2), v(0, 2)], [v(1, 1), v(2, 1), v(2, 2)], [v(1, 1), v(2, 2), v(1, 2)],
             [v(2, 1), v(3, 1), 12, v(3, 2), v(2, 2)]]
    return tv.Tissue.from_polygons(pts, polys, batch_size=2, cell_types=[0, 1, 0, 1, 1, 0], type_names=TYPES)


def test_vtu_export_reads_back_with_cell_and_edge_data(tmp_path: Path) -> None:
    tissue = _mixed_tissue()
    x = tissue.x.clone()
    x[1, 5, 2] = 0.4
    tissue = tissue.replace(x=x)
    pat = tv.Pattern.build(TYPES, tension={("outside", "patch"): 2.5}, default_bending=0.1)
    written = export.write_vtu(tmp_path / "m.vtu", tissue, b=1, source=pat, step=7)
    assert [p.name for p in written] == ["m.vtu", "m_edges.vtu", "m.json"]
    mesh = meshio.read(written[0])
    assert sorted(len(c.data[0]) for c in mesh.cells) == [3, 4, 5, 6]  # one block per side count
    n_poly = sum(len(c.data) for c in mesh.cells)
    assert n_poly == tissue.n_cells
    ids = np.concatenate(mesh.cell_data["cell_id"])
    assert sorted(ids.tolist()) == list(range(tissue.n_cells))
    q = export.cell_quantities(tissue, pat)
    for name in ("area", "cell_type", "energy_density", "normal", "sides"):
        values = np.concatenate(mesh.cell_data[name])
        np.testing.assert_allclose(values, q[name][1].numpy()[ids], rtol=1e-12, err_msg=name)
    polys = tissue.polygons(1)
    for block, block_ids in zip(mesh.cells, mesh.cell_data["cell_id"], strict=True):
        assert [list(p) for p in block.data] == [polys[i] for i in block_ids]
    assert float(q["energy"][1].sum()) == pytest.approx(float(tv.energy(tissue, pat.resolve(tissue))[1]), rel=1e-12)
    edges = meshio.read(written[1])
    assert edges.cells[0].type == "line" and len(edges.cells[0].data) == tissue.n_edges
    tension = pat.resolve(tissue).sigma[1].numpy()
    np.testing.assert_array_equal(edges.cell_data["tension"][0], tension[edges.cell_data["edge_id"][0]])
    assert set(np.unique(tension)) == {1.0, 2.5}
    meta = json.loads(written[2].read_text())
    assert meta["type_names"] == list(TYPES) and meta["tissue"] == 1 and meta["step"] == 7


def test_exported_mesh_imports_back_into_a_tissue(tmp_path: Path) -> None:
    tissue = _mixed_tissue()
    free = tissue.free.clone()
    free[:, 5] = torch.tensor([True, False, True])
    tissue = tissue.replace(free=free)
    export.write_vtu(tmp_path / "m.vtu", tissue, b=0)
    back = export.read_mesh(tmp_path / "m.vtu", batch_size=2)
    assert back.type_names == TYPES
    assert torch.equal(back.x, tissue.x) and torch.equal(back.cell_type, tissue.cell_type)
    assert back.polygons(0) == tissue.polygons(0)
    assert torch.equal(back.free, tissue.free)


def test_foreign_mesh_is_imported(tmp_path: Path) -> None:
    # "another program": a 3 x 2 quad grid in float32, one point used by nobody, a line
    # block and no torchvertex data, written as legacy VTK
    pts = np.array([(i, j, 0.1 * i * j) for j in range(3) for i in range(4)] + [(9, 9, 9)], dtype=np.float32)
    quads = np.array([[4 * j + i, 4 * j + i + 1, 4 * (j + 1) + i + 1, 4 * (j + 1) + i]
                      for j in range(2) for i in range(3)])
    mesh = meshio.Mesh(pts, [("quad", quads), ("line", np.array([[0, 1]]))],
                       cell_data={"label": [np.arange(6), np.zeros(1)]})
    mesh.write(tmp_path / "grid.vtk")
    tissue = export.read_mesh(tmp_path / "grid.vtk", batch_size=3, seed=[1, 2, 3])
    assert tissue.batch_size == 3 and tissue.n_cells == 6 and tissue.n_vertices == 12
    assert tissue.type_names == ("cell",)
    assert int((~tissue.free[0, :, 0]).sum()) == 10  # the outer ring of the 4 x 3 grid is fixed
    np.testing.assert_allclose(tissue.x[0].numpy(), pts[:12], rtol=1e-7)
    assert float(tv.energy(tissue, tv.Params())[0]) > 0
    meshio.Mesh(pts, [("line", np.array([[0, 1]]))]).write(tmp_path / "lines.vtk")
    with pytest.raises(FileFormatError, match="lines.vtk: no polygon cells"):
        export.read_mesh(tmp_path / "lines.vtk")
    (tmp_path / "junk.vtu").write_text("<VTKFile><broken")
    with pytest.raises(FileFormatError, match="junk.vtu: not a mesh meshio can read"):
        export.read_mesh(tmp_path / "junk.vtu")


def test_trajectory_exports_as_pvd_time_series(tmp_path: Path) -> None:
    tissue, pat = _sheet(2)
    path = tmp_path / "tr.h5"
    with TrajectoryWriter(path, every=50, source=pat, mode="w") as rec:
        rec.write(tissue, 0)
        tv.simulate(tissue, pat, CFG, on_check=rec)
    pvd = export.export_trajectory(path, tmp_path / "vtk", tissue=1)
    sets = ET.parse(pvd).getroot().find("Collection").findall("DataSet")
    tr = Trajectory(path)
    assert len(sets) == tr.n_frames == 4
    np.testing.assert_allclose([float(s.get("timestep")) for s in sets], tr.times[:, 1])
    for s in sets:
        mesh = meshio.read(pvd.parent / s.get("file"))
        assert sum(len(c.data) for c in mesh.cells) == tissue.n_cells
    assert len(ET.parse(pvd.parent / "edges.pvd").getroot().find("Collection")) == 4


# --------------------------------------------------------------------- figures
def _png_pixels(path: Path) -> np.ndarray:
    import matplotlib.image

    return matplotlib.image.imread(path)


def test_3d_render_of_a_buckled_sheet_is_a_real_picture(tmp_path: Path) -> None:
    tissue = _bump()
    pat = tv.Pattern.build(TYPES, tension={("outside", "patch"): 2.0})
    ax = render.plot_tissue_3d(tissue, 0, pat, elev=20, azim=30)
    out = render.save_figure(ax.figure, tmp_path / "bud.png", dpi=100)
    img = _png_pixels(out)
    assert out.stat().st_size > 10_000
    assert img.shape[:2] == (600, 800)
    background = np.all(img[..., :3] > 0.99, axis=-1)
    assert background.mean() < 0.9 and background.mean() > 0.1
    patch = np.array(matplotlib_rgb(render.TYPE_COLOURS[1]))
    assert (np.abs(img[..., :3] - patch).max(-1) < 0.08).sum() > 200  # the patch colour is visible
    for view, kw in (("top", {"color_by": "height"}), ("side", {})):
        fn = render.plot_top_view if view == "top" else render.plot_side_section
        path = render.save_figure(fn(tissue, 0, source=pat, **kw).figure, tmp_path / f"{view}.png")
        assert not np.all(_png_pixels(path)[..., :3] > 0.99)


def matplotlib_rgb(colour: str) -> tuple[float, float, float]:
    import matplotlib.colors

    return matplotlib.colors.to_rgb(colour)


def test_side_section_follows_the_bud() -> None:
    tissue = _bump(height=2.0)
    segs, cells = render.section_segments(tissue, 0, axis="x", position=0.0)
    assert len(segs) > 5 and segs[..., 1].max() == pytest.approx(2.0, abs=0.15)
    assert np.all(np.abs(segs[..., 1] - 2.0 * np.exp(-segs[..., 0] ** 2 / 6.0)) < 0.2)


def test_batch_grid_and_run_figures(tmp_path: Path) -> None:
    tissue, pat = _sheet(3)
    fig = render.plot_batch(tissue, pat, view="top", ncols=2, panel_size=(3, 3))
    assert len([a for a in fig.axes if a.get_label() != "<colorbar>"]) == 3
    render.save_figure(fig, tmp_path / "grid.png", dpi=50)
    written = render.write_run_figures(tmp_path / "run", tissue, pat, indices=[0, 2], dpi=40)
    assert [p.name for p in written] == ["final_3d.png", "final_top.png", "final_side.png"]
    assert all(p.stat().st_size > 2_000 for p in written)
    with pytest.raises(ValueError, match="needs the run's trajectory_path"):
        render.write_run_figures(tmp_path / "run", tissue, pat, indices=[0], movie=True)
    with pytest.raises(ValueError, match="unknown color_by 'colour'"):
        render.plot_top_view(tissue, 0, pat, color_by="colour")


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tissue, pat = _sheet(2)
    path = tmp_path_factory.mktemp("movie") / "trajectory.h5"
    with TrajectoryWriter(path, every=50, source=pat, mode="w") as rec:
        rec.write(tissue, 0)
        tv.simulate(tissue, pat, CFG, on_check=rec)
    return path


def test_movie_has_one_frame_per_recorded_frame(recorded: Path, tmp_path: Path) -> None:
    import imageio_ffmpeg
    from PIL import Image

    n = Trajectory(recorded).n_frames
    mp4 = render.render_movie(recorded, tmp_path / "m.mp4", tissue=1, dpi=40, figsize=(4, 3))
    assert imageio_ffmpeg.count_frames_and_secs(str(mp4))[0] == n
    gif = render.render_movie(recorded, tmp_path / "m.gif", view="top", frames=[0, 2, -1], dpi=30,
                              figsize=(4, 3), color_by="area")
    with Image.open(gif) as im:
        assert im.n_frames == 3


def test_render_cli_on_a_run_directory(recorded: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert render.main([str(recorded.parent), "--out", str(out), "--views", "top", "side", "--tissues", "1",
                        "--movie", "--format", "gif", "--movie-view", "side", "--dpi", "30"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["run_frame000003_side.png", "run_frame000003_top.png", "run_tissue1.gif"]
    (tmp_path / "bad.h5").write_text("not a trajectory")
    assert render.main([str(tmp_path / "bad.h5")]) == 2
