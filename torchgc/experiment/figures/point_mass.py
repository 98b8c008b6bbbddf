"""Figures of the point mass among obstacles (paper Fig. 2 and its comparison with the potential field).

Notation: the plotting window is the solver's centre box; a map is the state reward g(t, x) on an
R x R grid of that box, (R, R) with axis 0 along x1. The value gradient is the GC policy's p(0, x).
Trajectories are evaluation.trajectories.states, (N+1, S*B, d), draw-major (draw s of start b: s*B + b).

Stochastic problems add ``noisy_trajectories`` (a few draws from a subset of starts); moving obstacles add
``frames_<method>`` (snapshots at FRAME_TIMES: the reward map and the obstacles at that time, trajectories up
to it) and an animated ``moving_obstacles.gif`` of every method side by side, written to the run directory.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.colors import LogNorm
from matplotlib.figure import Figure
from PIL import Image

from ...systems.point_mass import obstacles
from ..context import MethodResult, RunContext

RESOLUTION = 161
NOISY_STARTS = 16  # starts shown in noisy_trajectories (an evenly spread subset of the start grid)
NOISY_DRAWS = 4  # draws shown per start
FRAME_TIMES = (0.0, 0.2, 0.4, 0.5, 0.7, 1.0)  # snapshot times as fractions of the horizon (2x3 panels)
GIF_FRAMES = 51  # frames of moving_obstacles.gif (every 0.1 s on scenario A2's horizon of 5 s)
GIF_RESOLUTION = 81
TRACE = "tab:blue"  # trajectories over a moving reward map (white vanishes on its pale background)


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


def _reward_at(ctx: RunContext, t: float, pts: torch.Tensor, n: int):
    """g(t, x) on the window's n x n points as an (n, n) array."""
    with torch.no_grad():
        return ctx.problem.state_reward(torch.full_like(pts[:, 0], t), pts).reshape(n, n).cpu().numpy()


def _evaluated(results: dict[str, MethodResult]) -> list[tuple[str, MethodResult]]:
    return [(name, r) for name, r in results.items() if r.evaluation is not None]


def _clearance_title(name: str, m: dict) -> str:
    title = f"{name}: average reward {m['avg_reward']:.4g}"
    if m.get("stderr"):
        title += f" +- {m['stderr']:.2g}"
    if "touch_fraction" in m:
        title += f"\ntouch {m['touch_fraction']:.1%}, reach {m.get('reached_fraction', float('nan')):.1%}"
    if "min_moving_obstacle_distance" in m:
        title += f"\nmin distance to the moving bump {m['min_moving_obstacle_distance']:.3f}"
    return title


def noisy_trajectories(ctx: RunContext, results: dict[str, MethodResult], x1, x2, g) -> Figure:
    """NOISY_DRAWS Euler-Maruyama draws from NOISY_STARTS starts per method, one colour per start."""
    methods = _evaluated(results)
    B = ctx.starts.shape[0]
    starts = torch.linspace(0, B - 1, min(NOISY_STARTS, B)).round().long().unique()
    colours = plt.cm.tab20(np.linspace(0, 1, len(starts), endpoint=False))
    fig, axes = plt.subplots(1, len(methods), figsize=(5.2 * len(methods), 4.9), squeeze=False)
    for ax, (name, result) in zip(axes[0], methods):
        _reward_map(ax, ctx, x1, x2, g)
        states = result.evaluation.trajectories.states
        draws = min(NOISY_DRAWS, states.shape[1] // B)
        for colour, b in zip(colours, starts.tolist()):
            x = states[:, [s * B + b for s in range(draws)]].cpu().numpy()
            ax.plot(x[:, :, 0], x[:, :, 1], color=colour, lw=0.6, alpha=0.9)
            ax.plot(x[0, 0, 0], x[0, 0, 1], "o", color=colour, ms=4, mec="w")
            ax.plot(x[-1, :, 0], x[-1, :, 1], ".", color=colour, ms=4)
        ax.set_title(_clearance_title(name, result.metrics), fontsize=9)
        ax.set_xlim(x1.min(), x1.max())
        ax.set_ylim(x2.min(), x2.max())
    fig.suptitle(f"{ctx.cfg.name}: {draws} of {ctx.samples} noisy draws from {len(starts)} of {B} starts", fontsize=10)
    fig.tight_layout()
    return fig


def _moving_artists(ax, obs, moving, t: float, ctx: RunContext) -> None:
    """The moving bumps' paths (dashed), and their centres and one-sigma circles at time t."""
    T = ctx.problem.horizon
    c, v = obs.centres[moving].cpu().numpy(), obs.velocities[moving].cpu().numpy()
    radius = torch.linalg.eigvalsh(torch.linalg.inv(obs.precisions[moving])).amax(-1).sqrt().cpu().numpy()
    for ci, vi, ri in zip(c, v, radius):
        ax.plot([ci[0], ci[0] + T * vi[0]], [ci[1], ci[1] + T * vi[1]], "--", color="c", lw=0.8)
        at = ci + t * vi
        ax.add_patch(plt.Circle(at, ri, fill=False, color="c", lw=1.2))
        ax.plot(*at, "+", color="c", ms=8)


def moving_frames(ctx: RunContext, name: str, result: MethodResult, x1, x2, pts) -> Figure:
    """2x3 snapshots: g(t, x), the moving bumps at t, every trajectory up to t and its position at t."""
    obs = obstacles(ctx.system_config)
    moving = (obs.velocities != 0).any(-1)
    states = result.evaluation.trajectories.states[:, : ctx.starts.shape[0]].cpu().numpy()
    N, dt = ctx.problem.n_steps, ctx.problem.dt
    fig, axes = plt.subplots(2, 3, figsize=(13.5, 8.6))
    for ax, frac in zip(axes.flat, FRAME_TIMES):
        n = int(round(frac * N))
        t = n * dt
        ax.contourf(x1, x2, _reward_at(ctx, t, pts, x1.shape[0]), levels=30, cmap="magma")
        _moving_artists(ax, obs, moving, t, ctx)
        ax.plot(*ctx.system_config.goal, "*", color="lime", ms=12, mec="k")
        ax.plot(states[: n + 1, :, 0], states[: n + 1, :, 1], color=TRACE, lw=0.6, alpha=0.8)
        ax.plot(states[n, :, 0], states[n, :, 1], "o", color=TRACE, mec="w", mew=0.5, ms=3.5)
        ax.set_title(f"t = {t:.2f} s", fontsize=10)
        ax.set_aspect("equal")
        ax.set_xlim(x1.min(), x1.max())
        ax.set_ylim(x2.min(), x2.max())
    fig.suptitle(_clearance_title(name, result.metrics).replace("\n", "; "), fontsize=10)
    fig.tight_layout()
    return fig


def moving_gif(ctx: RunContext, results: dict[str, MethodResult], path) -> None:
    """Every evaluated method side by side over time, GIF_FRAMES frames, written to ``path``."""
    methods = _evaluated(results)
    obs = obstacles(ctx.system_config)
    moving = (obs.velocities != 0).any(-1)
    radius = torch.linalg.eigvalsh(torch.linalg.inv(obs.precisions[moving])).amax(-1).sqrt().cpu().numpy()
    x1, x2, pts = _window(ctx, GIF_RESOLUTION)
    N, dt = ctx.problem.n_steps, ctx.problem.dt
    steps = np.unique(np.linspace(0, N, GIF_FRAMES).round().astype(int))
    maps = [_reward_at(ctx, n * dt, pts, GIF_RESOLUTION) for n in steps]
    low = min(m.min() for m in maps)
    extent = (x1.min(), x1.max(), x2.min(), x2.max())
    fig, axes = plt.subplots(1, len(methods), figsize=(4.2 * len(methods), 4.4), dpi=70, squeeze=False)
    frame = []
    for ax, (name, result) in zip(axes[0], methods):
        states = result.evaluation.trajectories.states[:, : ctx.starts.shape[0]].cpu().numpy()
        image = ax.imshow(maps[0].T, origin="lower", extent=extent, cmap="magma", vmin=low, vmax=0)
        ax.plot(*ctx.system_config.goal, "*", color="lime", ms=10, mec="k")
        (lines,) = ax.plot([], [], color=TRACE, lw=0.6, alpha=0.8)  # all trajectories, NaN-separated
        (heads,) = ax.plot(states[0, :, 0], states[0, :, 1], "o", color=TRACE, mec="w", mew=0.5, ms=3)
        circles = [ax.add_patch(plt.Circle((0, 0), r, fill=False, color="c", lw=1.2)) for r in radius]
        ax.set_title(name, fontsize=9)
        ax.set_xlim(x1.min(), x1.max())
        ax.set_ylim(x2.min(), x2.max())
        frame.append((image, lines, heads, circles, states))
    label = fig.suptitle(f"{ctx.cfg.name}: t = 0.00 s", fontsize=10)

    def draw(k: int):
        n = steps[k]
        t = n * dt
        centres = obs.centres_at(torch.tensor([t], dtype=obs.centres.dtype))[0][moving].cpu().numpy()
        for image, lines, heads, circles, states in frame:
            image.set_data(maps[k].T)
            path = np.concatenate([states[: n + 1], np.full((1, *states.shape[1:]), np.nan)]).transpose(1, 0, 2)
            lines.set_data(path[..., 0].ravel(), path[..., 1].ravel())
            heads.set_data(states[n, :, 0], states[n, :, 1])
            for circle, c in zip(circles, centres):
                circle.center = tuple(c)
        label.set_text(f"{ctx.cfg.name}: t = {t:.2f} s")

    fig.tight_layout(rect=(0, 0, 1, 0.95))
    # One canvas draw per frame, straight into Pillow (FuncAnimation.save with PillowWriter draws each frame
    # three times over, and most of a draw's cost is the axes and their tick labels).
    images = []
    for k in range(len(steps)):
        draw(k)
        fig.canvas.draw()
        images.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())).convert("RGB"))
    plt.close(fig)
    images[0].save(path, save_all=True, append_images=images[1:], duration=100, loop=0)


def figures(ctx: RunContext, results: dict[str, MethodResult]) -> dict[str, Figure]:
    """The maps of the plane above; none for a point mass in another dimension (it gets the common figures)."""
    if ctx.problem.state_dim != 2:
        return {}
    x1, x2, pts = _window(ctx, RESOLUTION)
    g = _reward_at(ctx, 0.0, pts, RESOLUTION)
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

    if ctx.solution is not None:  # None: the backward pass diverged, and there is no field to draw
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

    if ctx.problem.stochastic and ctx.samples > 1:
        figs["noisy_trajectories"] = noisy_trajectories(ctx, results, x1, x2, g)
    obs = obstacles(ctx.system_config)
    if obs is not None and obs.moving:
        for name, result in _evaluated(results):
            figs[f"frames_{name}"] = moving_frames(ctx, name, result, x1, x2, pts)
        moving_gif(ctx, results, ctx.run_dir / "moving_obstacles.gif")
    return figs
