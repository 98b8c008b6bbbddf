"""Batched iLQR (torchgc.baselines.ilqr) as a reported method: one iLQR per start state, zero initial controls.

Both of its controllers are replayed by the common simulator: the open-loop controls (the headline
``avg_reward``, the paper's comparison: iLQR plans a control sequence per start) and the tracking law
u = u_n + K_n (x - x_n). On a deterministic problem the two coincide to rounding, since the replay retraces
the planned trajectory; with noise the feedback law is the fairer comparison and is reported beside it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import field

from ...baselines.ilqr import ILQRSettings, ilqr
from ...rollout import evaluate
from ..config import ConfigError
from ..context import MethodResult, RunContext

# The options are ILQRSettings' fields (one source of names and defaults) plus the headline controller.
Config = dataclasses.make_dataclass(
    "Config",
    [("headline", str, field(default="open_loop"))]
    + [(f.name, f.type, field(default=f.default)) for f in dataclasses.fields(ILQRSettings)],
)

_CONTROLLERS = ("open_loop", "feedback")


def run(ctx: RunContext, config) -> MethodResult:
    if config.headline not in _CONTROLLERS:
        raise ConfigError(f"config key 'methods.ilqr.headline': must be one of {_CONTROLLERS}, got {config.headline!r}")
    options = {f.name: getattr(config, f.name) for f in dataclasses.fields(ILQRSettings)}
    try:
        settings = ILQRSettings(**options)
    except ValueError as e:
        raise ConfigError(f"config block 'methods.ilqr': {e}") from None
    result = ilqr(ctx.problem, ctx.starts, settings)
    evaluations = {
        name: evaluate(ctx.problem, getattr(result, name)(), ctx.starts, ctx.samples, ctx.seed) for name in _CONTROLLERS
    }
    headline = evaluations[config.headline]
    for i, cost in enumerate(result.history):
        ctx.writer.add_scalar("ilqr/mean_cost", cost, i)
    metrics = {
        "avg_reward": headline.avg_reward,
        "stderr": headline.stderr,
        "headline": config.headline,
        "solve_seconds": result.seconds,
        "eval_seconds": headline.seconds,
        "iterations_mean": float(result.iterations.double().mean()),
        "iterations_max": int(result.iterations.max()),
        "converged_fraction": float(result.converged.double().mean()),
        "planned_avg_reward": float(-result.cost.mean()),
    }
    for name, ev in evaluations.items():
        metrics[f"avg_reward_{name}"] = ev.avg_reward
        metrics[f"eval_seconds_{name}"] = ev.seconds
    controller = getattr(result, config.headline)()
    return MethodResult(metrics, headline, controller)


__all__ = ["Config", "run"]
