"""The frictionless cart-pole (Tedrake, Underactuated Robotics, ch. 3): a 4-D swing-up with a force on the cart.

A cart of mass m_c on a horizontal track carries a pole of length l with a point mass m_p at its tip. Angle
convention: theta = 0 is upright, theta = +-pi hangs down, and a positive theta tilts the tip towards +x
(tip at (x + l sin theta, l cos theta)). Tedrake's angle (0 hanging down) is pi - theta.

Notation: state (x, theta, xdot, thetadot): (B, 4), u = f the force on the cart: (B, 1).

    D      = m_c + m_p sin^2 theta
    a(x)   = (xdot, thetadot,
              m_p sin theta (l thetadot^2 - g cos theta) / D,
              (-m_p l thetadot^2 sin theta cos theta + (m_c + m_p) g sin theta) / (l D))        (B, 4)
    b(x)   = (0, 0, 1 / D, -cos theta / (l D))'                                             (B, 4, 1)
    g(x)   = -wall_weight [exp(-((x + track + offset) / width)^2) + exp(-((x - track - offset) / width)^2)]
    g_T(x) = -w_x x^2 - 2 w_theta (1 - cos theta) - w_xdot xdot^2 - w_thetadot thetadot^2
    cost   1/2 q f^2

g is rewards.BoundaryPenalty on the cart position: a smooth wall just outside the track |x| <= track. The
terminal reward measures the angle periodically, 2 (1 - cos theta) = 4 sin^2(theta / 2), which is theta^2 near
upright (so w_theta is the quadratic weight there) and smooth everywhere: theta = 2 pi is as upright as 0, and
the value has no kink at the hanging position beyond the one the swing direction makes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ..problem import Problem
from ..rewards import BoundaryPenalty

__all__ = ["Config", "build", "wrap_angle", "summarize"]

# A trajectory counts as swung up when it ends within these of upright and at rest (summarize).
UPRIGHT_ANGLE = 0.2  # rad
UPRIGHT_SPEED = 1.0  # rad/s


@dataclass
class Config:
    """The ``problem:`` block of a cart-pole config (theta = 0 upright; the control is the force on the cart)."""

    cart_mass: float = 1.0
    """m_c, > 0"""
    pole_mass: float = 0.1
    """m_p, a point mass at the tip of the pole, > 0"""
    length: float = 0.5
    """l, > 0"""
    gravity: float = 9.81
    """g"""
    control_cost: float = 0.1
    """q, > 0: the cost 1/2 q f^2"""
    track: float = 2.4
    """the track |x| <= track, > 0, held by a smooth wall in the state reward"""
    wall_offset: float = 0.1
    """the wall bumps' centres lie at +-(track + wall_offset)"""
    wall_width: float = 0.2
    """the state reward -wall_weight [exp(-((x + track + wall_offset)/wall_width)^2) + exp(-((x - track -
    wall_offset)/wall_width)^2)]"""
    wall_weight: float = 100.0
    """the walls' weight in that reward, per second"""
    position_weight: float = 1.0
    """w_x >= 0: the terminal reward -position_weight x^2 - 2 angle_weight (1 - cos theta) - velocity_weight
    xdot^2 - angular_velocity_weight thetadot^2, periodic in theta"""
    angle_weight: float = 10.0
    """w_theta >= 0: 2 (1 - cos theta) is theta^2 near upright, and hanging still costs 4 angle_weight"""
    velocity_weight: float = 1.0
    """w_xdot >= 0"""
    angular_velocity_weight: float = 1.0
    """w_thetadot >= 0"""
    horizon: float = 3.0
    """T, seconds"""
    dt: float = 0.01
    """the time step; T/dt must be an integer"""
    discount: float | None = None
    """the discount time constant tau (rewards weighted by e^(-t/tau)), > 0; `null`: no discounting"""


def build(config: Config, dtype=torch.float64, device="cpu") -> Problem:
    for key in ("cart_mass", "pole_mass", "length", "control_cost", "track"):
        if getattr(config, key) <= 0:
            raise ValueError(f"problem.{key} must be positive, got {getattr(config, key)}")
    weights = ("position_weight", "angle_weight", "velocity_weight", "angular_velocity_weight")
    if any(getattr(config, key) < 0 for key in weights):
        raise ValueError(f"problem.{', problem.'.join(weights)} must be >= 0 (they are penalties)")
    f = dict(dtype=dtype, device=device)
    mc, mp, length, g = config.cart_mass, config.pole_mass, config.length, config.gravity
    wall = BoundaryPenalty(
        torch.tensor([-config.track], **f),
        torch.tensor([config.track], **f),
        config.wall_offset,
        config.wall_width,
        config.wall_weight,
    )

    def drift(x: Tensor) -> Tensor:
        s, c, xdot, w = torch.sin(x[:, 1]), torch.cos(x[:, 1]), x[:, 2], x[:, 3]
        D = mc + mp * s * s
        return torch.stack(
            [
                xdot,
                w,
                mp * s * (length * w * w - g * c) / D,
                (-mp * length * w * w * s * c + (mc + mp) * g * s) / (length * D),
            ],
            dim=-1,
        )

    def control_matrix(x: Tensor) -> Tensor:
        s, c = torch.sin(x[:, 1]), torch.cos(x[:, 1])
        D = mc + mp * s * s
        zero = torch.zeros_like(s)
        return torch.stack([zero, zero, 1.0 / D, -c / (length * D)], dim=-1).unsqueeze(-1)

    def terminal_reward(x: Tensor) -> Tensor:
        # Products, not ``** 2``: forward-mode AD takes a slow path for a Python-scalar pow.
        pos, vel, w = x[:, 0], x[:, 2], x[:, 3]
        return -(
            config.position_weight * pos * pos
            + 2.0 * config.angle_weight * (1.0 - torch.cos(x[:, 1]))
            + config.velocity_weight * vel * vel
            + config.angular_velocity_weight * w * w
        )

    return Problem(
        state_dim=4,
        drift=drift,
        control_matrix=control_matrix,
        control_cost=torch.tensor([[config.control_cost]], **f),
        state_reward=lambda t, x: wall(x[:, :1]),
        terminal_reward=terminal_reward,
        horizon=config.horizon,
        dt=config.dt,
        discount=config.discount,
        name="cartpole",
    )


def wrap_angle(theta: Tensor) -> Tensor:
    """theta mapped to [-pi, pi): the distance from upright."""
    return torch.remainder(theta + math.pi, 2 * math.pi) - math.pi


def summarize(config: Config, problem: Problem, evaluation) -> dict[str, float]:
    """Swing-up and track statistics of evaluated trajectories (the runner's system hook).

    upright_fraction: share of trajectories ending within UPRIGHT_ANGLE of upright (any multiple of 2 pi) and
    UPRIGHT_SPEED of rest; off_track_fraction: share whose cart leaves |x| <= track at some step;
    max_abs_position: the largest |x| reached.
    """
    states = evaluation.trajectories.states  # (N+1, B, 4)
    end = states[-1]
    upright = (wrap_angle(end[:, 1]).abs() < UPRIGHT_ANGLE) & (end[:, 3].abs() < UPRIGHT_SPEED)
    reach = states[..., 0].abs().amax(0)
    return {
        "upright_fraction": float(upright.to(states.dtype).mean()),
        "off_track_fraction": float((reach > config.track).to(states.dtype).mean()),
        "max_abs_position": float(reach.max()),
    }
