"""Obstacle and goal rewards (eq. 11): values against the direct formula, derivatives against finite
differences, scenario A's bump count, and dtype following the input."""

from __future__ import annotations

import pytest
import torch

from torchgc import rewards
from torchgc.derivatives import jet
from torchgc.rewards import BoundaryPenalty, GaussianObstacles, QuadraticGoal, bump_line
from torchgc.systems import build_problem
from torchgc.systems.point_mass import obstacles as point_mass_obstacles

from . import problems

f64 = torch.float64


def random_obstacles(moving: bool, n: int = 5, w: int = 2, seed: int = 0) -> tuple[GaussianObstacles, torch.Tensor]:
    """Obstacles with full, anisotropic covariances (returned too) and, if ``moving``, random velocities."""
    g = torch.Generator().manual_seed(seed)
    L = torch.randn(n, w, w, generator=g, dtype=f64)
    covariances = L @ L.mT + 0.3 * torch.eye(w, dtype=f64)
    velocities = torch.randn(n, w, generator=g, dtype=f64) if moving else None
    centres, alphas = 3 * torch.randn(n, w, generator=g, dtype=f64), 1 + torch.rand(n, generator=g, dtype=f64)
    return GaussianObstacles(centres, alphas, covariances, velocities), covariances


def direct(obs: GaussianObstacles, covariances, t: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """eq. 11 written out: -sum_i alpha_i mean_j exp(-(p_j - mu_i(t))' Sigma_i^-1 (p_j - mu_i(t)))."""
    mu = obs.centres.expand(t.shape[0], *obs.centres.shape)  # (B, n, w)
    if obs.velocities is not None:
        mu = mu + t[:, None, None] * obs.velocities
    diff = points[:, :, None, :] - mu[:, None]
    q = torch.einsum("bzni,bzni->bzn", diff, torch.linalg.solve(covariances, diff[..., None]).squeeze(-1))
    return -(torch.exp(-q).mean(1) * obs.alphas).sum(-1)


@pytest.mark.parametrize("moving", [False, True])
def test_obstacle_values_match_the_direct_formula(moving):
    obs, covariances = random_obstacles(moving)
    g = torch.Generator().manual_seed(1)
    points = 3 * torch.randn(40, 7, 2, generator=g, dtype=f64)
    t = torch.rand(40, generator=g, dtype=f64) * 5
    value = obs(t, points)
    assert value.abs().max() > 0.1, "the test points must lie near the obstacles"
    torch.testing.assert_close(value, direct(obs, covariances, t, points), rtol=1e-12, atol=1e-13)
    assert obs.moving == moving


# 5 obstacles take the coefficient products, 2 the sum obstacle by obstacle (rewards._FEW)
@pytest.mark.parametrize("n", [5, 2])
@pytest.mark.parametrize("moving", [False, True])
def test_closed_form_gradients_match_reverse_mode(moving, n):
    obs, _ = random_obstacles(moving, n=n)
    g = torch.Generator().manual_seed(5)
    points = (3 * torch.randn(40, 7, 2, generator=g, dtype=f64)).requires_grad_(True)
    t = torch.rand(40, generator=g, dtype=f64) * 5
    (reference,) = torch.autograd.grad(obs(t, points).sum(), points)
    assert reference.abs().max() > 0.1
    torch.testing.assert_close(obs.gradient(t, points.detach()), reference, rtol=1e-10, atol=1e-12)
    weight = torch.tensor([[3.0, 1.0], [0.5, 2.0]], dtype=f64)  # not symmetric: both halves count
    goal = QuadraticGoal(torch.tensor([1.0, -2.0], dtype=f64), weight)
    ends = points[:, 0].detach().requires_grad_(True)
    (reference,) = torch.autograd.grad(goal(ends).sum(), ends)
    torch.testing.assert_close(goal.gradient(ends.detach()), reference, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n", [5, 2])
@pytest.mark.parametrize("moving", [False, True])
@pytest.mark.parametrize("w", [2, 3])
def test_closed_form_hessian_matches_forward_over_reverse_mode(moving, w, n):
    obs, _ = random_obstacles(moving, n=n, w=w)
    g = torch.Generator().manual_seed(6)
    points = 3 * torch.randn(30, 2, w, generator=g, dtype=f64)
    t = torch.rand(30, generator=g, dtype=f64) * 5
    # per point j: the Hessian of g in p_j, by autograd of the closed-form gradient (checked above)
    reference = torch.stack(
        [
            torch.autograd.functional.jacobian(lambda p, b=b: obs.gradient(t[b : b + 1], p[None])[0], points[b])
            .diagonal(dim1=0, dim2=2)
            .movedim(-1, 0)
            for b in range(points.shape[0])
        ]
    )  # (B, z, w, w)
    assert reference.abs().max() > 0.1
    gradient, hessian = obs.derivatives(t, points)  # both from one evaluation of the bumps
    torch.testing.assert_close(hessian, reference, rtol=1e-10, atol=1e-11)
    torch.testing.assert_close(gradient, obs.gradient(t, points), rtol=0, atol=0)


@pytest.mark.parametrize("moving", [False, True])
def test_obstacle_by_obstacle_derivatives_equal_the_coefficient_products(moving, monkeypatch):
    """Both ways of summing the derivatives over the obstacles (rewards._FEW picks one by the count)."""
    obs, _ = random_obstacles(moving, n=3, w=3)
    g = torch.Generator().manual_seed(7)
    near = obs.centres[torch.randint(3, (20, 4), generator=g)]  # (20, 4, 3): beside the centres
    points, t = near + 0.5 * torch.randn(20, 4, 3, generator=g, dtype=f64), torch.rand(20, generator=g, dtype=f64)
    results = []
    for few in (0, 3):
        monkeypatch.setattr(rewards, "_FEW", few)
        results.append((obs.gradient(t, points), *obs.derivatives(t, points)))
    assert results[0][1].abs().max() > 0.1
    for a, b in zip(*results):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11)


def central_differences(f, x: torch.Tensor, h: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-row gradient (B, d) and Hessian (B, d, d) of a row-wise f: (B, d) -> (B,) by central differences."""
    d = x.shape[1]
    e = torch.eye(d, dtype=x.dtype) * h
    grad = torch.stack([(f(x + e[j]) - f(x - e[j])) / (2 * h) for j in range(d)], -1)
    hess = torch.stack(
        [
            torch.stack(
                [
                    (f(x + e[j] + e[l]) - f(x + e[j] - e[l]) - f(x - e[j] + e[l]) + f(x - e[j] - e[l])) / (4 * h * h)
                    for l in range(d)
                ],
                -1,
            )
            for j in range(d)
        ],
        -2,
    )
    return grad, hess


def assert_derivatives_match_finite_differences(f, x):
    _, g1, g2 = jet(f, x, 2)
    fd1, fd2 = central_differences(f, x, 1e-4)
    scale1, scale2 = g1.abs().max(), g2.abs().max()
    assert scale1 > 1e-3 and scale2 > 1e-3, "the test points must see the reward vary"
    torch.testing.assert_close(g1, fd1, rtol=0, atol=1e-6 * scale1)
    torch.testing.assert_close(g2, fd2, rtol=0, atol=1e-5 * scale2)
    torch.testing.assert_close(g2, g2.mT, rtol=0, atol=1e-12 * scale2)


def test_scenario_a_reward_gradient_and_hessian_match_finite_differences():
    _, problem, _, _ = problems.point_mass()
    g = torch.Generator().manual_seed(2)
    x = torch.rand(64, 2, generator=g, dtype=f64) * 12 - 3
    t = torch.zeros(64, dtype=f64)
    assert_derivatives_match_finite_differences(lambda y: problem.state_reward(t, y), x)
    assert_derivatives_match_finite_differences(problem.terminal_reward, x)


def test_moving_obstacle_and_boundary_penalty_derivatives_match_finite_differences():
    obs, _ = random_obstacles(moving=True)
    x = 3 * torch.randn(32, 2, generator=torch.Generator().manual_seed(3), dtype=f64)
    t = torch.full((32,), 0.7, dtype=f64)
    assert_derivatives_match_finite_differences(lambda y: obs(t, y[:, None, :]), x)
    box = BoundaryPenalty(torch.zeros(2, dtype=f64), torch.full((2,), torch.pi, dtype=f64), 0.2, 0.15, 50.0)
    near_edges = torch.rand(32, 2, generator=torch.Generator().manual_seed(4), dtype=f64) * 0.6 - 0.5
    assert_derivatives_match_finite_differences(box, near_edges)
    torch.testing.assert_close(box.gradient(near_edges), jet(box, near_edges, 1)[1], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(box.hessian(near_edges), jet(box, near_edges, 2)[2], rtol=1e-12, atol=1e-10)


def test_scenario_a_has_69_bumps_on_the_u():
    sys_cfg = problems.point_mass().config
    obs = point_mass_obstacles(sys_cfg)
    assert obs.centres.shape == (69, 2)
    assert torch.all(obs.alphas == 150.0)
    base = obs.centres[:, 0] == 5.5
    assert int(base.sum()) == 29
    for arm in (-0.5, 6.5):
        on_arm = (obs.centres[:, 1] == arm) & ~base
        assert int(on_arm.sum()) == 20
        assert obs.centres[on_arm, 0].min() == 0.5 and obs.centres[on_arm, 0].max() == 5.25
    # no bump twice: the corners belong to the base line only
    assert torch.unique(obs.centres, dim=0).shape[0] == 69


def test_bump_line_rejects_a_spacing_that_does_not_divide_the_line():
    assert len(bump_line([0.0, 0.0], [1.0, 0.0], 0.25)) == 5
    with pytest.raises(ValueError, match="not a multiple of spacing"):
        bump_line([0.0, 0.0], [1.0, 0.0], 0.3)


def test_penalties_must_be_positive():
    with pytest.raises(ValueError, match="alpha must be positive"):
        GaussianObstacles(torch.zeros(1, 2), -torch.ones(1), torch.eye(2)[None])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rewards_follow_the_input_dtype_and_device(dtype):
    device = "cuda" if torch.cuda.is_available() else "cpu"
    sys_cfg, p64, _, _ = problems.point_mass()
    p = build_problem("point_mass", sys_cfg, dtype=dtype, device=device)
    x = torch.rand(50, 2, generator=torch.Generator().manual_seed(5), dtype=f64) * 12 - 3
    t = torch.zeros(50, dtype=f64)
    xd, td = x.to(dtype=dtype, device=device), t.to(dtype=dtype, device=device)
    for out, ref in ((p.state_reward(td, xd), p64.state_reward(t, x)), (p.terminal_reward(xd), p64.terminal_reward(x))):
        assert out.dtype == dtype and out.device.type == device
        tol = 1e-12 if dtype == f64 else 1e-4
        torch.testing.assert_close(out.cpu().to(f64), ref, rtol=tol, atol=tol * ref.abs().max())
    goal = QuadraticGoal(torch.tensor([1.0, 2.0], dtype=dtype), torch.eye(2, dtype=dtype))
    assert goal(torch.zeros(3, 2, dtype=dtype)).dtype == dtype
