"""Gradients of outcomes with respect to parameters (docs/gradients.md).

Three kinds, all batched over the ``B`` tissues of a :class:`~torchvertex.Tissue`:

1. **Equilibrium sensitivities** (:func:`equilibrium_gradient`, :func:`equilibrium_tangent`)
   by implicit differentiation of ``∇_x E(x*(θ), θ) = 0`` on the free degrees of freedom:
   ``dx*/dθ = −H⁻¹ ∂²E/∂x∂θ``. The gradient of an observable ``o(x, θ)`` is taken by the
   adjoint: one solve ``H w = ∂o/∂x`` per tissue, then ``do/dθ = ∂o/∂θ − ∂_θ (wᵀ ∇_x E)``,
   for a parameter tensor ``θ`` of any shape (one solve, whatever the number of parameters).
   The solve is dense (the coloured Hessian of :mod:`torchvertex.stability`) or
   conjugate gradients on Hessian-vector products.
2. **Eigenvalue derivatives** (:func:`eigenvalue_gradient`): at a flat equilibrium the
   lowest eigenvalue ``μ`` of the out-of-plane Hessian block, with unit mode ``v``, has
   ``dμ/dθ = vᵀ (∂H/∂θ) v + vᵀ (∂H/∂x · dx*/dθ) v`` (Hellmann–Feynman plus the motion of
   the flat state), i.e. the equilibrium gradient of the observable ``vᵀ H(x, θ) v`` with
   ``v`` held fixed. :func:`critical_parameter` is a safeguarded batched Newton solver
   for the parameter where ``λ_m = −η μ`` crosses zero.
3. **Gradients through a run** (:func:`run_gradient`): backward through fixed-step
   overdamped dynamics without topology changes, with checkpointing.

A *parametrisation* ``source_fn(θ)`` maps a tensor ``θ`` to a :class:`~torchvertex.Params`,
a :class:`~torchvertex.Pattern` or a callable of the tissue (``resolve_params``), built
from ``θ`` by differentiable torch operations (e.g. :func:`with_pair_value`). Returned
gradients are those of ``Σ_b o_b``: with ``θ [B, ...]`` whose row ``b`` acts on tissue
``b`` only, row ``b`` of the gradient is tissue ``b``'s own.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch

from .boundary import confine_to_plane
from .dynamics import FireConfig, ParamSource, relax, resolve_params
from .energy import energy
from .errors import ConfigError, ParameterError
from .params import Params
from .patterning import Pattern
from .stability import HessianOperator, _block_dofs, hessian
from .tissue import EQUILIBRATED, RUNNING, Tissue

SourceFn = Callable[[torch.Tensor], ParamSource]
#: ``observable(tissue, params) -> [B]``: a scalar per tissue of ``tissue.x`` (and of the
#: resolved parameters), written with differentiable torch operations.
Observable = Callable[[Tissue, Params], torch.Tensor]
SOLVERS = ("auto", "dense", "cg")


@dataclass(frozen=True)
class SolveConfig:
    """How the Hessian systems ``H w = r`` of the implicit derivatives are solved.

    Attributes:
        solver: ``"dense"`` (batched coloured Hessian + ``torch.linalg.solve``), ``"cg"``
            (conjugate gradients on Hessian-vector products; H must be positive definite
            on the free DOFs, i.e. a stable equilibrium) or ``"auto"`` (dense up to
            ``dense_max_dof`` DOFs).
        dense_max_dof: largest system solved densely by ``"auto"``.
        cg_tol: CG stops when ``|r| <= cg_tol · |b|`` for every tissue.
        cg_max_iter: CG iteration cap.
    """

    solver: str = "auto"
    dense_max_dof: int = 3000
    cg_tol: float = 1e-12
    cg_max_iter: int = 5000

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ConfigError(f"unknown solver {self.solver!r}; choose one of {SOLVERS}")
        if not self.cg_tol > 0 or self.cg_max_iter < 1 or self.dense_max_dof < 1:
            raise ConfigError("cg_tol must be > 0, cg_max_iter and dense_max_dof >= 1")


@dataclass
class Counter:
    """Work done: dense Hessian assemblies (``hessians``) and Hessian-vector products (``hvps``,
    those of the assemblies included)."""

    hessians: int = 0
    hvps: int = 0

    def add(self, other: Counter) -> None:
        self.hessians += other.hessians
        self.hvps += other.hvps


@dataclass(frozen=True)
class Sensitivity:
    """Result of :func:`equilibrium_gradient` / :func:`eigenvalue_gradient`.

    Attributes:
        value: ``[B]`` the observable (for eigenvalues: λ_m).
        grad: the gradient of ``Σ_b value_b`` with respect to ``θ`` (``θ``'s shape).
        residual: ``[B]`` largest free force at the state (the derivative assumes 0).
        work: Hessians and HVPs spent.
        mode: ``[B, V, 3]`` the unit eigenvector (eigenvalues only), else None.
    """

    value: torch.Tensor
    grad: torch.Tensor
    residual: torch.Tensor
    work: Counter
    mode: torch.Tensor | None = None


# ------------------------------------------------------------ parametrisations
def detached(params: Params) -> Params:
    """``params`` with every tensor detached (no graph back to θ)."""
    return Params(**{f.name: v.detach() if isinstance(v, torch.Tensor) else v
                     for f in dataclasses.fields(Params) for v in (getattr(params, f.name),)})


def with_pair_value(pattern: Pattern, field: str, pair: tuple[str, str], value: torch.Tensor) -> Pattern:
    """``pattern`` with the ``field`` (``"sigma"`` or ``"c"``) of type ``pair`` set to ``value [B]``.

    Differentiable in ``value``: the table becomes ``table + (value − table[pair]) · onehot``
    (both orders of the pair), so ``θ = value`` drives, e.g., the cable tension.
    """
    if field not in ("sigma", "c"):
        raise ConfigError(f"with_pair_value sets 'sigma' or 'c', got {field!r}")
    names = pattern.type_names
    for name in pair:
        if name not in names:
            raise ConfigError(f"unknown cell type {name!r}; known types: {names}")
    i, j = names.index(pair[0]), names.index(pair[1])
    table = getattr(pattern, field).expand(value.shape[0], len(names), len(names))
    onehot = torch.zeros_like(table[:1])
    onehot[0, i, j] = onehot[0, j, i] = 1.0
    new = table + (value.to(table.dtype).view(-1, 1, 1) - table[:, i, j].view(-1, 1, 1)) * onehot
    changes = {field: new}
    if field == "c":
        changes["has_bending"] = True
    return dataclasses.replace(pattern, **changes)


def with_edge_values(source: ParamSource, edges: torch.Tensor, values: torch.Tensor) -> Callable[[Tissue], Params]:
    """A parameter source whose per-edge tension on ``edges [n]`` (edge ids) is ``values [B, n]``.

    The other parameters come from ``source`` at the tissue's state; differentiable in ``values``.
    """
    def resolve(tissue: Tissue) -> Params:
        p = resolve_params(source, tissue)
        sigma = p.sigma if isinstance(p.sigma, torch.Tensor) else \
            torch.tensor(float(p.sigma), dtype=tissue.dtype, device=tissue.device)
        sigma = sigma.to(tissue.dtype).expand(tissue.batch_size, tissue.n_edges)
        onehot = torch.zeros(tissue.n_edges, values.shape[-1], dtype=tissue.dtype, device=tissue.device)
        onehot[edges.long(), torch.arange(edges.numel(), device=tissue.device)] = 1.0
        hit = onehot.sum(1)
        return dataclasses.replace(p, sigma=sigma * (1 - hit) + values.to(tissue.dtype) @ onehot.T)

    return resolve


# ------------------------------------------------------------- Hessian solves
def _equilibrium_block(tissue: Tissue) -> str:
    """``"xy"`` when no tissue has a free z (a flat, confined state), else ``"full"``."""
    return "full" if bool(tissue.free[..., 2].any()) else "xy"


def _dense_solve(tissue: Tissue, params: Params, rhs: torch.Tensor, block: str, work: Counter) -> torch.Tensor:
    op = HessianOperator(tissue, params)
    H, dofs, free = hessian(tissue, params, block, op)
    work.hessians += 1
    work.hvps += op.count
    fm = free.to(H.dtype)
    H = H + torch.diag_embed(1.0 - fm)
    B = rhs.shape[0]
    sol = torch.linalg.solve(H, (rhs.flatten(1)[:, dofs] * fm).unsqueeze(-1)).squeeze(-1) * fm
    out = torch.zeros(B, rhs[0].numel(), dtype=rhs.dtype, device=rhs.device)
    out[:, dofs] = sol
    return out.view_as(rhs)


def _cg_solve(tissue: Tissue, params: Params, rhs: torch.Tensor, config: SolveConfig, work: Counter
              ) -> torch.Tensor:
    """Batched CG on ``P H P w = P rhs``; each tissue stops updating once converged."""
    op = HessianOperator(tissue, params)
    mask = op.mask
    b = rhs * mask
    w = torch.zeros_like(b)
    r, p = b.clone(), b.clone()
    rr = (r * r).flatten(1).sum(1)
    stop = (config.cg_tol * torch.linalg.vector_norm(b.flatten(1), dim=1)) ** 2
    shape = (-1, 1, 1)
    for k in range(config.cg_max_iter):
        live = rr > stop
        if k % 10 == 0 and not bool(live.any()):
            break
        hp = op(p)
        alpha = torch.where(live, rr / (p * hp).flatten(1).sum(1).clamp_min(1e-300), 0.0)
        w = w + alpha.view(shape) * p
        r = r - alpha.view(shape) * hp
        rr_new = (r * r).flatten(1).sum(1)
        p = torch.where(live.view(shape), r + (rr_new / rr.clamp_min(1e-300)).view(shape) * p, p)
        rr = torch.where(live, rr_new, rr)
    work.hvps += op.count
    return w


def hessian_solve(tissue: Tissue, params: Params, rhs: torch.Tensor, config: SolveConfig = SolveConfig(),
                  work: Counter | None = None) -> torch.Tensor:
    """``w [B, V, 3]`` with ``P H P w = P rhs`` on the free DOFs (``P`` the ``free`` mask), per tissue.

    ``H`` is the energy Hessian at ``tissue.x``; ``rhs [B, V, 3]``. Entries on fixed DOFs are 0.
    """
    work = Counter() if work is None else work
    params = detached(resolve_params(params, tissue))
    block = _equilibrium_block(tissue)
    solver = config.solver
    if solver == "auto":
        n = int(_block_dofs(tissue, block)[0].numel())
        solver = "dense" if n <= config.dense_max_dof else "cg"
    if solver == "dense":
        return _dense_solve(tissue, params, rhs, block, work)
    return _cg_solve(tissue, params, rhs, config, work)


def free_force(tissue: Tissue, params: Params, x: torch.Tensor | None = None) -> torch.Tensor:
    """``[B, V, 3]`` ``−∇_x E`` on the free DOFs (zero on fixed ones)."""
    x = (tissue.x if x is None else x).detach().requires_grad_(True)
    with torch.enable_grad():
        (g,) = torch.autograd.grad(energy(tissue, detached(params), x).sum(), x)
    return -g * tissue.free.to(g.dtype)


def _fmax(f: torch.Tensor) -> torch.Tensor:
    return f.flatten(1).abs().amax(1)


def refine_equilibrium(tissue: Tissue, source: ParamSource, tol: float = 1e-11, max_iter: int = 12,
                       max_step: float = 0.2, config: SolveConfig = SolveConfig(),
                       work: Counter | None = None) -> tuple[Tissue, torch.Tensor]:
    """Newton iterations ``x ← x + H⁻¹ F`` on the free DOFs, from a nearby equilibrium (e.g. FIRE's).

    A tissue stops when its largest free force is below ``tol``; no vertex moves more than
    ``max_step`` per iteration. Converged tissues get status ``EQUILIBRATED``. Returns the
    refined batch and the largest free force ``[B]`` of each tissue.
    """
    work = Counter() if work is None else work
    params = detached(resolve_params(source, tissue))
    f = free_force(tissue, params)
    res = _fmax(f)
    for _ in range(max_iter):  # Newton iterations (a few), not a per-step loop of a run
        live = res >= tol
        if not bool(live.any()):
            break
        dx = hessian_solve(tissue, params, f, config, work)
        dx = torch.where(torch.isfinite(dx), dx, 0.0)
        scale = (max_step / _fmax(dx).clamp_min(1e-300)).clamp_max(1.0) * live
        tissue = tissue.replace(x=tissue.x + scale.view(-1, 1, 1) * dx)
        f = free_force(tissue, params)
        res = _fmax(f)
    status = torch.where(res < tol, EQUILIBRATED, tissue.status)
    return tissue.replace(status=status), res


# ------------------------------------------------------- equilibrium gradients
def _check_theta(theta: torch.Tensor) -> torch.Tensor:
    if not isinstance(theta, torch.Tensor) or not theta.is_floating_point():
        raise ParameterError("θ must be a floating-point tensor (the parameters to differentiate by)")
    return theta.detach().requires_grad_(True)


def _grad_or_zero(g: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros_like(like) if g is None else g


def equilibrium_gradient(tissue: Tissue, source_fn: SourceFn, theta: torch.Tensor, observable: Observable,
                         config: SolveConfig = SolveConfig()) -> Sensitivity:
    """Gradient of an observable at the equilibrium ``x*(θ)`` by implicit differentiation.

    Args:
        tissue: ``B`` tissues at an equilibrium of ``source_fn(θ)`` (e.g. from
            :func:`refine_equilibrium`); the free DOFs are those of ``tissue.free``.
        source_fn: ``θ -> ParamSource`` (differentiable in ``θ``).
        theta: the parameters, any shape (``[B, ...]`` for per-tissue gradients).
        observable: ``(tissue, params) -> [B]``.
    Returns:
        :class:`Sensitivity`: ``value [B]``, ``grad`` shaped like ``θ``
        (``do/dθ = ∂o/∂θ − ∂_θ (wᵀ ∇_x E)``, ``H w = ∂o/∂x``), the force residual and the work.
    """
    theta = _check_theta(theta)
    work = Counter()
    x = tissue.x.detach().requires_grad_(True)
    with torch.enable_grad():
        params = resolve_params(source_fn(theta), tissue)
        value = observable(tissue.replace(x=x), params)
        do_dx, do_dth = torch.autograd.grad(value.sum(), (x, theta), allow_unused=True)
    do_dx = _grad_or_zero(do_dx, x)
    w = hessian_solve(tissue, params, do_dx, config, work)
    with torch.enable_grad():
        params = resolve_params(source_fn(theta), tissue)
        (g,) = torch.autograd.grad(energy(tissue, params, x).sum(), x, create_graph=True)
        (mixed,) = torch.autograd.grad((g * w).sum(), theta, allow_unused=True)
    grad = _grad_or_zero(do_dth, theta) - _grad_or_zero(mixed, theta)
    residual = _fmax(free_force(tissue, params))
    return Sensitivity(value.detach(), grad.detach(), residual, work)


def equilibrium_tangent(tissue: Tissue, source_fn: SourceFn, theta: torch.Tensor, dtheta: torch.Tensor,
                        config: SolveConfig = SolveConfig(), work: Counter | None = None) -> torch.Tensor:
    """``dx*/dθ · dθ`` ``[B, V, 3]``: how the equilibrium moves along the direction ``dθ`` (θ's shape).

    Uses ``∂_θ ∇_x E · dθ = ∇_x (∂_θ E · dθ)`` and one solve per tissue (added to ``work``).
    Zero on fixed DOFs.
    """
    theta = _check_theta(theta)
    x = tissue.x.detach().requires_grad_(True)
    with torch.enable_grad():
        params = resolve_params(source_fn(theta), tissue)
        e = energy(tissue, params, x).sum()
        (de_dth,) = torch.autograd.grad(e, theta, create_graph=True)
        (rhs,) = torch.autograd.grad((de_dth * dtheta).sum(), x, allow_unused=True)
    rhs = _grad_or_zero(rhs, x)
    return -hessian_solve(tissue, params, rhs, config, work)


# ------------------------------------------------------------ eigenvalues
def _lowest_z_mode(tissue: Tissue, params: Params, work: Counter) -> tuple[torch.Tensor, torch.Tensor]:
    """Lowest eigenvalue ``μ [B]`` of the out-of-plane Hessian block and its unit mode ``[B, V, 3]``."""
    op = HessianOperator(tissue, params)
    H, dofs, free = hessian(tissue, params, "z", op)
    work.hessians += 1
    work.hvps += op.count
    fm = free.to(H.dtype)
    big = 1.0 + 2.0 * H.abs().sum(2).amax(1)
    evals, evecs = torch.linalg.eigh(H + torch.diag_embed((1.0 - fm) * big.unsqueeze(1)))
    B, V = tissue.batch_size, tissue.n_vertices
    mode = torch.zeros(B, V * 3, dtype=H.dtype, device=H.device)
    mode[:, dofs] = evecs[:, :, 0] * fm
    return evals[:, 0], mode.view(B, V, 3)


def curvature(mode: torch.Tensor) -> Observable:
    """The observable ``vᵀ H(x, θ) v`` ``[B]`` for fixed vectors ``mode [B, V, 3]`` (two backward passes)."""
    def q(tissue: Tissue, params: Params) -> torch.Tensor:
        x = tissue.x
        (g,) = torch.autograd.grad(energy(tissue, params, x).sum(), x, create_graph=True)
        (hv,) = torch.autograd.grad((g * mode).sum(), x, create_graph=True)
        return (hv * mode).flatten(1).sum(1)

    return q


def eigenvalue_gradient(tissue: Tissue, source_fn: SourceFn, theta: torch.Tensor, mobility: float = 1.0,
                        config: SolveConfig = SolveConfig()) -> Sensitivity:
    """λ_m ``= −η μ_min`` of the out-of-plane block at a flat equilibrium, and ``dλ_m/dθ``.

    ``tissue`` is the flat equilibrium (:func:`~torchvertex.stability.flat_equilibrium`,
    best refined by :func:`refine_equilibrium` on its plane-confined copy); its ``free``
    mask gives the z DOFs of the eigenproblem, and the flat state moves in the plane
    with θ (z fixed). Assumes a simple lowest eigenvalue.
    """
    theta = _check_theta(theta)
    work = Counter()
    params = detached(resolve_params(source_fn(theta), tissue))
    mu, mode = _lowest_z_mode(tissue, params, work)
    res = equilibrium_gradient(confine_to_plane(tissue), source_fn, theta, curvature(mode), config)
    work.add(res.work)
    return Sensitivity(-mobility * mu, -mobility * res.grad, res.residual, work, mode)


# ------------------------------------------------------------ Newton for λ_m = 0
@dataclass(frozen=True)
class CriticalResult:
    """Result of :func:`critical_parameter`.

    Attributes:
        theta: ``[B]`` the critical parameter values. lambda_max: ``[B]`` λ_m there.
        converged: ``[B]`` bool, the last Newton step was below ``tol · max(1, |θ|)`` at a
            finite λ_m (a tissue whose step could not be taken, e.g. λ_m not finite and no
            bracket yet, stops unconverged).
        iterations: Newton iterations. work: Hessians and HVPs (all of them: the
            eigenproblems, the Newton refinements of the flat states and the adjoint solves).
        fire_steps: FIRE relaxations run (the first flat states, and fallbacks).
        history: ``[iterations + 1, B]`` θ at each iterate.
        tissue: the flat equilibria at the critical values.
    """

    theta: torch.Tensor
    lambda_max: torch.Tensor
    converged: torch.Tensor
    iterations: int
    work: Counter
    fire_steps: int
    history: torch.Tensor
    tissue: Tissue


def flat_state(tissue: Tissue, source: ParamSource, tol: float = 1e-11, fire: FireConfig | None = None,
               work: Counter | None = None) -> tuple[Tissue, int]:
    """Flat equilibrium to ``tol``: z set to 0, then Newton in the plane, with a FIRE relaxation
    (``fire``, default to 1e-6) first when ``fire`` is given or Newton does not converge.

    Returns the equilibrium with the original ``free`` mask and the number of FIRE runs.
    """
    x = tissue.x.clone()
    x[..., 2] = 0.0
    plane = confine_to_plane(tissue.replace(x=x, status=torch.full_like(tissue.status, RUNNING)))
    n_fire = 0
    if fire is not None:
        plane, n_fire = relax(plane, source, fire), 1
    plane, res = refine_equilibrium(plane, source, tol, work=work)
    if not bool((res < tol).all()):
        retry = plane.replace(x=torch.where((res < tol).view(-1, 1, 1), plane.x, x),
                              status=torch.where(res < tol, plane.status, RUNNING))
        plane = relax(retry, source, fire or FireConfig(force_tol=1e-6, max_steps=30_000, dt_max=0.2))
        plane, res = refine_equilibrium(plane, source, tol, work=work)
        n_fire += 1
    return plane.replace(free=tissue.free), n_fire


def _eigen_forward(state: Tissue, source_fn: SourceFn, theta: torch.Tensor, mobility: float, config: SolveConfig,
                   work: Counter) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """λ_m ``[B]``, ``dλ_m/dθ`` ``[B]`` and the tangent ``dx*/dθ`` ``[B, V, 3]`` for one scalar θ per
    tissue, in forward mode: one in-plane solve gives both the tangent and the derivative."""
    params = detached(resolve_params(source_fn(theta), state))
    mu, mode = _lowest_z_mode(state, params, work)
    plane = confine_to_plane(state)
    th = _check_theta(theta)
    x = state.x.detach().requires_grad_(True)
    with torch.enable_grad():
        p = resolve_params(source_fn(th), plane)
        (de_dth,) = torch.autograd.grad(energy(plane, p, x).sum(), th, create_graph=True)
        (rhs,) = torch.autograd.grad(de_dth.sum(), x)
    tangent = -hessian_solve(plane, params, rhs, config, work)
    x = state.x.detach().requires_grad_(True)
    with torch.enable_grad():
        q = curvature(mode)(state.replace(x=x), resolve_params(source_fn(th), state))
        dq_dx, dq_dth = torch.autograd.grad(q.sum(), (x, th), allow_unused=True)
    dmu = _grad_or_zero(dq_dth, th) + (_grad_or_zero(dq_dx, x) * tangent).flatten(1).sum(1)
    return -mobility * mu, -mobility * dmu.detach(), tangent


def critical_parameter(tissue: Tissue, source_fn: SourceFn, theta0: torch.Tensor,
                       bounds: tuple[torch.Tensor, torch.Tensor] | None = None, tol: float = 1e-10,
                       max_iter: int = 30, max_rel_step: float = 0.2, state_tol: float = 1e-11,
                       fire: FireConfig | None = None, mobility: float = 1.0,
                       config: SolveConfig = SolveConfig()) -> CriticalResult:
    """Batched safeguarded Newton for ``λ_m(θ) = 0`` (one scalar ``θ`` per tissue, ``theta0 [B]``).

    Each iteration: λ_m and ``dλ_m/dθ`` at the flat state (one out-of-plane Hessian and one
    in-plane solve, :func:`_eigen_forward`), the step ``−λ_m / λ_m'`` (at most
    ``max_rel_step · |θ|``), then the flat state at the new θ: predicted along ``dx*/dθ``
    and Newton-refined to ``state_tol``. Safeguard: the sign change is bracketed as it is
    found (within ``bounds``, if given); a step leaving the bracket, or a non-finite one,
    is replaced by the bracket's midpoint. A tissue stops when its step is below
    ``tol · max(1, |θ|)``. ``fire`` relaxes the first flat state (default: Newton from the
    given positions).
    """
    theta = theta0.detach().clone().to(tissue.dtype)
    lo = torch.full_like(theta, -torch.inf) if bounds is None else bounds[0].to(theta).clone()
    hi = torch.full_like(theta, torch.inf) if bounds is None else bounds[1].to(theta).clone()
    work = Counter()
    state, n_fire = flat_state(tissue, source_fn(theta), state_tol, fire, work)
    live = torch.ones_like(theta, dtype=torch.bool)
    converged = torch.zeros_like(live)
    history, lam = [theta.clone()], torch.full_like(theta, torch.nan)
    for _ in range(max_iter):  # Newton iterations on θ, batched over tissues
        lam, dlam, tangent = _eigen_forward(state, source_fn, theta, mobility, config, work)
        lo, hi = _update_bracket(theta, lam, dlam, lo, hi)
        cap = max_rel_step * theta.abs().clamp_min(1.0)
        new = theta + (-lam / dlam).clamp(-cap, cap)
        bad = ~torch.isfinite(new) | (new <= lo) | (new >= hi)
        mid = torch.where(torch.isfinite(lo) & torch.isfinite(hi), 0.5 * (lo + hi), theta)
        new = torch.where(live, torch.where(bad, mid, new), theta)
        done = live & ((new - theta).abs() <= tol * theta.abs().clamp_min(1.0))
        converged = converged | (done & torch.isfinite(lam))
        live = live & ~done
        predicted = state.replace(x=state.x + torch.nan_to_num(tangent) * (new - theta).view(-1, 1, 1))
        theta = new
        history.append(theta.clone())
        state, k = flat_state(predicted, source_fn(theta), state_tol, None, work)
        n_fire += k
        if not bool(live.any()):
            break
    params = detached(resolve_params(source_fn(theta), state))
    lam = -mobility * _lowest_z_mode(state, params, work)[0]
    return CriticalResult(theta, lam, converged, len(history) - 1, work, n_fire, torch.stack(history), state)


def _update_bracket(theta: torch.Tensor, lam: torch.Tensor, dlam: torch.Tensor, lo: torch.Tensor,
                    hi: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Shrink ``[lo, hi]`` around the sign change of λ_m, oriented by the sign of ``dλ_m/dθ``."""
    up = dlam > 0  # λ_m grows with θ: unstable above
    stable_side = lam < 0
    below = stable_side == up  # θ lies below the root
    return torch.where(below, torch.maximum(lo, theta), lo), torch.where(~below, torch.minimum(hi, theta), hi)


# ------------------------------------------------------------ through a run
def _euler_segment(x: torch.Tensor, theta: torch.Tensor, tissue: Tissue, source_fn: SourceFn, n: int, dt: float,
                   mobility: float, create_graph: bool) -> torch.Tensor:
    """``n`` explicit Euler steps of ``dx/dt = η P F(x, θ)`` from ``tissue.t``; with
    ``create_graph`` differentiable in ``x`` and ``θ``, else without any graph kept."""
    mask = tissue.free.to(x.dtype)
    t = tissue.t
    for _ in range(n):  # steps of one checkpoint segment
        xg = x if create_graph else x.detach().requires_grad_(True)
        state = tissue.replace(x=xg, t=t)
        with torch.enable_grad():
            params = resolve_params(source_fn(theta if create_graph else theta.detach()), state)
            (g,) = torch.autograd.grad(energy(state, params, xg).sum(), xg, create_graph=create_graph)
        x = xg - (dt * mobility) * g * mask
        x = x if create_graph else x.detach()
        t = t + dt
    return x


def run_gradient(tissue: Tissue, source_fn: SourceFn, theta: torch.Tensor, observable: Observable, n_steps: int,
                 dt: float, checkpoint_every: int | None = None, mobility: float = 1.0
                 ) -> tuple[torch.Tensor, torch.Tensor, Tissue]:
    """Gradient of ``observable`` after ``n_steps`` fixed Euler steps of the overdamped dynamics.

    No topology changes happen (T1/T2 events are not differentiated; run this between
    them). With ``checkpoint_every = k`` the forward pass keeps only the states at the
    start of each ``k``-step segment (no graph); the backward pass recomputes one segment
    at a time with its graph and carries the adjoint ``∂o/∂x`` back through it: memory
    ``O(n_steps / k)`` states plus one ``k``-step graph, for one extra forward pass. Returns
    the observable ``[B]``, its gradient (θ's shape, of ``Σ_b o_b``) and the final tissue.
    """
    if n_steps < 1 or not dt > 0:
        raise ConfigError(f"need n_steps >= 1 and dt > 0, got {n_steps}, {dt}")
    if checkpoint_every is not None and checkpoint_every < 1:
        raise ConfigError(f"checkpoint_every must be >= 1, got {checkpoint_every}")
    theta = _check_theta(theta)
    k = n_steps if checkpoint_every is None else checkpoint_every
    starts = list(range(0, n_steps, k))

    def at(step: int) -> Tissue:
        return tissue.replace(t=tissue.t + step * dt)

    xs = [tissue.x.detach()]
    for s in starts[:-1]:  # forward pass, states at the segment starts only
        xs.append(_euler_segment(xs[-1], theta, at(s), source_fn, k, dt, mobility, False))
    adjoint, grad, value, end = None, torch.zeros_like(theta), None, None
    for s, x0 in zip(reversed(starts), reversed(xs)):  # backward, one recomputed segment at a time
        x0 = x0.requires_grad_(True)
        with torch.enable_grad():
            x1 = _euler_segment(x0, theta, at(s), source_fn, min(k, n_steps - s), dt, mobility, True)
            if adjoint is None:  # the last segment: ∂o/∂x at the end and the direct ∂o/∂θ (x held)
                xe = x1.detach().requires_grad_(True)
                end = tissue.replace(x=xe, t=tissue.t + n_steps * dt)
                value = observable(end, resolve_params(source_fn(theta), end))
                g_xe, g_th = torch.autograd.grad(value.sum(), (xe, theta), allow_unused=True)
                grad = grad + _grad_or_zero(g_th, theta)
                adjoint = _grad_or_zero(g_xe, xe)
            g_x0, g_th = torch.autograd.grad(x1, (x0, theta), adjoint, allow_unused=True)
        grad = grad + _grad_or_zero(g_th, theta)
        adjoint = _grad_or_zero(g_x0, x0)
    return value.detach(), grad.detach(), end.replace(x=end.x.detach())


def vertex_height(vertices: torch.Tensor | Sequence[int] | None = None) -> Observable:
    """Observable: the largest ``|z|`` above the mean plane of the fixed boundary, over
    ``vertices`` (a ``[B, V]`` / ``[V]`` bool mask or ids; default all live vertices)."""
    def h(tissue: Tissue, params: Params) -> torch.Tensor:
        x = tissue.x
        fixed = (~tissue.free[..., 2]).to(x.dtype)
        z_ref = (x[..., 2] * fixed).sum(1) / fixed.sum(1).clamp_min(1)
        sel = tissue.vertex_alive
        if vertices is not None:
            v = torch.as_tensor(vertices, device=x.device)
            if v.dtype != torch.bool:
                v = torch.zeros(tissue.n_vertices, dtype=torch.bool, device=x.device).index_fill(0, v.long(), True)
            sel = sel & v
        return ((x[..., 2] - z_ref.unsqueeze(1)).abs() * sel).amax(1)

    return h


__all__ = ["Counter", "CriticalResult", "Observable", "Sensitivity", "SolveConfig", "critical_parameter",
           "curvature", "detached", "eigenvalue_gradient", "equilibrium_gradient", "equilibrium_tangent",
           "flat_state", "free_force", "hessian_solve", "refine_equilibrium", "run_gradient", "vertex_height",
           "with_edge_values", "with_pair_value"]
