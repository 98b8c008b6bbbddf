"""The damped pendulum with a torque motor (paper VII-C, scenario C): minimum-torque swing-up.

    M theta'' + m g l sin(theta) = tau - nu theta'          theta = 0 hangs down, theta = pi is upright

Notation: x = (theta, thetadot): (B, 2), u = tau: (B, 1).

    a(x)   = (thetadot, (-m g l sin(theta) - nu thetadot) / M)      (B, 2)
    b(x)   = (0, 1/M)'                                                (B, 2, 1)
    g(x)   = 0                                                        no state reward
    g_T(x) = -w_theta (goal - theta)^2 - w_speed thetadot^2          (B,)
    cost   1/2 q tau^2

The terminal reward is deliberately not periodic in theta (no angle wrapping): theta = -pi and theta = 3 pi
are different states, as in the paper. The paper prints ``+ thetadot^2``; the task asks for minimal terminal
speed, so the speed term is a penalty (docs/scenarios.md C).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._checks import scalar
from ..problem import Problem


@dataclass
class Config:
    """The ``problem:`` block of a pendulum config; the defaults are scenario C's."""

    inertia: float = 1.0
    """M, > 0"""
    mass: float = 1.0
    """m, > 0"""
    length: float = 1.0
    """l, > 0"""
    gravity: float = 9.81
    """g, >= 0"""
    friction: float = 0.4
    """nu, the viscous friction, >= 0"""
    control_cost: float = 1.0
    """q, > 0: the cost 1/2 q tau^2"""
    goal_angle: float = math.pi
    """the terminal reward's target angle (pi: upright)"""
    angle_weight: float = 5.0
    """w_theta >= 0: the terminal reward -angle_weight (goal_angle - theta)^2 (not periodic in theta)"""
    speed_weight: float = 1.0
    """w_speed >= 0: the terminal reward -speed_weight thetadot^2"""
    horizon: float = 2.0
    """T, seconds"""
    dt: float = 0.01
    """the time step; T/dt must be an integer"""
    discount: float | None = None
    """the discount time constant tau (rewards weighted by e^(-t/tau)), > 0; `null`: no discounting"""


def build(config: Config, dtype=torch.float64, device="cpu") -> Problem:
    scalar("problem.goal_angle", config.goal_angle)
    for key in ("inertia", "mass", "length", "control_cost"):  # physical sizes
        scalar(f"problem.{key}", getattr(config, key), 0.0)
    for key in ("gravity", "friction"):  # magnitudes: negative friction would feed energy in
        scalar(f"problem.{key}", getattr(config, key), 0.0, strict=False)
    for key in ("angle_weight", "speed_weight"):  # penalties
        scalar(f"problem.{key}", getattr(config, key), 0.0, strict=False)
    f = dict(dtype=dtype, device=device)
    torque = config.mass * config.gravity * config.length  # m g l
    b = torch.tensor([[0.0], [1.0 / config.inertia]], **f)

    def drift(x: torch.Tensor) -> torch.Tensor:
        theta, speed = x[:, 0], x[:, 1]
        return torch.stack([speed, (-torque * torch.sin(theta) - config.friction * speed) / config.inertia], dim=-1)

    def terminal_reward(x: torch.Tensor) -> torch.Tensor:
        # Products, not ``** 2``: under forward-mode AD a Python-scalar pow takes a slow decomposed path
        # (it dominated iLQR's derivative pass).
        error, speed = x[:, 0] - config.goal_angle, x[:, 1]
        return -config.angle_weight * error * error - config.speed_weight * speed * speed

    return Problem(
        state_dim=2,
        drift=drift,
        control_matrix=lambda x: b.expand(x.shape[0], 2, 1),
        control_cost=torch.tensor([[config.control_cost]], **f),
        state_reward=lambda t, x: x.new_zeros(x.shape[0]),
        terminal_reward=terminal_reward,
        horizon=config.horizon,
        dt=config.dt,
        discount=config.discount,
        name="pendulum",
    )
