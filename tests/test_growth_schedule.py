"""The cost-saving schedule of the division step (T1Pass(divide_every=k)) and its CPU
sub-batch: divisions only on steps that are multiples of k, the mesh intact, the same bits
with and without the skip (and a cell's long axis the same bits wherever its row lies), and
the runner's refill period joined by k."""

from __future__ import annotations

import math

import pytest
import torch
from test_growth import flat_sheet, living, run, same_bits

import torchvertex as tv
from torchvertex import topology as topo
from torchvertex.errors import ConfigError
from torchvertex.runner import refill_period
from torchvertex.topology.division import batch_invariant_atan2, shape_axes
from torchvertex.topology.invariants import check_topology, euler_characteristic


def test_divisions_happen_only_on_steps_that_are_multiples_of_divide_every():
    """The pass driven by hand (a clock moving 0.05 per step, the mesh still): ``n_div``
    changes only at the steps ``4, 8, ...``, and every invariant holds after every call."""
    pattern, t = living(flat_sheet(4, 4, batch=2, seed=[1, 2]))
    chi = euler_characteristic(t)
    tp = topo.T1Pass("intercalate", life=pattern.life, divide_every=4, debug=True)
    tp.sync(0)
    changed = []
    for step in range(1, 61):
        t_new = t.replace(t=t.t + 0.05)
        t_new = tp(t_new, pattern.resolve(t_new))
        if not torch.equal(t_new.n_div, t.n_div):
            changed.append(step)
        t = t_new
    check_topology(t, chi)
    assert len(changed) >= 5 and all(s % 4 == 0 for s in changed), changed
    assert (t.n_div > 5).all() and int(t.n_div.sum()) == int((tp.events()["kind"] == "division").sum())
    # a due cell waits for the next check: none is left overdue by more than 4 steps
    alive = t.cell_alive
    assert (t.cell_division[alive] > t.t.unsqueeze(1).expand_as(alive)[alive] - 4 * 0.05).all()


def test_the_division_step_on_the_due_tissues_only_gives_the_bits_of_the_whole_batch(monkeypatch):
    """On CPU the step runs on the sub-batch of the tissues with a cell due; without the skip
    every tissue takes part at every step: the same tissues and events, bit for bit."""
    sizes = []
    inner = topo.t1pass.divide

    def spy(tissue: tv.Tissue, *args: object, **kw: object):
        sizes.append(tissue.batch_size)
        return inner(tissue, *args, **kw)

    monkeypatch.setattr(topo.t1pass, "divide", spy)
    pattern, sheet = living(flat_sheet(4, 4, batch=5, seed=[5, 6, 7, 8, 9]))
    a, tpa = run(sheet, pattern, 1.5)
    assert min(sizes) < 5  # the sub-batch was taken
    b, tpb = run(sheet, pattern, 1.5, skip_idle=False)
    assert max(sizes) == 5 and (a.tissue.n_div > 0).all()
    assert same_bits(a.tissue, b.tissue)
    assert tpa.events().reset_index(drop=True).equals(tpb.events().reset_index(drop=True))


def test_divide_every_joins_the_refill_period_and_is_checked():
    pattern, _ = living(flat_sheet(3, 3))
    cfg = tv.DynamicsConfig(check_every=50, record_every=10)
    assert refill_period(cfg, topo.T1Pass(life=pattern.life)) == 50
    assert refill_period(cfg, topo.T1Pass(life=pattern.life, divide_every=4)) == 100
    assert refill_period(cfg, topo.T1Pass(life=pattern.life, divide_every=3)) == math.lcm(50, 3)
    for bad in (0, -2, 1.5, True):
        with pytest.raises(ConfigError, match="divide_every"):
            topo.T1Pass(life=pattern.life, divide_every=bad)


def test_the_long_axis_angle_is_the_same_bits_wherever_an_element_lies():
    """``torch.atan2`` on CPU gives some elements other bits in a tensor's scalar tail than in
    its vectorised body; the division's angle does not: in a tensor of 16,384, in pieces of
    15 (all tail) and alone, every element alike (and like ``torch.atan2`` on the whole)."""
    gen = torch.Generator().manual_seed(1)
    y, x = torch.randn(2, 1 << 14, dtype=torch.float64, generator=gen)
    whole = batch_invariant_atan2(y, x)
    pieces = torch.cat([batch_invariant_atan2(y[i:i + 15], x[i:i + 15]) for i in range(0, len(y), 15)])
    alone = torch.stack([batch_invariant_atan2(y[i:i + 1], x[i:i + 1])[0] for i in range(500)])
    assert torch.equal(whole.view(torch.int64), pieces.view(torch.int64))
    assert torch.equal(whole[:500].view(torch.int64), alone.view(torch.int64))
    assert torch.equal(whole.view(torch.int64), torch.atan2(y, x).view(torch.int64))
    assert batch_invariant_atan2(y.view(128, 128)[:, :5], x.view(128, 128)[:, :5]).shape == (128, 5)


def test_the_long_axes_of_a_batch_are_those_of_each_tissue_alone():
    """(With ``torch.atan2`` one of these 20 tissues had other bits alone.)"""
    for n in (5, 6, 7, 8):
        t = tv.hex_sheet(n, n, z_noise=0.2, batch_size=5, seed=list(range(5)))
        long, short = shape_axes(t)
        for b in range(5):
            one_long, one_short = shape_axes(t.select([b]))
            assert torch.equal(one_long[0].view(torch.int64), long[b].view(torch.int64)), (n, b)
            assert torch.equal(one_short[0].view(torch.int64), short[b].view(torch.int64)), (n, b)
