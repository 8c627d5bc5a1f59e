"""Counter-based random numbers, one independent stream per tissue.

A batch of tissues cannot share ``torch.Generator`` objects without a Python loop, so
randomness is a pure function of ``(seed, counter, index)``: a 32-bit integer hash
(``lowbias32`` by C. Wellons) evaluated elementwise on int64 tensors. A tissue's draws
depend only on its own seed and counter, never on the other tissues in its batch, which
makes batched runs equal single runs bit for bit. Each call that draws advances the
tissue's counter by one.

The hash reads the low 32 bits of a seed, so the seeds it tells apart are those of
``[0, SEED_LIMIT)`` (``SEED_LIMIT = 2^32``): ``s`` and ``s + 2^32`` (or ``-1`` and
``2^32 - 1``) would draw the same numbers. :func:`check_seed` refuses the others, at
every public edge that takes a seed.
"""

from __future__ import annotations

import torch

_MASK = 0xFFFFFFFF
#: Seeds lie in ``[0, SEED_LIMIT)``: the 32 bits the hash reads.
SEED_LIMIT = 2**32


def check_seed(value: object, name: str = "seed") -> int:
    """``value`` as a Python int if it is an integer in ``[0, SEED_LIMIT)``.

    Raises:
        ConfigError: a non-integer (a bool, a float, a string) or an integer outside the
            range, naming ``name`` and the range.
    """
    import numpy as np

    from .errors import ConfigError

    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or not 0 <= value < SEED_LIMIT:
        raise ConfigError(f"{name} must be an integer in [0, 2^32), the generator's range (torchvertex.rng hashes "
                          f"32 bits of a seed: outside it, seeds repeat each other's streams), got {value!r}")
    return int(value)


def _hash32(x: torch.Tensor) -> torch.Tensor:
    """lowbias32 hash of the low 32 bits of an int64 tensor; result in [0, 2^32)."""
    x = x & _MASK
    x = x ^ (x >> 16)
    x = (x * 0x7FEB352D) & _MASK
    x = x ^ (x >> 15)
    x = (x * 0x846CA68B) & _MASK
    x = x ^ (x >> 16)
    return x


def uniform(
    seed: torch.Tensor, counter: torch.Tensor, shape: tuple[int, ...], dtype: torch.dtype
) -> torch.Tensor:
    """Uniform numbers in [0, 1), shape ``[B, *shape]``.

    Args:
        seed: ``[B]`` int64 per-tissue seeds.
        counter: ``[B]`` int64 per-tissue draw counters (the caller increments them).
        shape: trailing shape of the draw.
        dtype: floating dtype of the result.
    """
    n = 1
    for s in shape:
        n *= s
    idx = torch.arange(n, device=seed.device, dtype=torch.int64).view(1, *shape)
    view = (-1,) + (1,) * len(shape)
    key = _hash32(_hash32(seed.view(view)) ^ (counter.view(view) * 0x9E3779B9))
    h = _hash32(key ^ _hash32(idx + 0x632BE5AB))
    h2 = _hash32(h ^ 0x5BD1E995)
    # 53 random bits for float64, from two 32-bit hashes
    bits = ((h >> 6) << 27) | (h2 >> 5)
    return (bits.to(torch.float64) * (1.0 / 9007199254740992.0)).to(dtype)


def normal(
    seed: torch.Tensor, counter: torch.Tensor, shape: tuple[int, ...], dtype: torch.dtype
) -> torch.Tensor:
    """Standard normal numbers ``[B, *shape]`` by Box-Muller from two uniform draws."""
    u = uniform(seed, counter, (2, *shape), dtype)
    u1 = u[:, 0].clamp_min(1e-300 if dtype == torch.float64 else 1e-30)
    return torch.sqrt(-2.0 * torch.log(u1)) * torch.cos(2.0 * torch.pi * u[:, 1])
