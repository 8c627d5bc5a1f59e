"""Topology changes between accepted steps: T1 transitions, merges, pinch-off (docs/physics.md §3).

One :class:`T1Pass` object is the ``topology`` callable of :func:`torchvertex.simulate`.
After every step it handles all tissues of the batch at once, without a Python loop over
tissues or events and without a host sync (the event log goes to a device buffer that is
flushed every ``flush_every`` calls; on CPU, where it costs nothing, one tensor-to-bool
test skips steps with no short edge, see ``skip_idle``):

1. **Detection.** An edge is *short* when its length is below the threshold: a fixed
   length, or by default ``l_T1 = 2 |σ_ij| η Δt`` with the resolved per-edge tension of
   the step just taken, the mobility ``η`` and each tissue's current step ``Δt``
   (optionally never below ``min_threshold``).
2. **Candidates.** Short edges that can take part at all (:func:`eligible_edges`: both
   cells ≥ 4 sides, both vertices free and interior) compete; the first ``max_events`` of
   them (by edge id) in each tissue are compacted into ``[B, M]`` slots and checked: for
   a T1 both vertices are free (not fully fixed), interior and 3-fold, the two cells A, B
   that share the edge have ≥ 4 sides and the two cells C, D at its ends have fewer than
   ``max_sides``; for a merge both vertices are free and interior (any valence up to
   ``max_valence``) and A, B have ≥ 4 sides.
3. **Non-conflicting set.** Every candidate claims the cells around its two vertices;
   shortest first, a candidate wins when it holds the claim of all its cells; winners block
   their cells and ``rounds`` such rounds run. No two events of a step share a cell, so the
   rewirings are independent and are all written by a handful of batched scatters.
4. **Rewiring** of edge ``h`` (``i → j``, cell A on its left), twin ``t = h ^ 1``
   (``j → i``, cell B), ``hn = next[h]``, ``hp = prev[h]``, ``tn = next[t]``,
   ``tp = prev[t]``; C is the third cell at ``i`` (left of ``twin(tn)``), D the third cell
   at ``j`` (left of ``twin(hn)``).

   * T1: ``origin[hn] = i``, ``origin[tn] = j``, ``face[h] = D``, ``face[t] = C``,
     ``next[hp] = hn``, ``next[tp] = tn``, ``next[twin(hn)] = h``, ``next[h] = twin(tp)``,
     ``next[twin(tn)] = t``, ``next[t] = twin(hp)``. A and B lose a side and their
     contact, C and D gain a side and a shared edge. The new edge keeps the old midpoint,
     points along ``centroid(A) − centroid(B)`` (``i`` on A's side) and is
     ``new_length_factor`` (2.2) times the old length.
   * Merge: ``next[hp] = hn``, ``next[tp] = tn``, every half-edge leaving ``j`` now leaves
     ``i``, ``i`` moves to the midpoint, ``j`` and the edge are marked dead
     (``vertex_alive``, ``edge_alive``; their slots are kept, nothing is renumbered: the
     dead half-edges start at ``i``, are their own ``next`` and keep their stale faces). The
     four (or more, a rosette) cells meet at one vertex; since the edge is shorter than the
     threshold, the energy changes by ``O(σ l_T1)`` only.
5. **Bookkeeping.** ``edge_t1_count`` counts attempts per junction (edge id, which is
   permanent), ``edge_t1_time`` holds the time of the last one, ``n_t1`` counts T1s
   (neighbour exchanges; merges and rejected attempts are not T1s). The per-edge tension
   noise of an edge that changed its pair of cells is redrawn from the tissue's own stream;
   the tension itself follows from the :class:`~torchvertex.Pattern` at the next resolve,
   since it depends on the pair of cell types of the edge.

Policies (per run, or one per tissue) are ``"intercalate"``, ``"merge"``, ``"stochastic"``
(see :class:`StochasticResolution` for what the noise does) and ``"resolve"``: every short
edge merges, and after the kernel every many-fold vertex of those tissues is tested and
split along the split that separates fastest, if any does (:mod:`.junctions`). Under
``"stochastic"``, ``"merge"`` and ``"resolve"`` a short edge at a many-fold vertex merges
into it (a T1 needs two 3-fold ends); ``"intercalate"`` makes T1s only.

The package is split by concern: :mod:`.kernel` (eligibility and the batched resolution),
:mod:`.t1pass` (the pass, its event log and :func:`transition`), :mod:`.compiled` (the
detection and the kernel ``torch.compile``-d, ``T1Pass(compile=True)``), :mod:`.invariants`
(mesh checks), :mod:`.junctions` (many-fold vertices split by force); pinch-off and collapse
detection live in :mod:`torchvertex.outcomes`.
"""

from ..outcomes import NoPatchError, PinchCriterion
from .division import divide as divide  # the cell division operation (.division)
from .invariants import TopologyError, check_topology, euler_characteristic, topology_problems
from .kernel import (
    INTERCALATE,
    KIND_KEPT,
    KIND_MERGE,
    KIND_SPLIT,
    KIND_T1,
    KIND_T2,
    KINDS,
    LOG_COLUMNS,
    MERGE,
    POLICIES,
    RESOLVE,
    STOCHASTIC,
    StochasticResolution,
    eligible_edges,
)
from .t1pass import T1Pass, ThresholdError, UnknownPolicyError, transition

__all__ = [
    "INTERCALATE", "KIND_KEPT", "KIND_MERGE", "KIND_SPLIT", "KIND_T1", "KIND_T2", "LOG_COLUMNS", "MERGE", "RESOLVE",
    "STOCHASTIC", "eligible_edges",
    "KINDS", "POLICIES", "NoPatchError", "PinchCriterion", "StochasticResolution", "T1Pass", "ThresholdError",
    "TopologyError", "UnknownPolicyError", "check_topology", "euler_characteristic", "topology_problems",
    "transition",
]
