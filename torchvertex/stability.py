"""Batched linear stability of flat equilibria (docs/physics.md §5).

At an equilibrium ``x*`` the overdamped dynamics ``dx/dt = −η ∇E`` linearises to
``dδ/dt = J δ`` with ``J = −η H``, ``H`` the Hessian of the energy restricted to the free
degrees of freedom. The leading eigenvalue ``λ_m = −η μ_min(H)`` (``μ_min`` the lowest
eigenvalue of ``H``) is negative when the state is stable and crosses zero where it
buckles.

Pipeline, all batched over the ``B`` tissues of a :class:`~torchvertex.Tissue`:

1. :func:`flat_equilibrium` sets ``z = 0``, holds z fixed (:func:`~torchvertex.confine_to_plane`)
   and relaxes the sheet in the plane with batched FIRE (:func:`~torchvertex.relax`).
2. :func:`hessian` builds the dense Hessian by autograd: one gradient with
   ``create_graph=True`` and then one Hessian-vector product (HVP) per *colour* of a
   distance-2 colouring of the vertex coupling graph (two vertices are coupled when an
   energy term depends on both: the same cell, or two cells sharing an edge with
   bending). Vertices of one colour have disjoint Hessian columns, so a single HVP with
   all of them seeded recovers all their columns exactly (compressed Hessian, Curtis,
   Powell & Reid 1974). That is ~40-100 HVPs for a hexagonal sheet of any size instead
   of one per degree of freedom.
3. :func:`leading_eigenvalue` takes ``μ_min`` from a dense batched ``eigvalsh``/``eigh``
   (up to ``dense_max_dof`` DOFs) or from batched Lanczos with full
   re-orthogonalisation on HVPs (:func:`lanczos_lowest`, larger problems), and the
   unstable mode's shape on request. The low end of a sheet's spectrum is clustered
   (long-wavelength soft modes), so Lanczos needs a Krylov space of a few hundred
   vectors (≈ 400 HVPs for the 540 out-of-plane DOFs of a 16 × 19 sheet, against 18
   coloured HVPs for the dense Hessian at c = 0, 49 with bending): dense wins wherever
   the ``[B, n, n]`` matrices fit in memory.

Out-of-plane block. At a flat state (all vertices in one plane ``z = z0``) the energy is
even under the reflection ``z − z0 → −(z − z0)`` (areas, lengths and ``n_α · n_β`` are
all invariant), so the mixed derivatives ``∂²E/∂z∂x`` and ``∂²E/∂z∂y`` vanish and H is
block diagonal: in-plane ``(x, y)`` and out-of-plane ``(z, z)``. Because
:func:`flat_equilibrium` returns an in-plane *minimum*, the in-plane block is positive
semi-definite there and the ``z–z`` block alone decides buckling; with ``block="auto"``
that block is used whenever every tissue is flat to ``flat_tol``, and the full 3D
Hessian otherwise (``block="full"`` forces it, e.g. to check the decoupling). Note that
below the transition the ``z–z`` value is the out-of-plane stability exponent; the full
Hessian may have a soft in-plane mode closer to zero, which does not cause buckling.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from . import rng
from .boundary import confine_to_plane
from .dynamics import FireConfig, ParamSource, relax, resolve_params
from .energy import energy
from .errors import ConfigError
from .params import Params
from .tissue import RUNNING, Tissue

BLOCKS = ("auto", "z", "full")
METHODS = ("auto", "dense", "lanczos")
#: Coordinate axes of each Hessian block of :func:`hessian` (``"xy"``, the in-plane block,
#: only there: it is for the equilibrium solves of a flat state, whose z is held fixed, and
#: not an eigenvalue block of :class:`StabilityConfig`).
BLOCK_AXES = {"z": (2,), "xy": (0, 1), "full": (0, 1, 2)}


@dataclass(frozen=True)
class StabilityConfig:
    """Settings of :func:`linear_stability`.

    Attributes:
        fire: FIRE settings of the in-plane relaxation to the flat equilibrium.
        relax_chunk: FIRE steps between convergence checks, where the batch is
            compacted to its unconverged tissues (see :func:`relax_batch`).
        method: ``"dense"`` (batched ``eigh``), ``"lanczos"`` (HVPs + Lanczos) or
            ``"auto"`` (dense up to ``dense_max_dof`` degrees of freedom).
        block: ``"z"`` (out-of-plane block, valid at flat states), ``"full"`` or ``"auto"``.
        dense_max_dof: largest number of degrees of freedom solved densely by ``"auto"``.
        dense_max_elements: the dense assembly is done in batch chunks of at most this
            many matrix entries (memory bound).
        lanczos_max_iter, lanczos_tol: Lanczos iteration cap and relative residual
            tolerance ``|H v − μ v| <= tol · max(1, |μ|)``.
        flat_tol: largest ``|z − z_mean|`` for a tissue to count as flat.
        mobility: η of ``J = −η H``.
    """

    fire: FireConfig = FireConfig(force_tol=1e-9, max_steps=20_000, check_every=20)
    relax_chunk: int = 50
    method: str = "auto"
    block: str = "auto"
    dense_max_dof: int = 3000
    dense_max_elements: int = 30_000_000
    lanczos_max_iter: int = 1000
    lanczos_tol: float = 1e-8
    flat_tol: float = 1e-10
    mobility: float = 1.0

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ConfigError(f"unknown stability method {self.method!r}; choose one of {METHODS}")
        if self.block not in BLOCKS:
            raise ConfigError(f"unknown Hessian block {self.block!r}; choose one of {BLOCKS}")
        if not self.mobility > 0:
            raise ConfigError(f"mobility must be positive, got {self.mobility}")
        if self.relax_chunk < 1 or self.lanczos_max_iter < 1:
            raise ConfigError("relax_chunk and lanczos_max_iter must be >= 1")


@dataclass(frozen=True)
class StabilityResult:
    """Leading eigenvalue of ``J = −η H`` per tissue.

    Attributes:
        lambda_max: ``[B]`` largest real eigenvalue λ_m of J (positive: unstable).
        converged: ``[B]`` bool, the eigenvalue met its tolerance (always true for dense).
        mode: ``[B, V, 3]`` unit eigenvector of λ_m (zero on fixed DOFs), or None.
        tissue: the batch the Hessian was taken at (the flat equilibrium).
        block: ``"z"`` or ``"full"``. method: ``"dense"`` or ``"lanczos"``.
        n_dof: number of degrees of freedom of the eigenproblem.
        n_hvp: Hessian-vector products used. eig_time: seconds spent in the Hessian and
            eigensolver. relax_time: seconds spent relaxing to the flat state.
    """

    lambda_max: torch.Tensor
    converged: torch.Tensor
    mode: torch.Tensor | None
    tissue: Tissue
    block: str
    method: str
    n_dof: int
    n_hvp: int
    eig_time: float
    relax_time: float = 0.0


# ----------------------------------------------------------------- relaxation
def relax_batch(tissue: Tissue, source: ParamSource, fire: FireConfig = FireConfig(), chunk: int = 50) -> Tissue:
    """Batched FIRE (:func:`~torchvertex.relax`) compacting to the running tissues every ``chunk`` steps.

    Tissues that are not running on entry are left alone; the others end
    ``EQUILIBRATED``, ``FAILED`` (reason "non-finite state") or, after ``fire.max_steps``,
    ``MAX_STEPS``, as :func:`~torchvertex.relax` marks them.
    """
    return relax(tissue, source, dataclasses.replace(fire, check_every=chunk))


def flat_equilibrium(tissue: Tissue, source: ParamSource, fire: FireConfig = StabilityConfig.fire,
                     chunk: int = 50) -> Tissue:
    """Relax every tissue in the plane ``z = 0`` (z held fixed), all tissues at once.

    Returns the batch at its flat equilibrium with the *original* ``free`` mask (so that
    the Hessian is taken over all free degrees of freedom) and status ``EQUILIBRATED``
    where the largest in-plane force fell below ``fire.force_tol`` (else ``MAX_STEPS``, or
    ``FAILED`` for a non-finite state: :func:`relax_batch`).
    """
    x = tissue.x.clone()
    x[..., 2] = 0.0
    running = tissue.replace(x=x, status=torch.full_like(tissue.status, RUNNING))
    out = relax_batch(confine_to_plane(running), source, fire, chunk)
    return out.replace(free=tissue.free)


def add_z_noise(tissue: Tissue, amplitude: float) -> Tissue:
    """Add uniform noise in ``[-amplitude, amplitude]`` to the free z of each tissue,
    drawn from the tissue's own random stream (as :func:`~torchvertex.hex_sheet` does)."""
    dz = (2 * rng.uniform(tissue.seed, tissue.rng_counter, (tissue.n_vertices,), tissue.dtype) - 1) * amplitude
    x = tissue.x.clone()
    x[..., 2] += dz * tissue.free[..., 2]
    return tissue.replace(x=x, rng_counter=tissue.rng_counter + 1)


# ------------------------------------------------------------------ sparsity
def vertex_coupling(tissue: Tissue, params: Params) -> sp.csr_matrix:
    """``(V, V)`` boolean sparsity of the Hessian's vertex blocks, union over the batch.

    Vertices ``i, j`` are coupled when they lie in a common cell, or in two cells that
    share a live interior edge whose bending stiffness is nonzero in some tissue.
    """
    V, C = tissue.n_vertices, tissue.n_cells
    mats = []
    c = params.c
    bend_any = bool((c != 0).any()) if isinstance(c, torch.Tensor) else float(c) != 0.0
    keys = torch.cat([tissue.loops.long().flatten(1), tissue.loop_mask.flatten(1).long(), tissue.face.long()], 1)
    _, first = np.unique(keys.cpu().numpy(), axis=0, return_index=True)
    for b in first.tolist():  # one pass per distinct topology (setup only, not a hot loop)
        loops = tissue.loops[b].cpu().numpy()
        mask = tissue.loop_mask[b].cpu().numpy()
        cells = np.repeat(np.arange(C), loops.shape[1])[mask.ravel()]
        inc = sp.csr_matrix((np.ones(cells.size), (cells, loops.ravel()[mask.ravel()])), shape=(C, V))
        cc = sp.identity(C, format="csr")
        if bend_any:
            faces = tissue.edge_faces[b].long().cpu().numpy()
            cb = c if isinstance(c, torch.Tensor) else torch.tensor(float(c))
            cb = cb.expand(tissue.batch_size, tissue.n_edges)
            live = (faces >= 0).all(1) & tissue.edge_alive[b].cpu().numpy() & (cb != 0).any(0).cpu().numpy()
            f0, f1 = faces[live, 0], faces[live, 1]
            cc = cc + sp.csr_matrix((np.ones(2 * f0.size), (np.r_[f0, f1], np.r_[f1, f0])), shape=(C, C))
        mats.append(((inc.T @ cc @ inc) > 0).astype(np.int8))
    out = mats[0]
    for m in mats[1:]:
        out = out + m
    return (out > 0).tocsr()


def distance2_colouring(coupling: sp.csr_matrix) -> np.ndarray:
    """Greedy distance-2 colouring ``(V,)`` int: vertices of one colour share no coupled vertex.

    Largest-degree-first order; vertices coupled to each other directly or through a
    common neighbour get different colours (so their Hessian columns are disjoint).
    """
    conflict = ((coupling.astype(np.int32) @ coupling.astype(np.int32)) > 0).tocsr()
    n = conflict.shape[0]
    colour = np.full(n, -1, dtype=np.int64)
    order = np.argsort(-np.diff(conflict.indptr), kind="stable")
    for v in order:  # setup only: once per topology
        used = colour[conflict.indices[conflict.indptr[v]:conflict.indptr[v + 1]]]
        taken = np.zeros(used.size + 2, dtype=bool)
        taken[used[(used >= 0) & (used < taken.size)]] = True
        colour[v] = int(np.argmin(taken))
    return colour


# ------------------------------------------------------------------- Hessian
class HessianOperator:
    """Hessian-vector products of the energy at ``tissue.x``, batched over tissues.

    ``hvp(v)`` with ``v`` ``[B, V, 3]`` returns ``H v`` ``[B, V, 3]`` (each tissue's own
    Hessian applied to its own vector), restricted to the free DOFs: ``P H P v`` with
    ``P`` the ``free`` mask. The gradient graph is built once (``create_graph=True``)
    and each product is one backward pass through it.
    """

    def __init__(self, tissue: Tissue, params: Params) -> None:
        self.tissue, self.params = tissue, params
        self.mask = tissue.free.to(tissue.dtype)
        self.x = tissue.x.detach().clone().requires_grad_(True)
        with torch.enable_grad():
            e = energy(tissue, params, self.x)
            (self.grad,) = torch.autograd.grad(e.sum(), self.x, create_graph=True)
        self.count = 0

    def __call__(self, v: torch.Tensor) -> torch.Tensor:
        self.count += 1
        with torch.enable_grad():
            (hv,) = torch.autograd.grad(self.grad, self.x, v * self.mask, retain_graph=True)
        return hv * self.mask


def _block_dofs(tissue: Tissue, block: str) -> tuple[torch.Tensor, torch.Tensor]:
    """Flat DOF ids (into ``V * 3``) free in some tissue, ``[n]``, and per-tissue free ``[B, n]``."""
    axes = torch.zeros(3, dtype=torch.bool, device=tissue.device)
    axes[list(BLOCK_AXES[block])] = True
    free = (tissue.free & axes).flatten(1)
    dofs = torch.nonzero(free.any(0)).flatten()
    return dofs, free[:, dofs]


def is_flat(tissue: Tissue, tol: float = 1e-10) -> torch.Tensor:
    """``[B]`` bool, every live vertex of the tissue lies in one plane ``z = const`` (to ``tol``)."""
    z = tissue.x[..., 2]
    alive = tissue.vertex_alive
    top = torch.where(alive, z, torch.full_like(z, -math.inf)).amax(1)
    bottom = torch.where(alive, z, torch.full_like(z, math.inf)).amin(1)
    return (top - bottom) <= tol


def resolve_block(tissue: Tissue, block: str, flat_tol: float = 1e-10) -> str:
    """``"z"`` or ``"full"``: ``"auto"`` picks ``"z"`` when every tissue is flat."""
    if block not in BLOCKS:
        raise ConfigError(f"unknown Hessian block {block!r}; choose one of {BLOCKS}")
    if block == "auto":
        return "z" if bool(is_flat(tissue, flat_tol).all()) else "full"
    return block


def hessian(tissue: Tissue, source: ParamSource, block: str = "full",
            op: HessianOperator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Dense Hessian over the free DOFs of a block, for every tissue, by coloured HVPs.

    Args:
        block: ``"full"`` (x, y, z of every vertex) or ``"z"`` (z only; the whole
            out-of-plane block at a flat state, see the module docstring) or ``"xy"``
            (x and y only: the in-plane block).
        op: a :class:`HessianOperator` to reuse (its HVP counter is advanced).
    Returns:
        ``H`` ``[B, n, n]`` (n DOFs free in some tissue; rows and columns of DOFs fixed
        in a particular tissue are zero there), ``dofs`` ``[n]`` flat ids into ``V * 3``
        (``3 * vertex + axis``) and ``free`` ``[B, n]`` bool.
    """
    block = block if block == "xy" else resolve_block(tissue, block)
    params = resolve_params(source, tissue)
    op = HessianOperator(tissue, params) if op is None else op
    dofs, free = _block_dofs(tissue, block)
    coupling = vertex_coupling(tissue, params)
    colour = torch.as_tensor(distance2_colouring(coupling), device=tissue.device)
    n_colour = int(colour.max()) + 1
    axes = BLOCK_AXES[block]
    B, V = tissue.batch_size, tissue.n_vertices
    # compressed[b, k, :] = H[b] @ seed_k (flat over V * 3), seed k = (colour, axis)
    compressed = torch.empty(B, n_colour * len(axes), V * 3, dtype=tissue.dtype, device=tissue.device)
    for k in range(n_colour):
        for ia, ax in enumerate(axes):
            seed = torch.zeros(B, V, 3, dtype=tissue.dtype, device=tissue.device)
            seed[:, colour == k, ax] = 1.0
            compressed[:, k * len(axes) + ia] = op(seed).flatten(1)
    vert, ax_of = dofs // 3, dofs % 3
    ax_index = torch.as_tensor([axes.index(a) if a in axes else 0 for a in range(3)], device=tissue.device)
    seed_of = colour[vert] * len(axes) + ax_index[ax_of]  # [n] seed whose HVP holds column j
    # H[b, i, j] = compressed[b, seed_of[j], dofs[i]] where vertices of i and j are coupled
    cols = compressed[:, seed_of][:, :, dofs]  # [B, j, i]
    cp = coupling.tocoo()
    pattern = torch.zeros(V, V, dtype=torch.bool, device=tissue.device)
    pattern[torch.as_tensor(cp.row, dtype=torch.long), torch.as_tensor(cp.col, dtype=torch.long)] = True
    keep = pattern[vert][:, vert]
    H = cols.transpose(1, 2) * keep
    H = 0.5 * (H + H.transpose(1, 2))
    fm = free.to(H.dtype)
    return H * fm.unsqueeze(1) * fm.unsqueeze(2), dofs, free


# ----------------------------------------------------------------- eigensolvers
def lanczos_lowest(matvec, v0: torch.Tensor, max_iter: int = 400, tol: float = 1e-8,
                   check_every: int = 10) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, int]:
    """Lowest eigenpair of a batch of symmetric operators by Lanczos, full re-orthogonalisation.

    Args:
        matvec: ``[B, n] -> [B, n]``, each tissue's symmetric operator on its own vector.
        v0: ``[B, n]`` start vectors (zero entries stay out of the Krylov space only if the
            operator preserves them; mask both consistently).
        max_iter: Krylov dimension cap (at most ``n``).
        tol: converged when the residual ``|β_m y_m|`` is below ``tol · max(1, |μ|)``.
    Returns:
        ``mu`` ``[B]`` lowest Ritz value, ``vec`` ``[B, n]`` its unit Ritz vector,
        ``converged`` ``[B]`` bool and the number of iterations.
    """
    B, n = v0.shape
    m = min(max_iter, n)
    Q = torch.zeros(B, m + 1, n, dtype=v0.dtype, device=v0.device)
    alpha = torch.zeros(B, m, dtype=v0.dtype, device=v0.device)
    beta = torch.zeros(B, m, dtype=v0.dtype, device=v0.device)
    support = (v0 != 0).to(v0.dtype)
    Q[:, 0] = v0 / torch.linalg.vector_norm(v0, dim=1, keepdim=True).clamp_min(1e-300)
    gen = torch.Generator(device=v0.device).manual_seed(12345)
    mu = torch.zeros(B, dtype=v0.dtype, device=v0.device)
    y = torch.zeros(B, 1, dtype=v0.dtype, device=v0.device)
    converged = torch.zeros(B, dtype=torch.bool, device=v0.device)
    k = 0
    for k in range(1, m + 1):
        q = Q[:, k - 1]
        w = matvec(q)
        alpha[:, k - 1] = (w * q).sum(1)
        for _ in range(2):  # full re-orthogonalisation, twice is enough
            w = w - torch.einsum("bk,bkn->bn", torch.einsum("bkn,bn->bk", Q[:, :k], w), Q[:, :k])
        b_k = torch.linalg.vector_norm(w, dim=1)
        scale = alpha[:, :k].abs().amax(1).clamp_min(1e-300)
        broke = b_k <= 1e-10 * scale
        if bool(broke.any()) and k < m:  # invariant subspace: continue from a fresh vector
            r = torch.randn(B, n, generator=gen, dtype=v0.dtype, device=v0.device) * support
            for _ in range(2):
                r = r - torch.einsum("bk,bkn->bn", torch.einsum("bkn,bn->bk", Q[:, :k], r), Q[:, :k])
            w = torch.where(broke.unsqueeze(1), r / torch.linalg.vector_norm(r, dim=1, keepdim=True), w)
            b_k = torch.where(broke, torch.zeros_like(b_k), b_k)
            Q[:, k] = torch.where(broke.unsqueeze(1), w, w / b_k.clamp_min(1e-300).unsqueeze(1))
        else:
            Q[:, k] = w / b_k.clamp_min(1e-300).unsqueeze(1)
        beta[:, k - 1] = b_k
        if k % check_every == 0 or k == m:
            T = torch.diag_embed(alpha[:, :k]) + torch.diag_embed(beta[:, :k - 1], 1) + \
                torch.diag_embed(beta[:, :k - 1], -1)
            evals, evecs = torch.linalg.eigh(T)
            mu, y = evals[:, 0], evecs[:, :, 0]
            resid = (b_k * y[:, -1]).abs()
            converged = (resid <= tol * mu.abs().clamp_min(1.0)) | (k == n)
            if bool(converged.all()):
                break
    vec = torch.einsum("bk,bkn->bn", y, Q[:, :y.shape[1]])
    vec = vec / torch.linalg.vector_norm(vec, dim=1, keepdim=True).clamp_min(1e-300)
    return mu, vec, converged, k


def leading_eigenvalue(tissue: Tissue, source: ParamSource, method: str = "auto", block: str = "auto",
                       return_mode: bool = False, config: StabilityConfig = StabilityConfig()) -> StabilityResult:
    """λ_m, the largest real eigenvalue of ``J = −η H`` at the tissues' current positions.

    The positions should be an equilibrium (e.g. from :func:`flat_equilibrium`); nothing
    is relaxed here. ``method``/``block`` override the config (see :class:`StabilityConfig`).

    Returns:
        :class:`StabilityResult` with ``lambda_max`` ``[B]`` and, with ``return_mode``,
        the mode ``[B, V, 3]`` (unit norm, sign fixed so its largest entry is positive).
    """
    t0 = time.perf_counter()
    block = resolve_block(tissue, block, config.flat_tol)
    if method not in METHODS:
        raise ConfigError(f"unknown stability method {method!r}; choose one of {METHODS}")
    params = resolve_params(source, tissue)
    op = HessianOperator(tissue, params)
    dofs, free = _block_dofs(tissue, block)
    n = int(dofs.numel())
    if method == "auto":
        method = "dense" if n <= config.dense_max_dof else "lanczos"
    B, V = tissue.batch_size, tissue.n_vertices
    fm = free.to(tissue.dtype)
    if method == "dense":
        H, _, _ = hessian(tissue, params, block, op)
        # a tissue whose Hessian is not finite (a failed relaxation) gets λ_m = nan and does
        # not stop the eigensolver for the others: its matrix is replaced by the identity
        bad = ~torch.isfinite(H).flatten(1).all(1)
        H = torch.where(bad.view(-1, 1, 1), torch.eye(n, dtype=H.dtype, device=H.device), H)
        # DOFs fixed in this tissue (but free in another) go to the top of the spectrum
        big = 1.0 + 2.0 * H.abs().sum(2).amax(1)
        H = H + torch.diag_embed((1.0 - fm) * big.unsqueeze(1))
        chunk = max(1, config.dense_max_elements // max(1, n * n))
        mus, vecs = [], []
        for s in range(0, B, chunk):  # memory-bounded chunks of the batch
            if return_mode:
                evals, evecs = torch.linalg.eigh(H[s:s + chunk])
                vecs.append(evecs[:, :, 0])
            else:  # eigenvalues only: several times cheaper than eigh
                evals = torch.linalg.eigvalsh(H[s:s + chunk])
            mus.append(evals[:, 0])
        mu = torch.where(bad, torch.nan, torch.cat(mus))
        vec = torch.cat(vecs) if return_mode else None
        converged = ~bad
    else:
        def matvec(v: torch.Tensor) -> torch.Tensor:
            full = torch.zeros(B, V * 3, dtype=v.dtype, device=v.device)
            full[:, dofs] = v * fm
            return op(full.view(B, V, 3)).flatten(1)[:, dofs] * fm

        v0 = (2 * rng.uniform(tissue.seed, tissue.rng_counter + 7919, (n,), tissue.dtype) - 1) * fm
        mu, vec, converged, _ = lanczos_lowest(matvec, v0, config.lanczos_max_iter, config.lanczos_tol)
    mode = None
    if return_mode:
        full = torch.zeros(B, V * 3, dtype=vec.dtype, device=vec.device)
        full[:, dofs] = vec * fm
        sign = torch.sign(full.gather(1, full.abs().argmax(1, keepdim=True)))
        mode = (full * sign).view(B, V, 3)
    return StabilityResult(lambda_max=-config.mobility * mu, converged=converged, mode=mode, tissue=tissue,
                           block=block, method=method, n_dof=n, n_hvp=op.count,
                           eig_time=time.perf_counter() - t0)


def linear_stability(tissue: Tissue, source: ParamSource, config: StabilityConfig = StabilityConfig(),
                     return_mode: bool = False) -> StabilityResult:
    """Relax each tissue to its flat equilibrium (z held at 0), then λ_m of ``J = −η H``.

    Args:
        tissue: ``B`` tissues (positions are only a starting guess; z is reset to 0).
        source: :class:`~torchvertex.Params` or :class:`~torchvertex.Pattern` (constant).
        config: relaxation and eigensolver settings.
        return_mode: also return the leading mode ``[B, V, 3]``.
    Returns:
        :class:`StabilityResult`; ``tissue`` is the flat equilibrium, whose status says
        whether the in-plane relaxation converged.
    """
    t0 = time.perf_counter()
    flat = flat_equilibrium(tissue, source, config.fire, config.relax_chunk)
    t_relax = time.perf_counter() - t0
    res = leading_eigenvalue(flat, source, config.method, config.block, return_mode, config)
    return StabilityResult(**{**res.__dict__, "relax_time": t_relax})


def crossing(values: torch.Tensor | np.ndarray, lam: torch.Tensor | np.ndarray, unstable_above: bool = True
             ) -> float:
    """Interpolated zero of λ_m along a sorted grid (``nan`` if it does not change sign).

    Scans from the stable end (low values when ``unstable_above``) to the first grid
    interval where λ_m turns from ``< 0`` to ``>= 0`` and interpolates linearly.
    """
    v = np.asarray(values, dtype=float)
    y = np.asarray(lam, dtype=float)
    order = np.argsort(v) if unstable_above else np.argsort(-v)
    v, y = v[order], y[order]
    for i in range(1, len(v)):
        if y[i - 1] < 0 <= y[i]:
            return float(v[i - 1] + (v[i] - v[i - 1]) * (-y[i - 1]) / (y[i] - y[i - 1]))
    return math.nan


def grid_bracket(values: np.ndarray, lam: np.ndarray, unstable_above: bool = True) -> tuple[float, float]:
    """The grid interval ``(lo, hi)`` where λ_m first turns from ``< 0`` to ``>= 0``, scanning
    from the stable end (``(nan, nan)`` if it does not change sign)."""
    v, y = np.asarray(values, dtype=float), np.asarray(lam, dtype=float)
    order = np.argsort(v) if unstable_above else np.argsort(-v)
    v, y = v[order], y[order]
    for i in range(1, len(v)):
        if y[i - 1] < 0 <= y[i]:
            return tuple(sorted((float(v[i - 1]), float(v[i]))))
    return math.nan, math.nan


def bisect_crossing(lam_at: Callable[[np.ndarray, np.ndarray], np.ndarray], lo: np.ndarray, hi: np.ndarray,
                    unstable_above: bool = True, rtol: float = 1e-3, max_iter: int = 40
                    ) -> tuple[np.ndarray, np.ndarray, int]:
    """Batched bisection of ``λ_m(v) = 0`` inside brackets ``[lo, hi]`` (``[n]`` each).

    ``lam_at(mid, which)`` returns λ_m at the midpoints ``mid`` of the brackets ``which``
    (indices into ``lo``), all in one batch. Brackets with a ``nan`` end are left alone.
    Iterates until every bracket is narrower than ``rtol`` times its midpoint. Returns the
    final ``lo``, ``hi`` and the number of batched λ_m evaluations.
    """
    lo, hi = np.array(lo, dtype=float), np.array(hi, dtype=float)
    n_eval = 0
    for _ in range(max_iter):
        live = np.flatnonzero(np.isfinite(lo) & np.isfinite(hi) & (hi - lo > rtol * np.abs(0.5 * (lo + hi))))
        if not live.size:
            break
        mid = 0.5 * (lo[live] + hi[live])
        unstable = np.asarray(lam_at(mid, live)) >= 0
        n_eval += 1
        upper = unstable if unstable_above else ~unstable
        hi[live] = np.where(upper, mid, hi[live])
        lo[live] = np.where(upper, lo[live], mid)
    return lo, hi, n_eval


__all__ = ["HessianOperator", "StabilityConfig", "StabilityResult", "add_z_noise", "bisect_crossing", "crossing",
           "grid_bracket",
           "distance2_colouring", "flat_equilibrium", "hessian", "is_flat", "lanczos_lowest",
           "leading_eigenvalue", "linear_stability", "relax_batch", "resolve_block",
           "vertex_coupling"]
