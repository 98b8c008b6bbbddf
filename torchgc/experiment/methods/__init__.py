"""Methods reported beside the main solution, found by name from a config's ``methods:`` mapping.

Each entry is a module with ``Config`` (a dataclass: the keys of ``methods.<name>:``) and
``run(ctx: RunContext, config) -> MethodResult``. An entry whose options hold ``method: <registered name>``
runs that method under its own name, so that one method can be reported twice with different options.
"""

from __future__ import annotations

import importlib
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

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


def run_method(name: str, options: Any, ctx: RunContext) -> MethodResult:
    options = OmegaConf.to_container(options) if OmegaConf.is_config(options) else dict(options or {})
    key = f"methods.{name}" + (".method" if "method" in options else "")
    method = options.pop("method", name)
    if method not in METHODS:
        raise ConfigError(f"config key '{key}': unknown method {method!r}; known methods: {', '.join(sorted(METHODS))}")
    module = importlib.import_module(METHODS[method])
    try:
        merged = OmegaConf.merge(OmegaConf.structured(module.Config), options)
        config = OmegaConf.to_object(merged)
    except OmegaConfBaseException as e:
        raise ConfigError(
            f"config key 'methods.{name}.{getattr(e, 'full_key', '')}': {str(e).splitlines()[0]}"
        ) from None
    try:
        return module.run(ctx, config)
    except ConfigError as e:
        if method == name:
            raise
        # The modules name their own keys (methods.<method>...); an aliased entry's key is methods.<name>.
        raise ConfigError(str(e).replace(f"'methods.{method}", f"'methods.{name}", 1)) from None
