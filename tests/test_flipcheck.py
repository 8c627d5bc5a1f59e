"""The energy rule for T1s (VertAX): a flip is kept only if it does not raise the energy."""

from __future__ import annotations

import pytest
import torch
from test_topology import _shorten, adjacency, four_cells, marked_sheet, pair_pattern

import torchvertex as tv
from torchvertex import flipcheck
from torchvertex import topology as topo
from torchvertex.errors import ConfigError
from torchvertex.studies.intercalation import central_edge


def _short_central(highs: list[float], length: float = 0.02) -> tuple[tv.Tissue, tv.Pattern, int]:
    base = tv.hex_sheet(6, 6)
    e = central_edge(base)
    sheet = marked_sheet(6, 6, [e] * len(highs))
    x = torch.cat([_shorten(sheet.select([b]), e, length).x for b in range(len(highs))])
    return sheet.replace(x=x), pair_pattern(highs), e


def test_a_flip_that_raises_the_energy_is_kept_and_one_that_lowers_it_is_made():
    sheet, pattern, e = _short_central([1.0, 6.0])  # pair tension 1 (uniform) and 6 (driven)
    tp = topo.T1Pass("intercalate", threshold=0.05, energy_rule=True, pattern=pattern)
    out = tp(sheet, pattern.resolve(sheet))
    A, B, C, D = four_cells(sheet, e)
    assert out.n_t1.tolist() == [0, 1]
    assert frozenset((A, B)) in adjacency(out, 0) and frozenset((C, D)) in adjacency(out, 1)
    assert tp.refusals["t1_energy"] == 1
    ev = tp.events()
    assert ev.set_index("tissue").loc[0, "kind"] == "kept" and ev.set_index("tissue").loc[1, "kind"] == "t1"
    plain = topo.T1Pass("intercalate", threshold=0.05)(sheet, pattern.resolve(sheet))
    assert plain.n_t1.tolist() == [1, 1]  # without the rule both flip
    topo.check_topology(out)


def test_local_energy_difference_equals_the_total_energy_difference():
    sheet, pattern, e = _short_central([1.0, 3.0, 6.0])
    sheet = sheet.replace(x=sheet.x + 0.05 * torch.randn(sheet.x.shape, generator=torch.Generator().manual_seed(1),
                                                        dtype=sheet.dtype) * sheet.free)
    pattern = tv.Pattern.stack([tv.uniform_pattern(("cell", "pair"), tension={("pair", "pair"): s}, c=0.3)
                                for s in (1.0, 3.0, 6.0)])
    flipped, _ = topo.transition(sheet, [e] * 3)
    kept = tv.Tissue.replace(sheet, x=flipped.x)  # same positions, old topology: the unflipped edge rescaled
    four = torch.tensor([four_cells(sheet, e, b) for b in range(3)]).unsqueeze(1)
    active = torch.ones(3, 1, dtype=torch.bool)
    d_local = (flipcheck.local_energy(flipped, pattern.resolve(flipped), four, active)
               - flipcheck.local_energy(kept, pattern.resolve(kept), four, active))[:, 0]
    d_total = tv.energy(flipped, pattern) - tv.energy(kept, pattern)
    assert torch.allclose(d_local, d_total, atol=1e-12, rtol=0)
    assert (d_total.abs() > 1e-3).all()


def test_energy_rule_needs_the_pattern():
    with pytest.raises(ConfigError, match="pattern"):
        topo.T1Pass("intercalate", energy_rule=True)


def test_energy_rule_follows_compaction_of_the_batch():
    sheet, pattern, e = _short_central([1.0, 6.0, 6.0])
    tp = topo.T1Pass("intercalate", threshold=0.05, energy_rule=True, pattern=pattern)
    tp.select([0, 2])
    sub = sheet.select(torch.tensor([0, 2]))
    out = tp(sub, pattern.select([0, 2]).resolve(sub))
    assert out.n_t1.tolist() == [0, 1]
