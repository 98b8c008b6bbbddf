"""Ready-made problems, found by name: a config's ``problem.system`` key maps to one entry of SYSTEMS.

Each entry is a module with ``Config`` (a dataclass: the keys of the config's ``problem`` block, each with a
one-line docstring under it, from which docs/CONFIG.md's tables are made) and
``build(config, dtype, device) -> Problem``, and optionally ``well_posed(config)``: what a run demands beyond
a valid problem (ValueError naming the key otherwise).
"""

from __future__ import annotations

import importlib
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from .._structured import SchemaError, to_dataclass
from ..policy import FeedbackPolicy, load_policy
from ..problem import Problem

__all__ = ["SYSTEMS", "system_module", "system_config", "build_problem", "config_dict", "load_system_policy"]

# name -> module; modules are imported on first use so that, e.g., pytorch-kinematics loads only for the arm.
SYSTEMS: dict[str, str] = {
    "linear": "torchgc.systems.linear",
    "point_mass": "torchgc.systems.point_mass",
    "pendulum": "torchgc.systems.pendulum",
    "planar_arm": "torchgc.systems.planar_arm",
    "cartpole": "torchgc.systems.cartpole",
}


def system_module(name: str):
    """The module implementing system ``name``; an unknown name lists the known ones."""
    if name not in SYSTEMS:
        raise KeyError(f"unknown system {name!r}; known systems: {', '.join(sorted(SYSTEMS))}")
    return importlib.import_module(SYSTEMS[name])


def build_problem(name: str, config: Any, dtype: torch.dtype = torch.float64, device: Any = "cpu") -> Problem:
    """Build system ``name`` from ``config`` (its Config dataclass, or a mapping of its fields)."""
    return system_module(name).build(system_config(name, config), dtype=dtype, device=torch.device(device))


def system_config(name: str, config: Any) -> Any:
    """Validate ``config`` (a mapping, or the system's Config) against system ``name``'s Config schema.

    A typo or a wrong type raises an error naming the key, e.g. ``problem.gaol``.
    """
    module = system_module(name)
    if isinstance(config, module.Config):
        return config
    fields = OmegaConf.to_container(config) if isinstance(config, DictConfig) else dict(config)
    fields.pop("system", None)
    try:
        return to_dataclass(module.Config, fields, "problem")
    except SchemaError as e:
        raise SchemaError(e.key, f"{e.message} (system {name!r})") from None


def config_dict(config: Any) -> dict[str, Any]:
    """A plain dict of a system Config, for saving alongside a policy."""
    return asdict(config)


def load_system_policy(path: str | Path, map_location: Any = None) -> FeedbackPolicy:
    """``torchgc.load_policy`` for a file that names its system (a policy saved by train.py): b(x) is rebuilt
    from the registry, in the saved weights' dtype and device."""
    state = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or not state.get("system"):
        raise ValueError(f"load_system_policy: {path} names no system; use torchgc.load_policy(path, control_matrix)")
    system, q = state["system"], state["control_cost"]  # q: the dtype and device of every saved policy
    problem = build_problem(system["name"], system["config"], dtype=q.dtype, device=q.device)
    return load_policy(path, problem.control_matrix, map_location)
