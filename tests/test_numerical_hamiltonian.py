"""The Rusanov scheme (torchgc.numerical_hamiltonian, solver.method: rusanov) against closed forms."""

import dataclasses
import math

import pytest
import torch

from torchgc.baselines.riccati import linear_riccati_policy
from torchgc.basis import MixtureBasis, grid
from torchgc.gradient_collocation import RusanovOptions
from torchgc.numerical_hamiltonian import StencilHamiltonian, refined_grid, rusanov_gradient
from torchgc.problem import Problem, ProblemShapeError
from torchgc.rollout import evaluate
from torchgc.solver import DivergenceError, solve
from torchgc.systems import build_problem
from torchgc.systems.linear import Config

from . import problems
from .test_solver import max_relative_gradient_error

F64 = dict(dtype=torch.float64)


def extended_grid(low: list[float], spacing: torch.Tensor, counts: list[int]) -> torch.Tensor:
    """The grid of ``counts`` points per axis from ``low`` at ``spacing``, extended by one point each side:
    (n_1 + 2, .., n_d + 2, d)."""
    axes = [lo + h * torch.arange(-1, n + 1, **F64) for lo, h, n in zip(low, spacing, counts)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)


def test_central_difference_is_exact_on_a_quadratic_hamiltonian():
    # p linear, M constant, a linear: h = 1/2 p'Mp + a'p is quadratic, its central difference exact and
    # the second differences of p zero, so the estimate is grad h itself.
    g = torch.Generator().manual_seed(0)
    d = 3
    P, c = torch.randn(d, d, generator=g, **F64), torch.randn(d, generator=g, **F64)
    A, L = torch.randn(d, d, generator=g, **F64), torch.randn(d, d, generator=g, **F64)
    M = L @ L.mT
    spacing = torch.tensor([0.3, 0.2, 0.5], **F64)
    Y = extended_grid([-0.4, 0.1, -1.0], spacing, [4, 3, 5])[..., None, :]  # (6, 5, 7, B = 1, d)
    p = Y @ P.mT + c
    h = 0.5 * ((p @ M) * p).sum(-1) + ((Y @ A.mT) * p).sum(-1)
    f = Y @ A.mT + p @ M
    estimate, rate = rusanov_gradient(p.movedim(-1, 0), h, f.movedim(-1, 0), spacing)  # components first
    assert estimate.shape == (d, 4, 3, 5, 1) and rate.shape == (4, 3, 5, 1)
    X = Y[1:-1, 1:-1, 1:-1]
    x_p = X @ P.mT + c
    exact = x_p @ M @ P + (X @ A.mT) @ P + x_p @ A  # grad of 1/2 p'Mp + (Ax)'p
    assert torch.allclose(estimate.movedim(0, -1), exact, rtol=1e-12, atol=1e-12)
    # every axis: the max of |f_j| over its own 3 points is at most the max over the whole grid
    assert (rate <= (f.abs().amax((0, 1, 2)) / spacing).sum(-1) + 1e-12).all() and (rate > 0).all()


def test_dissipation_is_alpha_delta_over_two_times_the_second_derivative():
    # 1-D: h = 0 and p = x^2 on the stencil, a constant flow speed c: the estimate is the dissipation alone,
    # c / (2 delta) (p(x+delta) - 2 p(x) + p(x-delta)) = c delta, and the CFL rate is c / delta.
    delta, c = 0.25, 3.0
    spacing = torch.tensor([delta], **F64)
    Y = extended_grid([-1.0], spacing, [7])  # (9, 1): the field's points, with one batch column
    p, h, f = Y**2, torch.zeros(9, 1, **F64), torch.full((9, 1), -c, **F64)
    estimate, rate = rusanov_gradient(p[None], h, f[None], spacing)
    assert torch.allclose(estimate, torch.full((1, 7, 1), c * delta, **F64), rtol=1e-14)
    assert torch.allclose(rate, torch.full((7, 1), c / delta, **F64), rtol=1e-14)


def inward_lq(dtype=torch.float64, device="cpu", **overrides):
    """A stable LQ problem whose closed-loop flow -x - P x enters every face of a box centred at 0."""
    config = Config(
        A=[[-1.0, 0.0], [0.0, -1.0]],
        B=[[1.0, 0.0], [0.0, 1.0]],
        Q=[[1.0, 0.2], [0.2, 0.5]],
        R=[[1.0, 0.0], [0.0, 2.0]],
        Qf=[[2.0, 0.5], [0.5, 1.0]],
        horizon=1.0,
        dt=0.01,
        **overrides,
    )
    like = dict(dtype=dtype, device=device)
    basis = MixtureBasis(grid([-2.0, -2.0], [2.0, 2.0], [7, 7], **like), 3.0 * torch.eye(2, **like))
    return config, build_problem("linear", config, **like), basis


STATE_NOISE = [[[0.4, 0.0], [0.1, 0.3]], [[0.0, 0.2], [-0.3, 0.1]]]  # c(x) = [G_1 x, G_2 x]


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"discount": 1.5},
        {"C": [[0.3, 0.0], [0.1, 0.2]]},
        {"G": STATE_NOISE},
        {"G": STATE_NOISE, "discount": 1.5},
    ],
    ids=["plain", "discounted", "additive-noise", "state-noise", "state-noise-discounted"],
)
def test_lq_matches_riccati_at_every_step(overrides):
    # Additive noise adds a constant to v only; state-dependent noise adds sum_l G_l' P G_l to the Riccati
    # equation, through the trace term evaluated with J_p at every stencil point.
    config, problem, basis = inward_lq(**overrides)
    solution = solve(problem, basis, method="rusanov")
    exact = linear_riccati_policy(problem, config)
    if "G" in overrides:  # the noise changes the answer
        noise_free = linear_riccati_policy(problem, dataclasses.replace(config, G=None))
        assert not torch.allclose(exact.P[0], noise_free.P[0], rtol=1e-2)
    inner = grid([-1.5, -1.5], [1.5, 1.5], [5, 5], **F64)
    assert max_relative_gradient_error(solution.policy, exact, problem, inner) < 1e-6
    assert max_relative_gradient_error(solution.policy, exact, problem, solution.collocation_points) < 1e-6
    gc, ric = evaluate(problem, solution.policy, inner), evaluate(problem, exact, inner)  # the same noise draws
    assert abs(gc.avg_reward - ric.avg_reward) < 1e-5 * abs(ric.avg_reward)
    assert solution.clamp_removed is None  # no clamp in this scheme


@pytest.mark.parametrize(
    "device", ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA"))]
)
def test_float32_follows_the_inputs_and_stays_near_riccati(device):
    config, problem, basis = inward_lq(dtype=torch.float32, device=device)
    solution = solve(problem, basis, method="rusanov")
    assert solution.policy.weights.dtype == torch.float32 and solution.policy.weights.device.type == device
    exact = linear_riccati_policy(problem, config)
    inner = grid([-1.5, -1.5], [1.5, 1.5], [5, 5], dtype=torch.float32, device=device)
    assert max_relative_gradient_error(solution.policy, exact, problem, inner) < 1e-4


LAM, HORIZON, HALF_WIDTH = 1.0, 1.0, 3.0


def kinked_problem(dt: float = 0.01) -> Problem:
    """dx/dt = u, reward -1/2 u^2, terminal max(-lam (x-1)^2, -lam (x+1)^2): p jumps at x = 0."""
    return problems.integrator(
        lambda x: torch.maximum(-LAM * (x[:, 0] - 1) ** 2, -LAM * (x[:, 0] + 1) ** 2), HORIZON, dt
    )


def kink_error(n: int, method: str) -> float:
    """Mean |p - p_exact| at t = 0 over [-2, 2] for n centres at S h^2 = 0.4; the exact
    p(t, x) = -2 lam (x - sign x) / (1 + 2 lam (T - t))."""
    problem = kinked_problem()
    h = 2 * HALF_WIDTH / (n - 1)
    basis = MixtureBasis(grid([-HALF_WIDTH], [HALF_WIDTH], [n], **F64), torch.tensor([[0.4 / h**2]], **F64))
    policy = solve(problem, basis, method=method).policy
    x = torch.linspace(-2.0, 2.0, 401, **F64)[:, None]
    exact = -2 * LAM * (x - torch.sign(x)) / (1 + 2 * LAM * HORIZON)
    return float((policy.value_gradient_at_step(0, x) - exact).abs().mean())


def test_kinked_value_converges_at_first_order():
    # Measured: 0.130, 0.061, 0.029 at 17, 33, 65 centres (order 1.09); the clamped scheme stays at 0.47.
    ns = [17, 33, 65]
    errors = [kink_error(n, "rusanov") for n in ns]
    order = -math.log(errors[-1] / errors[0]) / math.log((ns[-1] - 1) / (ns[0] - 1))
    assert errors[0] > errors[1] > errors[2]
    assert order >= 0.9
    assert errors[-1] < 0.1 * kink_error(ns[-1], "clamped")


def test_cfl_violation_beyond_the_substep_limit_is_an_error():
    # p = -2e6 x at the terminal time: the CFL number dt |p| / delta is far beyond what sub-steps may fix.
    problem = problems.integrator(lambda x: -1e6 * x[:, 0] ** 2, horizon=0.1)
    basis = MixtureBasis(grid([-1.0], [1.0], [9], **F64), torch.tensor([[25.0]], **F64))
    with pytest.raises(DivergenceError, match="CFL number") as info:
        solve(problem, basis, method="rusanov")
    assert info.value.step == problem.n_steps - 1


def test_refined_grid_and_its_errors():
    X = grid([0.0, -1.0], [2.0, 1.0], [3, 5], **F64)
    fine, spacing = refined_grid(X, 2)
    assert fine.shape == (5 * 9, 2) and torch.allclose(spacing, torch.tensor([0.5, 0.25], **F64))
    assert torch.equal(fine, grid([0.0, -1.0], [2.0, 1.0], [5, 9], **F64))
    with pytest.raises(ProblemShapeError, match="tensor grid"):
        refined_grid(X[:-1], 2)
    with pytest.raises(ValueError, match="cfl"):
        RusanovOptions(cfl=1.5)
    _, problem, basis = inward_lq()
    with pytest.raises(ProblemShapeError, match="uniform tensor grid"):  # not row-major
        StencilHamiltonian(problem, basis, fine.flip(0), spacing)
    with pytest.raises(ProblemShapeError, match="uniform tensor grid"):  # not at this spacing
        StencilHamiltonian(problem, basis, fine, 2 * spacing)
