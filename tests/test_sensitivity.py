"""Gradients of outcomes with respect to parameters (torchvertex.sensitivity), on an 8 × 9 sheet.

Every derivative is checked against central finite differences of states re-relaxed at
θ ± h (Newton to a force of 1e-11 from the base state), in float64.
"""

import dataclasses

import numpy as np
import pytest
import torch

from torchvertex import hex_sheet
from torchvertex import sensitivity as sens
from torchvertex.dynamics import FireConfig, relax, resolve_params
from torchvertex.errors import ConfigError, ParameterError
from torchvertex.outcomes import ring_edges
from torchvertex.patterning import Pattern
from torchvertex.stability import add_z_noise, bisect_crossing, leading_eigenvalue
from torchvertex.studies.buckling import cable_pattern, stiffness_pattern
from torchvertex.tissue import RUNNING, Tissue

FIRE = FireConfig(force_tol=1e-6, max_steps=30_000, dt_max=0.2)
H_FD = 1e-5


def cable_source(c: float, batch: int):
    base = Pattern.stack([cable_pattern(1.0, c)] * batch)
    return lambda T: sens.with_pair_value(base, "sigma", ("outside", "patch"), T)


def bending_source(T: float, batch: int):
    base = Pattern.stack([cable_pattern(T, 0.0)] * batch)
    return lambda c: dataclasses.replace(base, c=c.view(-1, 1, 1) * torch.ones_like(base.c), has_bending=True)


def stiffness_source(c: float, batch: int):
    base = Pattern.stack([stiffness_pattern(1.0, c)] * batch)

    def source(f: torch.Tensor) -> Pattern:
        f = f.view(-1, 1)
        one = torch.ones_like(f)
        fo = torch.cat([f, one], 1)
        sigma = base.sigma * torch.stack([fo, torch.cat([one, one], 1)], 1)
        return dataclasses.replace(base, a=base.a * fo, b=base.b * fo, sigma=sigma,
                                   boundary_sigma=base.boundary_sigma * fo)

    return source


def buckled(source, theta: torch.Tensor) -> Tissue:
    """3D equilibria (buckled patch) of an 8 × 9 sheet, refined by Newton."""
    t = hex_sheet(8, 9, patch_radius=1.5, batch_size=theta.shape[0], seed=list(range(theta.shape[0])))
    flat, _ = sens.flat_state(t, source(theta), fire=FIRE)
    b = add_z_noise(flat.replace(status=torch.full_like(flat.status, RUNNING)), 1e-2)
    b, res = sens.refine_equilibrium(relax(b, source(theta), FIRE), source(theta))
    assert bool((res < 1e-11).all())
    return b


def fd_observable(state: Tissue, source, theta: torch.Tensor, observable, delta: torch.Tensor) -> torch.Tensor:
    vals = []
    for sign in (1, -1):
        th = theta + sign * H_FD * delta
        moved, res = sens.refine_equilibrium(state, source(th))
        assert bool((res < 1e-11).all())
        vals.append(observable(moved, sens.detached(resolve_params(source(th), moved))))
    return (vals[0] - vals[1]) / (2 * H_FD)


def energy_observable(tissue, params):
    from torchvertex.energy import energy_terms

    return sum(energy_terms(tissue, params).values())


@pytest.fixture(scope="module")
def cable_state():
    source = cable_source(0.03, 2)
    T = torch.tensor([2.8, 3.2], dtype=torch.float64)
    return source, T, buckled(source, T)


def rel_err(a: torch.Tensor, b: torch.Tensor) -> float:
    return float(((a - b).abs() / b.abs()).max())


def test_height_and_energy_gradient_in_T_match_finite_differences(cable_state):
    source, T, state = cable_state
    height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
    for observable in (height, energy_observable):
        g = sens.equilibrium_gradient(state, source, T, observable)
        fd = fd_observable(state, source, T, observable, torch.ones_like(T))
        assert rel_err(g.grad, fd) <= 1e-5
        assert bool((g.grad.abs() > 1e-3).all())  # a real dependence, not 0 = 0
    assert float(g.residual.max()) < 1e-11
    assert g.work.hessians == 1


def test_gradient_in_bending_and_stiffness_match_finite_differences():
    for source, theta in ((bending_source(3.0, 2), torch.tensor([0.02, 0.05], dtype=torch.float64)),
                          (stiffness_source(0.0, 2), torch.tensor([0.15, 0.25], dtype=torch.float64))):
        state = buckled(source, theta)
        height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
        assert bool((height(state, None) > 0.1).all())  # buckled: the bending and f act
        g = sens.equilibrium_gradient(state, source, theta, height)
        fd = fd_observable(state, source, theta, height, torch.ones_like(theta))
        assert rel_err(g.grad, fd) <= 1e-5


def test_per_edge_tension_gradient_and_tangent(cable_state):
    _, T, state = cable_state
    base = Pattern.stack([cable_pattern(1.0, 0.03)] * 2)
    ring, _ = ring_edges(state, 1)
    ids = torch.nonzero(ring[0]).flatten()
    sigma0 = base.resolve(state).sigma[:, ids].detach() * 0 + T.view(-1, 1)
    source = lambda s: sens.with_edge_values(base, ids, s)  # noqa: E731
    # one vertex's height: the largest over the patch has ties (symmetric vertices), a
    # kink an asymmetric perturbation would see
    top = int((state.x[0, :, 2].abs() * state.vertices_of(state.cell_type == 1)[0]).argmax())
    height = sens.vertex_height([top])
    g = sens.equilibrium_gradient(state, source, sigma0, height)
    assert g.grad.shape == sigma0.shape
    # the gradient in one edge's tension, and the sum over the ring equals the cable's dh/dT
    one = torch.zeros_like(sigma0)
    one[:, 3] = 1.0
    fd = fd_observable(state, source, sigma0, height, one)
    assert rel_err(g.grad[:, 3], fd) <= 1e-5
    gT = sens.equilibrium_gradient(state, cable_source(0.03, 2), T, height).grad
    assert rel_err(g.grad.sum(1), gT) <= 1e-9
    # forward mode: the tangent along that one edge gives the same directional derivative
    dx = sens.equilibrium_tangent(state, source, sigma0, one)
    moved, _ = sens.refine_equilibrium(state, source(sigma0 + H_FD * one))
    back, _ = sens.refine_equilibrium(state, source(sigma0 - H_FD * one))
    assert rel_err(dx.flatten(1).norm(dim=1), ((moved.x - back.x) / (2 * H_FD)).flatten(1).norm(dim=1)) <= 1e-5


def test_cg_solver_matches_dense(cable_state):
    source, T, state = cable_state
    height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
    dense = sens.equilibrium_gradient(state, source, T, height, sens.SolveConfig("dense"))
    cg = sens.equilibrium_gradient(state, source, T, height, sens.SolveConfig("cg", cg_tol=1e-13))
    assert rel_err(cg.grad, dense.grad) <= 1e-8
    assert cg.work.hessians == 0 and cg.work.hvps > 0


def flat_cases():
    cases = [(1.0, 0.0), (1.04, 0.03)]
    t = Tissue.stack([hex_sheet(8, 9, patch_radius=1.5, stretch=s) for s, _ in cases])
    base = Pattern.stack([cable_pattern(1.0, c) for _, c in cases])
    return t, (lambda T: sens.with_pair_value(base, "sigma", ("outside", "patch"), T))


def lam_of(tissue: Tissue, source, theta: torch.Tensor) -> torch.Tensor:
    flat, _ = sens.flat_state(tissue, source(theta))
    return leading_eigenvalue(flat, source(theta), "dense", "z").lambda_max


def test_eigenvalue_derivative_matches_finite_differences():
    t, source = flat_cases()
    T = torch.tensor([2.2, 3.0], dtype=torch.float64)
    flat, _ = sens.flat_state(t, source(T), fire=FIRE)
    res = sens.eigenvalue_gradient(flat, source, T)
    assert torch.allclose(res.value, lam_of(flat, source, T), rtol=1e-10, atol=0)
    fd = (lam_of(flat, source, T + H_FD) - lam_of(flat, source, T - H_FD)) / (2 * H_FD)
    assert rel_err(res.grad, fd) <= 1e-5
    # the motion of the flat state matters: Hellmann-Feynman alone (x held) differs
    th = T.clone().requires_grad_(True)
    x = flat.x.clone().requires_grad_(True)
    q = sens.curvature(res.mode)(flat.replace(x=x), source(th).resolve(flat))
    (frozen,) = torch.autograd.grad(q.sum(), th)
    assert rel_err(-frozen, fd) > 1e-3
    # forward mode (used by the Newton solver) gives the same derivative
    lam, dlam, _ = sens._eigen_forward(flat, source, T, 1.0, sens.SolveConfig(), sens.Counter())
    assert rel_err(dlam, res.grad) <= 1e-9


def test_newton_threshold_matches_bisection_in_fewer_hessians():
    t, source = flat_cases()
    newton = sens.critical_parameter(t, source, torch.full((2,), 2.5, dtype=torch.float64), fire=FIRE)
    assert bool(newton.converged.all()) and float(newton.lambda_max.abs().max()) < 1e-12
    work = sens.Counter()

    def lam_at(mid: np.ndarray, which: np.ndarray) -> np.ndarray:
        # the same flat branch, by Newton from a flat state of the same sheet (warm start)
        sub = newton.tissue.select(torch.as_tensor(which))
        base = source(torch.as_tensor(mid)).select(torch.as_tensor(which))
        flat, _ = sens.flat_state(sub, base, work=work)
        work.hessians += 1
        return leading_eigenvalue(flat, base, "dense", "z").lambda_max.numpy()

    lo, hi, n_eval = bisect_crossing(lam_at, np.array([2.0, 2.5]), np.array([3.0, 4.0]), rtol=1e-9, max_iter=60)
    mid = 0.5 * (lo + hi)
    assert np.max(np.abs(newton.theta.numpy() - mid) / mid) <= 1e-6
    assert newton.work.hessians < work.hessians and newton.iterations < n_eval


def test_run_gradient_checkpointed_equals_plain_and_finite_differences(cable_state):
    source, T, state = cable_state
    start = add_z_noise(state, 0.05)
    height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
    v, g, end = sens.run_gradient(start, source, T, height, n_steps=24, dt=0.05)
    vc, gc, _ = sens.run_gradient(start, source, T, height, n_steps=24, dt=0.05, checkpoint_every=5)
    assert torch.equal(v, vc) and rel_err(gc, g) <= 1e-12
    assert not torch.equal(end.x, start.x)
    fd = (sens.run_gradient(start, source, T + H_FD, height, 24, 0.05)[0]
          - sens.run_gradient(start, source, T - H_FD, height, 24, 0.05)[0]) / (2 * H_FD)
    assert rel_err(g, fd) <= 1e-5


def test_bad_input_is_named():
    with pytest.raises(ConfigError, match="solver"):
        sens.SolveConfig("lu")
    t, source = flat_cases()
    with pytest.raises(ParameterError, match="floating-point"):
        sens.equilibrium_gradient(t, source, torch.tensor([2, 3]), sens.vertex_height())
    with pytest.raises(ConfigError, match="n_steps"):
        sens.run_gradient(t, source, torch.ones(2, dtype=torch.float64), sens.vertex_height(), 0, 0.1)
    with pytest.raises(ConfigError, match="unknown cell type"):
        sens.with_pair_value(cable_pattern(1.0, 0.0), "sigma", ("outside", "bud"), torch.ones(1))


def test_in_plane_hessian_block_equals_the_full_one_with_z_held():
    from torchvertex.boundary import confine_to_plane
    from torchvertex.stability import HessianOperator, hessian

    t, source = flat_cases()
    T = torch.tensor([2.2, 3.0], dtype=torch.float64)
    plane = confine_to_plane(sens.flat_state(t, source(T), fire=FIRE)[0])
    p = source(T).resolve(plane)
    op_xy, op_full = HessianOperator(plane, p), HessianOperator(plane, p)
    H_xy, dofs_xy, _ = hessian(plane, p, "xy", op_xy)
    H_full, dofs_full, _ = hessian(plane, p, "full", op_full)
    assert torch.equal(dofs_xy, dofs_full) and torch.allclose(H_xy, H_full, rtol=0, atol=1e-12)
    assert float(H_xy.abs().max()) > 0.1 and op_xy.count * 3 == op_full.count * 2
