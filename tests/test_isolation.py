"""Failure isolation and progress budgets: one bad tissue is marked and stops, the rest go on."""

import math

import pytest
import torch

import torchvertex as tv
from torchvertex.errors import ParameterError
from torchvertex.tissue import EQUILIBRATED, FAILED, MAX_STEPS, MAX_TIME, REASON_NAMES, REASON_NAN, STALLED

TYPES = ("outside", "patch")


def _sheets(batch: int) -> tv.Tissue:
    return tv.hex_sheet(5, 5, patch_radius=1.1, z_noise=0.05, batch_size=batch, seed=list(range(batch)))


def _pattern(tensions) -> tv.Pattern:
    return tv.Pattern.stack([tv.Pattern.build(TYPES, tension={("outside", "patch"): T}) for T in tensions])


def test_relax_marks_a_non_finite_tissue_failed_and_relaxes_the_others():
    tissue = _sheets(3)
    x = tissue.x.clone()
    free = torch.nonzero(tissue.free[1, :, 2]).flatten()[0]
    x[1, free, 2] = math.nan
    pattern = _pattern([1.0, 1.0, 1.2])
    cfg = tv.FireConfig(force_tol=1e-7, check_every=50)
    out = tv.relax(tissue.replace(x=x), pattern, cfg)
    assert out.status.tolist() == [EQUILIBRATED, FAILED, EQUILIBRATED]
    assert REASON_NAMES[int(out.reason[1])] == "non-finite state" and int(out.reason[1]) == REASON_NAN
    alone = tv.relax(tissue.select([0, 2]), _pattern([1.0, 1.2]), cfg)
    assert torch.equal(out.x[[0, 2]], alone.x)


def test_a_nan_tension_in_one_tissue_is_refused_when_the_pattern_is_built():
    with pytest.raises(ParameterError, match=r"tension of type pair \('outside', 'patch'\) = nan; it must be finite"):
        _pattern([1.0, 1.5, math.nan])


def test_a_crawling_tissue_stalls_and_does_not_hold_the_batch():
    """T = -200 makes one tissue crawl with tiny steps: without a progress budget it holds the
    batch to max_steps (and stops as ``max_steps``); with one it stops as ``stalled`` and the
    others are unchanged."""
    tissue, pattern = _sheets(3), _pattern([1.0, -200.0, 1.5])
    base = dict(t_max=2.0, force_tol=1e-4, max_steps=1500, check_every=100)
    held = tv.simulate(tissue, pattern, tv.DynamicsConfig(**base, stall_fraction=None))
    assert held.steps == 1500 and held.tissue.status.tolist() == [MAX_TIME, MAX_STEPS, MAX_TIME]
    budget = tv.DynamicsConfig(**base, min_progress=1e-3, progress_window=100)
    run = tv.simulate(tissue, pattern, budget)
    assert run.tissue.status.tolist() == [MAX_TIME, STALLED, MAX_TIME]
    assert run.outcomes[1] == "stalled" and int(run.tissue.reason[1]) == 0
    assert run.steps < 500
    assert float(run.tissue.t[1]) < 1e-3 * 100  # stopped at the first window it crawled through
    assert torch.equal(run.tissue.x[[0, 2]], held.tissue.x[[0, 2]])
    assert torch.equal(run.tissue.t[[0, 2]], held.tissue.t[[0, 2]])


def test_normal_tissues_never_stall():
    tissue, pattern = _sheets(2), _pattern([1.0, 1.5])
    cfg = dict(t_max=1.0, force_tol=1e-4, max_steps=2000)
    plain = tv.simulate(tissue, pattern, tv.DynamicsConfig(**cfg))
    budget = tv.simulate(tissue, pattern, tv.DynamicsConfig(**cfg, min_progress=1e-3, progress_window=50))
    assert budget.outcomes == plain.outcomes and STALLED not in budget.tissue.status.tolist()
    assert torch.equal(budget.tissue.x, plain.tissue.x)


def test_a_non_finite_tissue_does_not_stop_the_eigensolver_for_the_others():
    from torchvertex.stability import leading_eigenvalue

    t = tv.hex_sheet(5, 5, batch_size=3)
    x = t.x.clone()
    x[1, 7, 0] = float("nan")
    res = leading_eigenvalue(t.replace(x=x), tv.Params(), method="dense", block="z")
    alone = leading_eigenvalue(t.select([0]), tv.Params(), method="dense", block="z")
    assert torch.isnan(res.lambda_max[1]) and not bool(res.converged[1])
    assert torch.isfinite(res.lambda_max[[0, 2]]).all() and bool(res.converged[[0, 2]].all())
    assert float(res.lambda_max[0]) == pytest.approx(float(alone.lambda_max[0]), rel=1e-12)
