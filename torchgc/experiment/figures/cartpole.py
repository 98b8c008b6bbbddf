"""Cart-pole figures: theta(t), x(t) and the force from a few starts per method, the (theta, thetadot) phase
portrait, and an animation of the main solution's swing-up (``swing_up.gif`` in the run directory).

Notation (systems/cartpole.py): states (N+1, B, 4) = (x, theta, xdot, thetadot), theta = 0 upright;
controls (N, B, 1) the force on the cart, for the B start states.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib.pyplot as plt
import torch
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.figure import Figure

from ..config import own_method
from ..context import MethodResult, RunContext
from . import evaluated, nearest_starts, plot_over_time

__all__ = ["figures", "time_series", "phase_portrait", "animate_swing_up", "showcase_starts"]

# (x, theta) of the starts shown over time, at rest: hanging down off centre (the pumping swing-up), half
# down, and tilted; the nearest start of the grid is used for each.
_SHOWCASE = ((1.0 / 3.0, math.pi), (-1.0, 3 * math.pi / 4), (-1.0 / 3.0, -math.pi / 2), (1.0, math.pi / 4))
GIF_STRIDE = 5  # simulation steps per animation frame
GIF_FPS = 20


def showcase_starts(starts: torch.Tensor) -> list[int]:
    """Indices of the starts nearest to _SHOWCASE in (x, theta), without repeats, in that order."""
    return nearest_starts(starts, _SHOWCASE, columns=2)


def time_series(ctx: RunContext, results: dict[str, MethodResult]) -> Figure:
    """theta(t) (top), x(t) (middle) and the force (bottom) from the showcase starts, one column per method."""
    methods = evaluated(results)
    chosen = showcase_starts(ctx.starts)
    rows = [("state", 1), ("state", 0), ("control", 0)]
    fig, axes = plt.subplots(3, len(methods), figsize=(5.5 * len(methods), 8), sharex=True, squeeze=False)
    for col, (name, res) in enumerate(methods):
        plot_over_time(axes[:, col], ctx.problem, res.evaluation, ctx.starts, chosen, rows)
        for k in (-2, 0, 2):
            axes[0, col].axhline(k * math.pi, color="k", ls="--", lw=0.8)
        axes[0, col].set_title(f"{name}: average reward {res.metrics['avg_reward']:.4g}", fontsize=10)
        axes[0, col].set_ylabel("theta [rad]  (upright 0, 2 pi k: dashed)")
        axes[1, col].set_ylabel("cart x [m]")
        axes[2, col].set_ylabel("force [N]")
        axes[2, col].set_xlabel("t [s]")
        axes[0, col].legend(fontsize=7, loc="upper right")
        for ax in axes[:, col]:
            ax.grid(alpha=0.3)
    fig.suptitle("Cart-pole swing-up: pole angle, cart position and force over time")
    fig.tight_layout()
    return fig


def phase_portrait(ctx: RunContext, results: dict[str, MethodResult]) -> Figure:
    """Each method's trajectories from every start in (theta, thetadot), one panel per method."""
    methods = evaluated(results)
    B = ctx.starts.shape[0]
    fig, axes = plt.subplots(1, len(methods), figsize=(5.5 * len(methods), 4.8), squeeze=False, sharey=True)
    for ax, (name, res) in zip(axes[0], methods):
        states = res.evaluation.trajectories.states[:, :B].cpu()
        ax.plot(states[:, :, 1], states[:, :, 3], color="k", lw=0.4, alpha=0.6)
        ax.plot(states[0, :, 1], states[0, :, 3], "k.", ms=3, label="x(0)")
        ax.plot(states[-1, :, 1], states[-1, :, 3], ".", color="tab:orange", ms=5, label="x(T)")
        upright = [k * 2 * math.pi for k in (-1, 0, 1)]
        ax.plot(upright, [0.0] * 3, "*", color="gold", mec="k", ms=13, label="upright at rest")
        ax.set_title(f"{name}: average reward {res.metrics['avg_reward']:.4g}", fontsize=10)
        ax.set_xlabel("theta [rad]  (0 upright, +-pi hanging)")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("thetadot [rad/s]")
    axes[0, 0].legend(loc="lower right", fontsize=8)
    fig.suptitle(f"Cart-pole phase portrait: trajectories from all {B} starts")
    fig.tight_layout()
    return fig


def animate_swing_up(states: torch.Tensor, length: float, track: float, dt: float, path: str | Path) -> int:
    """Write a GIF of one trajectory, states (N+1, 4), every GIF_STRIDE-th step; returns the frame count."""
    states = states.cpu()
    frames = list(range(0, states.shape[0], GIF_STRIDE))
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.set_xlim(-track - 0.3, track + 0.3)
    ax.set_ylim(-length - 0.2, length + 0.3)
    ax.set_aspect("equal")
    ax.axhline(0.0, color="0.6", lw=1)
    for side in (-track, track):
        ax.axvline(side, color="tab:red", lw=2)
    (cart,) = ax.plot([], [], "s", color="tab:blue", ms=16)
    (pole,) = ax.plot([], [], "-o", color="k", lw=2, ms=6)
    label = ax.set_title("")

    def draw(n: int):
        x, theta = float(states[n, 0]), float(states[n, 1])
        cart.set_data([x], [0.0])
        pole.set_data([x, x + length * math.sin(theta)], [0.0, length * math.cos(theta)])
        label.set_text(f"t = {n * dt:.2f} s")
        return cart, pole, label

    animation = FuncAnimation(fig, draw, frames=frames, blit=False)
    animation.save(str(path), writer=PillowWriter(fps=GIF_FPS))
    plt.close(fig)
    return len(frames)


def figures(ctx: RunContext, results: dict[str, MethodResult]) -> dict[str, Figure]:
    """The time series and phase portrait; also writes swing_up.gif, the main solution from the first showcase
    start (hanging down), into the run directory."""
    main = results[own_method(ctx.cfg)].evaluation.trajectories.states
    first = showcase_starts(ctx.starts)[0]
    cfg = ctx.system_config
    animate_swing_up(main[:, first], cfg.length, cfg.track, ctx.problem.dt, Path(ctx.run_dir) / "swing_up.gif")
    return {"swing_up": time_series(ctx, results), "phase_portrait": phase_portrait(ctx, results)}
