"""Cheap primitives of the energy kernel: explicit cross products and norms, a row gather
whose backward is a gather over an incidence table, and the loop width fitted to the sheet.

The gather ``y[b, n] = x[b, index[b, n]]`` is the one custom autograd primitive: its
adjoint ``g_x[b, r] = Σ_m g_y[b, inc[b, r, m]]`` sums the rows of ``g_y`` listed in the
incidence table ``inc`` (``[B, R, M]``, padded with the sentinel ``N`` that points at a
zero row) instead of scattering with atomics or a serial ``scatter_add``. The pair
(:class:`IncidenceGather`, :class:`IncidenceSum`) are each other's adjoints, so any order
of derivative (the Hessian of :mod:`torchvertex.stability`) stays available.

The incidence may leave out rows ``n`` whose gradient is exactly zero by construction (the
padded loop slots past a cell's closing slot): the sum is then still exact.
"""

from __future__ import annotations

import torch


def cross(u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``[..., 3]`` cross product ``u × v`` written out (the generic ``linalg.cross`` is slow on CPU)."""
    u0, u1, u2 = u.unbind(-1)
    v0, v1, v2 = v.unbind(-1)
    return torch.stack((u1 * v2 - u2 * v1, u2 * v0 - u0 * v2, u0 * v1 - u1 * v0), -1)


def norm(v: torch.Tensor, positive: torch.Tensor | None = None, dim: int = -1) -> torch.Tensor:
    """Euclidean norm over the axis ``dim`` (of length 3), with a zero (finite) gradient
    where ``v == 0`` or where ``positive`` is false."""
    sq = (v * v).sum(dim)
    pos = sq > 0 if positive is None else positive
    safe = sq.where(pos, 1.0)
    # sq · rsqrt(sq), not sqrt: aten's sqrt (like exp, pow) goes through MKL's vector math,
    # whose own thread team stalls for milliseconds per call on a shared, busy CPU
    return torch.where(pos, safe * safe.rsqrt(), 0.0)


def _gather_rows(src: torch.Tensor, index: torch.Tensor, columns: bool = False) -> torch.Tensor:
    """``[B, N, D]`` rows ``src[b, index[b, n]]`` of ``src [B, R, D]``; ``columns``: ``[B, D, N]``
    columns ``src[b, :, index[b, n]]`` of ``src [B, D, R]``."""
    if columns:
        return src.gather(2, index.unsqueeze(1).expand(src.shape[0], src.shape[1], index.shape[-1]))
    return src.gather(1, index.unsqueeze(-1).expand(*index.shape, src.shape[-1]))


def sum_incident(g: torch.Tensor, inc: torch.Tensor, columns: bool = False) -> torch.Tensor:
    """``[B, R, D]`` sums ``Σ_m g[b, inc[b, r, m]]`` of ``g [B, N, D]`` (``inc >= N``: zero, so
    a table made for a wider ``g`` serves a narrower one whose cut-off rows are all padding;
    compiled, the clamp fuses into the loads); ``columns``: ``[B, D, R]`` sums
    ``Σ_m g[b, :, inc[b, m, r]]`` of ``g [B, D, N]``, with ``inc [B, M, R]`` (the sums then
    vectorise along ``R``)."""
    if columns:
        B, M, R = inc.shape
        padded = torch.cat([g, g.new_zeros(B, g.shape[1], 1)], 2)
        return _gather_rows(padded, inc.reshape(B, M * R).clamp_max(g.shape[2]), True).view(B, -1, M, R).sum(2)
    B, R, M = inc.shape
    padded = torch.cat([g, g.new_zeros(B, 1, g.shape[-1])], 1)
    return _gather_rows(padded, inc.reshape(B, R * M).clamp_max(g.shape[1])).view(B, R, M, -1).sum(2)


class IncidenceGather(torch.autograd.Function):
    """``y = src[b, index]`` (rows, or ``columns``) with the backward :class:`IncidenceSum` over ``inc``."""

    @staticmethod
    def forward(src: torch.Tensor, index: torch.Tensor, inc: torch.Tensor, columns: bool) -> torch.Tensor:
        return _gather_rows(src, index, columns)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        _, index, inc, ctx.columns = inputs
        ctx.save_for_backward(index, inc)

    @staticmethod
    def backward(ctx, g: torch.Tensor):
        index, inc = ctx.saved_tensors
        return IncidenceSum.apply(g, index, inc, ctx.columns), None, None, None


class IncidenceSum(torch.autograd.Function):
    """The adjoint of :class:`IncidenceGather`: ``g_src[b, r] = Σ_m g[b, inc[b, r, m]]``."""

    @staticmethod
    def forward(g: torch.Tensor, index: torch.Tensor, inc: torch.Tensor, columns: bool) -> torch.Tensor:
        return sum_incident(g, inc, columns)

    @staticmethod
    def setup_context(ctx, inputs, output) -> None:
        _, index, inc, ctx.columns = inputs
        ctx.save_for_backward(index, inc)

    @staticmethod
    def backward(ctx, gg: torch.Tensor):
        index, inc = ctx.saved_tensors
        return IncidenceGather.apply(gg, index, inc, ctx.columns), None, None, None


def gather_rows(src: torch.Tensor, index: torch.Tensor, inc: torch.Tensor | None = None,
                columns: bool = False) -> torch.Tensor:
    """``[B, N, D]`` rows of ``src [B, R, D]`` at ``index [B, N]``; with an incidence table
    ``inc [B, R, M]`` (:func:`incidence`) the backward is a gather instead of a scatter-add.
    ``columns``: ``[B, D, N]`` columns of ``src [B, D, R]``, with ``inc [B, M, R]``."""
    if inc is None:
        return _gather_rows(src, index, columns)
    return IncidenceGather.apply(src, index, inc, columns)


def slot_sum(v: torch.Tensor) -> torch.Tensor:
    """``[..., K, C] -> [..., C]``: the sum over the slot axis, accumulated one slot after the
    other (``((v_0 + v_1) + v_2) + …``, the order in which trailing zero slots change no bit).

    The value is that sequential sum, taken off the autograd graph (``K − 1`` in-place adds
    of contiguous slices); the gradient comes from one vectorised sum added as an exact
    zero, ``s − s.detach()``, whose backward is a single broadcast (an autograd graph of
    ``K`` slices would scatter each slot's gradient into a fresh zero tensor). The value is
    the sequential sum exactly where it is finite.
    """
    w = v.detach()
    out = w.select(-2, 0).clone()
    for k in range(1, w.shape[-2]):  # over polygon slots (K <= max_sides), not cells or tissues
        out.add_(w.select(-2, k))
    if not v.requires_grad:
        return out
    s = v.sum(-2)
    return out + (s - s.detach())


def stored(t: torch.Tensor) -> torch.Tensor:
    """``t`` itself, but inside ``torch.compile`` computed once into a buffer of its own.

    Inductor inlines a gather into every consumer: each load of a gathered loop position
    becomes a lane-by-lane indirect load from the vertices, repeated wherever the position
    is used (42 such 8-lane loads in the energy kernel's loops over the slots, forward
    and backward). The input of
    ``as_strided`` must be a realized buffer, so an ``as_strided`` with the tensor's own
    size and strides stores the gather once; the consumers then load it as contiguous
    vectors. The values are the same bits (``tests/test_fast.py``)."""
    if not torch.compiler.is_compiling():
        return t
    return torch.as_strided(t, t.shape, t.stride())


def incidence(index: torch.Tensor, active: torch.Tensor, n_rows: int) -> torch.Tensor:
    """``[B, R, M]`` the positions ``n`` with ``index[b, n] == r`` and ``active[b, n]``, for
    every row ``r < n_rows``, padded with ``N`` (``M`` the largest count rounded up to even;
    a host sync).

    Args:
        index: ``[B, N]`` int64 row of each position.
        active: ``[B, N]`` bool, positions whose gradient may be non-zero.
    """
    B, N = index.shape
    key = torch.where(active, index, n_rows)
    counts = torch.zeros(B, n_rows + 1, dtype=torch.long, device=index.device)
    counts.scatter_add_(1, key, torch.ones_like(key))
    M = int(counts[:, :n_rows].amax())
    M = max(M + M % 2, 2)  # even: few distinct shapes for torch.compile
    order = key.argsort(dim=1, stable=True)
    skey = key.gather(1, order)
    start = counts.cumsum(1) - counts
    rank = torch.arange(N, device=index.device).expand(B, N) - start.gather(1, skey)
    dest = torch.where(skey < n_rows, skey * M + rank, n_rows * M)
    inc = torch.full((B, n_rows * M + 1), N, dtype=torch.long, device=index.device)
    inc.scatter_(1, dest, order)
    return inc[:, : n_rows * M].view(B, n_rows, M)


def loop_slots_active(mask: torch.Tensor) -> torch.Tensor:
    """``[B, C, K]`` loop slots whose position can carry a gradient: the real slots and the
    first padded slot (it closes the loop: the last real edge ends there)."""
    closing = torch.cat([torch.zeros_like(mask[..., :1]), mask[..., :-1]], -1)
    return mask | closing


def any_true(mask: torch.Tensor, dim: int | None = None) -> torch.Tensor:
    """``mask.any()`` (``dim`` ``None``) or ``mask.any(dim)`` of a bool tensor, as a max over
    its bytes: the same result, several times faster on CPU, where torch's ``any``
    reduction is slow (``benchmarks/bench_reductions.py``, README)."""
    if mask.numel() == 0 or mask.dtype != torch.bool:  # (empty: amax has no identity)
        return mask.any() if dim is None else mask.any(dim)
    u = mask.view(torch.uint8)
    return (u.amax() if dim is None else u.amax(dim)).bool()


def live_width(mask: torch.Tensor) -> int:
    """The largest number of sides of a live cell in ``mask [B, C, K]`` (a host sync)."""
    return max(int(mask.sum(-1).amax()), 1) if mask.numel() else 1
