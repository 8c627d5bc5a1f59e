"""Inverse design by gradients of equilibria (torchvertex.sensitivity, docs/gradients.md).

Part ``height``: a batch of 16 target bud heights on the Fig. 2 cable sheet (16 × 19,
14-cell patch, equilibrium size, c = 0.03); each tissue's cable tension T is found by
gradient descent on ``L = (h(T) − h*)²`` with the implicit derivative ``dh/dT`` (forward
mode: the tangent ``dx*/dT``) and a per-tissue Gauss–Newton step ``L' / (2 h'²)``, capped
at 0.5 and at half the distance to the buckling threshold T_c (found first by
:func:`~torchvertex.sensitivity.critical_parameter`; below it there is no bud to design).
After each step the 3D equilibrium is predicted along the same tangent and Newton-refined
to a force of 1e-11.

Part ``pattern``: a per-edge tension pattern. Targets are the shapes (z of every vertex)
made by ring tensions ``T(φ) = 2.6 + 0.8 cos(φ − φ_k)`` (φ the angle of the edge about
the patch centre, φ_k = 0°, 90°, 180°, 270°: tilted buds) on a 10 × 11 sheet (14-cell
patch, c = 0.03); starting from the uniform ring tension 2.6, L-BFGS on
``L = Σ_i (z_i − z_i*)²`` with the adjoint gradient (one solve per evaluation for all
ring edges) finds a tension per ring edge that makes the shape.

    python experiments/inverse_design/run.py [--part height|pattern|both] [--out DIR]

Writes ``height_design.csv``, ``height_convergence.png``, ``height_tension.png``,
``pattern_design.csv``, ``pattern_convergence.png``, ``pattern_shapes.png`` to ``--out``
(default: this folder).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from matplotlib.figure import Figure

from torchvertex import hex_sheet
from torchvertex import sensitivity as sens
from torchvertex.dynamics import FireConfig, relax
from torchvertex.geometry import edge_midpoints
from torchvertex.outcomes import ring_edges
from torchvertex.patterning import Pattern
from torchvertex.render import section_segments
from torchvertex.stability import add_z_noise
from torchvertex.studies.buckling import cable_pattern
from torchvertex.tissue import RUNNING, Tissue

HERE = Path(__file__).resolve().parent
FIRE = FireConfig(force_tol=1e-6, max_steps=30_000, dt_max=0.2)


def buckled_state(tissue: Tissue, source: object) -> Tissue:
    """3D equilibrium from the flat state plus a z seed (FIRE, then Newton)."""
    flat, _ = sens.flat_state(tissue, source, fire=FIRE)
    seeded = add_z_noise(flat.replace(status=torch.full_like(flat.status, RUNNING)), 1e-2)
    state, res = sens.refine_equilibrium(relax(seeded, source, FIRE), source)
    return equilibrate(state, source, res)


def equilibrate(state: Tissue, source: object, res: torch.Tensor | None = None,
                work: sens.Counter | None = None) -> Tissue:
    """Newton to 1e-11 from ``state``; FIRE first for the tissues where Newton alone fails."""
    if res is None:
        state, res = sens.refine_equilibrium(state, source, work=work)
    if not bool((res < 1e-11).all()):
        print(f"  FIRE for {int((res >= 1e-11).sum())} tissue(s) where Newton did not converge", flush=True)
        retry = state.replace(status=torch.where(res < 1e-11, state.status, RUNNING))
        state, res = sens.refine_equilibrium(relax(retry, source, FIRE), source, work=work)
    if not bool((res < 1e-11).all()):
        raise RuntimeError(f"equilibrium not reached: largest force {float(res.max()):.2e}")
    return state


# ------------------------------------------------------------------ part 1
def design_heights(out: Path, n_targets: int = 16, max_iter: int = 12) -> pd.DataFrame:
    targets = torch.linspace(0.4, 1.5, n_targets, dtype=torch.float64)
    base = Pattern.stack([cable_pattern(1.0, 0.03)] * n_targets)

    def source(T: torch.Tensor) -> Pattern:
        return sens.with_pair_value(base, "sigma", ("outside", "patch"), T)

    T = torch.full((n_targets,), 3.0, dtype=torch.float64)
    t0 = time.perf_counter()
    # the buckling threshold bounds the search: below T_c the bud is gone (h = 0, h' = 0)
    crit = sens.critical_parameter(hex_sheet(16, 19, patch_radius=2.1), lambda th: source(th.expand(n_targets))
                                   .select([0]), torch.tensor([2.5], dtype=torch.float64), fire=FIRE)
    T_c = float(crit.theta[0])
    print(f"[{time.perf_counter() - t0:6.1f}s] T_c = {T_c:.6f} by Newton ({crit.iterations} iterations)", flush=True)
    state = buckled_state(hex_sheet(16, 19, patch_radius=2.1, batch_size=n_targets,
                                    seed=list(range(n_targets))), source(T))
    height = sens.vertex_height(state.vertices_of(state.cell_type == 1))
    history, work = [], sens.Counter()
    for it in range(max_iter + 1):  # design iterations (each batched over the 16 tissues)
        # forward mode: the tangent dx*/dT gives dh/dT and predicts the next equilibrium
        dx_dT = sens.equilibrium_tangent(state, source, T, torch.ones_like(T), work=work)
        x = state.x.detach().requires_grad_(True)
        with torch.enable_grad():
            h = height(state.replace(x=x), None)
            (dh_dx,) = torch.autograd.grad(h.sum(), x)
        h, dh = h.detach(), (dh_dx * dx_dT).flatten(1).sum(1)
        history.append(dict(iteration=it, T=T.clone(), h=h.clone()))
        print(f"[{time.perf_counter() - t0:6.1f}s] iteration {it}: max |h − h*| / h* = "
              f"{float(((h - targets).abs() / targets).max()):.2e}", flush=True)
        if bool(((h - targets).abs() <= 1e-6 * targets).all()) or it == max_iter:
            break
        grad_loss = 2 * (h - targets) * dh  # dL/dT
        step = -(grad_loss / (2 * dh**2)).clamp(-0.5, 0.5)
        step = torch.maximum(step, -0.5 * (T - T_c))  # at most half-way to the threshold
        T = T + step
        state = equilibrate(state.replace(x=state.x + dx_dT * step.view(-1, 1, 1)), source(T), work=work)
    t_design = time.perf_counter() - t0
    # independent check: the designed T relaxed afresh (flat sheet, z seed, FIRE, Newton)
    fresh = buckled_state(hex_sheet(16, 19, patch_radius=2.1, batch_size=n_targets,
                                    seed=[100 + i for i in range(n_targets)]), source(T))
    h_fresh = height(fresh, None)
    rows = [dict(target=float(targets[i]), T=float(T[i]), h=float(h[i]),
                 rel_error=float((h[i] - targets[i]).abs() / targets[i]), h_fresh=float(h_fresh[i]),
                 rel_error_fresh=float((h_fresh[i] - targets[i]).abs() / targets[i]), iterations=len(history) - 1)
            for i in range(n_targets)]
    table = pd.DataFrame(rows)
    table.to_csv(out / "height_design.csv", index=False)
    print(table.to_string(index=False))
    print(f"height design: {len(history) - 1} iterations, {t_design:.1f} s (with T_c and the first 3D "
          f"relaxation), {work.hessians} Hessian assemblies after the first state (tangents and Newton "
          f"refinements); largest error of a fresh relaxation at the designed T: "
          f"{table.rel_error_fresh.max():.2e}")
    _plot_height(out, targets, history, state)
    return table


def _plot_height(out: Path, targets: torch.Tensor, history: list[dict], state: Tissue) -> None:
    fig = Figure(figsize=(11, 4), dpi=110)
    ax1, ax2 = fig.subplots(1, 2)
    err = np.array([((r["h"] - targets).abs() / targets).numpy() for r in history])
    for i in range(err.shape[1]):
        ax1.semilogy(np.arange(len(history)), np.maximum(err[:, i], 1e-16), color="tab:blue", alpha=0.5)
    ax1.axhline(0.01, color="k", ls="--", lw=0.8, label="1 %")
    ax1.set_xlabel("design iteration")
    ax1.set_ylabel("|h − h*| / h*")
    ax1.set_title(f"{len(targets)} targets, one batch")
    ax1.legend()
    cmap = __import__("matplotlib").colormaps["viridis"]
    for i in range(0, len(targets), 3):
        segs, _ = section_segments(state, i, "x")
        colour = cmap(i / max(1, len(targets) - 1))
        for s in segs:
            ax2.plot(s[:, 0], np.abs(s[:, 1]), color=colour, lw=1.2)
        ax2.axhline(float(targets[i]), color=colour, ls=":", lw=0.8)
    ax2.set_xlim(-5, 5)
    ax2.set_xlabel("x (section through the sheet centre)")
    ax2.set_ylabel("|z|")
    ax2.set_title("final shapes, every third target (dotted: h*, the highest patch vertex)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "height_convergence.png")
    fig2 = Figure(figsize=(6, 4), dpi=110)
    ax = fig2.subplots()
    T_final = history[-1]["T"].numpy()
    ax.plot(T_final, history[-1]["h"].numpy(), "o", label="designed (T, h)")
    ax.plot(T_final, targets.numpy(), "x", color="k", label="targets h*")
    ax.set_xlabel("cable tension T")
    ax.set_ylabel("patch height h")
    ax.legend()
    fig2.tight_layout()
    fig2.savefig(out / "height_tension.png")


# ------------------------------------------------------------------ part 2
def design_pattern(out: Path, max_eval: int = 80) -> pd.DataFrame:
    phases = (0.0, 90.0, 180.0, 270.0)
    B = len(phases)
    sheet = hex_sheet(10, 11, patch_radius=2.1, batch_size=B, seed=list(range(B)))
    base = Pattern.stack([cable_pattern(2.6, 0.03)] * B)
    ring, _ = ring_edges(sheet, 1)
    ids = torch.nonzero(ring[0]).flatten()
    mid = edge_midpoints(sheet)[0, ids]
    centre = sheet.x[0][sheet.vertices_of(sheet.cell_type == 1)[0]].mean(0)
    phi = torch.atan2(mid[:, 1] - centre[1], mid[:, 0] - centre[0])
    phase = torch.deg2rad(torch.tensor(phases, dtype=torch.float64)).view(-1, 1)
    true = 2.6 + 0.8 * torch.cos(phi.unsqueeze(0) - phase)

    def source(s: torch.Tensor) -> object:
        return sens.with_edge_values(base, ids, s)

    t0 = time.perf_counter()
    target = buckled_state(sheet, source(true))
    z_star = target.x[..., 2]
    sigma = torch.full_like(true, 2.6)
    state = equilibrate(target, source(sigma))
    start = state

    def loss(tissue: Tissue, params: object) -> torch.Tensor:
        return ((tissue.x[..., 2] - z_star) ** 2).sum(1)

    history, work = [], sens.Counter()
    s_param = sigma.clone().requires_grad_(True)
    opt = torch.optim.LBFGS([s_param], lr=1.0, max_iter=max_eval, history_size=20, tolerance_grad=1e-14,
                            tolerance_change=1e-16, line_search_fn="strong_wolfe")
    holder = {"state": state}

    def closure() -> torch.Tensor:
        s = s_param.detach()
        holder["state"] = equilibrate(holder["state"], source(s))
        g = sens.equilibrium_gradient(holder["state"], source, s, loss)
        work.add(g.work)
        history.append(dict(loss=g.value.clone(), sigma=s.clone()))
        s_param.grad = g.grad.clone()
        return g.value.sum()

    opt.step(closure)
    final = holder["state"]
    z_scale = z_star.abs().amax(1)
    rms = ((final.x[..., 2] - z_star) ** 2).mean(1).sqrt()
    rows = [dict(phase_deg=phases[b], n_edges=int(ids.numel()), evaluations=len(history),
                 initial_rms_over_height=float(history[0]["loss"][b].div(sheet.n_vertices).sqrt() / z_scale[b]),
                 final_rms_over_height=float(rms[b] / z_scale[b]), bud_height=float(z_scale[b]),
                 sigma_rms_error=float(((s_param.detach()[b] - true[b]) ** 2).mean().sqrt()))
            for b in range(B)]
    table = pd.DataFrame(rows)
    table.to_csv(out / "pattern_design.csv", index=False)
    print(table.to_string(index=False))
    print(f"pattern design: {len(history)} evaluations, {time.perf_counter() - t0:.1f} s, "
          f"{work.hessians} Hessians in the gradients")
    _plot_pattern(out, history, phi, true, s_param.detach(), (target, start, final), phases)
    return table


def _plot_pattern(out: Path, history: list[dict], phi: torch.Tensor, true: torch.Tensor, found: torch.Tensor,
                  shapes: tuple[Tissue, Tissue, Tissue], phases: tuple[float, ...]) -> None:
    fig = Figure(figsize=(11, 4), dpi=110)
    ax1, ax2 = fig.subplots(1, 2)
    losses = np.array([r["loss"].numpy() for r in history])
    for b, ph in enumerate(phases):
        ax1.semilogy(np.maximum(losses[:, b], 1e-30), label=f"φ_k = {ph:g}°")
    ax1.set_xlabel("L-BFGS evaluation")
    ax1.set_ylabel("Σ (z − z*)²")
    ax1.legend()
    order = torch.argsort(phi)
    deg = torch.rad2deg(phi[order]).numpy()
    for b in range(len(phases)):
        line, = ax2.plot(deg, true[b, order].numpy(), "-", lw=1)
        ax2.plot(deg, found[b, order].numpy(), "o", ms=3, color=line.get_color())
    ax2.set_xlabel("angle of the ring edge (°)")
    ax2.set_ylabel("ring tension σ")
    ax2.set_title("lines: pattern that made the target; dots: found")
    fig.tight_layout()
    fig.savefig(out / "pattern_convergence.png")
    fig2 = Figure(figsize=(12, 3.4), dpi=110)
    axes = fig2.subplots(1, len(phases))
    styles = (("k-", "target"), ("b:", "uniform σ (start)"), ("r--", "found"))
    for b, ax in enumerate(axes):
        axis = "x" if phases[b] % 180 == 0 else "y"  # the section along the tilt
        for tissue, (style, label) in zip(shapes, styles):
            for k, s in enumerate(section_segments(tissue, b, axis)[0]):
                ax.plot(s[:, 0], s[:, 1], style, lw=1.2, label=label if k == 0 else None)
        ax.set_xlim(-4, 4)
        ax.set_xlabel(f"{axis} (section through the centre)")
        ax.set_title(f"φ_k = {phases[b]:g}°", fontsize=9)
    axes[0].set_ylabel("z")
    axes[0].legend(fontsize=7)
    fig2.tight_layout()
    fig2.savefig(out / "pattern_shapes.png")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("height", "pattern", "both"), default="both")
    parser.add_argument("--out", default=str(HERE))
    args = parser.parse_args()
    torch.set_num_threads(1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.part in ("height", "both"):
        design_heights(out)
    if args.part in ("pattern", "both"):
        design_pattern(out)
    print("done")


if __name__ == "__main__":
    main()
