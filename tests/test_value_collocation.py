"""Value collocation against the exact answer of linear-quadratic problems (the Riccati recursion)."""

import pytest
import torch

from torchgc.baselines.riccati import riccati_matrices
from torchgc.basis import MixtureBasis, grid
from torchgc.derivatives import jet
from torchgc.policy import ValuePolicy
from torchgc.rollout import evaluate
from torchgc.solver import DivergenceError, solve
from torchgc.systems import build_problem
from torchgc.systems.linear import Config, matrices

F64 = torch.float64


LQ = dict(
    A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], Q=[[1.0, 0.0], [0.0, 0.5]], R=[[0.5]], Qf=[[2.0, 0.5], [0.5, 1.0]]
)


def riccati_value(config: dict):
    """The problem, P_n and the constant c_n of v_n(x) = -1/2 x'P_n x + c_n.

    The constant obeys c_n = (1 - dt/tau) c_{n+1} - dt/2 Tr[C C' P_{n+1}], c_N = 0: the scalar part of the
    same explicit-Euler step (noise enters the value only through it).
    """
    problem = build_problem("linear", config)
    mats = matrices(Config(**config))
    dt, N = problem.dt, problem.n_steps
    P = riccati_matrices(mats["A"], mats["B"], mats["Q"], mats["R"], mats["Qf"], dt, N, problem.discount)
    decay = 1.0 if problem.discount is None else 1.0 - dt / problem.discount
    const = torch.zeros(N + 1, dtype=F64)
    if mats["C"] is not None:
        D = mats["C"] @ mats["C"].mT
        for n in range(N - 1, -1, -1):
            const[n] = decay * const[n + 1] - 0.5 * dt * torch.trace(D @ P[n + 1])
    return problem, P, const


def max_errors(problem, policy, P, const, x):
    """Largest value and gradient errors over all steps, relative to the largest |v| and |p| at x."""
    v_err, p_err = 0.0, 0.0
    for n in range(problem.n_steps + 1):
        t = torch.full((x.shape[0],), n * problem.dt, dtype=F64)
        v_true = -0.5 * ((x @ P[n]) * x).sum(-1) + const[n]
        p_true = -x @ P[n]
        v_err = max(v_err, float((policy.value(t, x) - v_true).abs().max() / v_true.abs().max()))
        p_err = max(p_err, float((policy.value_gradient(t, x) - p_true).abs().max() / p_true.abs().max()))
    return v_err, p_err


@pytest.fixture(scope="module")
def test_points():
    return torch.rand(64, 2, dtype=F64, generator=torch.Generator().manual_seed(0)) * 4 - 2


def kernel_basis(n: int = 7) -> MixtureBasis:
    return MixtureBasis(grid([-2, -2], [2, 2], [n, n], dtype=F64), torch.eye(2, dtype=F64), degree=2)


@pytest.mark.parametrize(
    "extra",
    [dict(), dict(C=[[0.3], [0.1]], discount=2.0)],
    ids=["deterministic", "noise+discount"],
)
def test_derivative_fit_is_exact_on_lq(extra, test_points):
    problem, P, const = riccati_value(dict(LQ, horizon=0.5, dt=0.01, **extra))
    solution = solve(problem, kernel_basis(), method="value_collocation_derivatives")
    v_err, p_err = max_errors(problem, solution.policy, P, const, test_points)
    assert v_err < 1e-6
    assert p_err < 1e-5
    assert solution.diagnostics["clamped_fraction"].max() == 0  # the LQ value Hessian is negative definite


def test_hjb_fit_is_exact_on_lq_with_enough_points(test_points):
    """Eq. 13 alone has one row per point: with m = 400 >= K = 294 unknowns it pins the quadratic down."""
    problem, P, const = riccati_value(dict(LQ, horizon=0.5, dt=0.01, C=[[0.3], [0.1]]))
    points = grid([-2, -2], [2, 2], [20, 20], dtype=F64)
    solution = solve(problem, kernel_basis(), points, method="value_collocation")
    v_err, p_err = max_errors(problem, solution.policy, P, const, test_points)
    assert v_err < 1e-6 and p_err < 1e-6


def test_policy_reward_matches_riccati(test_points):
    from torchgc.baselines.riccati import RiccatiPolicy

    problem, P, _ = riccati_value(dict(LQ, horizon=0.5, dt=0.01))
    solution = solve(problem, kernel_basis(), method="value_collocation_derivatives")
    starts = grid([-1.5, -1.5], [1.5, 1.5], [5, 5], dtype=F64)
    ours = evaluate(problem, solution.policy, starts).avg_reward
    exact = evaluate(problem, RiccatiPolicy(problem, P), starts).avg_reward
    assert abs(ours - exact) < 1e-6 * abs(exact)


def test_closed_form_gradient_matches_forward_mode(test_points):
    """The policy's analytic grad v against torch.func derivatives of its own value, random weights."""
    basis = MixtureBasis(
        torch.randn(9, 3, dtype=F64), torch.tensor([[1.0, 0.2, 0.0], [0.2, 0.7, 0.1], [0, 0.1, 0.5]], dtype=F64), 2
    )
    weights = torch.randn(4, basis.n_features, dtype=F64)
    policy = ValuePolicy(
        basis, weights, lambda x: torch.eye(3, dtype=F64).expand(x.shape[0], 3, 3), torch.eye(3, dtype=F64), 0.1
    )
    x = torch.randn(20, 3, dtype=F64)
    t = torch.rand(20, dtype=F64) * 0.3
    expected = jet(lambda y: policy.value(t, y), x, 1)[1]
    torch.testing.assert_close(policy.value_gradient(t, x), expected, rtol=1e-12, atol=1e-12)


def test_degree_one_basis_uses_the_same_kernels():
    problem, _, _ = riccati_value(dict(LQ, horizon=0.05, dt=0.01))
    linear_basis = MixtureBasis(grid([-2, -2], [2, 2], [5, 5], dtype=F64), torch.eye(2, dtype=F64))
    solution = solve(problem, linear_basis, method="value_collocation_derivatives")
    assert solution.policy.basis.degree == 2
    assert torch.equal(solution.policy.basis.centres, linear_basis.centres)
    assert solution.n_parameters == 25 * 6


def test_unknown_method_and_option_are_named():
    problem, _, _ = riccati_value(dict(LQ, horizon=0.05, dt=0.01))
    with pytest.raises(ValueError, match="unknown method 'value'; known: clamped, rusanov, value_collocation"):
        solve(problem, kernel_basis(5), method="value")
    with pytest.raises(ValueError, match="method 'value_collocation' does not read 'hessian_clamp'"):
        solve(problem, kernel_basis(5), method="value_collocation", options={"hessian_clamp": 1.0})


def test_divergence_names_the_step():
    """A reward that grows away from the origin makes -dP/dt = ... - PMP + Q blow up in finite time."""
    config = dict(LQ, Q=[[-40.0, 0.0], [0.0, -40.0]], Qf=[[-5.0, 0.0], [0.0, -5.0]], horizon=3.0, dt=0.01)
    problem = build_problem("linear", config)
    with pytest.raises(DivergenceError, match="value_collocation_derivatives failed") as info:
        solve(problem, kernel_basis(5), method="value_collocation_derivatives", options={"hessian_clamp": None})
    assert 0 < info.value.step < problem.n_steps


def test_saved_value_policy_reloads_with_its_domain(tmp_path):
    """Saved and reloaded with its domain clamp: outside the points' box p is held at the boundary's."""
    from torchgc.policy import load_policy

    problem, _, _ = riccati_value(dict(LQ, horizon=0.05, dt=0.01))
    policy = solve(problem, kernel_basis(5), method="value_collocation_derivatives").policy
    policy.clamp_to(policy.basis.centres.amin(0), policy.basis.centres.amax(0))
    policy.save(tmp_path / "policy.pt")
    loaded = load_policy(tmp_path / "policy.pt", control_matrix=problem.control_matrix)
    assert isinstance(loaded, ValuePolicy)
    x, t = 3 * torch.randn(10, 2, dtype=F64), torch.rand(10, dtype=F64) * 0.05
    torch.testing.assert_close(loaded(t, x), policy(t, x), rtol=0, atol=0)
    torch.testing.assert_close(loaded.value_gradient(t, x), policy.value_gradient(t, x.clamp(-2, 2)), rtol=0, atol=0)


def test_runner_solves_by_value_collocation_and_reports_the_dp_reference(tmp_path):
    """A run with solver.method=value_collocation_derivatives and the grid_dp method (in-process: the
    subprocess entry point is tested in test_train.py)."""
    from torchgc.experiment.config import load_config
    from torchgc.experiment.runner import run

    from .helpers import ROOT

    overrides = ["problem.horizon=0.2", "solver.method=value_collocation_derivatives", "methods.grid_dp.n=[21,21]"]
    metrics = run(load_config(ROOT / "configs" / "lqr.yaml", overrides), tmp_path / "run", progress=False)
    methods = metrics["methods"]
    vc, ric, dp = (methods[k] for k in ("value_collocation_derivatives", "riccati", "grid_dp"))
    assert abs(vc["avg_reward"] - ric["avg_reward"]) < 1e-6 * abs(ric["avg_reward"])
    assert abs(dp["avg_reward"] - ric["avg_reward"]) < 1e-3 * abs(ric["avg_reward"])
    assert set(dp["gap"]) == {"value_collocation_derivatives", "riccati"} and dp["outside_fraction"] == 0.0
    assert (tmp_path / "run" / "policy.pt2").is_file()


def test_exported_value_policy_equals_the_live_one(tmp_path):
    from torchgc.export import export_policy, load_exported

    problem, _, _ = riccati_value(dict(LQ, horizon=0.05, dt=0.01))
    policy = solve(problem, kernel_basis(5), method="value_collocation_derivatives").policy
    exported = load_exported(export_policy(policy, tmp_path / "policy.pt2", 2))
    for batch in (1, 7):
        x, t = torch.randn(batch, 2, dtype=F64), torch.rand(batch, dtype=F64) * 0.06
        torch.testing.assert_close(exported(t, x), policy(t, x), rtol=1e-12, atol=1e-12)
