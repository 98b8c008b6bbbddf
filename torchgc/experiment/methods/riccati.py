"""The exact linear-quadratic answer as a reported method (system ``linear`` only)."""

from __future__ import annotations

import time
from dataclasses import dataclass

from ...baselines.riccati import linear_riccati_policy
from ...rollout import evaluate
from ...systems.linear import Config as LinearConfig
from ..config import ConfigError
from ..context import MethodResult, RunContext


@dataclass
class Config:
    """``methods.riccati`` has no keys."""


def check(ctx: RunContext, config: Config) -> None:
    if not isinstance(ctx.system_config, LinearConfig):
        raise ConfigError("config key 'methods.riccati': the Riccati solution exists for problem.system: linear only")


def run(ctx: RunContext, config: Config) -> MethodResult:
    begin = time.perf_counter()
    policy = linear_riccati_policy(ctx.problem, ctx.system_config)
    solve_seconds = time.perf_counter() - begin
    ev = evaluate(ctx.problem, policy, ctx.starts, ctx.samples, ctx.seed)
    metrics = {
        "avg_reward": ev.avg_reward,
        "stderr": ev.stderr,
        "solve_seconds": solve_seconds,
        "eval_seconds": ev.seconds,
    }
    return MethodResult(metrics, ev, policy)
