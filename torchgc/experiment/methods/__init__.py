"""Methods reported beside the main solution, found by name from a config's ``methods:`` mapping.

Each entry is a module with ``Config`` (a dataclass: the keys of ``methods.<name>:``, each with a one-line
docstring under it, from which docs/CONFIG.md's tables are made) and
``run(ctx: RunContext, config) -> MethodResult``, and optionally ``check(ctx, config)``: what can be checked
before the solve (``ctx.solution`` is still None), so that a bad entry stops the run before any work.
An entry whose options hold ``method: <registered name>`` runs that method under its own name, so that one
method can be reported twice with different options.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

from omegaconf import OmegaConf

from ..._structured import SchemaError, to_dataclass
from ..config import ConfigError
from ..context import MethodResult, RunContext

METHODS: dict[str, str] = {
    "riccati": "torchgc.experiment.methods.riccati",
    "ilqr": "torchgc.experiment.methods.ilqr",
    "mppi": "torchgc.experiment.methods.mppi",
    "potential_field": "torchgc.experiment.methods.potential_field",
    "grid_dp": "torchgc.experiment.methods.grid_dp",
    "frozen_obstacles": "torchgc.experiment.methods.frozen_obstacles",
}


def method_config(name: str, options: Any) -> tuple[str, Any, Any]:
    """The registered method, its module and the parsed Config of the entry ``methods.<name>: options``;
    ConfigError naming the key."""
    options = OmegaConf.to_container(options) if OmegaConf.is_config(options) else options
    if options is not None and not isinstance(options, dict):
        raise ConfigError(f"config key 'methods.{name}': the options must be a mapping, got {options!r}")
    options = dict(options or {})
    key = f"methods.{name}" + (".method" if "method" in options else "")
    method = options.pop("method", name)
    if not isinstance(method, str) or method not in METHODS:  # a mapping or list here is not hashable
        raise ConfigError(f"config key '{key}': unknown method {method!r}; known methods: {', '.join(sorted(METHODS))}")
    module = importlib.import_module(METHODS[method])
    try:
        return method, module, to_dataclass(module.Config, options, f"methods.{name}")
    except SchemaError as e:
        raise ConfigError(f"config key '{e.key}': {e.message}") from None


def _under_own_key(name: str, method: str, call: Callable[[], Any]) -> Any:
    """``call()``, with a ConfigError's key moved from the method's own name to the entry's (methods.<name>)."""
    try:
        return call()
    except ConfigError as e:
        if method == name:
            raise
        # The modules name their own keys (methods.<method>...); an aliased entry's key is methods.<name>.
        raise ConfigError(str(e).replace(f"'methods.{method}", f"'methods.{name}", 1)) from None


def check_method(name: str, options: Any, ctx: RunContext) -> None:
    """Everything about the entry that can be checked before any solve (its options, and the module's
    optional ``check(ctx, config)`` on the run's problem and starts); ConfigError naming the key."""
    method, module, config = method_config(name, options)
    check = getattr(module, "check", None)
    if check is not None:
        _under_own_key(name, method, lambda: check(ctx, config))


def run_method(name: str, options: Any, ctx: RunContext) -> MethodResult:
    check_method(name, options, ctx)
    method, module, config = method_config(name, options)
    return _under_own_key(name, method, lambda: module.run(ctx, config))
