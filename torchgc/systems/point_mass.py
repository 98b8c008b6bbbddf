"""A kinematic point mass among Gaussian-bump obstacles (paper VII-A): a = 0, b = I, c = optional constant.

The state is the position, so the world points are the state itself (psi(x) = x, z = 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .._checks import matrix, scalar, vector
from ..problem import Problem
from ..rewards import GaussianObstacles, QuadraticGoal, bump_line

Matrix = list[list[float]]


@dataclass
class ObstacleLine:
    """Bumps from ``start`` to ``end`` every ``spacing`` (a single bump when ``end`` is null), all with the
    same ``alpha`` and ``covariance``, moving with ``velocity`` (null: static)."""

    start: list[float]
    """the first bump's centre mu, in world coordinates (`len(goal)` entries)"""
    alpha: float
    """each bump's weight, > 0: the state reward -alpha exp(-(x-mu)' covariance^-1 (x-mu))"""
    covariance: Matrix
    """each bump's covariance, symmetric positive definite, `len(goal)` x `len(goal)`"""
    end: list[float] | None = None
    """the last bump's centre (included); `null`: a single bump at `start`"""
    spacing: float = 0.25
    """the distance between neighbouring bumps along the line, > 0"""
    velocity: list[float] | None = None
    """the constant velocity of every bump of the line; `null`: static"""


@dataclass
class Config:
    """The ``problem:`` block of a point-mass config: dx = u dt (+ c dB), state = position."""

    goal: list[float]
    """x*, the goal position; its length is the state dimension d"""
    goal_weight: Matrix
    """Lambda, d x d symmetric positive semidefinite: the terminal reward -(x-x*)'Lambda(x-x*)"""
    control_cost: Matrix
    """q, d x d symmetric positive definite: the cost 1/2 u'qu"""
    obstacles: list[ObstacleLine] = field(default_factory=list)
    """lines of Gaussian bumps (`problem.obstacles[i]` below)"""
    diffusion: Matrix | None = None
    """c, a d x k matrix of additive noise, or `null`"""
    horizon: float = 5.0
    """T, seconds"""
    dt: float = 0.01
    """the time step; T/dt must be an integer"""
    discount: float | None = None
    """the discount time constant tau (rewards weighted by e^(-t/tau)), > 0; `null`: no discounting"""


def obstacles(config: Config, dtype=torch.float64, device="cpu") -> GaussianObstacles | None:
    """All bumps of the config's obstacle lines, or None without obstacles.

    The obstacles live in the goal's world: every start, end and velocity has len(goal) entries and every
    covariance is a symmetric positive definite len(goal) x len(goal) matrix.
    """
    w = len(config.goal)
    f = dict(dtype=dtype, device=device)
    centres, alphas, covs, vels = [], [], [], []
    for i, line in enumerate(config.obstacles):
        key = f"problem.obstacles[{i}]"
        vector(f"{key}.start", line.start, w, **f)
        if line.end is not None:
            vector(f"{key}.end", line.end, w, **f)
        if line.velocity is not None:
            vector(f"{key}.velocity", line.velocity, w, **f)
        scalar(f"{key}.alpha", line.alpha, 0.0)
        scalar(f"{key}.spacing", line.spacing, 0.0)
        matrix(f"{key}.covariance", line.covariance, (w, w), definite="positive", **f)
        try:
            points = bump_line(line.start, line.end, line.spacing)
        except ValueError as e:
            raise ValueError(f"{key}: {e}") from None
        centres += points
        alphas += [line.alpha] * len(points)
        covs += [line.covariance] * len(points)
        vels += [line.velocity or [0.0] * w] * len(points)
    if not centres:
        return None
    v = torch.tensor(vels, **f)
    return GaussianObstacles(
        torch.tensor(centres, **f), torch.tensor(alphas, **f), torch.tensor(covs, **f), v if (v != 0).any() else None
    )


def goal_terms(config: Config, d: int, dtype, device) -> tuple[QuadraticGoal, torch.Tensor]:
    """The terminal reward -(psi - x*)' Lambda (psi - x*) of ``goal`` and ``goal_weight`` (Lambda symmetric
    positive semidefinite: a penalty), and the (d, d) control cost (symmetric positive definite)."""
    f = dict(dtype=dtype, device=device)
    goal = vector("problem.goal", config.goal, None, **f)
    w = goal.shape[0]
    if len(config.goal_weight) != w:
        raise ValueError(
            f"problem.goal has {w} entries but problem.goal_weight has {len(config.goal_weight)} rows; a goal "
            "and its weight matrix must have the same size"
        )
    weight = matrix("problem.goal_weight", config.goal_weight, (w, w), definite="semidefinite", **f)
    q = matrix("problem.control_cost", config.control_cost, (d, d), definite="positive", **f)
    return QuadraticGoal(goal, weight), q


def build(config: Config, dtype=torch.float64, device="cpu") -> Problem:
    f = dict(dtype=dtype, device=device)
    d = len(config.goal)
    goal, q = goal_terms(config, d, dtype, device)
    obs = obstacles(config, dtype, device)
    eye = torch.eye(d, **f)
    C = None if config.diffusion is None else matrix("problem.diffusion", config.diffusion, (d, None), **f)
    return Problem(
        state_dim=d,
        drift=torch.zeros_like,
        control_matrix=lambda x: eye.expand(x.shape[0], d, d),
        control_cost=q,
        state_reward=(lambda t, x: obs(t, x[:, None, :]))
        if obs is not None
        else (lambda t, x: x.new_zeros(x.shape[0])),
        terminal_reward=goal,
        diffusion=None if C is None else (lambda x: C.expand(x.shape[0], *C.shape)),
        horizon=config.horizon,
        dt=config.dt,
        discount=config.discount,
        reward_depends_on_time=obs is not None and obs.moving,
        state_reward_gradient=(lambda t, x: obs.gradient(t, x[:, None, :])[:, 0])
        if obs is not None
        else (lambda t, x: torch.zeros_like(x)),
        terminal_reward_gradient=goal.gradient,
        state_reward_derivatives=(lambda t, x: tuple(v[:, 0] for v in obs.derivatives(t, x[:, None, :])))
        if obs is not None
        else (lambda t, x: (torch.zeros_like(x), x.new_zeros(x.shape[0], d, d))),
        name="point_mass",
    )


def summarize(config: Config, problem: Problem, evaluation) -> dict[str, float]:
    """Goal and obstacle statistics of evaluated trajectories (every Monte-Carlo draw counts).

    reached_fraction: share of trajectories ending within 0.5 of the goal. A trajectory touches a bump when
    it comes within one standard deviation (sqrt of the largest eigenvalue of Sigma) of its centre at that
    time. Trajectories that start inside a bump touch it whatever the policy does, so the clearance figures
    count only the others: touch_fraction, min_obstacle_distance, and for moving bumps
    min_moving_obstacle_distance and moving_touch_fraction.
    """
    states = evaluation.trajectories.states  # (N+1, B, d)
    goal = torch.tensor(config.goal, dtype=states.dtype, device=states.device)
    out = {"reached_fraction": float(((states[-1] - goal).norm(dim=-1) < 0.5).to(states.dtype).mean())}
    obs = obstacles(config, states.dtype, states.device)
    if obs is None:
        return out
    radius = torch.linalg.eigvalsh(torch.linalg.inv(obs.precisions)).amax(-1).sqrt()  # (n,)
    moving = (obs.velocities != 0).any(-1) if obs.velocities is not None else torch.zeros_like(radius, dtype=bool)
    B = states.shape[1]
    nearest = states.new_full((B, 2), float("inf"))  # (all bumps, moving bumps)
    touched = torch.zeros(B, 2, dtype=torch.bool, device=states.device)
    for n in range(states.shape[0]):  # one time at a time keeps memory at (B, n_obstacles)
        t = states.new_full((B,), n * problem.dt)
        dist = (states[n][:, None, :] - obs.centres_at(t)).norm(dim=-1)
        inside = dist < radius
        if n == 0:
            clear_start = ~inside.any(-1)
        far = torch.where(moving, dist, torch.inf)
        nearest = torch.minimum(nearest, torch.stack([dist.amin(-1), far.amin(-1)], -1))
        touched |= torch.stack([inside.any(-1), (inside & moving).any(-1)], -1)
    out["starts_inside_obstacles"] = float((~clear_start).to(states.dtype).mean())
    out["min_obstacle_distance"] = float(nearest[clear_start, 0].min())
    out["touch_fraction"] = float(touched[clear_start, 0].to(states.dtype).mean())
    if moving.any():
        out["min_moving_obstacle_distance"] = float(nearest[clear_start, 1].min())
        out["moving_touch_fraction"] = float(touched[clear_start, 1].to(states.dtype).mean())
    return out
