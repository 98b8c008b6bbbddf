"""Figures of the point mass among obstacles (paper Fig. 2 and its comparison with the potential field).

Notation: the plotting window is the solver's centre box; a map is the state reward g(0, x) on an
R x R grid of that box, (R, R) with axis 0 along x1. The value gradient is the GC policy's p(0, x).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import torch
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure

from ...systems.point_mass import obstacles
from ..context import MethodResult, RunContext

RESOLUTION = 161


def _window(ctx: RunContext, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x1 (n, n), x2 (n, n) and their points (n*n, 2) in the problem's dtype and device."""
    c = ctx.cfg.solver.centres
    x1, x2 = torch.meshgrid(
        torch.linspace(c.low[0], c.high[0], n), torch.linspace(c.low[1], c.high[1], n), indexing="ij"
    )
    return x1.numpy(), x2.numpy(), torch.stack([x1.flatten(), x2.flatten()], -1).to(ctx.starts)


def _reward_map(ax, ctx: RunContext, x1, x2, g) -> None:
    """g(0, x) as a filled contour, the bump centres and the goal."""
    cs = ax.contourf(x1, x2, g, levels=30, cmap="magma")
    obs = obstacles(ctx.system_config)
    if obs is not None:
        ax.plot(*obs.centres.cpu().T.numpy(), ".", color="c", ms=2, label="bump centres")
    ax.plot(*ctx.system_config.goal, "*", color="lime", ms=14, mec="k", label="goal")
    ax.set_xlabel("x1")
    ax.set_ylabel("x2")
    ax.set_aspect("equal")
    return cs


def _trajectories(ax, result: MethodResult, n_starts: int, goal) -> None:
    states = result.evaluation.trajectories.states[:, :n_starts].cpu()
    ends = states[-1]
    reached = (ends - torch.tensor(goal, dtype=ends.dtype)).norm(dim=1) < 0.5
    x, missed = states.numpy(), (~reached).numpy()
    ax.plot(x[:, :, 0], x[:, :, 1], color="w", lw=0.6, alpha=0.8)
    ax.plot(x[0, :, 0], x[0, :, 1], "o", color="w", ms=2.5)
    ax.plot(x[-1, missed, 0], x[-1, missed, 1], "x", color="r", ms=5, label="ends > 0.5 from goal")


def figures(ctx: RunContext, results: dict[str, MethodResult]) -> dict[str, Figure]:
    x1, x2, pts = _window(ctx, RESOLUTION)
    with torch.no_grad():
        g = ctx.problem.state_reward(torch.zeros_like(pts[:, 0]), pts).reshape(RESOLUTION, RESOLUTION).cpu().numpy()
    goal = ctx.system_config.goal
    figs: dict[str, Figure] = {}

    fig, ax = plt.subplots(figsize=(5.6, 4.8))
    fig.colorbar(_reward_map(ax, ctx, x1, x2, g), ax=ax, label="state reward g(x)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(f"{ctx.cfg.name}: reward map with the obstacle", fontsize=10)
    fig.tight_layout()
    figs["reward_map"] = fig

    methods = [(name, r) for name, r in results.items() if r.evaluation is not None]
    fig, axes = plt.subplots(1, len(methods), figsize=(5.2 * len(methods), 4.8), squeeze=False)
    for ax, (name, result) in zip(axes[0], methods):
        _reward_map(ax, ctx, x1, x2, g)
        _trajectories(ax, result, ctx.starts.shape[0], goal)
        m = result.metrics
        title = f"{name}: average reward {m['avg_reward']:.4g}"
        if "reached_fraction" in m:
            title += f"\n{m['reached_fraction']:.1%} of the trajectories end within 0.5 of the goal"
        if "weights" in m:
            title += f"\nw_o = {m['weights']['obstacle']:.3g}, w_g = {m['weights']['goal']:.3g}"
        ax.set_title(title, fontsize=9)
        ax.set_xlim(x1.min(), x1.max())
        ax.set_ylim(x2.min(), x2.max())
    fig.tight_layout()
    figs["trajectories"] = fig

    n = 25
    q1, q2, qpts = _window(ctx, n)
    with torch.no_grad():
        p = ctx.solution.policy.value_gradient(torch.zeros_like(qpts[:, 0]), qpts).cpu()
    norm = p.norm(dim=1).clamp_min(1e-12)
    fig, ax = plt.subplots(figsize=(5.8, 4.8))
    _reward_map(ax, ctx, x1, x2, g)
    # Unit arrows coloured by |p| (log scale): |p| spans orders of magnitude between the goal and the U.
    arrows = ax.quiver(
        q1,
        q2,
        (p[:, 0] / norm).reshape(n, n).numpy(),
        (p[:, 1] / norm).reshape(n, n).numpy(),
        norm.reshape(n, n).numpy(),
        cmap="viridis",
        norm=LogNorm(),
        angles="xy",
        scale=32,
    )
    fig.colorbar(arrows, ax=ax, label="|p(0, x)|")
    ax.set_title("value gradient p(0, x) of gradient collocation (unit arrows)", fontsize=10)
    fig.tight_layout()
    figs["value_gradient"] = fig

    search = results.get("potential_field")
    if search is not None and "search" in search.metrics:
        s = search.metrics["search"]
        fig, ax = plt.subplots(figsize=(6.4, 4.8))
        table = torch.tensor(s["avg_rewards"], dtype=torch.float64)
        image = ax.imshow(
            -table.clamp_max(-1e-12).numpy(), origin="lower", norm=LogNorm(), cmap="viridis_r", aspect="auto"
        )
        ax.set_xticks(range(len(s["goal_weights"])), [f"{w:.2g}" for w in s["goal_weights"]], rotation=90, fontsize=7)
        ax.set_yticks(range(len(s["obstacle_weights"])), [f"{w:.2g}" for w in s["obstacle_weights"]], fontsize=7)
        ax.set_xlabel("goal weight w_g")
        ax.set_ylabel("obstacle weight w_o")
        i, j = divmod(int(table.argmax()), table.shape[1])
        ax.plot(j, i, "*", color="r", ms=12, mec="w", label=f"best: {table[i, j]:.4g}")
        ax.legend(loc="upper left", fontsize=8)
        fig.colorbar(image, ax=ax, label="- average reward (lower is better)")
        ax.set_title("potential-field weight search", fontsize=10)
        fig.tight_layout()
        figs["potential_field_search"] = fig
    return figs
