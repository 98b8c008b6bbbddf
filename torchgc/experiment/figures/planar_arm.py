"""Figures of the arm experiment (scenario B): the paper's Fig. 1 (arm, obstacles and goal in the world;
the reward landscape in joint space), Fig. 4 (arm configurations along a trajectory) and Fig. 3 (the
resolution sweep).

Notation (systems/planar_arm.py): theta (B, d) joint angles, points (B, z, w) world points, w = 2.
"""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import torch
from matplotlib.figure import Figure

from ...problem import time_grid
from ...systems.planar_arm import ArmKinematics, clearance, kinematics
from ...systems.point_mass import obstacles
from ..config import own_method
from ..context import MethodResult, RunContext

__all__ = ["figures"]

FRAMES = 9  # arm configurations drawn along a trajectory
REACHED = 0.3  # end-effector distance to the goal that counts as arrived, for picking the trajectory shown
LANDSCAPE = 151  # joint-space reward map: points per joint axis


def _draw_world(ax, ctx: RunContext, obs) -> None:
    """Obstacle penalty field, each obstacle's contact radius (clearance 1), goal, base, reach."""
    cfg = ctx.system_config
    f = dict(dtype=ctx.problem.dtype, device=ctx.problem.device)
    gx, gy = torch.meshgrid(torch.linspace(-2.2, 2.2, 221, **f), torch.linspace(-0.8, 2.4, 161, **f), indexing="ij")
    pts = torch.stack([gx.flatten(), gy.flatten()], -1)[:, None, :]
    penalty = -obs(torch.zeros(pts.shape[0], **f), pts).reshape(gx.shape).cpu()
    ax.contourf(gx.cpu(), gy.cpu(), penalty, levels=20, cmap="Greys", alpha=0.8)
    angle = torch.linspace(0, 2 * math.pi, 100, dtype=torch.float64)
    radii = torch.linalg.cholesky(torch.linalg.inv(obs.precisions)).cpu().double()
    for mu, sigma in zip(obs.centres.cpu().double(), radii):
        ring = mu[:, None] + sigma @ torch.stack([angle.cos(), angle.sin()])
        ax.plot(ring[0], ring[1], "r-", lw=1)
    ax.plot(*cfg.goal, "*", color="gold", mec="k", ms=14, label="goal x*")
    ax.plot(0, 0, "ks", ms=6)
    ax.set_aspect("equal")
    ax.set_xlabel("world x")
    ax.set_ylabel("world y")


def _draw_arm(ax, arm: ArmKinematics, theta: torch.Tensor, **style) -> None:
    """The chain's skeleton (frame origins) for configurations theta: (B, d)."""
    o = arm.origins(theta).cpu()  # (F, B, w)
    for b in range(o.shape[1]):
        ax.plot(o[:, b, 0], o[:, b, 1], "-o", ms=2.5, **style)


def _representative(ctx: RunContext, arm: ArmKinematics, obs, states: torch.Tensor) -> int:
    """The start, clear of the obstacles at t = 0 and ending within REACHED of the goal, whose end effector
    travels furthest: a motion that has to get around the obstacles (any clear start if none reaches)."""
    t0 = torch.zeros(states.shape[1], dtype=states.dtype, device=states.device)
    free = clearance(obs, t0, arm.world_points(states[0])) >= 1
    tips = torch.stack([arm.end_effector(s) for s in states])  # (N+1, B, w)
    travel = (tips[1:] - tips[:-1]).norm(dim=-1).sum(0)
    goal = torch.tensor(ctx.system_config.goal, dtype=states.dtype, device=states.device)
    reached = free & ((tips[-1] - goal).norm(dim=-1) < REACHED)
    return int(torch.where(reached if reached.any() else free, travel, -1.0).argmax())


def world_and_landscape(ctx: RunContext, arm: ArmKinematics, obs, results: dict[str, MethodResult]) -> Figure:
    """Paper Fig. 1: the arm among the obstacles in the world; the state reward g over joint space with
    the goal's contours and the main method's trajectories from every start."""
    main = results[own_method(ctx.cfg)]
    states = main.evaluation.trajectories.states[:, : ctx.starts.shape[0]]
    b = _representative(ctx, arm, obs, states)
    fig, (left, right) = plt.subplots(1, 2, figsize=(12, 5))
    _draw_world(left, ctx, obs)
    _draw_arm(left, arm, states[0, b : b + 1], color="tab:blue", label="start")
    _draw_arm(left, arm, states[-1, b : b + 1], color="tab:green", label=f"{ctx.cfg.solver.method} at T")
    left.legend(fontsize=8, loc="lower left")
    left.set_title("world: obstacles (contact radius red), goal, the arm", fontsize=10)

    f = dict(dtype=ctx.problem.dtype, device=ctx.problem.device)
    lo, hi = -0.3, math.pi + 0.3
    g1, g2 = torch.meshgrid(
        torch.linspace(lo, hi, LANDSCAPE, **f), torch.linspace(lo, hi, LANDSCAPE, **f), indexing="ij"
    )
    theta = torch.stack([g1.flatten(), g2.flatten()], -1)
    g = ctx.problem.state_reward(torch.zeros(theta.shape[0], **f), theta).reshape(g1.shape).cpu()
    gT = ctx.problem.terminal_reward(theta).reshape(g1.shape).cpu()
    image = right.imshow(
        g.T, origin="lower", extent=(lo, hi, lo, hi), cmap="viridis", vmin=float(g.quantile(0.02)), vmax=0.0
    )
    fig.colorbar(image, ax=right, label="state reward g(theta)")
    right.contour(g1.cpu(), g2.cpu(), gT, levels=[-4, -1, -0.25], colors="w", linewidths=1.0, linestyles="solid")
    best = int(gT.flatten().argmax())
    right.plot(g1.flatten()[best].cpu(), g2.flatten()[best].cpu(), "*", color="gold", mec="k", ms=12)
    s = states.cpu()
    right.plot(s[:, :, 0], s[:, :, 1], color="tab:orange", lw=0.5)
    right.plot(s[0, :, 0], s[0, :, 1], "k.", ms=2)
    right.plot(s[:, b, 0], s[:, b, 1], color="r", lw=1.5)
    right.set_xlim(lo, hi)
    right.set_ylim(lo, hi)
    right.set_xlabel("theta1 [rad]")
    right.set_ylabel("theta2 [rad]")
    right.set_title(
        f"joint space: g; g_T = -4, -1, -0.25 (white), best goal configuration (star);\n"
        f"{ctx.cfg.solver.method} trajectories from every start (red: the one at left)",
        fontsize=9,
    )
    fig.tight_layout()
    return fig


def trajectory_frames(ctx: RunContext, arm: ArmKinematics, obs, results: dict[str, MethodResult]) -> Figure:
    """Paper Fig. 4: the arm along one trajectory from the same start for every method."""
    methods = [(n, r) for n, r in results.items() if r.evaluation is not None]
    main = results[own_method(ctx.cfg)].evaluation.trajectories.states[:, : ctx.starts.shape[0]]
    b = _representative(ctx, arm, obs, main)
    fig, axes = plt.subplots(1, len(methods), figsize=(5.5 * len(methods), 4.8), squeeze=False)
    steps = torch.linspace(0, ctx.problem.n_steps, FRAMES).round().long()
    times = time_grid(ctx.problem)
    colours = plt.cm.viridis(torch.linspace(0, 1, FRAMES).numpy())
    for ax, (name, res) in zip(axes[0], methods):
        states = res.evaluation.trajectories.states[:, b]
        _draw_world(ax, ctx, obs)
        for n, colour in zip(steps, colours):
            _draw_arm(ax, arm, states[n : n + 1], color=colour, lw=1.5)
        tip = torch.stack([arm.end_effector(s[None])[0] for s in states]).cpu()
        ax.plot(tip[:, 0], tip[:, 1], "k--", lw=0.8)
        path_clearance = clearance(obs, times, arm.world_points(states)).min()
        ax.set_title(
            f"{name}: return {float(res.evaluation.returns[0, b]):.3g}, min clearance {float(path_clearance):.2f}",
            fontsize=10,
        )
    start = [round(float(v), 2) for v in ctx.starts[b]]
    fig.suptitle(f"the arm at t = 0 .. {ctx.problem.horizon:g} s (dark to light) from theta = {start}", fontsize=10)
    fig.tight_layout()
    return fig


def resolutions_plot(ctx: RunContext, results: dict[str, MethodResult]) -> Figure:
    """Paper Fig. 3: the main method's average reward (and solve time) against the centre grid."""
    rows = [r for r in ctx.resolutions if not r.get("diverged")]
    failed = [r["grid"][0] for r in ctx.resolutions if r.get("diverged")]
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    n = [r["grid"][0] for r in rows]
    ax.plot(n, [r["avg_reward"] for r in rows], "o-", color="tab:blue", label=ctx.cfg.solver.method)
    for name, res in results.items():
        if name != own_method(ctx.cfg):
            ax.axhline(res.metrics["avg_reward"], ls="--", color="tab:red", label=name)
    if failed:
        ax.plot(failed, [min(r["avg_reward"] for r in rows)] * len(failed), "kx", ms=9, label="diverged")
    # symmetric log: coarse grids can fail by orders of magnitude, and the fine ones differ by a few percent
    ax.set_yscale("symlog", linthresh=10)
    ax.set_xticks(n)
    ax.set_xlabel("centres per joint (n x n grid)")
    ax.set_ylabel("average reward (symlog)", color="tab:blue")
    ax.grid(alpha=0.3)
    seconds = ax.twinx()
    seconds.plot(n, [r["solve_seconds"] for r in rows], "s:", color="0.4")
    seconds.set_ylabel("solve seconds", color="0.4")
    ax.legend(fontsize=8, loc="lower right")
    ax.set_title("resolution ladder (paper Fig. 3)", fontsize=10)
    fig.tight_layout()
    return fig


def figures(ctx: RunContext, results: dict[str, MethodResult]) -> dict[str, Figure]:
    arm = kinematics(ctx.system_config, ctx.problem.dtype, ctx.problem.device)
    obs = obstacles(ctx.system_config, ctx.problem.dtype, ctx.problem.device)
    if obs is None or arm.world_dim != 2:
        raise ValueError("the planar_arm figures need a planar arm (2-D goal) and at least one obstacle")
    with torch.no_grad():
        figs = {
            "arm_world_and_landscape": world_and_landscape(ctx, arm, obs, results),
            "arm_trajectories": trajectory_frames(ctx, arm, obs, results),
        }
        if ctx.resolutions and any(not r.get("diverged") for r in ctx.resolutions):
            figs["arm_resolutions"] = resolutions_plot(ctx, results)
    return figs
