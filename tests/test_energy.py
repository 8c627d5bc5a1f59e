"""Energy and forces: autograd against the analytic expressions of docs/physics.md §1."""

import math

import numpy as np
import pytest
import torch

import torchvertex as tv
from torchvertex.tissue import hexagon_polygons


def perturbed_sheet(nx=4, ny=4, seed=0, amp=0.15, batch=1):
    t = tv.hex_sheet(nx, ny, batch_size=batch)
    g = torch.Generator().manual_seed(seed)
    x = t.x + amp * torch.randn(t.x.shape, generator=g, dtype=t.dtype)
    return t.replace(x=x)


def random_params(t, seed=1):
    g = torch.Generator().manual_seed(seed)
    B, C, E = t.batch_size, t.n_cells, t.n_edges

    def r(*s, lo=0.5, hi=1.5):
        return lo + (hi - lo) * torch.rand(*s, generator=g, dtype=t.dtype)

    return tv.Params(a=r(B, C), b=r(B, C, lo=0.05, hi=0.2), sigma=r(B, E, lo=-0.5, hi=1.5),
                     A0=r(B, C, lo=1.0, hi=2.5), c=r(B, E, lo=0.1, hi=0.5))


def analytic_forces(t, p, b=0):
    """Forces from the analytic expressions (loops over cells; tests only)."""
    x = t.x[b].numpy()
    f = np.zeros_like(x)
    polys = t.polygons(b)
    a, bb, A0 = (p.a[b].numpy(), p.b[b].numpy(), p.A0[b].numpy())
    sigma, c = p.sigma[b].numpy(), p.c[b].numpy()
    normals, areas, dvec = [], [], []
    for ci, loop in enumerate(polys):
        xs = x[loop]
        n = len(loop)
        av = 0.5 * sum(np.cross(xs[k], xs[(k + 1) % n]) for k in range(n))
        A = np.linalg.norm(av)
        nrm = av / A
        normals.append(nrm)
        areas.append(A)
        d = {loop[k]: xs[(k + 1) % n] - xs[k - 1] for k in range(n)}
        dvec.append(d)
        L = sum(np.linalg.norm(xs[(k + 1) % n] - xs[k]) for k in range(n))
        for k in range(n):
            xi = xs[k]
            up, um = xs[(k + 1) % n] - xi, xs[k - 1] - xi
            f[loop[k]] += 2 * bb[ci] * L * (up / np.linalg.norm(up) + um / np.linalg.norm(um))
            dA = 0.5 * np.cross(d[loop[k]], nrm)
            f[loop[k]] += -2 * a[ci] * (A - A0[ci]) * dA
    ev = t.edge_vertices[b].numpy()
    faces = t.edge_faces[b].numpy()
    for e, (i, j) in enumerate(ev):
        u = x[j] - x[i]
        u /= np.linalg.norm(u)
        f[i] += sigma[e] * u
        f[j] -= sigma[e] * u
        fa, fb = faces[e]
        if fa < 0 or fb < 0:
            continue
        for al, be in ((fa, fb), (fb, fa)):
            na, nb, A = normals[al], normals[be], areas[al]
            w = (nb - na * (na @ nb)) / A
            for v, d in dvec[al].items():
                f[v] += c[e] * 0.5 * np.cross(d, w)
    return f


def test_forces_match_analytic_expressions():
    t = perturbed_sheet(4, 4, seed=3, amp=0.2)
    p = random_params(t)
    f = tv.forces(t, p)[0].numpy()
    fa = analytic_forces(t, p)
    assert np.abs(f - fa).max() < 1e-10 * max(1.0, np.abs(fa).max())


def test_each_term_matches_analytic_expression():
    t = perturbed_sheet(3, 3, seed=5, amp=0.2)
    full = random_params(t)
    zero_c = torch.zeros_like(full.c)
    for kw in ({"b": 0 * full.b, "sigma": 0 * full.sigma, "c": zero_c},      # area only
               {"a": 0 * full.a, "sigma": 0 * full.sigma, "c": zero_c},      # perimeter only
               {"a": 0 * full.a, "b": 0 * full.b, "c": zero_c},              # tension only
               {"a": 0 * full.a, "b": 0 * full.b, "sigma": 0 * full.sigma}):  # bending only
        p = tv.Params(**{**full.__dict__, **kw})
        assert np.abs(tv.forces(t, p)[0].numpy() - analytic_forces(t, p)).max() < 1e-10


def test_forces_match_central_finite_differences():
    t = perturbed_sheet(3, 3, seed=7, amp=0.2)
    p = random_params(t, seed=2)
    f = tv.forces(t, p)[0]
    h = 1e-6
    rng = np.random.default_rng(0)
    for _ in range(12):
        v, k = int(rng.integers(t.n_vertices)), int(rng.integers(3))
        xp, xm = t.x.clone(), t.x.clone()
        xp[0, v, k] += h
        xm[0, v, k] -= h
        fd = -(tv.energy(t, p, x=xp) - tv.energy(t, p, x=xm)) / (2 * h)
        assert abs(float(fd[0]) - float(f[v, k])) < 1e-6


def test_gradcheck_float64():
    t = perturbed_sheet(2, 2, seed=1, amp=0.2)
    p = random_params(t, seed=4)
    x = t.x.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda y: tv.energy(t, p, x=y), (x,), eps=1e-6, atol=1e-6)


def test_energy_invariant_under_rigid_motions():
    t = perturbed_sheet(4, 3, seed=2, amp=0.2)
    p = random_params(t, seed=3)
    e0 = tv.energy(t, p)
    q = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(1), dtype=t.dtype))[0]
    if torch.det(q) < 0:
        q[:, 0] *= -1
    x = t.x @ q.T + torch.tensor([3.0, -7.0, 11.0], dtype=t.dtype)
    assert torch.allclose(tv.energy(t, p, x=x), e0, rtol=1e-12, atol=1e-10)


def test_vector_area_is_shoelace_area_and_origin_independent():
    rng = np.random.default_rng(4)
    ang = np.sort(rng.uniform(0, 2 * np.pi, 7))
    r = rng.uniform(0.5, 1.5, 7)
    xy = np.stack([r * np.cos(ang), r * np.sin(ang)], 1)
    shoelace = 0.5 * abs(np.sum(xy[:, 0] * np.roll(xy[:, 1], -1) - np.roll(xy[:, 0], -1) * xy[:, 1]))
    pts = np.concatenate([xy, np.zeros((7, 1))], 1)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    for shift in (np.zeros(3), np.array([100.0, -50.0, 20.0])):
        verts = pts @ q.T + shift
        t = tv.Tissue.from_polygons(verts, [list(range(7))])
        g = tv.tissue_geometry(t)
        assert abs(float(g.area[0, 0]) - shoelace) < 1e-12
        n = g.normal[0, 0].numpy()
        assert abs(abs(n @ q[:, 2]) - 1) < 1e-12


def test_regular_hexagon_area_and_perimeter():
    side = 0.8
    v, polys, _ = hexagon_polygons(1, 1, side)
    g = tv.tissue_geometry(tv.Tissue.from_polygons(v, polys))
    assert abs(float(g.area[0, 0]) - 1.5 * math.sqrt(3) * side**2) < 1e-12
    assert abs(float(g.perimeter[0, 0]) - 6 * side) < 1e-12


def test_per_term_breakdown_sums_to_total():
    t = perturbed_sheet(3, 3)
    p = random_params(t)
    terms = tv.energy(t, p, per_term=True)
    assert set(terms) == {"area", "perimeter", "tension", "bending"}
    assert torch.allclose(sum(terms.values()), tv.energy(t, p), rtol=1e-13)


def test_flat_sheet_has_no_bending_energy():
    t = tv.hex_sheet(4, 4)
    terms = tv.energy(t, tv.Params(c=0.5), per_term=True)
    assert float(terms["bending"].abs().max()) < 1e-14


def test_float32_agrees_with_float64():
    t = perturbed_sheet(6, 6, seed=9, amp=0.1)
    p = tv.Params(c=0.1)
    e64, f64 = tv.energy_and_forces(t, p)
    t32 = t.to(dtype=torch.float32)
    e32, f32 = tv.energy_and_forces(t32, p)
    assert e32.dtype == torch.float32 and f32.dtype == torch.float32
    assert torch.allclose(e32.double(), e64, rtol=1e-5)
    assert (f32.double() - f64).abs().max() < 1e-4 * f64.abs().max()


def test_pattern_tensions_by_type_pair():
    t = tv.hex_sheet(7, 7, patch_radius=1.1)
    pat = tv.Pattern.build(("outside", "patch"), tension={("patch", "outside"): 3.0, ("outside", "outside"): 0.5},
                           cells={"outside": {"a": 0.2}})
    p = pat.resolve(t)
    faces = t.edge_faces[0]
    types = t.cell_type[0]
    interior = (faces >= 0).all(1)
    cable = interior & (types[faces[:, 0].clamp_min(0)] != types[faces[:, 1].clamp_min(0)])
    n_patch = int((types == 1).sum())
    assert n_patch >= 3 and int(cable.sum()) >= n_patch  # the ring around the patch
    assert torch.all(p.sigma[0][cable] == 3.0)
    both_out = interior & (types[faces[:, 0].clamp_min(0)] == 0) & (types[faces[:, 1].clamp_min(0)] == 0)
    assert torch.all(p.sigma[0][both_out] == 0.5)
    assert torch.all(p.a[0][types == 0] == 0.2) and torch.all(p.a[0][types == 1] == 1.0)


def test_ramp_and_midline_profile_and_noise():
    t = tv.hex_sheet(7, 7, patch_radius=1.1, batch_size=2, seed=[1, 2])
    pat = tv.Pattern.build(("outside", "patch"), tension={("patch", "outside"): 3.0},
                           ramps=[{"pair": ("patch", "outside"), "t0": 0.0, "t1": 2.0, "start": 1.0, "end": 3.0}],
                           noise={("patch", "outside"): 0.15}).expand(2)
    t = t.replace(t=torch.tensor([0.5, 5.0], dtype=t.dtype))
    t = pat.draw_noise(t)
    p = pat.resolve(t)
    cable = p.sigma != 1.0
    s0 = p.sigma[0][cable[0]]
    s1 = p.sigma[1][cable[1]]
    assert s0.min() >= 1.5 * 0.85 - 1e-12 and s0.max() <= 1.5 * 1.15 + 1e-12
    assert s1.min() >= 3 * 0.85 - 1e-12 and s1.max() <= 3 * 1.15 + 1e-12
    assert not torch.allclose(s0 / s0.mean(), s1 / s1.mean())  # different seeds, different noise
    prof = tv.Pattern.build(("outside", "patch"), profiles=[{"pair": ("patch", "outside")}]).with_centre_from(
        t.select([0]), "patch")
    sig = prof.resolve(t.select([0])).sigma[0]
    mid = tv.edge_midpoints(t.select([0]))[0]
    top = (sig > 1.0) & (mid[:, 1] > 0.5) & (mid[:, 0].abs() < 0.3)
    assert top.any() and torch.allclose(sig[top], torch.tensor(3.4, dtype=sig.dtype), atol=0.05)


@pytest.mark.parametrize("bad", [{"a": -1.0}, {"b": -0.1}, {"c": -0.01}, {"A0": -1.0}, {"sigma": float("nan")}])
def test_impossible_parameters_are_refused(bad):
    with pytest.raises(tv.ParameterError):
        tv.Params(**bad)
