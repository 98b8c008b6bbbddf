"""What the runner hands to every method and figure module."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import DictConfig
from torch import Tensor

from ..problem import Problem
from ..rollout import Evaluation
from ..solver import Solution


@dataclass
class MethodResult:
    """One method's outcome. ``metrics`` goes to metrics.json["methods"][name] and must hold avg_reward,
    solve_seconds and eval_seconds; ``evaluation`` and ``controller`` serve the figures."""

    metrics: dict[str, Any]
    evaluation: Evaluation | None = None
    controller: Callable[[Tensor, Tensor], Tensor] | None = None


@dataclass
class RunContext:
    cfg: DictConfig
    problem: Problem
    system_config: Any
    starts: Tensor
    samples: int
    seed: int
    solution: Solution | None = None  # None while the run's inputs are checked, before the solve
    run_dir: Path | None = None
    writer: Any = None
    results: dict[str, MethodResult] = field(default_factory=dict)
    resolutions: list[dict[str, Any]] = field(default_factory=list)
