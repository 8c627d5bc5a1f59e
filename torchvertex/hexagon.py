"""The regular hexagonal sheet: energy per cell and equilibrium side (docs/physics.md §4)."""

from __future__ import annotations

import math

import numpy as np

from .errors import ParameterError


def hexagon_cell_energy(side: float, a: float, b: float, sigma: float, A0: float) -> float:
    """Energy per cell of an infinite sheet of regular hexagons of side ``side``.

    ``a (3√3/2 ℓ² − A0)² + b (6ℓ)² + 3σℓ`` (docs/physics.md §4; each edge is shared by two cells).
    """
    return a * (1.5 * math.sqrt(3) * side**2 - A0) ** 2 + b * (6 * side) ** 2 + 3 * sigma * side


def equilibrium_side(a: float, b: float, sigma: float, A0: float) -> float:
    """Hexagon side ℓ0 of an infinite uniform sheet at mechanical equilibrium.

    The stable positive root of ``9aℓ³ + (24b − 2√3 a A0) ℓ + σ = 0`` (the derivative of
    :func:`hexagon_cell_energy`, divided by 3); stable means the second derivative
    ``27aℓ² + 24b − 2√3 a A0`` is positive. Among several, the one of lowest energy.

    Raises:
        ParameterError: a parameter is negative or non-finite, or no stable positive root exists.
    """
    vals = dict(a=a, b=b, sigma=sigma, A0=A0)
    for name, v in vals.items():
        if not math.isfinite(float(v)):
            raise ParameterError(f"{name} = {v} is not finite")
    for name in ("a", "b", "A0"):
        if vals[name] < 0:
            raise ParameterError(f"{name} = {vals[name]} is negative; it must be >= 0")
    roots = np.roots([9 * a, 0.0, 24 * b - 2 * math.sqrt(3) * a * A0, sigma]) if a > 0 else (
        np.roots([24 * b, sigma]) if b > 0 else np.array([]))
    stable = [r.real for r in np.atleast_1d(roots)
              if abs(r.imag) < 1e-9 * max(1.0, abs(r)) and r.real > 0
              and 27 * a * r.real**2 + 24 * b - 2 * math.sqrt(3) * a * A0 > 0]
    if not stable:
        raise ParameterError(
            f"no stable equilibrium hexagon side for a={a}, b={b}, sigma={sigma}, A0={A0}: "
            "9aℓ³ + (24b − 2√3aA0)ℓ + σ = 0 has no positive root with positive curvature "
            "(tension and perimeter stiffness too large against the area stiffness, or a = b = 0)")
    return float(min(stable, key=lambda r: hexagon_cell_energy(r, a, b, sigma, A0)))


__all__ = ["equilibrium_side", "hexagon_cell_energy"]
