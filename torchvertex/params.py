"""Mechanical parameters: per cell ``a, b, A0``, per edge ``σ``, per adjacent pair ``c``.

A parameter is a Python number (the same everywhere) or a tensor that broadcasts against
``[B, C]`` (cell parameters) or ``[B, E]`` (edge parameters): ``[C]`` is shared by all
tissues, ``[B, 1]`` gives one value per tissue, ``[B, C]`` one per element. Bending acts
between the two cells on either side of an interior edge, so ``c`` is indexed by edge.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from .errors import ParameterError
from .tissue import Tissue

Value = float | torch.Tensor

REFERENCE_A0 = 1.5 * math.sqrt(3.0)


def _check_nonnegative(name: str, value: Value) -> None:
    if isinstance(value, torch.Tensor):
        if not torch.isfinite(value).all():
            raise ParameterError(f"parameter {name} contains non-finite values")
        if (value < 0).any():
            raise ParameterError(f"parameter {name} must be >= 0 (a stiffness), got min {float(value.min())}")
    else:
        if not math.isfinite(float(value)):
            raise ParameterError(f"parameter {name} = {value} is not finite")
        if float(value) < 0:
            raise ParameterError(f"parameter {name} must be >= 0 (a stiffness), got {value}")


@dataclass(frozen=True)
class Params:
    """Energy parameters of docs/physics.md §1 (reference values by default).

    Attributes:
        a: area stiffness per cell. b: perimeter stiffness per cell.
        sigma: line tension per edge (may be negative).
        A0: preferred area per cell. c: bending stiffness per edge (adjacent pair).
    """

    a: Value = 1.0
    b: Value = 0.1
    sigma: Value = 1.0
    A0: Value = REFERENCE_A0
    c: Value = 0.0

    def __post_init__(self) -> None:
        for name in ("a", "b", "A0", "c"):
            _check_nonnegative(name, getattr(self, name))
        s = self.sigma
        if isinstance(s, torch.Tensor) and not torch.isfinite(s).all():
            raise ParameterError("parameter sigma contains non-finite values")
        if not isinstance(s, torch.Tensor) and not math.isfinite(float(s)):
            raise ParameterError(f"parameter sigma = {s} is not finite")

    @classmethod
    def resolved(cls, a: Value, b: Value, sigma: Value, A0: Value, c: Value) -> Params:
        """Params built without the value checks of ``__post_init__``, for the per-step
        parameters a validated :class:`~torchvertex.Pattern` resolves: its tables were
        checked when it was built, and checking again would be a host sync every step. A
        non-finite value can then only come from a non-finite state, and makes that
        tissue's energy non-finite (it stops as failed, the others go on)."""
        obj = object.__new__(cls)
        for name, value in (("a", a), ("b", b), ("sigma", sigma), ("A0", A0), ("c", c)):
            object.__setattr__(obj, name, value)
        return obj

    def resolve(self, tissue: Tissue) -> Params:
        """Parameters for ``tissue`` at its current state (plain Params are constant).

        Raises:
            ParameterError: a tensor that does not broadcast against ``[B, C]`` (``a, b, A0``)
                or ``[B, E]`` (``sigma, c``); the message names the parameter. The check
                reads shapes only (no host sync).
        """
        B, C, E = tissue.batch_size, tissue.n_cells, tissue.n_edges
        for name, n, what in (("a", C, "C cells"), ("b", C, "C cells"), ("A0", C, "C cells"),
                              ("sigma", E, "E edges"), ("c", E, "E edges")):
            v = getattr(self, name)
            if isinstance(v, torch.Tensor) and (v.dim() > 2 or any(
                    s not in (1, want) for s, want in zip(reversed(v.shape), (n, B)))):
                raise ParameterError(f"parameter {name} has shape {tuple(v.shape)}, which does not broadcast "
                                     f"to [B, {what[0]}] = [{B}, {n}] (B tissues, {what}); use a number, [{n}], "
                                     f"[{B}, 1] or [{B}, {n}]")
        return self

    def select(self, index: torch.Tensor, batch_size: int) -> Params:
        """Rows ``index`` of every per-tissue tensor (those ``[B, n]`` with ``B == batch_size``);
        numbers and ``[n]`` tensors are shared by all tissues and kept."""

        def sel(v: Value) -> Value:
            if isinstance(v, torch.Tensor) and v.dim() >= 2 and v.shape[0] == batch_size:
                return v[index]
            return v

        return Params(a=sel(self.a), b=sel(self.b), sigma=sel(self.sigma), A0=sel(self.A0), c=sel(self.c))


def tension_weights(tissue: Tissue) -> torch.Tensor:
    """``[B, C, K]`` weight of each loop half-edge in the tension sum.

    An interior edge appears in two loops (weight ½ each), a boundary edge in one
    (weight 1), so every physical edge counts once; padding has weight 0.
    """
    return half_edge_weights(tissue.loop_he, tissue.face, tissue.dtype)


def half_edge_weights(loop_he: torch.Tensor, face: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """:func:`tension_weights` of the loop half-edges ``loop_he [B, C, K]`` (``-1``: padding;
    any width, e.g. loops cut to the live width) with the half-edge cells ``face [B, H]``."""
    he = loop_he.clamp_min(0).long()
    twin_face = face.long().gather(1, (he ^ 1).flatten(1)).view_as(he)
    return torch.where(twin_face >= 0, 0.5, 1.0).to(dtype) * (loop_he >= 0)


def loop_tension(tissue: Tissue, sigma: Value) -> torch.Tensor:
    """``[B, C, K]`` (or scalar-broadcast) tension times weight for each loop half-edge."""
    w = tension_weights(tissue)
    if not isinstance(sigma, torch.Tensor):
        return w * sigma
    sig = sigma.to(tissue.dtype).expand(tissue.batch_size, tissue.n_edges)
    edge = (tissue.loop_he.clamp_min(0) >> 1).long()
    return w * sig.gather(1, edge.flatten(1)).view_as(edge)


def resolve_params(source: Any, tissue: Tissue, compile: bool = False) -> Params:
    """Parameters of ``tissue`` now from ``source``: a :class:`Params`, anything with
    ``resolve`` (a :class:`~torchvertex.Pattern`), or a callable of the tissue. ``compile``:
    a :class:`~torchvertex.Pattern` resolves its topology-dependent part compiled (the
    same values; :meth:`~torchvertex.Pattern.resolve`)."""
    if isinstance(source, Params):
        return source
    if hasattr(source, "resolve"):
        return source.resolve(tissue, compile=True) if compile and getattr(source, "compiles", False) \
            else source.resolve(tissue)
    return source(tissue)
