"""Batched iLQR (torchgc.baselines.ilqr) as a reported method: one iLQR per start state, zero initial controls.

Both of its controllers are replayed by the common simulator: the open-loop controls (the headline
``avg_reward``, the paper's comparison: iLQR plans a control sequence per start) and the tracking law
u = u_n + K_n (x - x_n). On a deterministic problem the two coincide to rounding, since the replay retraces
the planned trajectory; with noise the feedback law is the fairer comparison and is reported beside it.

With ``refine: true`` a second iLQR starts from gradient collocation's closed-loop controls. It finds the
local optimum in GC's basin, so per start max(GC, iLQR, refined) is the best return known (an achieved return,
hence a bound the true optimum is at least as good as), and each method's gap to it is reported.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch

from ...baselines.ilqr import ILQRSettings, ilqr
from ...rollout import evaluate
from ..config import ConfigError, copied_fields, own_method, settings_error
from ..context import MethodResult, RunContext


@dataclass
class Replay:
    """The method's own keys; ILQRSettings' fields join them in Config."""

    headline: str = "open_loop"
    """which replay is `avg_reward`: `open_loop` (the planned controls) or `feedback` (the tracking law u = u_n +
    K_n (x - x_n)); both are reported"""
    refine: bool = False
    """`true`: also iLQR from gradient collocation's controls (a gradient-collocation scheme only), reporting the
    best known return per start and each method's gap to it"""


# The options: Replay's and ILQRSettings' fields (one source of names, defaults and docstrings).
Config = dataclasses.make_dataclass("Config", copied_fields(Replay, ILQRSettings), namespace={"__module__": __name__})

_CONTROLLERS = ("open_loop", "feedback")


def _settings(config) -> ILQRSettings:
    options = {f.name: getattr(config, f.name) for f in dataclasses.fields(ILQRSettings)}
    try:
        return ILQRSettings(**options)
    except ValueError as e:
        raise settings_error(e, list(options), "methods.ilqr") from None


def check(ctx: RunContext, config) -> None:
    if config.headline not in _CONTROLLERS:
        raise ConfigError(f"config key 'methods.ilqr.headline': must be one of {_CONTROLLERS}, got {config.headline!r}")
    _settings(config)
    if config.refine and own_method(ctx.cfg) != "gradient_collocation":
        raise ConfigError(
            "config key 'methods.ilqr.refine': starts from gradient collocation's controls, so it needs a "
            f"gradient-collocation scheme (solver.method: clamped or rusanov), got {ctx.cfg.solver.method!r}"
        )


def run(ctx: RunContext, config) -> MethodResult:
    settings = _settings(config)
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
    if config.refine:
        metrics.update(_refine(ctx, settings, headline.returns.mean(0)))
    controller = getattr(result, config.headline)()
    return MethodResult(metrics, headline, controller)


def _refine(ctx: RunContext, settings: ILQRSettings, ilqr_returns) -> dict:
    """iLQR warm-started from GC's controls; the best known return per start and each method's gap to it."""
    gc = ctx.results.get("gradient_collocation")
    if gc is None or gc.evaluation is None:
        raise ConfigError("config key 'methods.ilqr.refine': needs the gradient_collocation solution")
    B = ctx.starts.shape[0]
    refined = ilqr(ctx.problem, ctx.starts, settings, gc.evaluation.trajectories.controls[:, :B].clone())
    ev = evaluate(ctx.problem, refined.open_loop(), ctx.starts, ctx.samples, ctx.seed)
    gc_returns = gc.evaluation.returns.mean(0)
    best = torch.stack([gc_returns, ilqr_returns, ev.returns.mean(0)]).amax(0)
    return {
        "refined_from_gc_avg_reward": ev.avg_reward,
        "refined_from_gc_solve_seconds": refined.seconds,
        "best_known_avg_reward": float(best.mean()),
        "gap_to_best_known": {
            "gradient_collocation": float((best - gc_returns).mean()),
            "ilqr": float((best - ilqr_returns).mean()),
        },
    }


__all__ = ["Config", "run"]
