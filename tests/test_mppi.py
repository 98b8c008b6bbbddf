"""The MPPI baseline: its sampled cost is the problem's objective, it repeats without touching the global
generator, it must be called in time order, and on a linear-quadratic problem it comes near the Riccati optimum."""

import math

import pytest
import torch

from torchgc.baselines.ilqr import TrackingController
from torchgc.baselines.mppi import MPPIController, MPPISettings
from torchgc.baselines.riccati import linear_riccati_policy
from torchgc.rollout import evaluate, rollout
from torchgc.systems import build_problem
from torchgc.systems.linear import Config as LinearConfig

pytest.importorskip("pytorch_mppi")

LQ = LinearConfig(A=[[0.0]], B=[[1.0]], Q=[[1.0]], R=[[1.0]], Qf=[[10.0]], horizon=0.5, dt=0.01)


def _cartpole_starts(dtype=torch.float64):
    return torch.tensor([[0.3, math.pi, 0.0, 0.0], [-1.0, 1.0, 0.5, -2.0], [2.3, 0.2, 1.0, 0.0]], dtype=dtype)


@pytest.mark.parametrize("plan_horizon", [None, 0.05])
def test_sampled_cost_is_the_objective_without_the_control_cost(plan_horizon):
    """Summed along any control sequence from step n, the plan cost is minus the problem's return over the
    plan's steps, less the control cost and the constant reward at step n; a plan that ends early ends on
    the terminal reward."""
    p = build_problem("cartpole", {"horizon": 0.1, "discount": 0.7, "wall_offset": -0.1})
    starts = _cartpole_starts()
    N, B = p.n_steps, starts.shape[0]
    U = torch.randn(N, B, 1, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    traj = rollout(p, TrackingController(p, U), starts)
    controller = MPPIController(p, MPPISettings(samples=4, plan_horizon=plan_horizon))
    controller._start(starts)
    for n in (0, 3):
        controller._step, controller._mppi.T = n, min(N - n, controller._mppi.T)
        end = n + controller._mppi.T
        x, cost = traj.states[n], torch.zeros(B, dtype=torch.float64)
        for s in range(end - n):
            x = controller._dynamics(x, U[n + s], s)
            cost = cost + controller._cost(x, U[n + s], s)
        torch.testing.assert_close(x, traj.states[end], rtol=0, atol=0)  # the same Euler step
        t = torch.arange(N + 1, dtype=torch.float64) * p.dt
        w = p.discount_factor(t)
        rewards = [w[k] * p.dt * p.state_reward(t[k].expand(B), traj.states[k]) for k in range(n + 1, end)]
        expected = -sum(rewards, torch.zeros(B, dtype=torch.float64)) - w[end] * p.terminal_reward(traj.states[end])
        torch.testing.assert_close(cost, expected, rtol=1e-12, atol=1e-12)


def test_repeats_and_leaves_the_global_generator_alone():
    p = build_problem("cartpole", {"horizon": 0.05})
    starts = _cartpole_starts()
    torch.manual_seed(123)
    before = torch.random.get_rng_state()
    runs = [evaluate(p, MPPIController(p, MPPISettings(samples=8, seed=s)), starts).returns for s in (0, 0, 1)]
    assert torch.equal(torch.random.get_rng_state(), before)
    assert torch.equal(runs[0], runs[1]) and not torch.equal(runs[0], runs[2])


def test_out_of_order_calls_are_refused():
    p = build_problem("cartpole", {"horizon": 0.05})
    controller = MPPIController(p, MPPISettings(samples=4))
    x = _cartpole_starts()
    t = torch.zeros(3, dtype=torch.float64)
    controller(t, x)
    with pytest.raises(ValueError, match="in order from t = 0"):
        controller(t + 2 * p.dt, x)
    with pytest.raises(ValueError, match="temperature must be positive"):
        MPPISettings(temperature=0.0)


def test_near_the_riccati_optimum_on_a_linear_quadratic_problem():
    """x' = u, reward -1/2 (x^2 + u^2), terminal -5 x^2 over 0.5 s: MPPI closes at least 95% of the gap between
    zero control and the exact optimum."""
    p = build_problem("linear", LQ)
    starts = torch.tensor([[1.0], [-2.0]], dtype=torch.float64)
    optimum = evaluate(p, linear_riccati_policy(p, LQ), starts).avg_reward
    zero = evaluate(p, lambda t, x: torch.zeros_like(x), starts).avg_reward
    mppi = evaluate(p, MPPIController(p, MPPISettings(samples=256, temperature=0.01)), starts).avg_reward
    assert mppi <= optimum
    assert (optimum - mppi) <= 0.05 * (optimum - zero), (optimum, mppi, zero)
