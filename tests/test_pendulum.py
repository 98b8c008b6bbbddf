"""The pendulum system (scenario C): drift derivatives against finite differences, the shape contract, the
terminal reward's signs and the config schema."""

import math

import pytest
import torch

from torchgc.derivatives import jet
from torchgc.systems import build_problem, system_config
from torchgc.systems.pendulum import Config


def _states(n: int = 64, dtype=torch.float64) -> torch.Tensor:
    g = torch.Generator().manual_seed(0)
    return torch.stack(
        [
            torch.empty(n, dtype=dtype).uniform_(-math.pi, 3 * math.pi, generator=g),
            5 * torch.randn(n, generator=g, dtype=dtype),
        ],
        dim=-1,
    )


def test_drift_matches_the_equation_of_motion():
    cfg = Config(inertia=2.0, mass=1.5, length=0.7, friction=0.3)
    p = build_problem("pendulum", cfg)
    x = _states()
    tau = torch.randn(x.shape[0], 1, dtype=x.dtype)
    xdot = p.drift(x) + (p.control_matrix(x) @ tau.unsqueeze(-1)).squeeze(-1)
    # M theta'' + m g l sin(theta) = tau - nu theta'
    residual = (
        cfg.inertia * xdot[:, 1]
        + cfg.mass * cfg.gravity * cfg.length * torch.sin(x[:, 0])
        - (tau[:, 0] - cfg.friction * x[:, 1])
    )
    torch.testing.assert_close(xdot[:, 0], x[:, 1], rtol=0, atol=0)
    torch.testing.assert_close(residual, torch.zeros_like(residual), rtol=0, atol=1e-13)


def test_drift_derivatives_match_finite_differences():
    p = build_problem("pendulum", {})
    x = _states()
    _, J, H = jet(p.drift, x, 2)
    eps = 1e-6
    for j in range(2):
        e = torch.zeros_like(x)
        e[:, j] = eps
        fd = (p.drift(x + e) - p.drift(x - e)) / (2 * eps)
        torch.testing.assert_close(J[..., j], fd, rtol=1e-8, atol=1e-8)
        fd2 = (jet(p.drift, x + e, 1)[1] - jet(p.drift, x - e, 1)[1]) / (2 * eps)
        torch.testing.assert_close(H[..., j], fd2, rtol=1e-6, atol=1e-6)


def test_terminal_reward_penalises_angle_error_and_speed_without_wrapping():
    p = build_problem("pendulum", {})
    x = torch.tensor([[math.pi, 0.0], [math.pi, 2.0], [math.pi, -2.0], [-math.pi, 0.0], [3 * math.pi, 0.0]])
    x = x.to(torch.float64)
    torch.testing.assert_close(
        p.terminal_reward(x),
        torch.tensor([0.0, -4.0, -4.0, -5 * (2 * math.pi) ** 2, -5 * (2 * math.pi) ** 2], dtype=torch.float64),
    )


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_shape_contract_and_dtype_follow_the_inputs(dtype):
    p = build_problem("pendulum", {}, dtype=dtype)
    p.check(_states(dtype=dtype))  # raises ProblemShapeError on any violation
    assert p.control_matrix(_states(5, dtype)).shape == (5, 2, 1)
    assert p.n_steps == 200 and p.control_dim == 1 and p.dtype == dtype


def test_config_typo_names_the_key():
    with pytest.raises(ValueError, match="problem.frictoin"):
        system_config("pendulum", {"frictoin": 0.4})
