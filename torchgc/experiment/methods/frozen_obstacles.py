"""The control for a moving-obstacle problem solved as if every obstacle stayed at its t = 0 position,
evaluated on the real, moving problem: what ignoring the motion costs (systems with ``obstacles`` lines).

``solver: main`` solves the frozen problem with the run's own solver, basis and collocation points;
``solver: grid_dp`` with the grid DP reference (2-D, deterministic), whose options ``grid_dp`` takes: what an
optimal policy that ignores the motion costs.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from ...rollout import evaluate
from ...systems import build_problem
from ..build import basis_and_points, solve_config
from ..config import ConfigError
from ..context import MethodResult, RunContext
from . import grid_dp


@dataclass
class Config:
    """The keys of ``methods.frozen_obstacles``."""

    solver: str = "main"
    """`main` (the run's own solver, basis and points) or `grid_dp` (the grid DP reference, an optimal policy that
    ignores the motion)"""
    grid_dp: grid_dp.Config = field(default_factory=grid_dp.Config)
    """that reference's keys (as `methods.grid_dp`'s), read with `solver: grid_dp`"""


def check(ctx: RunContext, config: Config) -> None:
    lines = getattr(ctx.system_config, "obstacles", None)
    if not lines or not any(line.velocity for line in lines):
        raise ConfigError("config key 'methods.frozen_obstacles': the problem has no moving obstacles")
    if config.solver not in ("main", "grid_dp"):
        raise ConfigError(f"config key 'methods.frozen_obstacles.solver': 'main' or 'grid_dp', got {config.solver!r}")
    if config.solver == "grid_dp":  # the frozen problem has the run's dimension and noise
        grid_dp.check_options(ctx, ctx.problem, config.grid_dp, "methods.frozen_obstacles.grid_dp")


def run(ctx: RunContext, config: Config) -> MethodResult:
    lines = ctx.system_config.obstacles
    frozen_cfg = dataclasses.replace(
        ctx.system_config, obstacles=[dataclasses.replace(o, velocity=None) for o in lines]
    )
    frozen = build_problem(ctx.cfg.problem.system, frozen_cfg, ctx.problem.dtype, ctx.problem.device)
    if config.solver == "grid_dp":
        dp, _ = grid_dp.solve(ctx, frozen, config.grid_dp, "methods.frozen_obstacles.grid_dp")
        policy, solve_seconds = dp.policy, dp.solve_seconds
    else:
        basis, points = basis_and_points(ctx.cfg, ctx.problem.dtype, ctx.problem.device)
        solution = solve_config(ctx.cfg, frozen, basis, points)
        policy, solve_seconds = solution.policy, solution.solve_seconds
    ev = evaluate(ctx.problem, policy, ctx.starts, ctx.samples, ctx.seed)
    metrics = {
        "avg_reward": ev.avg_reward,
        "stderr": ev.stderr,
        "solve_seconds": solve_seconds,
        "eval_seconds": ev.seconds,
    }
    return MethodResult(metrics, ev, policy)
