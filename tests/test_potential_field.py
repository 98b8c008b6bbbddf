"""The potential-field baseline: its control against the closed-form gradient, the vectorised search against
a loop of single evaluations, and the kinematic-system check."""

from __future__ import annotations

import pytest
import torch

from torchgc.baselines.potential_field import PotentialField, search, weight_grid
from torchgc.basis import grid
from torchgc.rollout import evaluate
from torchgc.systems import build_problem
from torchgc.systems.point_mass import obstacles as point_mass_obstacles

from . import problems

f64 = torch.float64


def test_control_is_the_weighted_reward_gradient():
    sys_cfg, problem, _, _ = problems.point_mass()
    x = torch.rand(30, 2, generator=torch.Generator().manual_seed(0), dtype=f64) * 12 - 3
    t = torch.zeros(30, dtype=f64)
    w_o, w_g = torch.rand(30, dtype=f64), 0.3
    # Scenario A by hand: g = -150 sum_i exp(-2 |x - mu_i|^2) (Sigma = I/2), g_T = -10 |x - x*|^2.
    mu = point_mass_obstacles(sys_cfg).centres
    diff = x[:, None, :] - mu
    grad_g = (600 * diff * torch.exp(-2 * (diff**2).sum(-1, keepdim=True))).sum(1)
    grad_gT = -20 * (x - torch.tensor(sys_cfg.goal, dtype=f64))
    u = PotentialField(problem, w_o, w_g)(t, x)
    assert grad_g.abs().max() > 1.0
    torch.testing.assert_close(u, w_o[:, None] * grad_g + w_g * grad_gT, rtol=1e-11, atol=1e-11)


def test_vectorised_search_equals_a_loop_of_evaluations():
    _, problem, _, _ = problems.point_mass(horizon=0.3)
    starts = grid([-1.0, 1.0], [4.0, 5.0], [3, 2], dtype=f64)
    w_o, w_g = torch.tensor([0.0, 0.1, 1.0], dtype=f64), torch.tensor([0.03, 0.3], dtype=f64)
    # max_rows below one pair's rows still simulates a pair at a time; 10 rows put pairs 2 to a chunk, with a
    # short last chunk.
    for max_rows in (1, 10):
        result = search(problem, starts, w_o, w_g, max_rows=max_rows)
        looped = torch.tensor(
            [
                [evaluate(problem, PotentialField(problem, float(a), float(b)), starts).avg_reward for b in w_g]
                for a in w_o
            ],
            dtype=f64,
        )
        torch.testing.assert_close(result.avg_rewards, looped, rtol=1e-12, atol=0)
    i, j = divmod(int(looped.argmax()), 2)
    assert (result.obstacle_weight, result.goal_weight) == (float(w_o[i]), float(w_g[j]))
    assert result.avg_reward == pytest.approx(float(looped.max()), rel=1e-12)
    assert result.evaluation.trajectories.states.shape == (problem.n_steps + 1, 6, 2)


def test_weight_grid_is_the_scenario_grid():
    w_o = weight_grid(-12, 8, 4, zero=True)
    assert len(w_o) == 22 and w_o[0] == 0
    torch.testing.assert_close(w_o[1:], torch.tensor([10 ** (k / 4) for k in range(-12, 9)], dtype=f64))
    with pytest.raises(ValueError, match="low <= high"):
        weight_grid(3, 2, 4)


def test_potential_field_rejects_a_non_kinematic_system():
    linear = build_problem(
        "linear",
        {"A": [[0.0, 1.0], [0.0, 0.0]], "B": [[0.0], [1.0]], "Q": [[1, 0], [0, 1]], "R": [[1]], "Qf": [[1, 0], [0, 1]]},
    )
    with pytest.raises(ValueError, match="not kinematic"):
        search(linear, torch.zeros(3, 2, dtype=f64), torch.ones(1, dtype=f64), torch.ones(1, dtype=f64))


def test_noisy_search_reports_the_winner_with_the_evaluation_draws():
    _, problem, _, _ = problems.point_mass(horizon=0.2, diffusion=[[0.5, 0.0], [0.0, 0.5]])
    starts = grid([-1.0, 1.0], [4.0, 5.0], [2, 2], dtype=f64)

    def noisy_search():
        weights = torch.tensor([0.0, 0.1], dtype=f64), torch.tensor([0.3], dtype=f64)
        return search(problem, starts, *weights, samples=2, seed=1, evaluation_samples=8)

    result = noisy_search()
    assert torch.isfinite(result.avg_rewards).all()
    assert result.evaluation.returns.shape == (8, 4) and result.evaluation.stderr > 0
    again = noisy_search()
    torch.testing.assert_close(again.avg_rewards, result.avg_rewards, rtol=0, atol=0)  # seeded: repeatable
