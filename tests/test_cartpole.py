"""The cart-pole system: a(x) + b(x) f against the Euler-Lagrange equations of its Lagrangian (differentiated
by autograd, an independent derivation), energy conservation without force, the wall and terminal rewards'
closed forms, the shape contract and the config schema."""

import math
from types import SimpleNamespace

import pytest
import torch

from torchgc.systems import build_problem, system_config
from torchgc.systems.cartpole import Config, summarize, wrap_angle

CFG = Config(cart_mass=1.3, pole_mass=0.4, length=0.7, gravity=9.5)


def _states(n: int = 64, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    scale = torch.tensor([2.0, 2 * math.pi, 3.0, 8.0], dtype=dtype)
    return (2 * torch.rand(n, 4, generator=g, dtype=dtype) - 1) * scale


def _lagrangian(q: torch.Tensor, qdot: torch.Tensor) -> torch.Tensor:
    """Per row of q, qdot (B, 2): tip at (x + l sin theta, l cos theta), theta = 0 upright."""
    mc, mp, length, g = CFG.cart_mass, CFG.pole_mass, CFG.length, CFG.gravity
    tip_vx = qdot[:, 0] + length * torch.cos(q[:, 1]) * qdot[:, 1]
    tip_vy = -length * torch.sin(q[:, 1]) * qdot[:, 1]
    kinetic = 0.5 * mc * qdot[:, 0] ** 2 + 0.5 * mp * (tip_vx**2 + tip_vy**2)
    return kinetic - mp * g * length * torch.cos(q[:, 1])


def _euler_lagrange(state: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
    """(qdot, qddot) from M(q) qddot = dL/dq - (d^2 L / dqdot dq) qdot + (f, 0), M = d^2 L / dqdot^2, by autograd
    (the rows are independent, so derivatives of sums are per-row derivatives)."""
    q, qdot = state[:, :2].clone().requires_grad_(True), state[:, 2:].clone().requires_grad_(True)
    dq, dqdot = torch.autograd.grad(_lagrangian(q, qdot).sum(), (q, qdot), create_graph=True)
    rows = [torch.autograd.grad(dqdot[:, j].sum(), (qdot, q), retain_graph=True) for j in range(2)]
    mass = torch.stack([r[0] for r in rows], dim=1)  # (B, 2, 2): d^2 L / dqdot_j dqdot_k
    mixed = torch.stack([r[1] for r in rows], dim=1)  # (B, 2, 2): d^2 L / dqdot_j dq_k
    rhs = dq - (mixed @ qdot.unsqueeze(-1)).squeeze(-1) + torch.cat([force, torch.zeros_like(force)], dim=1)
    return torch.cat([qdot, torch.linalg.solve(mass, rhs)], dim=1).detach()


def test_dynamics_match_the_euler_lagrange_equations():
    p = build_problem("cartpole", CFG)
    x = _states()
    f = 5 * torch.randn(x.shape[0], 1, generator=torch.Generator().manual_seed(1), dtype=x.dtype)
    xdot = p.drift(x) + (p.control_matrix(x) @ f.unsqueeze(-1)).squeeze(-1)
    torch.testing.assert_close(xdot, _euler_lagrange(x, f), rtol=1e-12, atol=1e-12)


def test_energy_is_conserved_without_force():
    p = build_problem("cartpole", CFG)
    mc, mp, length, g = CFG.cart_mass, CFG.pole_mass, CFG.length, CFG.gravity

    def energy(x):
        tip_vx = x[:, 2] + length * torch.cos(x[:, 1]) * x[:, 3]
        tip_vy = -length * torch.sin(x[:, 1]) * x[:, 3]
        return 0.5 * mc * x[:, 2] ** 2 + 0.5 * mp * (tip_vx**2 + tip_vy**2) + mp * g * length * torch.cos(x[:, 1])

    x = _states(16) * 0.5
    e0, h = energy(x), 1e-3
    for _ in range(500):  # classical RK4 over 0.5 s: its error is far below the drift a wrong a(x) would cause
        k1 = p.drift(x)
        k2 = p.drift(x + 0.5 * h * k1)
        k3 = p.drift(x + 0.5 * h * k2)
        k4 = p.drift(x + h * k3)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    torch.testing.assert_close(energy(x), e0, rtol=0, atol=1e-9)


def test_wall_reward_closed_form():
    cfg = Config(track=2.4, wall_offset=0.1, wall_width=0.2, wall_weight=100.0)
    p = build_problem("cartpole", cfg)
    x = torch.zeros(5, 4, dtype=torch.float64)
    x[:, 0] = torch.tensor([0.0, 2.5, -2.5, 2.4, -1.0], dtype=torch.float64)
    g = p.state_reward(torch.zeros(5, dtype=torch.float64), x)
    bump = lambda c: math.exp(-(((c - 2.5) / 0.2) ** 2)) + math.exp(-(((c + 2.5) / 0.2) ** 2))
    expected = torch.tensor([-100 * bump(c) for c in (0.0, 2.5, -2.5, 2.4, -1.0)], dtype=torch.float64)
    torch.testing.assert_close(g, expected, rtol=1e-14, atol=0.0)
    assert g[1] < -99.99 and g[0] > -1e-50  # full weight on the wall's centre, nothing at the track's centre
    # Only the cart position counts.
    y = x.clone()
    y[:, 1:] = _states(5)[:, 1:]
    torch.testing.assert_close(p.state_reward(torch.zeros(5, dtype=torch.float64), y), g, rtol=0, atol=0)


def test_terminal_reward_closed_form_is_periodic_in_theta():
    cfg = Config(position_weight=2.0, angle_weight=10.0, velocity_weight=0.5, angular_velocity_weight=0.25)
    p = build_problem("cartpole", cfg)
    x = torch.tensor(
        [
            [0.0, 0.0, 0.0, 0.0],
            [0.0, math.pi, 0.0, 0.0],
            [0.0, -math.pi, 0.0, 0.0],
            [0.0, 2 * math.pi, 0.0, 0.0],
            [1.0, math.pi / 2, 2.0, -2.0],
        ],
        dtype=torch.float64,
    )
    expected = torch.tensor([0.0, -40.0, -40.0, 0.0, -2.0 - 20.0 - 2.0 - 1.0], dtype=torch.float64)
    torch.testing.assert_close(p.terminal_reward(x), expected, rtol=0, atol=1e-13)
    # Near upright the angle term is the quadratic -angle_weight theta^2.
    small = torch.tensor([[0.0, 1e-4, 0.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(p.terminal_reward(small), torch.tensor([-10.0 * 1e-8], dtype=torch.float64))


def test_wrap_angle():
    theta = torch.tensor([0.0, 2 * math.pi, -2 * math.pi + 0.1, math.pi - 0.1, 3 * math.pi - 0.1], dtype=torch.float64)
    torch.testing.assert_close(
        wrap_angle(theta), torch.tensor([0.0, 0.0, 0.1, math.pi - 0.1, math.pi - 0.1], dtype=torch.float64)
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shape_contract_and_dtype_follow_the_inputs(dtype):
    p = build_problem("cartpole", {}, dtype=dtype)
    p.check(_states(dtype=dtype))  # raises ProblemShapeError on any violation
    assert p.control_matrix(_states(5, dtype)).shape == (5, 4, 1)
    assert p.n_steps == 300 and p.control_dim == 1 and p.dtype == dtype


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match="problem.pole_mas"):
        system_config("cartpole", {"pole_mas": 0.1})
    with pytest.raises(ValueError, match="problem.length"):
        build_problem("cartpole", {"length": 0.0})


def test_summarize_counts_upright_ends_and_track_exits():
    p = build_problem("cartpole", {})
    states = torch.zeros(3, 3, 4, dtype=torch.float64)  # (N+1, B, 4)
    states[-1, 0] = torch.tensor([0.5, 2 * math.pi - 0.1, 0.0, 0.5])  # upright (a full turn on), slow
    states[-1, 1] = torch.tensor([0.0, 0.1, 0.0, 2.0])  # upright but spinning
    states[1, 2, 0] = -2.5  # leaves the track and comes back hanging
    states[:, 2, 1] = math.pi
    evaluation = SimpleNamespace(trajectories=SimpleNamespace(states=states))
    summary = summarize(Config(), p, evaluation)
    assert summary == {"upright_fraction": 1 / 3, "off_track_fraction": 1 / 3, "max_abs_position": 2.5}
