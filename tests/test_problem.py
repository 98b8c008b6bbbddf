import dataclasses

import pytest
import torch

from torchgc.problem import ProblemShapeError
from torchgc.solver import solve
from torchgc.systems import build_problem

from . import problems


@pytest.fixture(scope="module")
def lq():
    _, problem, basis, _ = problems.lqr(horizon=0.05)
    return problem, basis


@pytest.mark.parametrize(
    "field, bad, message",
    [
        ("drift", lambda x: x[:, 0], r"drift returned shape \(81,\) .* expected \(81, 2\)"),
        (
            "control_matrix",
            lambda x: torch.ones_like(x),
            r"control_matrix returned shape \(81, 2\) .* expected \(81, 2, 1\)",
        ),
        ("state_reward", lambda t, x: x, r"state_reward returned shape \(81, 2\) .* expected \(81,\)"),
        ("terminal_reward", lambda x: x.float().sum(-1), r"terminal_reward returned torch.float32"),
        ("diffusion", lambda x: torch.ones(x.shape[0], 3, 1, dtype=x.dtype), r"diffusion returned shape \(81, 3, 1\)"),
    ],
)
def test_shape_contract_names_the_callable(lq, field, bad, message):
    problem, basis = lq
    with pytest.raises(ProblemShapeError, match=message):
        solve(dataclasses.replace(problem, **{field: bad}), basis)


def test_time_dependence_must_be_declared(lq):
    problem, basis = lq
    moving = dataclasses.replace(problem, state_reward=lambda t, x: -((x[:, 0] - t) ** 2))
    with pytest.raises(ProblemShapeError, match="reward_depends_on_time"):
        solve(moving, basis)
    solve(dataclasses.replace(moving, reward_depends_on_time=True), basis)
    # a change at the rounding of the reward's scale, where the reward is near 0 (a multi-threaded sum may
    # round differently between calls), is not a time dependence; one a million times larger is
    rounding = dataclasses.replace(problem, state_reward=lambda t, x: -(x**2).sum(-1) + 1e-15 * t)
    rounding.check(basis.centres)
    drifting = dataclasses.replace(problem, state_reward=lambda t, x: -(x**2).sum(-1) + 1e-9 * t)
    with pytest.raises(ProblemShapeError, match="reward_depends_on_time"):
        drifting.check(basis.centres)


def test_reward_gradients_closed_form_or_reverse_mode():
    _, problem, basis, _ = problems.moving_wall(horizon=0.05)
    x = torch.rand(50, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64) * 12 - 3
    t = torch.full((50,), 1.3, dtype=torch.float64)
    closed = problem.reward_gradients(t, x)
    plain = dataclasses.replace(problem, state_reward_gradient=None, terminal_reward_gradient=None)
    reverse = plain.reward_gradients(t, x)
    # Each reward's own gradient, not their sum: both are taken in one call when neither has a closed form.
    assert (reverse[0] - reverse[1]).abs().max() > 1.0
    for a, b in zip(closed, reverse):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)
    # A wrong closed form is caught before a solve uses the problem.
    wrong = dataclasses.replace(problem, terminal_reward_gradient=lambda y: 2 * problem.terminal_reward_gradient(y))
    with pytest.raises(ProblemShapeError, match="terminal_reward_gradient differs from the reverse-mode"):
        solve(wrong, basis)
    # so is a wrong gradient or Hessian in state_reward_derivatives (iLQR's)
    derivatives = problem.state_reward_derivatives
    for scale, part in ((1.5, 0), (1.5, 1)):

        def off(t, y, scale=scale, part=part):
            g, H = derivatives(t, y)
            return (scale * g, H) if part == 0 else (g, scale * H)

        wrong = dataclasses.replace(problem, state_reward_derivatives=off)
        message = "state_reward_derivatives differs from the reverse-mode" if part == 0 else "Hessian differs"
        with pytest.raises(ProblemShapeError, match=message):
            wrong.check(x)


def test_reward_that_does_not_depend_on_x_has_gradient_zero():
    # A point mass without obstacles: its state reward is a constant 0, which reverse mode cannot differentiate.
    config = dict(goal=[1.0, 0.0], goal_weight=[[1.0, 0.0], [0.0, 1.0]], control_cost=[[1.0, 0.0], [0.0, 1.0]])
    free = build_problem("point_mass", {**config, "obstacles": []})
    x = torch.rand(20, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    t = torch.zeros(20, dtype=torch.float64)
    free.check(x)  # compares the closed-form gradients against reverse mode
    plain = dataclasses.replace(free, state_reward_gradient=None, terminal_reward_gradient=None)
    grad_g, grad_g_T = plain.reward_gradients(t, x)
    assert torch.equal(grad_g, torch.zeros_like(x))
    torch.testing.assert_close(grad_g_T, free.terminal_reward_gradient(x), rtol=1e-12, atol=1e-12)
    # ... a reward that uses x only in a way without a gradient path: also 0
    detached = dataclasses.replace(plain, state_reward=lambda t, y: y.detach().sum(-1))
    assert torch.equal(detached.reward_gradients(t, x)[0], torch.zeros_like(x))
    # ... and one that has a gradient path, through a parameter, but none to x (autograd's unused input)
    weight = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
    unused = dataclasses.replace(plain, state_reward=lambda t, y: weight * y.new_ones(y.shape[0]))
    assert torch.equal(unused.reward_gradients(t, x)[0], torch.zeros_like(x))


def test_invalid_problem_parameters(lq):
    problem, _ = lq
    with pytest.raises(ProblemShapeError, match="positive definite"):
        dataclasses.replace(problem, control_cost=-torch.eye(1, dtype=torch.float64))
    with pytest.raises(ValueError, match="horizon / dt must be an integer"):
        dataclasses.replace(problem, dt=0.03)


def test_states_must_match_problem_dtype(lq):
    problem, _ = lq
    with pytest.raises(ProblemShapeError, match="float32"):
        problem.check(torch.zeros(3, 2, dtype=torch.float32))
