"""The grid dynamic-programming reference: its spline, its maximisation, and its optimum against Riccati."""

import pytest
import torch

from torchgc.baselines.grid_dp import CubicSpline2D, solve_grid_dp
from torchgc.baselines.riccati import RiccatiPolicy, riccati_matrices
from torchgc.basis import grid
from torchgc.rollout import evaluate
from torchgc.systems import build_problem
from torchgc.systems.linear import Config, matrices

F64 = torch.float64


LQ = dict(
    A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], Q=[[1.0, 0.0], [0.0, 0.5]], R=[[0.5]], Qf=[[2.0, 0.5], [0.5, 1.0]]
)


def cubic(x):
    return x[:, 0] ** 3 - 2 * x[:, 0] * x[:, 1] ** 2 + x[:, 1] + 0.5 * x[:, 0] ** 2 * x[:, 1] - 1.0


def cubic_gradient(x):
    x1, x2 = x[:, 0], x[:, 1]
    return torch.stack([3 * x1**2 - 2 * x2**2 + x1 * x2, -4 * x1 * x2 + 1 + 0.5 * x1**2], dim=-1)


def test_spline_reproduces_cubics_and_holds_the_boundary_value_outside():
    spline = CubicSpline2D([-1.0, -2.0], [2.0, 1.0], [9, 11], F64, "cpu")
    patches = spline.patches(spline.coefficients(cubic(spline.nodes).reshape(9, 11)))
    x = torch.rand(200, 2, dtype=F64, generator=torch.Generator().manual_seed(1)) * 3 - torch.tensor([1.0, 2.0])
    value, gradient = spline(patches, x)
    torch.testing.assert_close(value, cubic(x), rtol=0, atol=1e-10)
    torch.testing.assert_close(gradient, cubic_gradient(x), rtol=0, atol=1e-9)
    outside = torch.tensor([[50.0, 0.0], [1e30, -1e30], [-3.0, 0.5]], dtype=F64)
    on_boundary = torch.tensor([[2.0, 0.0], [2.0, -2.0], [-1.0, 0.5]], dtype=F64)
    torch.testing.assert_close(spline(patches, outside, False)[0], cubic(on_boundary), rtol=0, atol=1e-10)


def test_spline_error_falls_as_h_to_the_fourth():
    f = lambda x: torch.sin(2 * x[:, 0]) * torch.cos(x[:, 1])  # noqa: E731
    x = torch.rand(500, 2, dtype=F64, generator=torch.Generator().manual_seed(2)) * 2 - 1
    errors = []
    for n in (11, 21):
        spline = CubicSpline2D([-1.0, -1.0], [1.0, 1.0], [n, n], F64, "cpu")
        patches = spline.patches(spline.coefficients(f(spline.nodes).reshape(n, n)))
        errors.append(float((spline(patches, x, False)[0] - f(x)).abs().max()))
    assert errors[1] < errors[0] / 12  # 16 for h^4; linear interpolation would give 4


@pytest.fixture(scope="module")
def lq():
    problem = build_problem("linear", dict(LQ, horizon=1.0, dt=0.01))
    mats = matrices(Config(**LQ))
    P = riccati_matrices(mats["A"], mats["B"], mats["Q"], mats["R"], mats["Qf"], problem.dt, problem.n_steps)
    return problem, P, solve_grid_dp(problem, [-3.0, -3.0], [3.0, 3.0], [21, 21])


def test_dp_matches_riccati_on_lq(lq):
    problem, P, dp = lq
    starts = grid([-1.5, -1.5], [1.5, 1.5], [7, 7], dtype=F64)
    ours = evaluate(problem, dp.policy, starts)
    exact = evaluate(problem, RiccatiPolicy(problem, P), starts).avg_reward
    assert abs(ours.avg_reward - exact) < 1e-3 * abs(exact)
    # DP optimises the discrete problem that rollout simulates; Riccati is the Euler step of the continuous one.
    assert ours.avg_reward >= exact - 1e-12
    # Its value estimate is the return its own greedy policy collects (to the interpolation error that the
    # clamped boundary, where the quadratic is held constant, sends inwards).
    torch.testing.assert_close(dp.value(0, starts), ours.returns[0], rtol=1e-3, atol=1e-6)


def test_backup_maximiser_beats_a_dense_control_search(lq):
    """At every node and a few steps, no control on a fine 1-D grid scores above the chosen one."""
    problem, _, dp = lq
    X = dp.spline.nodes
    drift, bmat = problem.drift(X), problem.control_matrix(X)
    u_grid = torch.linspace(-20, 20, 801, dtype=F64)
    rep = lambda t: t.expand(len(u_grid), *t.shape).reshape(-1, *t.shape[1:])  # noqa: E731
    dense_u = u_grid[:, None].expand(-1, X.shape[0]).reshape(-1, 1)
    for step in (0, 50, 99):
        patches = dp.spline.patches(dp.coefficients[step + 1])
        policy_u = dp.policy(torch.full((X.shape[0],), step * problem.dt, dtype=F64), X)
        chosen = dp.backup.score(patches, X, drift, bmat, policy_u, False)[0]
        dense = dp.backup.score(patches, rep(X), rep(drift), rep(bmat), dense_u, False)[0]
        assert (chosen >= dense.reshape(len(u_grid), -1).max(0).values - 1e-12).all()


def test_only_deterministic_2d_problems():
    three = build_problem(
        "linear",
        dict(
            A=torch.eye(3).tolist(),
            B=[[1.0], [0.0], [0.0]],
            Q=torch.eye(3).tolist(),
            R=[[1.0]],
            Qf=torch.eye(3).tolist(),
        ),
    )
    with pytest.raises(ValueError, match="2-D problems only.*dimension 3"):
        solve_grid_dp(three, [-1] * 3, [1] * 3, [11] * 3)
    noisy = build_problem("linear", dict(LQ, C=[[0.1], [0.1]]))
    with pytest.raises(ValueError, match="stochastic"):
        solve_grid_dp(noisy, [-1, -1], [1, 1], [11, 11])
    with pytest.raises(ValueError, match="at least 5 nodes"):
        solve_grid_dp(build_problem("linear", LQ), [-1, -1], [1, 1], [4, 11])


def test_backup_maximiser_with_obstacles_and_two_controls():
    """The point mass (b = I, 2-D control) by a bump, at the experiments' dt: at every node the chosen
    control scores at least as well as the best of a dense 2-D control grid, by the same backup.

    (The maximisation is local; with dt = 0.1 it misses jumps over the bump, see the module docstring.)"""
    config = dict(
        goal=[1.0, 0.0],
        goal_weight=[[10.0, 0.0], [0.0, 10.0]],
        control_cost=[[1.0, 0.0], [0.0, 1.0]],
        obstacles=[dict(start=[0.0, 0.0], alpha=150.0, covariance=[[0.5, 0.0], [0.0, 0.5]])],
        horizon=0.02,
        dt=0.01,
    )
    problem = build_problem("point_mass", config)
    dp = solve_grid_dp(problem, [-2.0, -2.0], [2.0, 2.0], [13, 13])
    X = dp.spline.nodes
    drift, bmat = problem.drift(X), problem.control_matrix(X)
    axis = torch.linspace(-40, 40, 101, dtype=F64)
    dense_u = torch.cartesian_prod(axis, axis)  # (U, 2)
    for step in (0, 1):
        patches = dp.spline.patches(dp.coefficients[step + 1])
        chosen_u = dp.policy(torch.full((X.shape[0],), step * problem.dt, dtype=F64), X)
        chosen = dp.backup.score(patches, X, drift, bmat, chosen_u, False)[0]
        dense = torch.full_like(chosen, -torch.inf)
        for chunk in dense_u.split(2000):  # chunks keep the memory small
            U = chunk.shape[0]
            rep = lambda t: t.expand(U, *t.shape).reshape(-1, *t.shape[1:])  # noqa: E731, B023
            u_all = chunk[:, None, :].expand(U, X.shape[0], 2).reshape(-1, 2)
            scores = dp.backup.score(patches, rep(X), rep(drift), rep(bmat), u_all, False)[0]
            dense = torch.maximum(dense, scores.reshape(U, -1).max(0).values)
        assert (chosen >= dense - 1e-9).all()
