"""The potential-field baseline as a reported method: the grid search over (w_o, w_g) and its winner.

Defaults are scenario A's grids (docs/scenarios.md): w_o in {0} U {10^(k/4): k = -12..8}, w_g in
{10^(k/4): k = -12..4}.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from ...baselines.potential_field import check_kinematic, search, weight_grid
from ..config import ConfigError
from ..context import MethodResult, RunContext
from ..tasks import config_map


@dataclass
class WeightGrid:
    """{0 if zero} U {10^(k / per_decade): k = low..high}."""

    low: int
    """the smallest exponent k"""
    high: int
    """the largest exponent k"""
    per_decade: int = 4
    """exponents per decade: the weights 10^(k / per_decade)"""
    zero: bool = False
    """also the weight 0"""


@dataclass
class Config:
    """The keys of ``methods.potential_field``: the grids of (w_o, w_g) searched, and how the search runs."""

    obstacle_weights: WeightGrid = field(default_factory=lambda: WeightGrid(-12, 8, 4, zero=True))
    """the obstacle weights w_o searched (scenario A's by default)"""
    goal_weights: WeightGrid = field(default_factory=lambda: WeightGrid(-12, 4, 4))
    """the goal weights w_g searched (scenario A's by default)"""
    max_rows: int = 4096
    """trajectories simulated at once: chunks of whole weight pairs; >= 1"""
    search_samples: int | None = None
    """Monte-Carlo draws per start in the search of a stochastic problem, >= 1 (the search costs as many
    evaluations as there are weight pairs); `null`: `evaluation.samples`, with which the winner is always
    reported"""
    ray: bool = False
    """`true`: each chunk is a Ray task (experiment.tasks.map_runs), on a local instance or the cluster of
    `train.py --ray-address`, with the same numbers; in this process when Ray is not installed. Ray's start-up
    takes seconds: it pays for searches that take minutes (the arm's full search)"""


def _grids(ctx: RunContext, config: Config) -> list:
    f = dict(dtype=ctx.starts.dtype, device=ctx.starts.device)
    try:
        return [
            weight_grid(g.low, g.high, g.per_decade, g.zero, **f)
            for g in (config.obstacle_weights, config.goal_weights)
        ]
    except ValueError as e:
        raise ConfigError(f"config block 'methods.potential_field': {e}") from None


def check(ctx: RunContext, config: Config) -> None:
    _grids(ctx, config)
    if config.max_rows < 1 or (config.search_samples is not None and config.search_samples < 1):
        raise ConfigError(
            "config keys 'methods.potential_field.max_rows' and '.search_samples' must be >= 1 (search_samples: "
            f"or null), got {config.max_rows} and {config.search_samples}"
        )
    try:
        check_kinematic(ctx.problem, ctx.starts)
    except ValueError as e:
        raise ConfigError(f"config key 'methods.potential_field': {e}") from None


def run(ctx: RunContext, config: Config) -> MethodResult:
    grids = _grids(ctx, config)
    try:
        samples = config.search_samples or ctx.samples
        parallel = config_map("methods.potential_field.ray", ctx.cfg.threads) if config.ray else None
        result = search(ctx.problem, ctx.starts, *grids, samples, ctx.seed, config.max_rows, ctx.samples, parallel)
    except ValueError as e:
        raise ConfigError(f"config block 'methods.potential_field': {e}") from None
    metrics = {
        "avg_reward": result.avg_reward,
        "stderr": result.evaluation.stderr,
        "weights": {"obstacle": result.obstacle_weight, "goal": result.goal_weight},
        # The search is this method's solve: it is what choosing the controller costs.
        "solve_seconds": result.search_seconds,
        "eval_seconds": result.evaluation.seconds,
        "search": {
            "obstacle_weights": grids[0].tolist(),
            "goal_weights": grids[1].tolist(),
            "avg_rewards": result.avg_rewards.tolist(),  # [i][j]: obstacle_weights[i], goal_weights[j]
        },
    }
    return MethodResult(metrics, result.evaluation, result.controller)
