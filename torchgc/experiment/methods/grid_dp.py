"""The grid dynamic-programming reference as a reported method (deterministic 2-D problems only).

Besides its own average reward it reports every earlier method's optimality gap against it,
``gap[name] = avg_reward(grid_dp) - avg_reward(name)`` (>= 0 when the DP is the better policy), so list it
last in ``methods:``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ...baselines.grid_dp import GridDP, solve_grid_dp
from ...problem import Problem
from ...rollout import evaluate
from ..config import ConfigError
from ..context import MethodResult, RunContext


@dataclass
class Config:
    """The keys of ``methods.grid_dp``."""

    n: list[int] | None = None
    """nodes per axis, at least 5 (a not-a-knot cubic spline); `null`: [121, 121]"""
    low: list[float] | None = None
    """the grid's lower corner, finite; `null`: the start grid's, padded by `margin`"""
    high: list[float] | None = None
    """the grid's upper corner, finite and above `low`; `null`: the start grid's, padded by `margin`"""
    margin: float = 0.1
    """padding on each side, as a fraction of the start grid's extent; >= 0"""
    iterations: int = 3
    """fixed-point refinements of the best candidate control; >= 0"""


def domain(ctx: RunContext, config: Config) -> tuple[list[float], list[float], list[int]]:
    """The DP grid: the configured corners, or the start grid's box padded by ``margin`` on each side."""
    starts = ctx.starts
    lo, hi = starts.min(0).values, starts.max(0).values
    pad = config.margin * (hi - lo)
    low = config.low if config.low is not None else (lo - pad).tolist()
    high = config.high if config.high is not None else (hi + pad).tolist()
    return list(low), list(high), list(config.n or [121, 121])


def check_options(ctx: RunContext, problem: Problem, config: Config, key: str = "methods.grid_dp") -> None:
    """The DP's needs: a deterministic 2-D ``problem``, 2 corners and node counts of at least 5 per axis (a
    not-a-knot cubic spline), margin and iterations >= 0, finite corners with high above low. Errors name the
    config key ``key``."""
    if problem.state_dim != 2 or problem.stochastic:
        raise ConfigError(
            f"config key '{key}': the grid DP reference needs a deterministic 2-D problem; "
            f"{ctx.cfg.problem.system!r} has state dimension {problem.state_dim}"
            + (" and noise" if problem.stochastic else "")
            + "; remove it from methods"
        )
    for name in ("n", "low", "high"):
        value = getattr(config, name)
        if value is not None and len(value) != 2:
            raise ConfigError(f"config key '{key}.{name}': needs 2 entries (one per state axis), got {value}")
    if config.n is not None and min(config.n) < 5:
        raise ConfigError(f"config key '{key}.n': needs at least 5 nodes per axis (cubic splines), got {config.n}")
    if not config.margin >= 0 or config.iterations < 0:
        raise ConfigError(
            f"config keys '{key}.margin' and '{key}.iterations' must be >= 0, "
            f"got {config.margin} and {config.iterations}"
        )
    low, high, _ = domain(ctx, config)
    if not all(math.isfinite(v) for v in (*low, *high)) or not all(h > lo for lo, h in zip(low, high)):
        raise ConfigError(
            f"config keys '{key}.low' and '{key}.high' (or '{key}.margin'): the grid's corners must be finite "
            f"with high above low on both axes, got low {low} and high {high}"
        )


def check(ctx: RunContext, config: Config) -> None:
    check_options(ctx, ctx.problem, config)


def solve(ctx: RunContext, problem: Problem, config: Config, key: str = "methods.grid_dp") -> tuple[GridDP, list]:
    """The DP of ``problem`` (the run's, or a variant of it) on the grid of ``config``; returns it and
    [low, high, n]. Errors name the config key ``key``."""
    check_options(ctx, problem, config, key)
    low, high, n = domain(ctx, config)
    try:
        return solve_grid_dp(problem, low, high, n, config.iterations), [low, high, n]
    except ValueError as e:
        raise ConfigError(f"config key '{key}': {e}") from None


def run(ctx: RunContext, config: Config) -> MethodResult:
    p = ctx.problem
    dp, (low, high, n) = solve(ctx, p, config)
    ev = evaluate(p, dp.policy, ctx.starts, ctx.samples, ctx.seed)
    box = [torch.tensor(bound, dtype=torch.float64) for bound in (low, high)]
    metrics = {
        "avg_reward": ev.avg_reward,
        "stderr": ev.stderr,
        "solve_seconds": dp.solve_seconds,
        "eval_seconds": ev.seconds,
        "grid": {"low": low, "high": high, "n": n},
        # extrapolated states: the reference is only as good as its grid covers the trajectories
        "outside_fraction": ev.outside_fraction(*box),
        "gap": {name: ev.avg_reward - r.metrics["avg_reward"] for name, r in ctx.results.items()},
    }
    return MethodResult(metrics, ev, dp.policy)
