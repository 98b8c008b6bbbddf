"""The control for a moving-obstacle problem solved as if every obstacle stayed at its t = 0 position,
evaluated on the real, moving problem: what ignoring the motion costs (systems with ``obstacles`` lines)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from ...rollout import evaluate
from ...systems import build_problem
from ..config import ConfigError, solver_settings
from ..context import MethodResult, RunContext


@dataclass
class Config:
    pass


def run(ctx: RunContext, config: Config) -> MethodResult:
    lines = getattr(ctx.system_config, "obstacles", None)
    if not lines or not any(line.velocity for line in lines):
        raise ConfigError("config key 'methods.frozen_obstacles': the problem has no moving obstacles")
    frozen_cfg = dataclasses.replace(
        ctx.system_config, obstacles=[dataclasses.replace(o, velocity=None) for o in lines]
    )
    frozen = build_problem(ctx.cfg.problem.system, frozen_cfg, ctx.problem.dtype, ctx.problem.device)
    # The main solve's basis and collocation points (imported here: the runner imports the methods).
    from ..runner import SOLVERS, basis_and_points

    basis, points = basis_and_points(ctx.cfg, ctx.problem.dtype, ctx.problem.device)
    solution = SOLVERS[ctx.cfg.solver.method](frozen, basis, points, solver_settings(ctx.cfg.solver), None)
    ev = evaluate(ctx.problem, solution.policy, ctx.starts, ctx.samples, ctx.seed)
    metrics = {
        "avg_reward": ev.avg_reward,
        "stderr": ev.stderr,
        "solve_seconds": solution.solve_seconds,
        "eval_seconds": ev.seconds,
    }
    return MethodResult(metrics, ev, solution.policy)
