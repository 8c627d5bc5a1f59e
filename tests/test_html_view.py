"""The self-contained HTML view of a run (issue 31, item 8): ``render --html``."""

import json
import re
import shutil
import subprocess

import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex import html_view, render
from torchvertex.trajectory import TrajectoryWriter


def _run_dir(tmp_path, frames=3):
    """A run directory with a ``trajectory.h5`` of two tissues over ``frames`` frames, the
    second tissue's sheet lifted into a dome, one T1 in tissue 0 between frames 1 and 2."""
    from torchvertex import topology as topo

    t = tv.hex_sheet(4, 5, batch_size=2)
    pattern = tv.uniform_pattern(t.type_names, c=0.05)
    out = tmp_path / "run"
    with TrajectoryWriter(out / "trajectory.h5", every=None, final=False, source=pattern, mode="w") as rec:
        for k in range(frames):
            x = t.x.clone()
            r2 = (x[1, :, :2] ** 2).sum(-1)
            x[1, :, 2] = 0.5 * k * torch.exp(-r2 / 4.0)
            t = t.replace(x=x)
            if k == 2:
                edges = torch.full((2, 1), -1)
                edges[0] = int(torch.nonzero(topo.eligible_edges(t)[0]).flatten()[10])
                t, _ = topo.transition(t, edges)
            rec.write(t, 10 * k)
    return out, t


def _data(html: str) -> dict:
    return json.loads(re.search(r'<script id="tv-data" type="application/json">(.*?)</script>', html, re.S).group(1))


def test_the_html_page_is_self_contained_and_holds_every_frame(tmp_path):
    run, last = _run_dir(tmp_path)
    path = html_view.write_html(run)
    assert path == run / "render" / "view.html"
    html = path.read_text()
    assert not re.search(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//""", html, re.I)  # nothing fetched
    assert "<script src" not in html and "<link" not in html
    data = _data(html)
    assert data["type_names"] == list(last.type_names)
    assert [t["index"] for t in data["tissues"]] == [0, 1] and data["frames"] == [0, 10, 20]
    assert {"area", "height", "energy"} <= set(data["quantities"])
    for b, tissue in enumerate(data["tissues"]):
        assert len(tissue["frames"]) == 3
        final = tissue["frames"][-1]
        cells = final["cells"] if isinstance(final["cells"], list) else tissue["frames"][final["cells"]]["cells"]
        live = last.sides[b] >= 3
        assert len(cells) == int(live.sum()) == len(final["q"]["area"])
        # the page's positions are the tissue's, to 4 decimals, in the order the loops use them
        x = np.array(final["x"], dtype=float).reshape(-1, 3)
        used = np.unique(np.concatenate([last.loops[b, c, :n].numpy() for c, n in enumerate(last.sides[b]) if n >= 3]))
        assert np.abs(x - last.x[b, used].numpy()).max() <= 5e-5
        assert sorted({v for c in cells for v in c}) == list(range(len(used)))
    dome = data["tissues"][1]["frames"]
    assert max(dome[2]["q"]["height"]) > max(dome[0]["q"]["height"]) == 0
    # tissue 1 has no T1: its later frames refer to the first frame's loops; tissue 0 changed at frame 2
    assert dome[1]["cells"] == 0 and dome[2]["cells"] == 0
    assert isinstance(data["tissues"][0]["frames"][2]["cells"], list)


def test_the_page_falls_back_to_the_final_geometry_and_the_cli_writes_it(tmp_path):
    t = tv.hex_sheet(3, 4, batch_size=2)
    run = tmp_path / "npz_run"
    run.mkdir()
    np.savez(run / "final_geometry.npz", x=t.x.numpy(), loops=t.loops.numpy(), loop_mask=t.loop_mask.numpy(),
             cell_type=t.cell_type.numpy(), vertex_alive=t.vertex_alive.numpy(), finished=np.array([True, False]),
             type_names=np.array(t.type_names))
    assert render.main([str(run), "--html", "--out", str(tmp_path / "out")]) == 0
    data = _data((tmp_path / "out" / "view.html").read_text())
    assert data["source"].endswith("final_geometry.npz")
    assert [t["index"] for t in data["tissues"]] == [0]  # tissue 1 did not finish: nothing to show
    (frame,) = data["tissues"][0]["frames"]
    assert len(frame["cells"]) == t.n_cells and frame["step"] is None
    assert np.allclose(frame["q"]["area"], tv.geometry(t.x, t.loops, t.loop_mask).area[0].numpy(), rtol=1e-3)
    assert render.main([str(tmp_path / "missing"), "--html"]) == 2


def _palette_pixels(png, colours, shade=(0.55, 1.02), tol=14.0):
    """Fraction of the image's pixels that are one of ``colours`` (hex) under the page's
    shading (scaled by a factor in ``shade``), per colour."""
    from PIL import Image

    img = np.asarray(Image.open(png).convert("RGB"), dtype=float).reshape(-1, 3)
    out = []
    for h in colours:
        c = np.array([int(h[i:i + 2], 16) for i in (1, 3, 5)], dtype=float)
        s = img @ c / (c @ c)
        near = np.linalg.norm(img - s[:, None] * c, axis=1) < tol
        out.append(float((near & (s >= shade[0]) & (s <= shade[1])).mean()))
    return out


@pytest.mark.slow
def test_headless_chromium_shows_the_sheet(tmp_path):
    """The page opened in headless Chromium (Debian's package) draws the sheet: a fair part
    of the screenshot is the cell colour, not just background, and coloured by height the
    dome spans the colour map."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium)")
    pytest.importorskip("PIL")
    run, _ = _run_dir(tmp_path)
    path = html_view.write_html(run)
    shots = {}
    for name, anchor in (("type", ""), ("height", "#tissue=1&colour=height&frame=2")):
        png = tmp_path / f"{name}.png"
        subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                        "--disable-background-networking", "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={png}", "--window-size=800,600",
                        path.as_uri() + anchor], check=True, capture_output=True, timeout=120)
        shots[name] = png
    (sheet,) = _palette_pixels(shots["type"], html_view.TYPE_COLOURS[:1])
    assert sheet > 0.08, sheet  # the hexagons cover a good part of the canvas (about 14 %)
    (background,) = _palette_pixels(shots["type"], ["#fbfbfd"], shade=(0.99, 1.01), tol=3)
    assert 0.3 < background < 0.9, background
    # coloured by height the dome spans the colour map: both ends of viridis appear
    low, high = _palette_pixels(shots["height"], ["#440154", "#fde725"], shade=(0.55, 1.02), tol=40)
    assert low > 0.002 and high > 0.002, (low, high)
