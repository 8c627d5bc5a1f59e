"""Linear stability (docs/physics.md §5): coloured Hessian, eigensolvers, λ_m of the cable study."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from torchvertex import FireConfig, Pattern, Tissue, forces, hex_sheet
from torchvertex.errors import ConfigError
from torchvertex.stability import (
    StabilityConfig,
    crossing,
    distance2_colouring,
    flat_equilibrium,
    hessian,
    lanczos_lowest,
    leading_eigenvalue,
    linear_stability,
    relax_batch,
    vertex_coupling,
)
from torchvertex.studies.buckling import cable_pattern

torch.set_num_threads(1)

FAST = StabilityConfig(fire=FireConfig(force_tol=1e-8, max_steps=5000, dt_max=0.2))


@pytest.fixture(scope="module")
def small_flat() -> tuple[Tissue, Pattern]:
    """A 6 x 7 sheet with a 4-cell patch, two cable tensions, bending on, at flat equilibrium."""
    t = hex_sheet(6, 7, patch_radius=1.1, batch_size=2, seed=[3, 4])
    pat = Pattern.stack([cable_pattern(T, 0.03) for T in (1.0, 2.5)])
    return flat_equilibrium(t, pat, FAST.fire), pat


def _fd_hessian_columns(tissue: Tissue, pat: Pattern, dofs: torch.Tensor, cols: list[int], eps: float = 1e-6):
    p = pat.resolve(tissue)
    out = []
    for j in cols:
        v, a = int(dofs[j]) // 3, int(dofs[j]) % 3
        xp, xm = tissue.x.clone(), tissue.x.clone()
        xp[:, v, a] += eps
        xm[:, v, a] -= eps
        df = (forces(tissue, p, xp) - forces(tissue, p, xm)).flatten(1)[:, dofs]
        out.append(-df / (2 * eps))
    return torch.stack(out, -1)


def test_flat_equilibrium_is_flat_and_converged(small_flat):
    flat, pat = small_flat
    assert (flat.status == 1).all()
    assert float(flat.x[..., 2].abs().max()) == 0.0
    f = forces(flat, pat.resolve(flat)) * flat.free
    assert float(f.norm(dim=-1).amax()) < 1e-8


@pytest.mark.parametrize("bent", [False, True])
def test_hessian_matches_finite_differences_of_forces(small_flat, bent):
    flat, pat = small_flat
    t = flat
    if bent:  # a generic 3D state, where the coupling pattern is the whole story
        x = flat.x.clone()
        gen = torch.Generator().manual_seed(0)
        x[..., 2] += 0.2 * torch.rand(x.shape[:2], generator=gen, dtype=x.dtype) * flat.free[..., 2]
        t = flat.replace(x=x)
    H, dofs, free = hessian(t, pat, "full")
    assert H.shape == (2, dofs.numel(), dofs.numel())
    assert torch.allclose(H, H.transpose(1, 2), atol=1e-10)
    cols = list(range(0, dofs.numel(), 7))
    fd = _fd_hessian_columns(t, pat, dofs, cols)
    assert float((H[:, :, cols] - fd).abs().max()) < 1e-6 * max(1.0, float(H.abs().max()))


def test_colouring_is_distance2(small_flat):
    flat, pat = small_flat
    cp = vertex_coupling(flat, pat.resolve(flat))
    colour = distance2_colouring(cp)
    c2 = ((cp.astype(np.int32) @ cp.astype(np.int32)) > 0).tocoo()
    off = c2.row != c2.col
    assert not np.any(colour[c2.row[off]] == colour[c2.col[off]])
    assert colour.max() + 1 < flat.n_vertices / 2  # far fewer HVPs than DOFs


def test_out_of_plane_block_decouples_at_flat_state(small_flat):
    flat, pat = small_flat
    H, dofs, _ = hessian(flat, pat, "full")
    Hz, dz, _ = hessian(flat, pat, "z")
    z = dofs % 3 == 2
    assert torch.equal(dofs[z], dz)
    assert float(H[:, z][:, :, ~z].abs().max()) < 1e-12
    assert torch.allclose(H[:, z][:, :, z], Hz, atol=1e-12)


@pytest.mark.parametrize("block", ["z", "full"])
def test_dense_and_lanczos_agree(small_flat, block):
    flat, pat = small_flat
    dense = leading_eigenvalue(flat, pat, "dense", block, return_mode=True)
    lanczos = leading_eigenvalue(flat, pat, "lanczos", block, return_mode=True)
    assert lanczos.converged.all()
    assert torch.allclose(dense.lambda_max, lanczos.lambda_max, rtol=1e-6, atol=1e-8)
    # the modes agree up to sign where the eigenvalue is simple
    overlap = (dense.mode * lanczos.mode).flatten(1).sum(1).abs()
    assert (overlap > 0.999).all()
    # the mode is an eigenvector of H with eigenvalue −λ_m (η = 1)
    H, dofs, _ = hessian(flat, pat, block)
    v = dense.mode.flatten(1)[:, dofs]
    Hv = torch.einsum("bij,bj->bi", H, v)
    assert torch.allclose(Hv, -dense.lambda_max.unsqueeze(1) * v, atol=1e-8)


def test_lanczos_on_known_spectrum():
    gen = torch.Generator().manual_seed(1)
    q, _ = torch.linalg.qr(torch.randn(3, 40, 40, generator=gen, dtype=torch.float64))
    evals = torch.linspace(-2.0, 5.0, 40, dtype=torch.float64).expand(3, 40) + torch.arange(3).view(3, 1)
    A = q @ torch.diag_embed(evals) @ q.transpose(1, 2)
    mu, vec, conv, _ = lanczos_lowest(lambda v: torch.einsum("bij,bj->bi", A, v),
                                      torch.randn(3, 40, generator=gen, dtype=torch.float64), max_iter=40)
    assert conv.all()
    assert torch.allclose(mu, evals[:, 0], atol=1e-9)


def test_z_block_is_the_out_of_plane_part_of_the_full_spectrum(small_flat):
    flat, pat = small_flat
    full = leading_eigenvalue(flat, pat, "dense", "full")
    z = leading_eigenvalue(flat, pat, "dense", "z")
    assert z.block == "z" and leading_eigenvalue(flat, pat, "dense", "auto").block == "z"
    assert (full.lambda_max >= z.lambda_max - 1e-12).all()


def test_lambda_changes_sign_across_the_cable_transition():
    """10 x 11 sheet, 10-cell patch, equilibrium size, c = 0: T_crit ≈ 2.1."""
    Ts = (1.5, 3.5)
    t = hex_sheet(10, 11, patch_radius=1.6, batch_size=2)
    pat = Pattern.stack([cable_pattern(T, 0.0) for T in Ts])
    res = linear_stability(t, pat, FAST, return_mode=True)
    assert (res.tissue.status == 1).all()
    assert res.lambda_max[0] < 0 < res.lambda_max[1]
    assert res.mode.shape == (2, t.n_vertices, 3) and float(res.mode[..., :2].abs().max()) == 0.0


def test_batch_equals_single_runs(small_flat):
    flat, pat = small_flat
    both = leading_eigenvalue(flat, pat, "dense", "z").lambda_max
    for b in range(2):
        one = leading_eigenvalue(flat.select([b]), Pattern.stack([cable_pattern((1.0, 2.5)[b], 0.03)]), "dense", "z")
        assert torch.allclose(one.lambda_max, both[b:b + 1], atol=1e-12)


def test_relax_batch_leaves_converged_and_stopped_tissues_alone(small_flat):
    flat, pat = small_flat
    out = relax_batch(flat, pat, FAST.fire)  # already equilibrated: not running, untouched
    assert torch.equal(out.x, flat.x)


def test_crossing_interpolates_and_handles_direction():
    assert crossing([1.0, 2.0, 3.0], [-1.0, -0.5, 0.5]) == pytest.approx(2.5)
    assert crossing([0.1, 0.2, 0.3], [0.2, -0.2, -0.4], unstable_above=False) == pytest.approx(0.15)
    assert np.isnan(crossing([1.0, 2.0], [-1.0, -2.0]))


def test_bad_settings_are_refused():
    with pytest.raises(ConfigError):
        StabilityConfig(method="arnoldi")
    with pytest.raises(ConfigError):
        StabilityConfig(block="xy")
