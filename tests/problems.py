"""Test problems built in code (not from configs/, which may change): each with its basis and start grid.

Every builder takes the system Config's fields as keyword overrides, and ``grid`` (centres per axis).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, NamedTuple

import torch
from torch import Tensor

from torchgc import MixtureBasis, Problem, grid
from torchgc.systems import build_problem
from torchgc.systems import linear as linear_system
from torchgc.systems import pendulum as pendulum_system
from torchgc.systems import point_mass as point_mass_system

F64 = dict(dtype=torch.float64)


class Case(NamedTuple):
    config: Any  # the system Config
    problem: Problem
    basis: MixtureBasis
    starts: Tensor


def _case(system: str, config: Any, low, high, n: int, width: float, starts: Tensor) -> Case:
    """The problem, and n^d centres on [low, high] with precision width / h^2 per axis (h: the spacing)."""
    h = torch.tensor([(b - a) / (n - 1) for a, b in zip(low, high)], **F64)
    basis = MixtureBasis(grid(low, high, [n] * len(low), **F64), torch.diag(width / h**2))
    return Case(config, build_problem(system, config), basis, starts)


def integrator(terminal_reward, horizon: float, dt: float = 0.01) -> Problem:
    """dx/dt = u in 1-D, reward -1/2 u^2, the given terminal reward: the closed forms' test bed (a kinked value,
    a stiff closed loop)."""
    return Problem(
        state_dim=1,
        drift=torch.zeros_like,
        control_matrix=lambda x: torch.ones(x.shape[0], 1, 1, dtype=x.dtype, device=x.device),
        control_cost=torch.eye(1, **F64),
        state_reward=lambda t, x: torch.zeros_like(x[:, 0]),
        terminal_reward=terminal_reward,
        horizon=horizon,
        dt=dt,
    )


def lqr(grid_n: int = 9, **changes) -> Case:
    """A coupled 2-D linear-quadratic problem (a damped oscillator, rank-1 control)."""
    config = linear_system.Config(
        A=[[0.0, 1.0], [-1.0, -0.3]],
        B=[[0.0], [1.0]],
        Q=[[1.0, 0.0], [0.0, 0.5]],
        R=[[0.5]],
        Qf=[[4.0, 1.0], [1.0, 2.0]],
        horizon=2.0,
        dt=0.01,
    )
    config = dataclasses.replace(config, **changes)
    return _case("linear", config, [-2.0, -2.0], [2.0, 2.0], grid_n, 1.0, grid([-1.5, -1.5], [1.5, 1.5], [7, 7], **F64))


def bump_line(start, end=None, alpha: float = 150.0, velocity=None) -> point_mass_system.ObstacleLine:
    return point_mass_system.ObstacleLine(
        start=list(start), end=end and list(end), alpha=alpha, covariance=[[0.5, 0.0], [0.0, 0.5]], velocity=velocity
    )


U_OBSTACLE = [
    bump_line([5.5, -0.5], [5.5, 6.5]),
    bump_line([0.5, -0.5], [5.25, -0.5]),
    bump_line([0.5, 6.5], [5.25, 6.5]),
]


def point_mass(obstacles=None, grid_n: int = 13, **changes) -> Case:
    """A kinematic point mass on [-3, 9]^2 with the goal (8, 3), Lambda = 10 I, among ``obstacles`` (default:
    a sideways U of bumps opening towards -x1); the paper's kernel width S = I / 2.5 at 13 x 13."""
    config = point_mass_system.Config(
        goal=[8.0, 3.0],
        goal_weight=[[10.0, 0.0], [0.0, 10.0]],
        control_cost=[[1.0, 0.0], [0.0, 1.0]],
        obstacles=U_OBSTACLE if obstacles is None else obstacles,
        horizon=5.0,
        dt=0.01,
    )
    config = dataclasses.replace(config, **changes)
    low, high = [-3.0, -3.0], [9.0, 9.0]
    return _case("point_mass", config, low, high, grid_n, 0.4, grid(low, high, [13, 13], **F64))


def moving_wall(**changes) -> Case:
    """A wall at x1 = 3 with a gate (2 < x2 < 4) and one bump moving up it at 2.4 per second."""
    wall = [bump_line([3.0, -3.0], [3.0, 2.0]), bump_line([3.0, 4.0], [3.0, 9.0])]
    return point_mass(wall + [bump_line([3.0, -3.0], velocity=[0.0, 2.4])], **changes)


def pendulum(grid_n: int = 21, **changes) -> Case:
    """The damped pendulum swing-up on theta in [-pi, 3 pi], thetadot in [-5, 5] (theta = 0 hangs down)."""
    config = dataclasses.replace(pendulum_system.Config(horizon=2.0, dt=0.01), **changes)
    low, high = [-math.pi, -5.0], [3 * math.pi, 5.0]
    return _case("pendulum", config, low, high, grid_n, 1.8, grid(low, high, [21, 21], **F64))
