"""Check: the measured relative differences between the sensitivities and central finite
differences of re-relaxed states, for the cases `tests/test_sensitivity.py` asserts (≤ 1e-5).

Uses the test module's sheets and parametrisations (8 × 9 sheet, 10-cell patch) and prints
one line per derivative.

    python benchmarks/check_gradients_fd.py
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import test_sensitivity as ts  # noqa: E402

from torchvertex import sensitivity as sens  # noqa: E402
from torchvertex.outcomes import ring_edges  # noqa: E402
from torchvertex.patterning import Pattern  # noqa: E402
from torchvertex.studies.buckling import cable_pattern  # noqa: E402


def report(name: str, grad: torch.Tensor, fd: torch.Tensor) -> None:
    print(f"{name:44s} grad {[round(v, 8) for v in grad.tolist()]}  rel. diff {ts.rel_err(grad, fd):.1e}")


def main() -> None:
    torch.set_num_threads(1)
    T = torch.tensor([2.8, 3.2], dtype=torch.float64)
    source = ts.cable_source(0.03, 2)
    state = ts.buckled(source, T)
    height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
    for label, obs in (("height", height), ("energy", ts.energy_observable)):
        g = sens.equilibrium_gradient(state, source, T, obs)
        report(f"d{label}/dT", g.grad, ts.fd_observable(state, source, T, obs, torch.ones_like(T)))
    for label, src, theta in (("dh/dc", ts.bending_source(3.0, 2), torch.tensor([0.02, 0.05], dtype=torch.float64)),
                              ("dh/df", ts.stiffness_source(0.0, 2), torch.tensor([0.15, 0.25], dtype=torch.float64))):
        st = ts.buckled(src, theta)
        h = sens.vertex_height(st.vertices_of(st.cell_type == 1))
        report(label, sens.equilibrium_gradient(st, src, theta, h).grad,
               ts.fd_observable(st, src, theta, h, torch.ones_like(theta)))
    base = Pattern.stack([cable_pattern(1.0, 0.03)] * 2)
    ids = torch.nonzero(ring_edges(state, 1)[0][0]).flatten()
    sigma0 = torch.zeros(2, ids.numel(), dtype=torch.float64) + T.view(-1, 1)
    edge_src = lambda s: sens.with_edge_values(base, ids, s)  # noqa: E731
    top = int((state.x[0, :, 2].abs() * state.vertices_of(state.cell_type == 1)[0]).argmax())
    one = torch.zeros_like(sigma0)
    one[:, 3] = 1.0
    h1 = sens.vertex_height([top])
    g = sens.equilibrium_gradient(state, edge_src, sigma0, h1)
    fd = ts.fd_observable(state, edge_src, sigma0, h1, one)
    report("d(one vertex's height)/dσ of one ring edge", g.grad[:, 3], fd)
    t, src = ts.flat_cases()
    T2 = torch.tensor([2.2, 3.0], dtype=torch.float64)
    flat, _ = sens.flat_state(t, src(T2), fire=ts.FIRE)
    res = sens.eigenvalue_gradient(flat, src, T2)
    fd = (ts.lam_of(flat, src, T2 + ts.H_FD) - ts.lam_of(flat, src, T2 - ts.H_FD)) / (2 * ts.H_FD)
    report("dλ_m/dT (flat state)", res.grad, fd)


if __name__ == "__main__":
    main()
