"""Tissue construction, mesh validation and boundaries."""

import math

import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex.tissue import hexagon_polygons


def test_hex_sheet_counts_and_orientation():
    t = tv.hex_sheet(16, 19, patch_radius=2.1)
    assert (t.n_cells, t.batch_size) == (304, 1)
    assert t.n_vertices - t.n_edges + t.n_cells == 1  # Euler characteristic of a disc
    assert int((t.cell_type == 1).sum()) == 14  # docs/physics.md §8: a patch of about 14 cells
    g = tv.tissue_geometry(t)
    assert torch.all(g.normal[0, :, 2] > 0.999)
    side = tv.equilibrium_side(1, 0.1, 1, 1.5 * math.sqrt(3))
    assert torch.allclose(g.area, torch.tensor(1.5 * math.sqrt(3) * side**2, dtype=t.dtype))
    # twins, next and face are consistent
    h = torch.arange(2 * t.n_edges)
    origin, nxt, face = t.origin[0].long(), t.next[0].long(), t.face[0].long()
    assert torch.all(origin[nxt[h]] == origin[h ^ 1])  # next starts where h ends
    assert torch.all(face[nxt[h]] == face[h])


def test_from_polygons_fixes_inconsistent_orientation():
    v, polys, _ = hexagon_polygons(3, 3, 1.0)
    flipped = [p[::-1] if i % 2 else p for i, p in enumerate(polys)]
    t = tv.Tissue.from_polygons(v, flipped)
    assert torch.all(tv.tissue_geometry(t).normal[0, :, 2] > 0.999)
    assert t.boundary_vertex.sum() == int((~t.free[0, :, 0]).sum())


def test_stack_keeps_each_tissue():
    a = tv.hex_sheet(4, 4, z_noise=0.1, seed=1)
    b = tv.hex_sheet(4, 4, z_noise=0.1, seed=2)
    s = tv.Tissue.stack([a, b])
    assert s.batch_size == 2
    assert torch.equal(s.x[1], b.x[0]) and not torch.equal(s.x[0], s.x[1])
    with pytest.raises(tv.MeshError, match="sizes"):
        tv.Tissue.stack([a, tv.hex_sheet(5, 4)])


def test_seeded_z_noise_is_per_tissue_and_reproducible():
    t = tv.hex_sheet(5, 5, z_noise=0.01, batch_size=3, seed=[4, 5, 4])
    assert torch.equal(t.x[0], t.x[2]) and not torch.equal(t.x[0], t.x[1])
    assert float(t.x[..., 2].abs().max()) <= 0.01
    assert torch.all(t.x[..., 2][~t.free[..., 2]] == 0)


def square_grid(n=2):
    v = [(i, j, 0.0) for j in range(n + 1) for i in range(n + 1)]
    polys = [[j * (n + 1) + i, j * (n + 1) + i + 1, (j + 1) * (n + 1) + i + 1, (j + 1) * (n + 1) + i]
             for j in range(n) for i in range(n)]
    return v, polys


@pytest.mark.parametrize("case, match", [
    ("short", "at least 3"),
    ("range", "outside 0"),
    ("nan", "non-finite"),
    ("three", "shared by 3 cells"),
    ("unused", "belongs to no polygon"),
    ("repeat", "visits a vertex twice"),
    ("moebius", "cannot be oriented"),
])
def test_malformed_meshes_are_refused_with_a_clear_error(case, match):
    v, polys = square_grid()
    if case == "short":
        polys = polys + [[0, 1]]
    elif case == "range":
        polys = [[0, 1, 99]] + polys
    elif case == "nan":
        v = [list(p) for p in v]
        v[4][1] = float("nan")
    elif case == "three":
        v = v + [(0.5, 0.5, 1.0)]
        polys = polys + [[1, 4, len(v) - 1]]
    elif case == "unused":
        v = v + [(5.0, 5.0, 0.0)]
    elif case == "repeat":
        polys = [[0, 1, 4, 1]] + polys[1:]
    elif case == "moebius":
        n = 6
        ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
        v = []
        for a in ang:
            for s in (-0.3, 0.3):
                v.append(((1 + s * np.cos(a / 2)) * np.cos(a), (1 + s * np.cos(a / 2)) * np.sin(a), s * np.sin(a / 2)))
        polys = [[2 * k, 2 * k + 1, 2 * k + 3, 2 * k + 2] for k in range(n - 1)] + [[2 * n - 2, 2 * n - 1, 0, 1]]
    with pytest.raises(tv.MeshError, match=match):
        tv.Tissue.from_polygons(v, polys)


def test_mesh_errors_are_value_errors():
    assert issubclass(tv.MeshError, ValueError) and issubclass(tv.ParameterError, ValueError)


def test_equilibrium_side_reference_value_and_stationarity():
    A0 = 1.5 * math.sqrt(3)
    side = tv.equilibrium_side(1.0, 0.1, 1.0, A0)
    assert abs(side - 0.767) < 5e-4
    h = 1e-6
    de = (tv.hexagon_cell_energy(side + h, 1, 0.1, 1, A0) - tv.hexagon_cell_energy(side - h, 1, 0.1, 1, A0)) / (2 * h)
    assert abs(de) < 1e-8
    # the same stationarity from the model's own energy: one hexagon whose edges are half-shared
    v, polys, _ = hexagon_polygons(1, 1, 1.0)
    t = tv.Tissue.from_polygons(v, polys)
    scale = torch.tensor(side, dtype=torch.float64, requires_grad=True)
    e = tv.energy(t, tv.Params(sigma=0.5), x=t.x * scale)
    (g,) = torch.autograd.grad(e.sum(), scale)
    assert abs(float(g)) < 1e-10


@pytest.mark.parametrize("a, b, sigma", [(0.0, 0.0, -1.0), (1.0, 2.0, 5.0), (0.0, 0.0, 1.0)])
def test_no_equilibrium_is_refused(a, b, sigma):
    with pytest.raises(tv.ParameterError, match="no stable equilibrium"):
        tv.equilibrium_side(a, b, sigma, 1.5 * math.sqrt(3))


def test_negative_stiffness_is_refused():
    with pytest.raises(tv.ParameterError, match="negative"):
        tv.equilibrium_side(-1.0, 0.1, 1.0, 2.0)


def test_uniform_sheet_at_equilibrium_side_has_no_interior_force():
    t = tv.hex_sheet(8, 8)
    f = tv.forces(t, tv.Params())
    assert float((f * t.free).abs().max()) < 1e-12


def test_constraints_per_axis():
    t = tv.hex_sheet(4, 4)
    free_v = int(torch.nonzero(t.free[0, :, 0])[0])
    c = tv.constrain(t, [free_v], "x")
    assert c.free[0, free_v].tolist() == [True, False, False]
    assert not tv.confine_to_plane(t).free[..., 2].any()
    with pytest.raises(tv.ParameterError):
        tv.constrain(t, [free_v], "q")


def test_derived_masks_and_heights_by_hand():
    from torchvertex.geometry import max_height

    t = tv.hex_sheet(8, 9, patch_radius=1.6, z_noise=0.2, batch_size=2, seed=[3, 4])
    patch = t.cell_type == 1
    for b in range(2):  # the vertices of the patch cells, from the loops one cell at a time
        want = {int(v) for c in torch.nonzero(patch[b]).flatten() for v, m in zip(t.loops[b, c], t.loop_mask[b, c])
                if m}
        assert set(torch.nonzero(t.vertices_of(patch)[b]).flatten().tolist()) == want
    faces = t.edge_faces
    interior = (faces >= 0).all(-1)
    assert torch.equal(t.interior_edges, interior & t.edge_alive)
    types = t.edge_cell_types
    assert ((types == -1) == (faces < 0)).all()
    ring = t.type_pair_edges(0, 1)
    assert torch.equal(ring, t.type_pair_edges(1, 0)) and ring.any()
    assert torch.equal(ring, interior & (types[..., 0] != types[..., 1]))
    # the height over a vertex set: |z - mean z of the fixed vertices|, largest over the set
    z = t.x[..., 2]
    fixed = ~t.free[..., 2]
    ref = torch.stack([z[b][fixed[b]].mean() for b in range(2)])
    mask = t.vertices_of(patch)
    want = torch.stack([(z[b][mask[b]] - ref[b]).abs().max() for b in range(2)])
    torch.testing.assert_close(max_height(t, vertices=mask), want, rtol=0, atol=1e-15)
    assert (max_height(t) >= max_height(t, vertices=mask)).all()
