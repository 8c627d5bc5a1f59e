"""The pass's fixed-shape parts ``torch.compile``-d (opt-in: ``T1Pass(compile=True)``).

Eager, the T1 kernel (:func:`.kernel.resolve`, a few hundred ops on ``[B, M]`` candidates)
and the detection of every step (edge lengths, thresholds, eligibility on ``[B, E]``) are
bound by the overhead of their many small ops; compiled, each is a handful of fused loops.
The compiled functions are the eager ones, traced: the integer topology (``origin``,
``next``, ``face``, loops, counters, the event log) is equal to eager's bit for bit, the
positions to rounding (the norms and vector areas are summed in another order; 2e-16 on
the budding sheet). The batch dimension is marked dynamic, so a compacted batch reuses the
compiled code (a batch of one compiles once more: dynamo specialises sizes 0 and 1).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import torch

from ..outcomes import PinchCriterion, _patch_cells
from ..tissue import Tissue
from .kernel import StochasticResolution, detect, resolve, t2_candidates

#: Inductor options. ``cpp.simdlen`` 1 (no vectorisation) on CPU: these loops are chains of
#: indirect loads, which vectorised code gathers lane by lane through 8 x 8 transposes; the
#: T1 kernel of the budding job ran 2.5-2.9 ms per call vectorised (AVX2 or AVX-512),
#: 1.0-1.5 ms not. No indirect-indexing asserts: every index comes from the tissue's own
#: tables with in-range sentinels, and the eager path checks the same gathers.
COMPILE_OPTIONS: dict[str, object] = {"assert_indirect_indexing": False, "cpp.simdlen": 1}

_COMPILED: dict[str, Callable] = {}


def _compiled(name: str, fn: Callable) -> Callable:
    """``fn`` compiled once per process (:data:`COMPILE_OPTIONS`, dynamic dimensions allowed)."""
    if name not in _COMPILED:
        _COMPILED[name] = torch.compile(fn, dynamic=None, options=COMPILE_OPTIONS)
    return _COMPILED[name]


def _mark_batch(batch: int, *values: object) -> None:
    """Mark dim 0 dynamic in the tensors (a tissue: its tensors) whose dim 0 is ``batch``."""
    for v in values:
        if isinstance(v, Tissue):
            _mark_batch(batch, *(getattr(v, f.name) for f in dataclasses.fields(v)))
        elif isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == batch:
            torch._dynamo.maybe_mark_dynamic(v, 0)


def detect_compiled(tissue: Tissue, sigma: torch.Tensor, threshold: float | None, factor: float,
                    min_threshold: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`.kernel.detect`, compiled (same results bit for bit but the lengths, to rounding)."""
    _mark_batch(tissue.batch_size, tissue, sigma)
    return _compiled("detect", detect)(tissue, sigma, threshold, factor, min_threshold)


def resolve_compiled(tissue: Tissue, short: torch.Tensor, lengths: torch.Tensor, policy: torch.Tensor,
                     length_factor: float, stoch: StochasticResolution, max_events: int, rounds: int,
                     max_valence: int) -> tuple[Tissue, torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`.kernel.resolve` without the energy rule, compiled (its arguments and results)."""
    _mark_batch(tissue.batch_size, tissue, short, lengths, policy)
    return _compiled("resolve", resolve)(tissue, short, lengths, policy, length_factor, stoch, max_events, rounds,
                                         max_valence)


def pinch_compiled(criterion: PinchCriterion, tissue: Tissue, A0: float | torch.Tensor) -> Tissue:
    """:meth:`PinchCriterion.apply`, its measures compiled (the statuses are eager's; the
    measures agree to rounding, so a tissue at a threshold to the last bit may differ)."""
    ids, real = _patch_cells(tissue, tissue.type_names.index(criterion.patch))
    _mark_batch(tissue.batch_size, tissue, A0, ids, real)
    return tissue.replace(status=_compiled("pinch", PinchCriterion.stopped)(criterion, tissue, A0, ids, real))


def t2_candidates_compiled(tissue: Tissue, threshold: torch.Tensor, length: torch.Tensor | None, A0: object,
                           t2_area: float) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`.kernel.t2_candidates`, compiled (the lengths and areas to rounding)."""
    _mark_batch(tissue.batch_size, tissue, threshold, length, A0)
    return _compiled("t2", t2_candidates)(tissue, threshold, length, A0, t2_area)
