"""The compact-support basis and the sparse backward pass against the dense ones and against Riccati."""

import math

import pytest
import torch
from omegaconf import OmegaConf

from torchgc.baselines.riccati import linear_riccati_policy
from torchgc.basis import MixtureBasis, grid
from torchgc.experiment.build import basis_and_points
from torchgc.experiment.config import ConfigError
from torchgc.export import export_policy, load_exported
from torchgc.gradient_collocation import ClampedOptions
from torchgc.linear_solvers import CHOLESPY_CUDA_COLUMNS, SparseRidgeSolver
from torchgc.policy import load_policy
from torchgc.rewards import with_goals
from torchgc.solver import solve
from torchgc.sparse import features_jet
from torchgc.systems import build_problem
from torchgc.systems.linear import Config as LinearConfig
from torchgc.systems.point_mass import Config as PointMassConfig
from torchgc.systems.point_mass import ObstacleLine

F64 = dict(dtype=torch.float64)


def scenario_a_basis(truncation=0.0):
    """Scenario A's 13x13 centres on [-3, 9]^2 with S = I / 2.5."""
    centres = grid([-3.0, -3.0], [9.0, 9.0], [13, 13], **F64)
    return MixtureBasis(centres, 0.4 * torch.eye(2, **F64), truncation=truncation)


def scenario_a_problem(horizon, device="cpu"):
    cov = [[0.5, 0.0], [0.0, 0.5]]
    lines = [
        ObstacleLine(start=[5.5, -0.5], end=[5.5, 6.5], alpha=150.0, covariance=cov),
        ObstacleLine(start=[0.5, -0.5], end=[5.25, -0.5], alpha=150.0, covariance=cov),
        ObstacleLine(start=[0.5, 6.5], end=[5.25, 6.5], alpha=150.0, covariance=cov),
    ]
    config = PointMassConfig(
        goal=[8.0, 3.0], goal_weight=[[10.0, 0.0], [0.0, 10.0]], control_cost=[[1.0, 0.0], [0.0, 1.0]],
        obstacles=lines, horizon=horizon,
    )  # fmt: skip
    return build_problem("point_mass", config, device=device)


def random_points(n, d, low, high, seed):
    return low + (high - low) * torch.rand(n, d, generator=torch.Generator().manual_seed(seed), **F64)


@pytest.mark.parametrize("tol", [1e-6, 1e-3])
def test_truncated_responsibilities_err_by_at_most_the_dropped_weight(tol):
    dense, cut = scenario_a_basis(), scenario_a_basis(tol)
    x = random_points(300, 2, -4.0, 10.0, seed=0)
    weights = torch.exp(-dense._quadratic_form(x, torch.arange(dense.n_centres).expand(300, -1)))
    dropped = torch.where(weights < tol, weights, 0.0).sum(-1)
    err = (cut.responsibilities(x) - dense.responsibilities(x)).abs().amax(-1)
    # removing mass `dropped` from a softmax changes each share by at most dropped / (what is kept)
    assert (err <= dropped / (weights.sum(-1) - dropped) * (1 + 1e-9) + 1e-15).all()
    assert err.max() > 0.1 * tol  # the truncation acts
    assert cut.n_window < dense.n_centres


@pytest.mark.parametrize("tol", [1e-8, 1e-4])
def test_truncated_derivatives_stay_within_the_tolerance(tol):
    """Values and x-derivatives up to order 3 of the basis, the sparse triplets against the dense jet."""
    dense, cut = scenario_a_basis(), scenario_a_basis(tol)
    x = random_points(40, 2, -3.0, 9.0, seed=1)
    reference = dense.features_jet(x, 3)
    for n, (i, e, col, value) in enumerate(features_jet(cut, x, 3)):
        full = torch.zeros(40 * 2**n, dense.n_features, **F64).index_put_((i * 2**n + e, col), value)
        err = (full - reference[n].reshape(40 * 2**n, -1)).abs().max()
        # the n-th derivative of a dropped kernel scales with |2 S (x - mu)|^n <= (2 sqrt(0.4 ln 1/tol))^n
        assert err < 3 * tol * (1 + 2 * (0.4 * -torch.log(torch.tensor(tol))).sqrt()) ** n


def test_tolerance_zero_is_the_dense_basis():
    dense, zero, tiny = scenario_a_basis(), scenario_a_basis(0.0), scenario_a_basis(1e-300)
    x = random_points(50, 2, -5.0, 11.0, seed=2)
    W = torch.randn(dense.n_features, 3, generator=torch.Generator().manual_seed(3), **F64)
    assert torch.equal(zero.features(x), dense.features(x)) and torch.equal(zero(x, W), dense(x, W))
    # the windowed code path, every weight above the tolerance: the dense basis to rounding
    assert tiny.truncated and tiny.n_window == dense.n_centres
    assert (tiny.features(x) - dense.features(x)).abs().max() < 1e-12
    assert (tiny(x, W) - dense(x, W)).abs().max() < 1e-12


def test_truncation_needs_grid_centres():
    centres = random_points(20, 2, 0.0, 1.0, seed=4)
    with pytest.raises(ValueError, match="needs centres on a grid"):
        MixtureBasis(centres, torch.eye(2, **F64), truncation=1e-6)


def test_sparse_solve_equals_dense_solve_on_scenario_a():
    problem, basis = scenario_a_problem(horizon=0.2), scenario_a_basis()
    dense = solve(problem, basis, options={"linear_solver": "dense"})
    sparse = solve(problem, basis, options={"linear_solver": "sparse"})
    assert math.isnan(sparse.condition_number) and sparse.effective_rank is None
    x = random_points(100, 2, -3.0, 9.0, seed=5)
    for n in range(problem.n_steps + 1):
        p_dense, p_sparse = (s.policy.value_gradient_at_step(n, x) for s in (dense, sparse))
        assert (p_sparse - p_dense).abs().max() < 1e-8 * p_dense.abs().max()
    assert torch.allclose(sparse.diagnostics["residual"], dense.diagnostics["residual"], rtol=1e-6, atol=1e-10)


def test_goals_share_the_sparse_factor():
    """Several goals on the sparse path: the (K, G d) weights equal the dense multi-goal solve's."""
    problem, basis = scenario_a_problem(horizon=0.1), scenario_a_basis(1e-6)
    goals = with_goals(problem, [[8.0, 3.0], [-2.0, 7.0]], 10 * torch.eye(2, **F64))
    dense = solve(goals, basis, options={"linear_solver": "dense"})
    sparse = solve(goals, basis, options={"linear_solver": "sparse"})
    assert len(sparse.policies) == 2
    for a, b in zip(sparse.policies, dense.policies):
        assert (a.weights - b.weights).abs().max() < 1e-8 * b.weights.abs().max()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_sparse_ridge_solve_in_blocks_of_columns_equals_the_dense_one(dtype):
    # more right-hand sides than cholespy's CUDA solve takes at once: they are solved in blocks of columns
    g = torch.Generator().manual_seed(0)
    A = torch.randn(300, 40, generator=g, **F64) * (torch.rand(300, 40, generator=g, **F64) < 0.2)
    Y = torch.randn(300, CHOLESPY_CUDA_COLUMNS + 3, generator=g, **F64)
    solver = SparseRidgeSolver(A.to(dtype).to_sparse(), 1e-6)
    expected = torch.linalg.solve(A.T @ A + solver.rho * torch.eye(40, **F64), A.T @ Y)
    W = solver.solve(Y.to(dtype))
    assert W.dtype == dtype
    assert (W.double() - expected).abs().max() < 1e3 * torch.finfo(dtype).eps * expected.abs().max()


@pytest.mark.parametrize("method", ["rusanov", "value_collocation", "value_collocation_derivatives"])
def test_the_dense_schemes_have_no_linear_solver_option(method):
    problem, basis = scenario_a_problem(horizon=0.05), scenario_a_basis(1e-6)
    with pytest.raises(ValueError, match=f"method '{method}' does not read 'linear_solver'"):
        solve(problem, basis, method=method, options={"linear_solver": "sparse"})


def test_linear_solver_and_truncation_are_checked():
    with pytest.raises(ValueError, match="linear_solver must be one of auto, dense, sparse, got 'qr'"):
        ClampedOptions(linear_solver="qr")
    block = dict(centres=dict(low=[0.0, 0.0], high=[1.0, 1.0], grid=[3, 3]), precision=[[1.0, 0.0], [0.0, 1.0]])
    cfg = OmegaConf.create({"solver": dict(block, collocation_points=None, resolutions_scale_precision=True)})
    for tol, ok in ((1e-6, True), (1.5, False)):
        cfg.solver.truncation = tol
        if ok:
            assert basis_and_points(cfg, torch.float64, "cpu")[0].truncation == tol
        else:
            with pytest.raises(ConfigError, match="'solver.truncation': truncation must be in \\[0, 1\\), got 1.5"):
                basis_and_points(cfg, torch.float64, "cpu")


def linear_problem(d):
    """A coupled stable d-D linear system, one control per pair of states, quadratic rewards."""
    g = torch.Generator().manual_seed(d)
    A = 0.3 * torch.randn(d, d, generator=g, **F64) - 0.5 * torch.eye(d, **F64)
    B = torch.randn(d, (d + 1) // 2, generator=g, **F64)
    Qf = torch.randn(d, d, generator=g, **F64)
    config = LinearConfig(
        A=A.tolist(), B=B.tolist(), Q=torch.eye(d).tolist(), R=torch.eye(B.shape[1]).tolist(),
        Qf=(Qf @ Qf.T / d + torch.eye(d)).tolist(), horizon=0.2,
    )  # fmt: skip
    return build_problem("linear", config), config


@pytest.mark.parametrize("d, n", [(3, 7), (4, 5)])
def test_lq_stays_exact_with_a_truncated_basis_and_the_sparse_solve(d, n):
    """Truncated kernels still sum to one, so identical local models reproduce a linear p exactly."""
    problem, config = linear_problem(d)
    h = 3.0 / (n - 1)
    basis = MixtureBasis(grid([-1.5] * d, [1.5] * d, [n] * d, **F64), 6.0 / h**2 * torch.eye(d, **F64), truncation=1e-3)
    assert basis.n_window < basis.n_centres
    solution = solve(problem, basis, options={"linear_solver": "sparse"})
    exact = linear_riccati_policy(problem, config)
    x = random_points(60, d, -1.2, 1.2, seed=6)
    for step in range(problem.n_steps + 1):
        t = torch.full((60,), step * problem.dt, **F64)
        p, ref = solution.policy.value_gradient(t, x), exact.value_gradient(t, x)
        assert (p - ref).norm() < 1e-6 * ref.norm()


def test_truncated_policy_saves_loads_and_exports(tmp_path):
    problem, basis = scenario_a_problem(horizon=0.05), scenario_a_basis(1e-4)
    policy = solve(problem, basis).policy
    t = torch.tensor([0.0, 0.02, 0.05, 0.031], **F64)
    x = random_points(4, 2, -3.0, 9.0, seed=7)
    policy.save(tmp_path / "p.pt")
    loaded = load_policy(tmp_path / "p.pt", control_matrix=problem.control_matrix)
    assert loaded.basis.truncation == 1e-4 and torch.equal(loaded(t, x), policy(t, x))
    exported = load_exported(export_policy(policy, tmp_path / "p.pt2", 2))
    assert torch.allclose(exported(t, x), policy(t, x), rtol=1e-12, atol=1e-12)
    # the per-row weight gather equals the shared-step path
    assert torch.allclose(policy.value_gradient(t[:1].expand(4), x), policy.value_gradient_at_step(0, x), rtol=1e-12)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_sparse_solve_on_cuda_equals_cpu():
    problem, basis = scenario_a_problem(horizon=0.1), scenario_a_basis(1e-4)
    options = {"linear_solver": "sparse"}
    cpu = solve(problem, basis, options=options)
    gpu = solve(scenario_a_problem(horizon=0.1, device="cuda"), basis.to("cuda"), options=options)
    assert torch.allclose(gpu.policy.weights.cpu(), cpu.policy.weights, rtol=1e-8, atol=1e-10)
