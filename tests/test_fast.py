"""The fast evaluation path (issue 12): primitives, fitted loops, chunks, compile."""

import importlib
import math

import pytest
import torch

import torchvertex as tv
from torchvertex.geometry import tissue_geometry
from torchvertex.kernels import any_true, cross, gather_rows, incidence, live_width, loop_slots_active, norm
from torchvertex.tissue import build_loops

energy_module = importlib.import_module("torchvertex.energy")
engine_module = importlib.import_module("torchvertex.engine")


def _sheet(batch=2, seed=0):
    t = tv.hex_sheet(4, 5, batch_size=batch)
    g = torch.Generator().manual_seed(seed)
    return t.replace(x=t.x + 0.1 * torch.randn(t.x.shape, generator=g, dtype=t.dtype))


def _widened(t, row):
    """``t`` after four T1s in tissue ``row`` (the same edge ranks every time): that tissue
    gets cells of 7 and more sides, the others stay hexagonal."""
    from torchvertex import topology as topo

    for k in (40, 10, 10, 10):
        edges = torch.full((t.batch_size, 1), -1)
        edges[row] = int(torch.nonzero(topo.eligible_edges(t)[row]).flatten()[k])
        t, _ = topo.transition(t, edges)
    return t


def test_cross_and_norm_match_torch():
    g = torch.Generator().manual_seed(0)
    u = torch.randn(5, 7, 3, generator=g, dtype=torch.float64)
    v = torch.randn(5, 7, 3, generator=g, dtype=torch.float64)
    assert torch.allclose(cross(u, v), torch.linalg.cross(u, v), atol=1e-15)
    assert torch.allclose(norm(u), torch.linalg.vector_norm(u, dim=-1), atol=1e-15)
    z = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    norm(z).sum().backward()
    assert torch.equal(z.grad, torch.zeros_like(z))


def test_incidence_gather_gradcheck_and_gradgradcheck():
    g = torch.Generator().manual_seed(1)
    B, R, N = 2, 5, 9
    index = torch.randint(0, R, (B, N), generator=g)
    inc = incidence(index, torch.ones(B, N, dtype=torch.bool), R)
    src = torch.randn(B, R, 3, generator=g, dtype=torch.float64, requires_grad=True)
    assert torch.equal(gather_rows(src, index, inc), gather_rows(src, index))

    def fn(s):
        return gather_rows(s, index, inc) ** 2

    assert torch.autograd.gradcheck(fn, (src,))
    assert torch.autograd.gradgradcheck(fn, (src,))

    # the column form (coordinates first, the incidence slot-major) of the same gather
    cols, inc_t = src.detach().transpose(1, 2).contiguous().requires_grad_(True), inc.transpose(1, 2).contiguous()
    assert torch.equal(gather_rows(cols, index, inc_t, columns=True), gather_rows(src, index).transpose(1, 2))

    def fn_columns(s):
        return gather_rows(s, index, inc_t, columns=True) ** 2

    assert torch.autograd.gradcheck(fn_columns, (cols,))
    assert torch.autograd.gradgradcheck(fn_columns, (cols,))


def test_incidence_lists_every_active_slot_once():
    index = torch.tensor([[0, 2, 2, 1, 2, 0]])
    active = torch.tensor([[True, True, False, True, True, True]])
    inc = incidence(index, active, 3)
    rows = [sorted(int(n) for n in inc[0, r] if n < 6) for r in range(3)]
    assert rows == [[0, 5], [3], [1, 4]]


def test_fitted_loops_equal_full_width_energy_and_forces():
    t = _sheet()
    p = tv.Params(c=0.05)
    closed, mask, vinc, *_ = energy_module._fitted_topology(t, with_incidence=True)
    assert closed.shape[1] == 7 and mask.shape[1] == 6 == live_width(t.loop_mask)
    assert vinc.shape[1] >= 3 and vinc.shape[2] == t.n_vertices
    e, f = tv.energy_and_forces(t, p)
    terms = tv.energy_terms(t, p)
    assert torch.allclose(e, sum(terms.values()), rtol=1e-12)
    x = t.x.detach().requires_grad_(True)
    (g,) = torch.autograd.grad(sum(tv.energy_terms(t, p, x).values()).sum(), x)
    assert torch.allclose(f, -g, atol=1e-12)


def test_loop_slots_active_includes_the_closing_slot():
    mask = torch.tensor([[[True, True, True, False, False]]])
    assert loop_slots_active(mask).tolist() == [[[True, True, True, True, False]]]


def test_chunks_equal_one_batch():
    t = _sheet(batch=5, seed=3)
    p = tv.Params(c=0.05)
    e0, f0 = tv.energy_and_forces(t, p, chunk_size=5)
    for chunk in (1, 2, None):
        e1, f1 = tv.energy_and_forces(t, p, chunk_size=chunk)
        assert torch.allclose(e0, e1, rtol=1e-13) and torch.allclose(f0, f1, atol=1e-13)


def test_dead_cell_has_no_energy_and_no_smallest_area():
    t = _sheet(batch=2)
    p = tv.Params(c=0.05)
    c = 7
    fs = t.face_start.clone()
    edges = (t.loop_he[0, c][t.loop_mask[0, c]] >> 1).long()
    fs[0, c] = -1
    loops, loop_he, _ = build_loops(t.origin, t.next, fs, t.max_sides)
    alive_e = t.edge_alive.clone()
    alive_e[0, edges] = False  # a T2 kills the extruded cell's edges
    dead = t.replace(face_start=fs, loops=loops, loop_he=loop_he, edge_alive=alive_e)
    assert not dead.loop_mask[0, c].any()
    e, f, amin = energy_module.energy_forces_min_area(dead, p)
    terms = tv.energy_terms(dead, p)
    assert torch.allclose(e, sum(terms.values()), rtol=1e-12)
    x = dead.x.detach().requires_grad_(True)
    (g,) = torch.autograd.grad(sum(tv.energy_terms(dead, p, x).values()).sum(), x)
    assert torch.allclose(f, -g, atol=1e-12)
    areas = tissue_geometry(t).area
    alive = torch.ones_like(areas, dtype=torch.bool)
    alive[0, c] = False
    assert torch.allclose(amin, torch.where(alive, areas, torch.inf).amin(1))


def test_float32_agrees_with_float64_on_the_fast_path():
    t = _sheet()
    p = tv.Params(c=0.05)
    e64, f64 = tv.energy_and_forces(t, p)
    for compile in (False, True):
        e32, f32 = tv.energy_and_forces(t.to(dtype=torch.float32), p, compile=compile)
        assert e32.dtype == torch.float32
        assert torch.allclose(e32.double(), e64, rtol=1e-5)
        assert (f32.double() - f64).abs().max() < 1e-4 * max(1.0, float(f64.abs().max()))
    t32 = t.to(dtype=torch.float32)  # the compiled kernel itself (compile=True may pick eager)
    e32, f32, _ = energy_module._compiled_energy_and_forces(t32.x, *energy_module._kernel_args(t32, p, True))
    assert torch.allclose(e32.double(), e64, rtol=1e-5)
    assert (f32.double() - f64).abs().max() < 1e-4 * max(1.0, float(f64.abs().max()))


def test_float32_compiled_forces_leave_the_graph_as_a_view_and_come_back_contiguous():
    """The float32 kernel returns its forces as a ``[B, V, 3]`` view of ``[B, 3, V]`` (the copy
    runs after the graph); the public call gives them contiguous, in one batch and in chunks,
    and they agree with the kernel's."""
    t = _sheet(batch=4, seed=2).to(dtype=torch.float32)
    p = tv.Params(c=0.05)
    _, f_view, _ = energy_module._compiled_energy_and_forces(t.x, *energy_module._kernel_args(t, p, True))
    assert f_view.shape == t.x.shape and not f_view.is_contiguous()
    tol = 1e-5 * float(f_view.abs().max())
    for chunk in (4, 2):
        _, f, _ = energy_module.energy_forces_min_area(t, p, compile=True, chunk_size=chunk)
        assert f.is_contiguous() and (f - f_view).abs().max() <= tol, chunk


def test_compiled_kernel_equals_eager():
    t = _sheet(batch=3, seed=5)
    p = tv.Params(c=0.05)
    args = energy_module._kernel_args(t, p, with_incidence=True)
    e0, f0, a0 = energy_module._kernel_energy_and_forces(t.x, *args)
    e1, f1, a1 = energy_module._compiled_energy_and_forces(t.x, *args)
    assert torch.allclose(e0, e1, rtol=1e-12) and torch.allclose(f0, f1, atol=1e-12)
    assert torch.allclose(a0, a1, rtol=1e-13)
    e2, f2 = tv.energy_and_forces(t, p, compile=True)
    assert torch.allclose(e0, e2, rtol=1e-12) and torch.allclose(f0, f2, atol=1e-12)


def test_compiled_kernel_runs_no_scatter():
    """The compiled kernel's backward is gathers over the incidence tables: no aten scatter
    fallback runs (traced through ``torch.func.grad``, an ``IncidenceGather`` of the
    function's own input used to be inlined as a plain gather, whose backward was a serial
    ``scatter_reduce_`` with an int64 copy of the index)."""
    from torch.profiler import profile

    t = _sheet(batch=3, seed=5)
    for dynamic in (False, True):
        args = energy_module._kernel_args(t, tv.Params(c=0.05), with_incidence=True, dynamic_widths=dynamic)
        fn = energy_module._compiled_any_width if dynamic else energy_module._compiled_energy_and_forces
        fn(t.x, *args)
        with profile() as prof:
            fn(t.x, *args)
        ops = {e.key for e in prof.key_averages()}
        assert any(k.startswith("## Call CompiledFxGraph") for k in ops), ops
        assert not any("scatter" in k or "index_add" in k for k in ops), ops


def test_forces_do_not_depend_on_the_widest_cell_of_the_batch():
    """The loops are cut to the batch's widest live cell; a tissue's energy and forces must
    be the same bits alone and beside a tissue with a 7-sided cell (wider loops)."""
    t = tv.hex_sheet(8, 8, batch_size=2, seed=[0, 1], z_noise=0.1)
    t = _widened(t, 1)
    assert t.sides[0].max() < t.sides[1].max()
    for c in (0.0, 0.1):
        e_b, f_b = tv.energy_and_forces(t, tv.Params(c=c))
        e_1, f_1 = tv.energy_and_forces(t.select([0]), tv.Params(c=c))
        assert torch.equal(e_b[0], e_1[0]) and torch.equal(f_b[0], f_1[0])



def test_forces_do_not_depend_on_the_batch_width_where_a_cell_fills_its_loop():
    """A cell with as many sides as the loop width has no padded slot: its closing edge must
    still end at a slot of its own (the closed loops), not wrap round to slot 0, or the
    gradient at its first vertex is added in another order when the same tissue sits in a
    wider batch (the batch dependence of long budding runs, found at 5.6e-17). Every
    cell's loop is started two vertices on, so that first vertices are shared with
    lower-numbered cells (on the generated sheet they are not, which hid it)."""
    from torchvertex import topology as topo

    t = tv.hex_sheet(6, 6, batch_size=2, seed=[0, 1], z_noise=0.1)
    nxt, fs = t.next.long(), t.face_start.long()
    for _ in range(2):
        fs = torch.where(fs >= 0, nxt.gather(1, fs.clamp_min(0)), fs)
    loops, loop_he, _ = build_loops(t.origin, t.next, fs.to(t.face_start.dtype), t.max_sides)
    t = t.replace(face_start=fs.to(t.face_start.dtype), loops=loops, loop_he=loop_he)
    edge = int(torch.nonzero(topo.eligible_edges(t)[1]).flatten()[10])
    t, _ = topo.transition(t, torch.tensor([[-1], [edge]]))
    assert int(t.sides[0].max()) == 6 and int(t.sides[1].max()) == 7  # widths 6 alone, 8 together
    e_b, f_b = tv.energy_and_forces(t, tv.Params(c=0.1))
    e_1, f_1 = tv.energy_and_forces(t.select([0]), tv.Params(c=0.1))
    assert torch.equal(e_b[0], e_1[0]) and torch.equal(f_b[0], f_1[0])

def test_slot_sum_is_the_slot_order_sum_with_a_broadcast_gradient():
    """The value is ((v0 + v1) + v2) + ... bit for bit (trailing zero slots change nothing)
    and the gradient is one per slot; second derivatives pass through."""
    from torchvertex.kernels import slot_sum

    g = torch.Generator().manual_seed(4)
    v = torch.randn(3, 7, 11, generator=g, dtype=torch.float64, requires_grad=True)
    seq = v[:, 0]
    for k in range(1, 7):
        seq = seq + v[:, k]
    out = slot_sum(v)
    assert torch.equal(out, seq)
    padded = torch.cat([v, torch.zeros(3, 5, 11, dtype=v.dtype)], 1)
    assert torch.equal(slot_sum(padded), out)
    (grad,) = torch.autograd.grad((out * out).sum(), v, create_graph=True)
    assert torch.allclose(grad, 2 * out.detach().unsqueeze(1).expand_as(v), atol=1e-14)
    (hess,) = torch.autograd.grad(grad.sum(), v)
    assert torch.allclose(hess, torch.full_like(v, 14.0), atol=1e-12)
    assert torch.autograd.gradcheck(lambda w: slot_sum(w) ** 2, (v.detach()[:1, :3, :4].clone().requires_grad_(),))


def test_resolved_pattern_is_reused_only_while_the_tissue_is_unchanged():
    from torchvertex import topology as topo

    t = tv.hex_sheet(6, 6, batch_size=2, seed=[0, 1], z_noise=0.1)
    pat = tv.uniform_pattern(t.type_names, sigma=1.0, noise={("outside", "outside"): 0.2})
    t = pat.draw_noise(t)
    p0 = pat.resolve(t)
    assert pat.resolve(t.replace(x=t.x + 0.01)) is p0  # positions do not enter this pattern
    t2 = t.replace(edge_noise=t.edge_noise.clone())
    assert pat.resolve(t2) is p0  # an equal copy (CPU): recognised by value
    t2.edge_noise.mul_(0.5)  # changed in place: the version check sees it
    p2 = pat.resolve(t2)
    assert p2 is not p0 and torch.equal(p2.sigma, pat._fixed(t2)["params"].sigma)
    assert not torch.equal(p2.sigma, p0.sigma)
    t3 = t.replace(edge_noise=t2.edge_noise.clone())
    t2.edge_noise.mul_(2.0)  # the cached table changed in place: an equal copy of its new values is no hit
    p3 = pat.resolve(t3)
    assert p3 is not p2 and torch.equal(p3.sigma, pat._fixed(t3)["params"].sigma)
    edge = int(torch.nonzero(topo.eligible_edges(t)[0]).flatten()[5])
    t1, _ = topo.transition(t, torch.tensor([[edge], [-1]]))
    p1 = pat.resolve(t1)
    assert p1 is not p0 and torch.equal(p1.sigma, pat._fixed(t1)["params"].sigma)


def test_cached_kernel_arguments_follow_parameters_and_live_edges():
    """The kernel arguments are cached per (topology, live edges, parameters): a parameter
    tensor changed in place, another Params and a killed edge each rebuild them."""
    t = _sheet(batch=2, seed=7)
    sigma = torch.full((t.n_edges,), 0.3, dtype=t.dtype)
    p = tv.Params(sigma=sigma, c=0.05)

    def check(tissue, params):
        for compile in (False, True):
            e, f = tv.energy_and_forces(tissue, params, compile=compile)
            assert torch.allclose(e, sum(tv.energy_terms(tissue, params).values()), rtol=1e-12)
            x = tissue.x.detach().requires_grad_(True)
            (g,) = torch.autograd.grad(sum(tv.energy_terms(tissue, params, x).values()).sum(), x)
            assert torch.allclose(f, -g, atol=1e-10)

    check(t, p)
    assert energy_module._kernel_args(t, p) is energy_module._kernel_args(t, p)
    sigma.mul_(2.0)
    check(t, p)
    check(t, tv.Params(sigma=sigma, c=0.2))
    alive = t.edge_alive.clone()
    alive[0, int(torch.nonzero(t.interior_edges[0]).flatten()[3])] = False
    check(t.replace(edge_alive=alive), p)


def test_walked_vertex_incidence_lists_the_same_slots_as_the_sorted_one():
    """The compiled kernel's vertex incidence, built by walking round each vertex, holds for
    every vertex the same closed-loop slots as :func:`incidence` (a sort), after T1s, merges
    and T2s (dead cells, dead edges, four-fold vertices)."""
    from torchvertex import topology as topo
    from torchvertex.extrusion import extrude

    gen = torch.Generator().manual_seed(1)
    t = tv.hex_sheet(6, 6, batch_size=3, seed=[0, 1, 2], z_noise=0.1)
    for r in range(12):
        score = torch.rand(t.edge_alive.shape, generator=gen, dtype=torch.float64)
        score = score.masked_fill(~topo.eligible_edges(t), -1)
        top = score.topk(3, dim=1)
        t, _ = topo.transition(t, torch.where(top.values > 0, top.indices, -1),
                               policy="merge" if r % 4 == 3 else "intercalate")
        t, _, _ = extrude(t, t.sides == 3, max_events=2)
    assert int(t.n_t2.sum()) > 0 and not bool(t.vertex_alive.all())
    v = energy_module._compiled_topology(t)
    eager = energy_module._incidence_tables(*energy_module._cut_loops(t), t.face, t.origin, t.next, t.edge_alive,
                                            t.dtype, t.n_vertices, energy_module._walk_length(t.origin, t.edge_alive,
                                                                                              t.n_vertices))
    assert eager.keys() == v.keys()
    for k in eager:  # the compiled build gives the eager tables
        assert k == "n_vertices" or torch.equal(eager[k], v[k]), k
    B, K1, C = v["closed_t"].shape
    mask = v["mask_t"].transpose(1, 2)
    active = loop_slots_active(torch.cat([mask, torch.zeros_like(mask[..., :1])], -1))
    closed = v["closed_t"].transpose(1, 2).long()
    ref = incidence(closed.reshape(B, C * K1), active.reshape(B, C * K1), t.n_vertices)
    ref = torch.where(ref < C * K1, (ref % K1) * C + ref // K1, K1 * C)
    for b in range(B):
        for i in range(t.n_vertices):
            walked = sorted(int(n) for n in v["vinc"][b, :, i] if n < K1 * C)
            assert walked == sorted(int(n) for n in ref[b, i] if n < K1 * C), (b, i)


@pytest.mark.slow  # inductor compiles of their own: 80-210 s on a cold cache (CI)
def test_compiled_forces_do_not_depend_on_the_widest_cell_of_the_batch():
    """With dynamic widths (the default of runs with a topology pass) the compiled kernel
    too gives a tissue the same bits alone (loop width 6) and beside a tissue with a
    7-sided cell (width 8), from one graph; with a graph per width it does not."""
    t = tv.hex_sheet(8, 8, batch_size=2, seed=[0, 1], z_noise=0.1)
    t = _widened(t, 1)
    p = tv.Params(c=0.1)
    both = energy_module._kernel_args(t, p, with_incidence=True, dynamic_widths=True)
    e_b, f_b, _ = energy_module._compiled_any_width(t.x, *both)
    alone = energy_module._kernel_args(t.select([0]), p, with_incidence=True, dynamic_widths=True)
    assert alone[0].shape[1] < both[0].shape[1]
    e_1, f_1, _ = energy_module._compiled_any_width(t.x[:1], *alone)
    assert torch.equal(e_b[0], e_1[0]) and torch.equal(f_b[0], f_1[0])
    with torch._dynamo.config.patch(error_on_recompile=True):  # one graph for both widths
        energy_module._compiled_any_width(t.x, *both)
    e_s, f_s = tv.energy_and_forces(t, p, compile=True, dynamic_widths=True)
    assert torch.equal(e_s, e_b) or torch.allclose(f_s, f_b, atol=1e-12)  # (compile may pick eager)


def test_chunks_cut_to_their_own_widest_cell_give_the_same_bits():
    """The compiled kernel's arguments of a chunk are cut to the chunk's widest cell
    (``_narrowed``): views of narrower loops and tables (no copies), the vertex incidence
    kept (its entries past the narrower loops read the zero), the same energy and forces bit
    for bit, eager's to rounding; a chunk as wide as its widest cell is left as it is."""
    t = tv.hex_sheet(8, 8, batch_size=3, seed=[0, 1, 2], z_noise=0.1)
    t = _widened(t, 2)  # tissue 2 gets cells of 7 and more sides
    p = tv.Params(c=0.1)
    args = energy_module._kernel_args(t, p, with_incidence=True, dynamic_widths=True)
    assert args[2].shape[1] >= 8
    first = tuple(v[:2] if isinstance(v, torch.Tensor) else v for v in args)
    cut = energy_module._mark_dynamic(energy_module._narrowed(first), True)
    assert cut[2].shape[1] == 6 and cut[0].shape[1] == 7 and cut[1] is first[1]
    assert int(cut[1].max()) > 7 * t.n_cells  # entries past the narrower loops: read as zero
    assert all(c.data_ptr() == f.data_ptr() for c, f in zip(cut, first) if isinstance(c, torch.Tensor))
    e_w, f_w, a_w = energy_module._compiled_any_width(t.x[:2], *first)
    e_n, f_n, a_n = energy_module._compiled_any_width(t.x[:2], *cut)
    assert torch.equal(e_w, e_n) and torch.equal(f_w, f_n) and torch.equal(a_w, a_n)
    e_e, f_e, _ = energy_module._kernel_energy_and_forces(t.x[:2], *cut)  # eager, the incidence backward
    assert torch.allclose(e_e, e_w, rtol=1e-12) and torch.allclose(f_e, f_w, atol=1e-12)
    whole = energy_module._narrowed(args)  # the batch: its widest cell (the tables are even-rounded)
    assert whole[2].shape[1] == live_width(t.loop_mask) and energy_module._narrowed(whole) is whole
    parts = energy_module._chunks(args, 3, 2, widths=True, narrow=True)
    assert [p[0] for p in parts] == [slice(0, 3)]  # no chunk of one tissue


def test_tables_of_a_few_changed_tissues_are_updated_in_place_with_the_same_forces():
    """After a T1 in one tissue of four, the compiled kernel's cached tables are rebuilt for
    that row only (the cached dict kept, in place): they equal a fresh build at the same
    width and walk, and the compiled kernel gives the same bits as from fresh tables. A T1
    that widens the widest cell rebuilds them all."""
    from torchvertex import topology as topo

    def t1(t, row, k=40):
        edges = torch.full((t.batch_size, 1), -1)
        edges[row] = int(torch.nonzero(topo.eligible_edges(t)[row]).flatten()[k])
        return topo.transition(t, edges)[0]

    def tables(t):
        energy_module._kernel_args(t, p, with_incidence=True, dynamic_widths=True)
        return energy_module._TOPOLOGY_CACHE["compiled"][2]

    t = tv.hex_sheet(8, 8, batch_size=4, seed=[0, 1, 2, 3], z_noise=0.1)
    p = tv.Params(c=0.1)
    energy_module._TOPOLOGY_CACHE.clear()
    value = tables(t)
    assert value["mask_t"].shape[1] == 6
    t = t1(t, 1)  # seven-sided cells: wider than the cached tables
    value, old = tables(t), value
    assert value is not old and value["mask_t"].shape[1] == 8
    K, walk = 8, value["vinc"].shape[1] // 2
    t = t1(t, 2)
    args = energy_module._kernel_args(t, p, with_incidence=True, dynamic_widths=True)
    assert tables(t) is value  # updated in place, not rebuilt
    fresh = energy_module._tables_call(energy_module._table_inputs(t), K, walk, t.dtype, t.n_vertices)
    for k in fresh:
        assert k == "n_vertices" or torch.equal(fresh[k], value[k]), k
    e, f, _ = energy_module._compiled_any_width(t.x, *args)
    energy_module._TOPOLOGY_CACHE.clear()
    e0, f0, _ = energy_module._compiled_any_width(t.x, *energy_module._kernel_args(
        t, p, with_incidence=True, dynamic_widths=True))
    assert torch.equal(e, e0) and torch.equal(f, f0)


def test_any_true_equals_torch_any():
    """``kernels.any_true`` (a max over the bytes) gives ``torch.any``'s result and shape, on
    sparse and empty masks, strided views, every dimension and the whole tensor."""
    g = torch.Generator().manual_seed(0)
    for shape, p in (((5, 7, 3), 0.05), ((4, 9), 0.0), ((3, 0, 2), 0.5), ((6, 11), 0.9)):
        m = torch.rand(shape, generator=g) < p
        for v in (m, m.transpose(0, -1), m[..., ::2]):
            assert torch.equal(any_true(v), v.any())
            for d in range(v.dim()):
                assert torch.equal(any_true(v, d), v.any(d)), (shape, d)


def test_rows_put_back_are_the_only_rows_compared_and_give_the_full_comparison():
    """``Tissue.put`` (the T1 pass writing its sub-batch back) remembers the rows it replaced:
    the table comparisons of the caches look at those rows only and find what comparing
    everything finds; a tensor modified since, or another source, falls back to the full
    comparison. A field that comes back with the same bits keeps its tensor."""
    from torchvertex import tissue as tissue_module
    from torchvertex import topology as topo
    from torchvertex.tissue import replaced_rows, same_tables

    t = tv.hex_sheet(8, 8, batch_size=4, seed=[0, 1, 2, 3], z_noise=0.1)
    rows = torch.tensor([1, 2])
    sub = t.select(rows)
    edges = torch.full((2, 1), -1)
    edges[0] = int(torch.nonzero(topo.eligible_edges(sub)[0]).flatten()[40])
    new = t.put(rows, sub, topo.transition(sub, edges)[0])  # a T1 in tissue 1; tissue 2 unchanged
    cached, now = (t.loops, t.loop_he, t.face), (new.loops, new.loop_he, new.face)
    assert all(replaced_rows(b, a) is rows for a, b in zip(cached, now))
    assert replaced_rows(new.loops, t.loop_he) is None and replaced_rows(t.loops, new.loops) is None
    full = energy_module._rows_differ(cached, now)
    assert full.tolist() == [False, True, False, False]
    assert torch.equal(energy_module._changed_rows(cached, now), full)
    versions = tuple(a._version for a in cached)
    assert not same_tables(cached, versions, now)
    kept = t.put(rows, sub, sub.replace(loops=sub.loops.clone(), x=sub.x.clone()))  # new objects, the same bits
    assert kept.loops is t.loops and kept.x is t.x
    assert not tissue_module._same_bits(torch.tensor([0.0]), torch.tensor([-0.0]))  # equal, other bits
    assert tissue_module._same_bits(torch.tensor([math.nan]), torch.tensor([math.nan]))
    copy = tissue_module._rows_put(t.loops, rows, sub.loops.clone())  # a put copy with equal rows
    assert replaced_rows(copy, t.loops) is rows and same_tables(cached, versions, (copy, t.loop_he, t.face))
    assert not same_tables(cached, versions, (copy, new.loop_he, t.face))
    new.loops[3, 0, 0] += 1  # modified after the put: rows outside [1, 2] may differ now
    assert replaced_rows(new.loops, t.loops) is None
    assert energy_module._changed_rows(cached, now).tolist() == [False, True, False, True]


def test_compiled_pattern_tables_equal_the_eager_ones():
    """Under ``dynamics.compile`` a Pattern resolves its topology-dependent part through one
    compiled function (``patterning._fixed_tables``): the same tensors as eager, bit for
    bit, with bending, noise, boundary tensions and two cell types."""
    from torchvertex.config import SheetConfig
    from torchvertex.studies import budding

    cfg = budding.Config(T=(2.0, 4.0), n_seeds=2, c=0.1, tissue=SheetConfig(nx=8, ny=8, patch_radius=2.1))
    tissue, pattern, _ = budding.build(cfg)
    eager, compiled = pattern._fixed(tissue), pattern._fixed(tissue, compile=True)
    assert eager.keys() == compiled.keys()
    for k in eager:
        if k != "params":
            assert torch.equal(eager[k], compiled[k]), k
    for name in ("a", "b", "A0", "sigma", "c"):
        assert torch.equal(getattr(eager["params"], name), getattr(compiled["params"], name)), name
    assert bool(eager["boundary"].any()) and bool((eager["noise"] != 1).any())
    assert bool((eager["params"].c != 0).any())


@pytest.mark.slow  # inductor compiles of their own: 80-210 s on a cold cache (CI)
def test_the_graph_of_every_width_is_chosen_once_per_batch_and_sheet_without_a_timing(monkeypatch):
    """The compiled kernel with dynamic widths (runs with topology changes) is chosen
    without a timing, so the choice, and the bits, cannot depend on the machine's load;
    one decision is recorded per device, dtype, batch and sheet size, and wider loops
    after T1s reuse it."""
    def no_timing(*args, **kw):
        raise AssertionError("the dynamic-width graph must not be timed")

    monkeypatch.setattr(engine_module, "_best_times", no_timing)
    t = tv.hex_sheet(8, 8, batch_size=2, seed=[0, 1], z_noise=0.1)
    energy_module._DECISIONS.clear()
    energy_module.energy_forces_min_area(t, tv.Params(), compile=True, dynamic_widths=True)
    width = int(t.sides.max())
    t = _widened(t, 1)
    assert int(t.sides.max()) > width
    energy_module.energy_forces_min_area(t, tv.Params(), compile=True, dynamic_widths=True)
    decisions = energy_module.compile_decisions()
    keys = [k for k in decisions if k[3] == "_compiled_any_width"]
    assert len(keys) == 1 and keys[0][2] == 2 and keys[0][4] == (t.n_vertices, t.n_cells) and decisions[keys[0]]


@pytest.mark.slow  # inductor compiles of their own: 80-210 s on a cold cache (CI)
def test_compiled_kernel_stores_the_gathered_loop_positions_once(monkeypatch):
    """``kernels.stored`` makes inductor write the gathered loop positions into a buffer
    once, instead of re-gathering them lane by lane from the vertices in every consumer
    (fewer indirect-load blocks in the generated code); the energy and forces are the
    same bits."""
    from torch._inductor.utils import run_and_get_code

    t = _sheet(batch=3, seed=5)
    args = energy_module._kernel_args(t, tv.Params(c=0.05), with_incidence=True)
    out, blocks = {}, {}
    for mode in ("stored", "inlined"):
        if mode == "inlined":
            monkeypatch.setattr(energy_module, "stored", lambda v: v)
        torch._dynamo.reset()
        fn = torch.compile(energy_module._energy_grad, dynamic=False, options=energy_module.COMPILE_OPTIONS)
        out[mode], codes = run_and_get_code(fn, t.x, *args)
        blocks[mode] = sum(code.count("_inner] = in_ptr") for code in codes)
    torch._dynamo.reset()
    assert blocks["stored"] < blocks["inlined"], blocks
    for a, b in zip(out["stored"], out["inlined"]):
        assert torch.equal(a, b)


def test_the_compile_timing_takes_turns_so_a_burst_of_load_does_not_decide_it():
    """A burst of load over the first three calls of the timing: the faster call still
    times faster, since the calls take turns (timed one after the other, the burst would
    have covered all three of the faster call's and picked the slower)."""
    import time

    burst = [3]

    def call(seconds):
        def fn(x):
            time.sleep(seconds + (0.03 if burst[0] > 0 else 0.0))
            burst[0] -= 1
        return fn

    fast, slow = energy_module._best_times([(call(0.002), ()), (call(0.008), ())], torch.zeros(1))
    assert fast < slow < 0.03
