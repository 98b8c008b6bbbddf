"""Batched iLQR: exact in one iteration on a linear-quadratic problem (oracle: the Riccati recursion of the
Euler-discretised system), a local optimum on the pendulum, and its controllers replayed by the common
simulator."""

import math

import pytest
import torch

from torchgc.baselines.ilqr import ILQRSettings, TrackingController, _factor, _factor_solve, ilqr
from torchgc.basis import grid
from torchgc.rollout import evaluate, rollout
from torchgc.systems import build_problem, system_config
from torchgc.systems.linear import matrices

LQR = dict(
    A=[[0.0, 1.0], [-2.0, -0.3]],
    B=[[0.0], [1.0]],
    Q=[[1.0, 0.2], [0.2, 0.5]],
    R=[[0.5]],
    Qf=[[4.0, 0.5], [0.5, 2.0]],
    horizon=1.0,
    dt=0.01,
)


def discrete_lqr(config: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """Value matrices P_n (N+1, d, d) and gains K_n (N, m, d) of the Euler-discretised problem.

    x_{n+1} = F x_n + G u_n with F = I + dt A, G = dt B; cost sum_n w_n dt (x'Qx + u'Ru)/2 + w_N x_N'Qf x_N/2,
    w_n = e^{-t_n/tau}. Cost-to-go x'P_n x/2 with P_N = w_N Qf and, by dynamic programming,
        K_n = -(w_n dt R + G'P G)^{-1} G'P F,  P_n = w_n dt Q + F'P F + F'P G K_n   (P = P_{n+1}).
    """
    mats = matrices(system_config("linear", config))
    A, B, Q, R, Qf = (mats[k] for k in ("A", "B", "Q", "R", "Qf"))
    dt, N, tau = config["dt"], round(config["horizon"] / config["dt"]), config.get("discount")
    w = [1.0 if tau is None else math.exp(-n * dt / tau) for n in range(N + 1)]
    F = torch.eye(A.shape[0], dtype=A.dtype) + dt * A
    G = dt * B
    P = [None] * (N + 1)
    K = [None] * N
    P[N] = w[N] * Qf
    for n in range(N - 1, -1, -1):
        Ps = P[n + 1]
        K[n] = -torch.linalg.solve(w[n] * dt * R + G.mT @ Ps @ G, G.mT @ Ps @ F)
        P[n] = w[n] * dt * Q + F.mT @ Ps @ F + F.mT @ Ps @ G @ K[n]
    return torch.stack(P), torch.stack(K)


@pytest.mark.parametrize("discount", [None, 0.7])
def test_matches_discrete_lqr_in_one_iteration(discount):
    config = dict(LQR, discount=discount)
    problem = build_problem("linear", config)
    starts = grid([-2.0, -2.0], [2.0, 2.0], [3, 3], dtype=torch.float64)[[0, 1, 2, 3, 5, 6, 7, 8]]  # not 0
    result = ilqr(problem, starts, ILQRSettings(max_iterations=1))
    P, K = discrete_lqr(config)
    assert result.iterations.tolist() == [1] * len(starts)
    # Closed-loop LQR from each start, stepped by hand: the oracle trajectory.
    F = torch.eye(2, dtype=torch.float64) + config["dt"] * torch.tensor(config["A"], dtype=torch.float64)
    G = config["dt"] * torch.tensor(config["B"], dtype=torch.float64)
    x = starts
    for n in range(problem.n_steps):
        u = x @ K[n].mT
        torch.testing.assert_close(result.controls[n], u, rtol=1e-9, atol=1e-11)
        torch.testing.assert_close(result.gains[n], K[n].expand_as(result.gains[n]), rtol=1e-9, atol=1e-11)
        x = x @ F.mT + u @ G.mT
    optimal = 0.5 * ((starts @ P[0]) * starts).sum(-1)
    torch.testing.assert_close(result.cost, optimal, rtol=1e-10, atol=0)
    # The common simulator replays the controls to the same return, and a second iteration has nothing left.
    torch.testing.assert_close(evaluate(problem, result.open_loop(), starts).returns[0], -optimal, rtol=1e-10, atol=0)
    again = ilqr(problem, starts, initial_controls=result.controls)
    assert again.converged.all() and again.iterations.max() == 0


def _cost_gradient(problem, start, controls):
    """dJ/du by autograd through torchgc.rollout: zero at a local optimum."""
    u = controls.clone().requires_grad_(True)
    ret = rollout(problem, TrackingController(problem, u), start).returns.sum()
    (grad,) = torch.autograd.grad(-ret, u)
    return grad


@pytest.fixture(scope="module")
def pendulum_from_rest():
    problem = build_problem("pendulum", {})
    rest = torch.zeros(1, 2, dtype=torch.float64)
    return problem, rest, ilqr(problem, rest)


def test_pendulum_swing_up_from_rest_is_a_local_optimum_and_the_best_of_many_guesses(pendulum_from_rest):
    problem, rest, result = pendulum_from_rest
    assert result.converged.all()
    theta = result.states[:, 0, 0]
    # The pumping motion: a back-swing first (theta < 0), then up through the horizontal towards pi.
    assert theta.min() < -0.5 and theta[-1] > math.pi / 2
    assert float(-result.cost) > -5 * math.pi**2  # better than hanging still
    # First-order optimality, against the gradient at the zero-control start.
    g0 = _cost_gradient(problem, rest, torch.zeros_like(result.controls)).norm()
    assert _cost_gradient(problem, rest, result.controls).norm() < 1e-3 * g0
    # Brute force over basins: iLQR from pumping guesses (amplitudes, phases, frequencies) finds nothing better.
    # Every iterate is a feasible control sequence, so a capped run still bounds the optimum from below.
    t = torch.arange(problem.n_steps, dtype=torch.float64) * problem.dt
    w0 = math.sqrt(9.81)
    guesses = [a * torch.sin(f * w0 * t + phase) for a in (2, 5) for phase in (0, math.pi) for f in (0.8, 1.2)]
    initial = torch.stack(guesses, 1)[..., None]
    others = ilqr(problem, rest.expand(initial.shape[1], 2), ILQRSettings(max_iterations=15), initial)
    assert float(others.cost.min()) >= float(result.cost) - 1e-6


def test_feedback_gains_reject_a_perturbation_that_open_loop_does_not(pendulum_from_rest):
    problem, rest, result = pendulum_from_rest
    torch.testing.assert_close(evaluate(problem, result.feedback(), rest).returns[0], -result.cost)
    torch.testing.assert_close(evaluate(problem, result.open_loop(), rest).returns[0], -result.cost)
    nudged = rest + torch.tensor([[0.1, 0.3], [-0.1, -0.3]], dtype=torch.float64)
    controls = result.controls.expand(-1, 2, -1)
    feedback = TrackingController(
        problem, controls, result.states.expand(-1, 2, -1), result.gains.expand(-1, 2, -1, -1)
    )
    closed = evaluate(problem, feedback, nudged).returns[0]
    open_loop = evaluate(problem, TrackingController(problem, controls), nudged).returns[0]
    assert (closed > open_loop).all()


def test_batched_equals_one_at_a_time_and_rejects_a_wrong_batch():
    problem = build_problem("pendulum", {"horizon": 0.5})
    starts = torch.tensor([[0.3, 1.0], [2.0, -2.0]], dtype=torch.float64)
    batched = ilqr(problem, starts)
    for i in range(len(starts)):
        single = ilqr(problem, starts[i : i + 1])
        torch.testing.assert_close(batched.controls[:, i], single.controls[:, 0], rtol=1e-9, atol=1e-9)
        assert batched.iterations[i] == single.iterations[0]
    # rollout's per-step path and the (t, x) call agree, open loop and with gains, also for repeated starts.
    x = starts.repeat(2, 1) + 0.1
    for controller in (batched.open_loop(), batched.feedback()):
        for n in (0, 17, problem.n_steps - 1):
            t = torch.full((4,), n * problem.dt, dtype=torch.float64)
            torch.testing.assert_close(controller.control_at_step(n, x), controller(t, x), rtol=0, atol=0)
    with pytest.raises(ValueError, match="controls for 2 starts"):
        batched.open_loop()(torch.zeros(3, dtype=torch.float64), starts[[0, 1, 0]])


def test_regularisation_engages_where_quu_is_indefinite_and_nothing_is_claimed():
    # A terminal reward growing with |x| makes the cost concave: Quu = dt R + fu' Vxx fu < 0 near T, so the
    # Cholesky factorisation fails and mu must rise until Quu + mu s I is positive definite. The problem has no
    # minimum, so no start may be reported converged, and everything must stay finite.
    problem = build_problem("linear", dict(LQR, Qf=[[-1e4, 0.0], [0.0, -1e4]]))
    starts = torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)
    result = ilqr(problem, starts, ILQRSettings(max_iterations=5))
    assert (result.regularisation > 0).all()
    assert not result.converged.any()
    assert torch.isfinite(result.controls).all() and torch.isfinite(result.gains).all()
    assert (result.cost < ilqr(problem, starts, ILQRSettings(max_iterations=1)).cost).all()  # still descending


@pytest.mark.parametrize("m", [1, 2, 3, 5])
def test_small_factor_solves_like_lapack_and_flags_indefinite_rows(m):
    """The backward pass's Quu factor (closed-form inverse for m <= 2, hand Cholesky up to 4, LAPACK above):
    the same solution as torch.linalg.solve on positive definite rows, and the flag exactly on the others."""
    M = torch.randn(64, m, m, dtype=torch.float64)
    A = M @ M.mT + 0.1 * torch.eye(m, dtype=torch.float64)
    A[::4] -= 2.0 * torch.linalg.eigvalsh(A[::4])[:, -1:, None] * torch.eye(m, dtype=torch.float64)  # indefinite
    R = torch.randn(64, m, 3, dtype=torch.float64)
    F, bad = _factor(A)
    definite = torch.linalg.eigvalsh(A)[:, 0] > 0
    assert torch.equal(bad, ~definite) and bool(definite.any() & ~definite.all())
    X = _factor_solve(R, F)
    torch.testing.assert_close(X[definite], torch.linalg.solve(A[definite], R[definite]), rtol=1e-10, atol=1e-10)
    assert bool(torch.isfinite(X).all())
