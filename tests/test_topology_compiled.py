"""The compiled topology pass (``T1Pass(compile=True)``) equals the eager one (issue 12)."""

from __future__ import annotations

import pytest
import torch
from test_extrusion import CENTRE, cable_on, triangle_sheet

import torchvertex as tv
from torchvertex import topology as topo

INTEGER_FIELDS = ("origin", "next", "face", "face_start", "loops", "loop_he", "vertex_alive", "edge_alive",
                  "edge_t1_count", "n_t1", "n_t2", "rng_counter", "status", "reason")


class BothPasses:
    """A topology pass that runs the eager and the compiled pass on the same tissue, checks
    that they agree and goes on with the eager result."""

    def __init__(self, **settings: object) -> None:
        self.eager = topo.T1Pass(**settings)
        self.compiled = topo.T1Pass(**settings, compile=True)
        self.calls = 0

    def __call__(self, tissue: tv.Tissue, params: tv.Params) -> tv.Tissue:
        eager, compiled = self.eager(tissue, params), self.compiled(tissue, params)
        for name in INTEGER_FIELDS:
            assert torch.equal(getattr(eager, name), getattr(compiled, name)), (name, self.calls)
        for name in ("x", "edge_noise", "edge_t1_time", "t", "dt"):
            torch.testing.assert_close(getattr(compiled, name), getattr(eager, name), rtol=0, atol=1e-12)
        self.calls += 1
        return eager


def test_compiled_pass_equals_the_eager_pass_at_every_step_with_t1s_and_t2s():
    t = triangle_sheet(batch=3)
    noise = torch.rand(t.x.shape, generator=torch.Generator().manual_seed(1), dtype=t.dtype)
    t = t.replace(x=t.x + 0.02 * noise * t.free)
    # cables around the triangle (extruded) and around a hexagon (a storm of T1s and kept ones)
    sig = torch.cat([cable_on(t.select([b]), CENTRE, s).sigma * cable_on(t.select([b]), 10, s).sigma
                     for b, s in enumerate([2.0, 4.0, 8.0])])
    both = BothPasses(policy="stochastic", min_threshold=0.05, t2_area=0.05)
    res = tv.simulate(t, tv.Params(sigma=sig), tv.DynamicsConfig(t_max=0.4, force_tol=1e-6), topology=both)
    events = both.eager.events()
    assert events.equals(both.compiled.events()) and both.calls == res.steps
    kinds = events["kind"].value_counts()
    assert kinds["t1"] >= 10 and kinds["kept"] >= 10 and kinds["t2"] >= 3, kinds
    assert both.eager.refusals == both.compiled.refusals
    # a compacted batch reuses the compiled code (the sheet shrunk: every edge is short)
    pair = res.tissue.select([1, 2])
    pair = pair.replace(x=0.05 * pair.x, status=torch.zeros(2, dtype=torch.int64))
    again = BothPasses(policy="stochastic", min_threshold=0.05, t2_area=0.05)
    with torch._dynamo.config.patch(error_on_recompile=True):
        for _ in range(3):
            pair = again(pair, tv.Params(sigma=sig[[1, 2]]))
    assert len(again.compiled.events()) > 0


@pytest.mark.slow  # inductor compiles of their own: 80-210 s on a cold cache (CI)
def test_compiled_pinch_detection_gives_the_eager_statuses():
    """``T1Pass(compile=True)`` runs the pinch criterion's measures compiled: each rule
    (pinched, closed flat, collapsed, none) gives the statuses of the eager criterion."""
    from torchvertex.outcomes import PinchCriterion
    from torchvertex.tissue import CLOSED_FLAT, COLLAPSED, PINCHED, RUNNING
    from torchvertex.topology.compiled import pinch_compiled

    t = tv.hex_sheet(11, 11, patch_radius=2.1, batch_size=3, seed=[0, 1, 2], z_noise=0.3)
    lift = torch.tensor([0.0, 0.5, 3.0], dtype=t.dtype).view(3, 1)  # no bud, a small and a tall one
    t = t.replace(x=t.x + torch.stack([torch.zeros_like(t.x[..., 0]), torch.zeros_like(t.x[..., 0]),
                                       lift * t.vertices_of(t.cell_type == 1).to(t.dtype)], -1))
    seen = set()
    closed = {"min_ring_edges": 10_000}  # every ring counts as closed
    for crit, A0 in ((PinchCriterion(), 1.0), (PinchCriterion(**closed), 1.0),
                     (PinchCriterion(**closed, bud_aspect=0.05, one_side=1.0), 1.0),
                     (PinchCriterion(collapse_fraction=0.99, flat_height=10.0), 100.0)):
        eager = crit.apply(t, A0).status
        assert torch.equal(pinch_compiled(crit, t, A0).status, eager), crit
        seen |= set(eager.tolist())
    assert seen == {RUNNING, PINCHED, CLOSED_FLAT, COLLAPSED}, seen
