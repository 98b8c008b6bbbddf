"""A kinematic point mass among Gaussian-bump obstacles (paper VII-A): a = 0, b = I, c = optional constant.

The state is the position, so the world points are the state itself (psi(x) = x, z = 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ..problem import Problem
from ..rewards import GaussianObstacles, QuadraticGoal, bump_line
from ..rollout import Evaluation

Matrix = list[list[float]]


@dataclass
class ObstacleLine:
    """Bumps from ``start`` to ``end`` every ``spacing`` (a single bump when ``end`` is null), all with the
    same ``alpha`` and ``covariance``, moving with ``velocity`` (null: static)."""

    start: list[float]
    alpha: float
    covariance: Matrix
    end: list[float] | None = None
    spacing: float = 0.25
    velocity: list[float] | None = None


@dataclass
class Config:
    goal: list[float]
    goal_weight: Matrix
    control_cost: Matrix
    obstacles: list[ObstacleLine] = field(default_factory=list)
    diffusion: Matrix | None = None
    horizon: float = 5.0
    dt: float = 0.01
    discount: float | None = None


def obstacles(config: Config, dtype=torch.float64, device="cpu") -> GaussianObstacles | None:
    """All bumps of the config's obstacle lines, or None without obstacles."""
    centres, alphas, covs, vels = [], [], [], []
    for i, line in enumerate(config.obstacles):
        try:
            points = bump_line(line.start, line.end, line.spacing)
        except ValueError as e:
            raise ValueError(f"problem.obstacles[{i}]: {e}") from None
        centres += points
        alphas += [line.alpha] * len(points)
        covs += [line.covariance] * len(points)
        vels += [line.velocity or [0.0] * len(line.start)] * len(points)
    if not centres:
        return None
    f = dict(dtype=dtype, device=device)
    v = torch.tensor(vels, **f)
    return GaussianObstacles(
        torch.tensor(centres, **f), torch.tensor(alphas, **f), torch.tensor(covs, **f), v if (v != 0).any() else None
    )


REACH_RADIUS = 0.5  # issue 3's criterion: a trajectory reaches the goal when it ends this close to x*


def touching(config: Config, states: Tensor, dt: float, steps_per_chunk: int = 64) -> Tensor:
    """(B,) bool: the trajectory enters some bump's unit ellipse (p - mu_i(t))' Sigma_i^-1 (p - mu_i(t)) < 1
    at one of its states (N+1, B, d), the states at t_n = n dt. Chunked over time to bound memory."""
    obs = obstacles(config, states.dtype, states.device)
    hit = torch.zeros(states.shape[1], dtype=torch.bool, device=states.device)
    if obs is None:
        return hit
    for first in range(0, states.shape[0], steps_per_chunk):
        chunk = states[first : first + steps_per_chunk]
        n, B, d = chunk.shape
        t = (first + torch.arange(n, dtype=states.dtype, device=states.device)).repeat_interleave(B) * dt
        inside = obs.bumps(t, chunk.reshape(n * B, 1, d)) > math.exp(-1.0)  # (n B, 1, bumps)
        hit |= inside.reshape(n, B, -1).any(-1).any(0)
    return hit


def summarize(config: Config, problem: Problem, evaluation: Evaluation) -> dict[str, float | int]:
    """Per-method metrics for the runner: trajectories that end within REACH_RADIUS of the goal, and those
    that pass through an obstacle (enter a bump's unit ellipse)."""
    final = evaluation.final_states
    distance = (final - torch.tensor(config.goal, dtype=final.dtype, device=final.device)).norm(dim=1)
    return {
        "n_reached": int((distance < REACH_RADIUS).sum()),
        "n_trajectories": final.shape[0],
        "reach_radius": REACH_RADIUS,
        "max_final_distance": float(distance.max()),
        "n_touching_obstacle": int(touching(config, evaluation.trajectories.states, problem.dt).sum()),
    }


def build(config: Config, dtype=torch.float64, device="cpu") -> Problem:
    f = dict(dtype=dtype, device=device)
    d = len(config.goal)
    goal = QuadraticGoal(torch.tensor(config.goal, **f), torch.tensor(config.goal_weight, **f))
    obs = obstacles(config, dtype, device)
    eye = torch.eye(d, **f)
    C = None if config.diffusion is None else torch.tensor(config.diffusion, **f)
    if C is not None and (C.ndim != 2 or C.shape[0] != d):
        raise ValueError(f"problem.diffusion must be a {d}xk matrix, got shape {tuple(C.shape)}")
    return Problem(
        state_dim=d,
        drift=torch.zeros_like,
        control_matrix=lambda x: eye.expand(x.shape[0], d, d),
        control_cost=torch.tensor(config.control_cost, **f),
        state_reward=(lambda t, x: obs(t, x[:, None, :]))
        if obs is not None
        else (lambda t, x: x.new_zeros(x.shape[0])),
        terminal_reward=goal,
        diffusion=None if C is None else (lambda x: C.expand(x.shape[0], *C.shape)),
        horizon=config.horizon,
        dt=config.dt,
        discount=config.discount,
        reward_depends_on_time=obs is not None and obs.moving,
        name="point_mass",
    )
