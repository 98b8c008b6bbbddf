"""Pendulum figures (scenario C): the phase portrait over GC's torque field, and theta(t), torque(t) per method.

Notation: states (N+1, B, 2) = (theta, thetadot), controls (N, B, 1) = torque, for the B start states.
"""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import torch
from matplotlib.figure import Figure

from ..context import MethodResult, RunContext
from . import evaluated, nearest_starts, plot_over_time

# Starts shown over time: hanging at rest (the pumping swing-up), hanging with some speed, already upright
# at -pi (a full turn to the goal's branch), and at 2 pi (half a turn back).
_SHOWCASE = ((0.0, 0.0), (0.0, 2.5), (-math.pi, 0.0), (2 * math.pi, 0.0))


def phase_portrait(ctx: RunContext, results: dict[str, MethodResult]) -> Figure:
    """Each method's trajectories in (theta, thetadot), every 4th start for legibility; under GC's panel its
    torque u(0, x) (iLQR has no policy field: its controls belong to one start each)."""
    methods = evaluated(results)
    c = ctx.cfg.solver.centres
    n = 121
    th, om = torch.meshgrid(
        torch.linspace(c.low[0], c.high[0], n), torch.linspace(c.low[1], c.high[1], n), indexing="ij"
    )
    pts = torch.stack([th.flatten(), om.flatten()], -1).to(ctx.starts)
    policy = None if ctx.solution is None else ctx.solution.policy  # None: the backward pass diverged
    if policy is not None:
        with torch.no_grad():
            u = policy(torch.zeros_like(pts[:, 0]), pts)[:, 0].reshape(n, n).cpu()
        limit = float(u.abs().quantile(0.98))
    fig, axes = plt.subplots(1, len(methods), figsize=(6 * len(methods), 4.8), squeeze=False)
    for ax, (name, res) in zip(axes[0], methods):
        if policy is not None and res.controller is policy:
            mesh = ax.pcolormesh(th, om, u, cmap="RdBu_r", vmin=-limit, vmax=limit, shading="auto")
            fig.colorbar(mesh, ax=ax, label=f"{name} torque u(t=0, x)")
        states = res.evaluation.trajectories.states[:, : ctx.starts.shape[0] : 4].cpu()
        ax.plot(states[:, :, 0], states[:, :, 1], color="k", lw=0.4, alpha=0.6)
        ax.plot(states[0, :, 0], states[0, :, 1], "k.", ms=2)
        ax.plot(states[-1, :, 0], states[-1, :, 1], ".", color="tab:orange", ms=4, label="x(T)")
        ax.plot([math.pi], [0.0], "*", color="gold", mec="k", ms=14, label="goal (pi, 0)")
        ax.set_xlim(float(th.min()) - 0.5, float(th.max()) + 0.5)
        ax.set_ylim(float(om.min()) - 3, float(om.max()) + 3)
        ax.set_title(f"{name}: average reward {res.metrics['avg_reward']:.4g}", fontsize=10)
        ax.set_xlabel("theta [rad]  (0 hangs down)")
        ax.set_ylabel("thetadot [rad/s]")
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle("Pendulum: trajectories from every 4th start (black dots) to x(T) (orange)")
    fig.tight_layout()
    return fig


def time_series(ctx: RunContext, results: dict[str, MethodResult]) -> Figure:
    """theta(t) (top) and torque(t) (bottom) from a few starts, one column per method."""
    methods = evaluated(results)
    chosen = nearest_starts(ctx.starts, _SHOWCASE)
    fig, axes = plt.subplots(2, len(methods), figsize=(6 * len(methods), 6.5), sharex=True, squeeze=False)
    for col, (name, res) in enumerate(methods):
        plot_over_time(axes[:, col], ctx.problem, res.evaluation, ctx.starts, chosen, [("state", 0), ("control", 0)])
        axes[0, col].axhline(math.pi, color="k", ls="--", lw=0.8)
        axes[0, col].set_title(f"{name}", fontsize=10)
        axes[0, col].set_ylabel("theta [rad]  (goal pi, dashed)")
        axes[1, col].set_ylabel("torque")
        axes[1, col].set_xlabel("t [s]")
        axes[1, col].legend(*axes[0, col].get_legend_handles_labels(), fontsize=7, loc="lower left")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    fig.suptitle("Pendulum swing-up: angle and torque over time")
    fig.tight_layout()
    return fig


def figures(ctx: RunContext, results: dict[str, MethodResult]) -> dict[str, Figure]:
    return {"phase_portrait": phase_portrait(ctx, results), "swing_up": time_series(ctx, results)}
