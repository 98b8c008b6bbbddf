"""Figures of a run: the common ones here, system-specific ones from SYSTEM_FIGURES.

A system figure module has ``figures(ctx, results) -> dict[str, matplotlib.figure.Figure]``.
Figures are drawn with the non-interactive Agg backend; the runner logs and saves them.
"""

from __future__ import annotations

import importlib
import math

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from ..context import MethodResult, RunContext  # noqa: E402

SYSTEM_FIGURES: dict[str, str] = {
    "pendulum": "torchgc.experiment.figures.pendulum",
    "point_mass": "torchgc.experiment.figures.point_mass",
    "planar_arm": "torchgc.experiment.figures.planar_arm",
    "cartpole": "torchgc.experiment.figures.cartpole",
}


def fit_diagnostics(ctx: RunContext) -> Figure:
    """Per-step fit diagnostics against t: residual, weight norm and the scheme's own (the largest target
    Hessian eigenvalue and the clamped share, the step number and sub-steps)."""
    diag = ctx.solution.diagnostics
    t = torch.arange(diag["residual"].shape[0]) * ctx.problem.dt
    panels = [
        ("residual", "relative fit residual", True),
        ("weight_norm", "weight norm", True),
        ("max_hessian_eigenvalue", "largest target Hessian eigenvalue (before clamp)", False),
        ("clamped_fraction", "share of points clamped", False),
        ("cfl", "step number (solver.cfl: CFL or stiffness number)", False),
        ("substeps", "sub-steps", False),
    ]
    panels = [p for p in panels if p[0] in diag]
    rows = math.ceil(len(panels) / 2)
    fig, axes = plt.subplots(rows, 2, figsize=(9, 3 * rows), sharex=True, squeeze=False)
    for ax, (key, title, log) in zip(axes.flat, panels):
        ax.plot(t, diag[key])
        ax.set_title(title, fontsize=9)
        if log:
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(f"{ctx.cfg.solver.method}: backward-pass diagnostics ({ctx.cfg.name})")
    fig.tight_layout()
    return fig


def hessian_clamp_map(ctx: RunContext) -> Figure:
    """For 2-D states: what the Hessian clamp removed at each collocation point over the pass (Solution.
    clamp_removed), over the state reward at t = 0: where the stabiliser, not the problem, shaped the fit."""
    X = ctx.solution.collocation_points.cpu()
    removed = ctx.solution.clamp_removed.cpu()
    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    lo, hi = X.amin(0), X.amax(0)
    g1, g2 = torch.meshgrid(torch.linspace(lo[0], hi[0], 81), torch.linspace(lo[1], hi[1], 81), indexing="ij")
    pts = torch.stack([g1.flatten(), g2.flatten()], -1).to(ctx.starts)
    with torch.no_grad():
        g = ctx.problem.state_reward(torch.zeros_like(pts[:, 0]), pts).reshape(81, 81).cpu()
    if g.max() > g.min():
        cs = ax.contourf(g1, g2, g, levels=30, cmap="Greys_r")
        fig.colorbar(cs, ax=ax, label="state reward g(0, x)", location="bottom", fraction=0.05, pad=0.12)
    acted = removed > 0
    ax.scatter(*X[~acted].T, s=12, facecolors="none", edgecolors="tab:blue", lw=0.6, label="never clamped")
    if acted.any():
        sc = ax.scatter(*X[acted].T, c=removed[acted], s=28, cmap="autumn_r", norm=LogNorm(), edgecolors="k", lw=0.3)
        fig.colorbar(sc, ax=ax, label="eigenvalue mass removed, summed over steps")
        top = int(removed.argmax())
        title = f"Hessian clamp: most removed at {tuple(round(v, 3) for v in X[top].tolist())} ({removed[top]:.3g})"
    else:
        title = "Hessian clamp: never active"
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    return fig


def state_trajectories(ctx: RunContext, results: dict[str, MethodResult]) -> Figure:
    """For 2-D states: each method's trajectories from every start, with the t = 0 value-gradient field."""
    methods = [(n, r) for n, r in results.items() if r.evaluation is not None]
    fig, axes = plt.subplots(1, len(methods), figsize=(5 * len(methods), 4.6), squeeze=False)
    c = ctx.cfg.solver.centres
    gx, gy = torch.meshgrid(
        torch.linspace(c.low[0], c.high[0], 21), torch.linspace(c.low[1], c.high[1], 21), indexing="ij"
    )
    pts = torch.stack([gx.flatten(), gy.flatten()], -1).to(ctx.starts)
    p = None
    if ctx.solution is not None:  # None: the backward pass diverged, and there is no field to draw
        with torch.no_grad():
            p = ctx.solution.policy.value_gradient(torch.zeros_like(pts[:, 0]), pts).cpu()
    for ax, (name, res) in zip(axes[0], methods):
        if p is not None:
            ax.quiver(gx, gy, p[:, 0].reshape(21, 21), p[:, 1].reshape(21, 21), color="0.75", angles="xy")
        states = res.evaluation.trajectories.states[:, : ctx.starts.shape[0]].cpu()
        ax.plot(states[:, :, 0], states[:, :, 1], lw=0.7)
        ax.plot(states[0, :, 0], states[0, :, 1], "k.", ms=3)
        ax.set_title(f"{name}: average reward {res.metrics['avg_reward']:.3g}", fontsize=10)
        ax.set_xlabel("x1")
        ax.set_ylabel("x2")
    fig.tight_layout()
    return fig


def evaluated(results: dict[str, MethodResult]) -> list[tuple[str, MethodResult]]:
    """The methods that have an evaluation to draw, in order."""
    return [(n, r) for n, r in results.items() if r.evaluation is not None]


def nearest_starts(starts: torch.Tensor, targets, columns: int | None = None) -> list[int]:
    """Indices of the starts (B, d) nearest to each target (in the first ``columns`` coordinates, or all), in
    the targets' order, without repeats."""
    points = starts[:, : columns or starts.shape[1]].cpu()
    chosen: list[int] = []
    for target in targets:
        i = int(((points - torch.tensor(target, dtype=points.dtype)) ** 2).sum(-1).argmin())
        if i not in chosen:
            chosen.append(i)
    return chosen


def plot_over_time(axes, problem, evaluation, starts: torch.Tensor, chosen: list[int], rows) -> None:
    """One column of a time-series figure: in ``axes[r]`` the series ``rows[r]`` of each chosen start, where a
    series is ("state", k) or ("control", k); the first row's lines are labelled with the start and its return."""
    t = torch.arange(problem.n_steps + 1) * problem.dt
    traj, returns, starts = evaluation.trajectories, evaluation.returns[0].cpu(), starts.cpu()
    for i in chosen:
        label = f"x0 = ({', '.join(f'{v:.2f}' for v in starts[i].tolist()[:2])}), return {returns[i]:.3g}"
        color = None
        for ax, (kind, k) in zip(axes, rows):
            data = traj.states[:, i, k] if kind == "state" else traj.controls[:, i, k]
            (line,) = ax.plot(t[: data.shape[0]], data.cpu(), color=color, label=label if color is None else None)
            color = line.get_color()


def run_figures(ctx: RunContext, results: dict[str, MethodResult]) -> dict[str, Figure]:
    figs = {} if ctx.solution is None else {"fit_diagnostics": fit_diagnostics(ctx)}  # None: the pass diverged
    if ctx.problem.state_dim == 2 and ctx.solution is not None and ctx.solution.clamp_removed is not None:
        figs["hessian_clamp_map"] = hessian_clamp_map(ctx)
    system = ctx.cfg.problem.system
    if system in SYSTEM_FIGURES:
        figs.update(importlib.import_module(SYSTEM_FIGURES[system]).figures(ctx, results))
    elif ctx.problem.state_dim == 2:
        figs["trajectories"] = state_trajectories(ctx, results)
    return figs
