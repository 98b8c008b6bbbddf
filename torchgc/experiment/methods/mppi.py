"""MPPI (torchgc.baselines.mppi, ``pytorch-mppi``) as a reported method: a receding-horizon controller run
inside the common simulator over every start (and Monte-Carlo draw) in one batch.

MPPI plans while it is simulated, so it has no separate solve: ``solve_seconds`` is the time of its updates,
``eval_seconds`` the whole simulation including them.
"""

from __future__ import annotations

import dataclasses

from ...baselines.mppi import MPPIController, MPPISettings
from ...rollout import evaluate
from ..config import ConfigError, copied_fields, settings_error
from ..context import MethodResult, RunContext

# The options are MPPISettings' fields (one source of names, defaults and docstrings).
Config = dataclasses.make_dataclass("Config", copied_fields(MPPISettings), namespace={"__module__": __name__})


def _settings(config) -> MPPISettings:
    options = dataclasses.asdict(config)
    try:
        return MPPISettings(**options)
    except ValueError as e:
        raise settings_error(e, list(options), "methods.mppi") from None


def check(ctx: RunContext, config) -> None:
    """Before any work (experiment/validate.py): the settings, named by their keys."""
    _settings(config)


def run(ctx: RunContext, config) -> MethodResult:
    settings = _settings(config)
    try:
        controller = MPPIController(ctx.problem, settings)
    except ImportError as e:
        raise ConfigError(f"config key 'methods.mppi': needs the mppi extra (pip install -e '.[mppi]'): {e}") from None
    ev = evaluate(ctx.problem, controller, ctx.starts, ctx.samples, ctx.seed)
    metrics = {
        "avg_reward": ev.avg_reward,
        "stderr": ev.stderr,
        "solve_seconds": controller.seconds,
        "eval_seconds": ev.seconds,
        "settings": dataclasses.asdict(settings),
    }
    return MethodResult(metrics, ev, controller)


__all__ = ["Config", "check", "run"]
