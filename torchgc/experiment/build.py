"""From a config to the library's objects: the basis and collocation points, and the configured solve."""

from __future__ import annotations

from collections.abc import Callable

import torch
from omegaconf import DictConfig, OmegaConf

from .._checks import matrix
from ..basis import MixtureBasis, grid
from ..problem import Problem
from ..rewards import smoothed
from ..solver import Solution, solve
from ..systems import system_module
from .config import ConfigError, solver_options

__all__ = ["config_grid", "basis_and_points", "solver_problem", "planning_problem", "solve_config"]


def config_grid(g: DictConfig, dtype, dev, n: int | None = None, key: str = "grid") -> torch.Tensor:
    """The points of a grid block ({low, high, grid}) at config key ``key``, or of an n^d grid over the same
    box; ConfigError naming the key for counts that are not whole numbers >= 1 or corners that are not finite."""
    counts = list(g.grid) if n is None else [n] * len(g.grid)
    try:
        return grid(list(g.low), list(g.high), counts, dtype=dtype, device=dev)
    except ValueError as e:
        raise ConfigError(f"config key {key!r}: {e}") from None


def basis_and_points(cfg: DictConfig, dtype, dev, n: int | None = None) -> tuple[MixtureBasis, torch.Tensor]:
    """The basis and collocation points of the solver block, or of an n^d grid for the sweep."""
    s = cfg.solver
    centres = config_grid(s.centres, dtype, dev, n, "solver.centres")
    d = centres.shape[1]
    try:
        precision = matrix("solver.precision", OmegaConf.to_container(s.precision), (d, d), dtype, dev, "positive")
    except ValueError as e:
        raise ConfigError(f"config key 'solver.precision': {str(e).removeprefix('solver.precision ')}") from None
    if n is not None and s.resolutions_scale_precision:
        # Keep the kernel width in proportion to the grid spacing: spacing scales as 1/(n - 1).
        scale = torch.tensor([(n - 1) / (g - 1) for g in s.centres.grid], dtype=dtype, device=dev)
        precision = precision * scale[:, None] * scale[None, :]
    if s.collocation_points is None or n is not None:
        points = centres
    else:
        points = config_grid(s.collocation_points, dtype, dev, key="solver.collocation_points")
    try:
        return MixtureBasis(centres, precision, truncation=s.truncation), points
    except ValueError as e:  # the precision and grids are checked above: what is left is the truncation
        raise ConfigError(f"config key 'solver.truncation': {str(e).removeprefix('MixtureBasis: ')}") from None


def solver_problem(cfg: DictConfig, problem: Problem) -> Problem:
    """The problem the solver block solves: ``problem`` with its state reward filtered when
    solver.reward_smoothing is set (policies are evaluated on ``problem`` itself)."""
    s = cfg.solver
    if s.reward_smoothing is None:
        return problem
    try:
        return smoothed(problem, list(s.reward_smoothing), s.reward_smoothing_nodes)
    except ValueError as e:
        raise ConfigError(f"config key 'solver.reward_smoothing': {e}") from None


def planning_problem(cfg: DictConfig, sys_cfg, problem: Problem) -> Problem:
    """The problem solver.refine plans on: the system's ``planning_problem`` hook where it has one (the arm's,
    with fewer world points), else ``problem``; policies are evaluated on ``problem`` itself."""
    hook = getattr(system_module(cfg.problem.system), "planning_problem", None)
    return problem if hook is None else hook(sys_cfg, problem)


def solve_config(
    cfg: DictConfig,
    problem: Problem,
    basis: MixtureBasis,
    points: torch.Tensor,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> Solution:
    """``torchgc.solve`` as the solver block says: its scheme and the scheme's options, on the problem with its
    reward filtered (solver.reward_smoothing), the policy clamped to the points' box (solver.clamp_to_domain)."""
    s = cfg.solver
    solution = solve(solver_problem(cfg, problem), basis, points, s.method, solver_options(s), callback)
    if s.clamp_to_domain:
        for policy in solution.policies:  # one per goal; solution.policy is the first
            policy.clamp_to(*solution.domain)
    return solution
