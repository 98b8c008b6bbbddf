"""Gradient collocation against closed-form truth: linear-quadratic problems and the Riccati recursion."""

import dataclasses
import math

import pytest
import torch

from torchgc import smoothed
from torchgc.baselines.riccati import RiccatiPolicy, linear_riccati_policy
from torchgc.fit import Design, FitOptions
from torchgc.hjb import HJBTerms, clamp_hessian
from torchgc.rewards import gaussian_quadrature
from torchgc.rollout import evaluate
from torchgc.separable import SeparableJet
from torchgc.solver import DivergenceError, solve
from torchgc.systems import build_problem

from . import problems


def max_relative_gradient_error(policy, reference, problem, x):
    err = 0.0
    for n in range(problem.n_steps + 1):
        t = torch.full((x.shape[0],), n * problem.dt, dtype=x.dtype)
        g, r = policy.value_gradient(t, x), reference.value_gradient(t, x)
        err = max(err, float((g - r).norm() / r.norm()))
    return err


@pytest.mark.parametrize(
    "changes, settings",
    [
        ({}, {}),
        ({"discount": 1.5}, {}),
        ({}, {"agreement_weight": 0.5, "hessian_clamp": 5.0}),
        # a filtered quadratic reward keeps its gradient and Hessian: LQ stays exact
        ({}, {"smoothing": [0.3, 0.1]}),
    ],
    ids=["undiscounted", "discounted", "strong-agreement", "reward-smoothing"],
)
def test_lq_matches_riccati_at_every_step(changes, settings):
    sys_cfg, problem, basis, starts = problems.lqr(**changes)
    std = settings.pop("smoothing", None)
    solved = problem if std is None else smoothed(problem, std)
    solution = solve(solved, basis, options=settings)
    exact = linear_riccati_policy(problem, sys_cfg)
    assert max_relative_gradient_error(solution.policy, exact, problem, starts) < 1e-6
    assert max_relative_gradient_error(solution.policy, exact, problem, basis.centres) < 1e-6
    gc, ric = evaluate(problem, solution.policy, starts), evaluate(problem, exact, starts)
    assert abs(gc.avg_reward - ric.avg_reward) < 1e-4 * abs(ric.avg_reward)
    # the LQ value Hessian is negative definite: the clamp never acts
    assert torch.equal(solution.clamp_removed, torch.zeros(basis.n_centres, dtype=torch.float64))


def test_lq_with_additive_noise():
    sys_cfg, problem, basis, starts = problems.lqr(C=[[0.3, 0.0], [0.0, 0.3]])
    noisy = solve(problem, basis)
    quiet = solve(build_problem("linear", dataclasses.replace(sys_cfg, C=None)), basis)
    exact = linear_riccati_policy(problem, sys_cfg)
    # Additive noise only adds a constant to v: the gradient is the noise-free one.
    assert max_relative_gradient_error(noisy.policy, quiet.policy, problem, starts) < 1e-7
    assert max_relative_gradient_error(noisy.policy, exact, problem, starts) < 1e-6
    gc = evaluate(problem, noisy.policy, starts, samples=32, seed=3)
    ric = evaluate(problem, exact, starts, samples=32, seed=3)
    assert gc.stderr > 0
    assert abs(gc.avg_reward - ric.avg_reward) < gc.stderr
    # The optimal expected return: -1/2 x'P_0 x minus the noise constant 1/2 sum_n dt Tr(C C' P_{n+1}).
    C = torch.tensor(sys_cfg.C, dtype=torch.float64)
    P = exact.P
    const = 0.5 * problem.dt * torch.einsum("ij,nji->", C @ C.mT, P[1:])
    value = float((-0.5 * torch.einsum("bi,ij,bj->b", starts, P[0], starts) - const).mean())
    assert abs(gc.avg_reward - value) < 4 * gc.stderr + 0.01 * abs(value)


@pytest.mark.parametrize("discount", [None, 1.5], ids=["undiscounted", "discounted"])
def test_state_dependent_noise_enters_through_the_trace_term(discount):
    # c(x) = [G_1 x, G_2 x]: the value stays quadratic, and the Riccati equation gains sum_l G_l' P G_l.
    G = [[[0.4, 0.0], [0.1, 0.3]], [[0.0, 0.2], [-0.3, 0.1]]]
    sys_cfg, problem, basis, starts = problems.lqr(G=G, discount=discount)
    exact = linear_riccati_policy(problem, sys_cfg)
    noise_free = linear_riccati_policy(problem, dataclasses.replace(sys_cfg, G=None))
    assert not torch.allclose(exact.P[0], noise_free.P[0], rtol=1e-2)  # the noise matters
    solution = solve(problem, basis)
    assert max_relative_gradient_error(solution.policy, exact, problem, starts) < 1e-5


def test_stiff_lq_is_sub_stepped_to_the_riccati_recursion_of_its_sub_steps():
    # Cheap control (R = 0.005) makes the closed loop at t = T stiff: dt rho(A - M Qf) > cfl = 1, beyond which the
    # explicit step's amplification 1 + dt (lambda_i + lambda_j) of the Hessian passes -1. The pass then takes
    # equal sub-steps, their count from the field at the start of each step; LQ stays exact against that recursion.
    sys_cfg, problem, basis, starts = problems.lqr(R=[[0.005]], horizon=0.5)
    solution = solve(problem, basis)
    A, B, Q, R = (torch.tensor(m, dtype=torch.float64) for m in (sys_cfg.A, sys_cfg.B, sys_cfg.Q, sys_cfg.R))
    M = B @ torch.linalg.solve(R, B.mT)
    P = torch.tensor(sys_cfg.Qf, dtype=torch.float64)
    Ps, counts = [P], []
    for _ in range(problem.n_steps):
        count = math.ceil(problem.dt * float(torch.linalg.eigvals(A - M @ P).abs().max()) - 1e-9)
        k = problem.dt / count
        for _ in range(count):
            P = P + k * (A.mT @ P + P @ A - P @ M @ P + Q)
        Ps.append(P)
        counts.append(count)
    exact = RiccatiPolicy(problem, torch.stack(Ps[::-1]))
    assert counts[0] == 4 and counts[-1] == 1  # sub-steps near t = T only
    assert solution.diagnostics["substeps"][problem.n_steps - 1] == 4
    assert max_relative_gradient_error(solution.policy, exact, problem, starts) < 1e-5  # more fits: more rounding
    plain = linear_riccati_policy(problem, sys_cfg)  # one Euler step per dt: off by far more
    assert max_relative_gradient_error(solution.policy, plain, problem, starts) > 1e-2


def lstsq_solve(design, Y, ridge):
    """The reference solve of a dense design: ``torch.linalg.lstsq`` (driver gelsd) of [A; sqrt(rho) I] against
    [Y; 0], rho = ridge * lambda_max(A'A)."""
    A = design.A
    rho = ridge * torch.linalg.eigvalsh(A.mT @ A)[-1]
    ridge_rows = torch.cat([A, rho.sqrt() * torch.eye(A.shape[1], dtype=A.dtype)])
    rhs = torch.cat([Y, Y.new_zeros(ridge_rows.shape[0] - Y.shape[0], Y.shape[1])])
    return torch.linalg.lstsq(ridge_rows, rhs, driver="gelsd").solution


def test_factored_solve_matches_the_lstsq_reference(monkeypatch):
    # every row of the design formed (no separable normal matrix), each fit solved by lstsq
    _, problem, basis, starts = problems.lqr(horizon=0.1)
    factored = solve(problem, basis)
    monkeypatch.setattr(SeparableJet, "build", staticmethod(lambda *args: None))
    ridge = FitOptions().ridge
    monkeypatch.setattr(Design, "solve", lambda design, Y: lstsq_solve(design, Y, ridge))
    direct = solve(problem, basis)
    assert torch.allclose(factored.policy.weights, direct.policy.weights, rtol=1e-8, atol=1e-9)


def test_eigendecomposition_solves_where_cholesky_fails(monkeypatch):
    # The dense design falls back to eigh where the regularised normal matrix does not factor (ridge 0 on a
    # singular design); on a well-posed one both give the same solve.
    _, problem, basis, starts = problems.lqr(horizon=0.1)
    factored = solve(problem, basis)
    monkeypatch.setattr(torch.linalg, "cholesky_ex", lambda A: (A, torch.ones((), dtype=torch.int32)))
    fallback = solve(problem, basis)
    torch.testing.assert_close(fallback.policy.weights, factored.policy.weights, rtol=1e-9, atol=1e-11)


def test_ridge_zero_on_a_singular_design_is_the_minimum_norm_fit():
    # Below the rounding of A'A the ridge regularises nothing: the solve is the pseudo-inverse over the
    # effective rank (its null directions dropped, as lstsq does), not 1 / e of rounding-level eigenvalues.
    g = torch.Generator().manual_seed(0)
    R, K, rank = 60, 30, 24
    U = torch.linalg.qr(torch.randn(R, K, generator=g, dtype=torch.float64))[0]
    V = torch.linalg.qr(torch.randn(K, K, generator=g, dtype=torch.float64))[0]
    singular_values = torch.cat(
        [torch.linspace(10.0, 1.0, rank, dtype=torch.float64), torch.zeros(K - rank, dtype=torch.float64)]
    )
    A = (U * singular_values) @ V.mT
    Y = torch.randn(R, 3, generator=g, dtype=torch.float64)
    design = Design([A], R, ridge=0.0)
    assert design.effective_rank == rank
    torch.testing.assert_close(design.solve(Y), torch.linalg.pinv(A, rtol=1e-10) @ Y, rtol=1e-12, atol=1e-12)


def test_float32_takes_cholesky_where_no_eigenvalue_is_at_rounding(monkeypatch):
    # float32's default ridge is below its rounding of A'A; on a design with no eigenvalue there the
    # pseudo-inverse would drop nothing, and Cholesky solves the same system more accurately than eigh.
    g = torch.Generator().manual_seed(0)
    A = torch.randn(80, 20, generator=g, dtype=torch.float64)
    Y = torch.randn(80, 3, generator=g, dtype=torch.float64)
    monkeypatch.setattr(torch.linalg, "eigh", lambda *a, **k: pytest.fail("eigh on a well-conditioned design"))
    design = Design([A.float()], 80, FitOptions().ridge)
    assert design.effective_rank == 20
    exact = torch.linalg.lstsq(A, Y).solution
    torch.testing.assert_close(design.solve(Y.float()).double(), exact, rtol=1e-5, atol=1e-5)


def test_divergence_is_detected_with_its_step():
    # A convex terminal reward (value Hessian +5 I) makes the Riccati equation escape in finite time.
    _, problem, basis, _ = problems.lqr(Qf=[[-5.0, 0.0], [0.0, -5.0]], horizon=1.0)
    with pytest.raises(DivergenceError) as info:
        solve(problem, basis, options={"hessian_clamp": None})
    assert 0 <= info.value.step < problem.n_steps
    assert f"step {info.value.step}" in str(info.value) and "grew" in info.value.cause
    # The clamp on the value Hessian is what keeps this problem finite.
    solve(problem, basis, options={"hessian_clamp": 1.0})


def test_non_finite_targets_stop_the_pass():
    _, problem, basis, _ = problems.lqr(horizon=0.1)
    bad = dataclasses.replace(
        problem, state_reward=lambda t, x: torch.where(t > 0.05, torch.nan, 0.0) * x[:, 0], reward_depends_on_time=True
    )
    with pytest.raises(DivergenceError, match="non-finite targets"):
        solve(bad, basis)


def test_neighbour_agreement_removes_the_cancelling_combinations():
    """On scenario A's 13x13 grid the value and Jacobian rows leave 90 of 507 directions to the ridge; the
    agreement rows determine them, and the weights stay small."""
    _, problem, basis, _ = problems.point_mass(horizon=0.1)
    plain = solve(problem, basis, options={"agreement_weight": 0.0})
    agreeing = solve(problem, basis)  # the default agreement weight
    assert plain.effective_rank < 0.9 * basis.n_features
    assert agreeing.effective_rank == basis.n_features
    assert agreeing.diagnostics["weight_norm"].max() < 1e-2 * plain.diagnostics["weight_norm"].max()


def test_u_shaped_obstacle_every_start_reaches_the_goal():
    """Scenario A with the paper's 13x13 grid and the default stabilisation."""
    sys_cfg, problem, basis, starts = problems.point_mass()
    solution = solve(problem, basis)
    assert solution.diagnostics["weight_norm"].isfinite().all()
    ev = evaluate(problem, solution.policy, starts)
    goal = torch.tensor(sys_cfg.goal, dtype=torch.float64)
    assert ((ev.final_states - goal).norm(dim=1) < 0.5).all()


def test_gaussian_quadrature_matches_closed_form_expectations():
    std = torch.tensor([0.3, 0.7], dtype=torch.float64)
    nodes, weights = gaussian_quadrature(std, 3)
    assert nodes.shape == (9, 2) and abs(float(weights.sum()) - 1.0) < 1e-14
    # three nodes integrate degree 5 exactly: E[z1^4] = 3 std1^4, E[z1^2 z2^2] = std1^2 std2^2
    assert abs(float((weights * nodes[:, 0] ** 4).sum()) - 3 * 0.3**4) < 1e-14
    assert abs(float((weights * nodes[:, 0] ** 2 * nodes[:, 1] ** 2).sum()) - 0.3**2 * 0.7**2) < 1e-14
    # a Gaussian bump exp(-|x - mu|^2 / s) filtered by N(0, std^2): prod_i sqrt(s / (s + 2 std_i^2))
    # exp(-(x_i - mu_i)^2 / (s + 2 std_i^2)); the rule converges to it (error 5e-3, 4e-7, 1e-13 at 5, 20, 40 nodes)
    s, x, mu = 0.5, torch.tensor([0.2, -0.1], dtype=torch.float64), torch.tensor([0.5, 0.3], dtype=torch.float64)
    exact = torch.prod(torch.sqrt(s / (s + 2 * std**2)) * torch.exp(-((x - mu) ** 2) / (s + 2 * std**2)))
    nodes, weights = gaussian_quadrature(std, 40)
    quad = (weights * torch.exp(-((x + nodes - mu) ** 2).sum(-1) / s)).sum()
    assert abs(float(quad - exact)) < 1e-12


def test_reward_smoothing_gives_the_filtered_bump_in_the_targets():
    # One bump -150 exp(-|x - mu|^2 / 0.5): filtered by N(0, std^2 I) in 2-D it is
    # -150 c exp(-|x - mu|^2 / (0.5 + 2 std^2)), c = 0.5 / (0.5 + 2 std^2); its gradient and Hessian follow.
    _, problem, basis, _ = problems.point_mass([problems.bump_line([3.0, 3.0])])
    std, X, mu = 0.3, basis.centres, torch.tensor([3.0, 3.0], dtype=torch.float64)
    w = 0.5 + 2 * std**2
    r = X - mu
    g = -150 * (0.5 / w) * torch.exp(-(r**2).sum(-1) / w)
    grad = g[:, None] * (-2 * r / w)
    hess = g[:, None, None] * (4 * r[:, :, None] * r[:, None, :] / w**2 - 2 * torch.eye(2, dtype=X.dtype) / w)
    terms = HJBTerms(smoothed(problem, [std], nodes=30), X)
    g0, g1, g2 = terms.reward(0)
    scale = float(g.abs().max())
    assert float((g0 - g).abs().max()) < 1e-8 * scale
    assert float((g1 - grad).abs().max()) < 1e-8 * scale
    assert float((g2 - hess).abs().max()) < 1e-8 * scale


def test_reward_smoothing_filters_the_targets_of_a_narrow_obstacle():
    _, problem, basis, starts = problems.point_mass()
    raw = solve(problem, basis)
    smooth = solve(smoothed(problem, [0.3]), basis)
    # the U's bumps are 0.25 apart: filtering changes the targets, so the fit, but not the goal-seeking
    assert float((smooth.policy.weights[0] - raw.policy.weights[0]).norm()) > 1e-3
    raw_reward, smooth_reward = (evaluate(problem, s.policy, starts).avg_reward for s in (raw, smooth))
    assert abs(smooth_reward - raw_reward) < 0.1 * abs(raw_reward)
    with pytest.raises(ValueError, match="std must be"):
        smoothed(problem, [-0.1])
    with pytest.raises(ValueError, match="std must be"):
        smoothed(problem, [0.1, 0.1, 0.1])


def test_clamp_reports_what_it_removes_from_each_point():
    U = torch.linalg.qr(torch.randn(3, 2, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0)))[0]
    evals = torch.tensor([[-3.0, 0.5], [0.5, 4.0], [2.0, 7.0]], dtype=torch.float64)
    J = (U * evals[:, None, :]) @ U.mT
    clamped = clamp_hessian(J, 1.0)
    assert torch.allclose(clamped.removed, torch.tensor([0.0, 3.0, 7.0], dtype=torch.float64), atol=1e-12)
    assert torch.allclose(torch.linalg.eigvalsh(clamped.hessian), evals.clamp_max(1.0), atol=1e-12)
    assert torch.allclose(clamped.top, evals[:, -1], atol=1e-12)
    assert clamped.info()["clamped_fraction"] == 2 / 3
    unclamped = clamp_hessian(J, None)
    assert not unclamped.removed.any() and torch.allclose(unclamped.hessian, J, atol=1e-12)


def test_closed_form_2x2_clamp_equals_the_eigendecomposition():
    """The 2-D clamp (closed form) against eigh's, on random matrices and on repeated and nearly repeated
    eigenvalues on either side of the bound, both above it, diagonal and large entries."""
    g = torch.Generator().manual_seed(1)
    special = torch.tensor(
        [
            [[3.0, 0.0], [0.0, 3.0]],  # repeated, above the bound
            [[-1.0, 0.0], [0.0, -1.0]],  # repeated, below
            [[1.0, 0.0], [0.0, 1.0]],  # repeated, at the bound
            [[2.0, 1e-9], [1e-9, 2.0]],  # nearly repeated, above
            [[1.0 + 1e-12, 0.0], [0.0, 1.0 - 1e-12]],  # nearly repeated, straddling the bound
            [[0.0, 5.0], [3.0, 0.0]],  # non-symmetric input
            [[1e6, 2.0], [2.0, -1e6]],
        ],
        dtype=torch.float64,
    )
    J = torch.cat([3 * torch.randn(500, 2, 2, dtype=torch.float64, generator=g), special])
    Js = 0.5 * (J + J.mT)
    evals, evecs = torch.linalg.eigh(Js)
    scale = Js.abs().amax((1, 2))[:, None, None].clamp_min(1.0)
    for upper in (1.0, 0.0, -4.0, None):
        clamped = clamp_hessian(J, upper)
        cut = evals if upper is None else evals.clamp_max(upper)
        expected = (evecs * cut[:, None, :]) @ evecs.mT
        assert ((clamped.hessian - expected).abs() / scale).max() < 1e-14
        assert torch.allclose(clamped.top, evals[:, -1], rtol=0, atol=1e-15 * float(scale.max()))
        removed = torch.zeros(len(J), dtype=torch.float64) if upper is None else (evals - upper).clamp_min(0).sum(-1)
        assert torch.allclose(clamped.removed, removed, rtol=0, atol=1e-9)
    # a point with nothing above the bound keeps its symmetrised Hessian exactly
    below = evals[:, -1] <= 1.0
    assert torch.equal(clamp_hessian(J, 1.0).hessian[below], Js[below])


def test_clamp_acts_on_the_ridge_of_an_obstacle_centred_on_a_collocation_point():
    """A bump's centre is a trough of v (a kink where escapes to either side part): its target Hessian is
    positive there, and that point is where the clamp removes most."""
    _, problem, basis, _ = problems.point_mass([problems.bump_line([3.0, 3.0])], horizon=0.2)
    solution = solve(problem, basis)
    removed = solution.clamp_removed
    assert removed.shape == (basis.n_centres,) and torch.equal(solution.collocation_points, basis.centres)
    assert solution.collocation_points[removed.argmax()].tolist() == [3.0, 3.0]
    far = (basis.centres - torch.tensor([3.0, 3.0], dtype=torch.float64)).norm(dim=1) > 4
    assert removed[far].max() < 1e-3 * removed.max()
    assert (solution.diagnostics["clamped_fraction"] > 0).any()


def test_closed_form_spectral_radius_equals_eigvals():
    from torchgc.gradient_collocation import spectral_radius

    g = torch.Generator().manual_seed(0)
    J = torch.randn(200, 2, 2, generator=g, dtype=torch.float64) * 3
    J[:5] = torch.tensor([[0.0, -2.0], [2.0, 0.0]])  # a complex pair of modulus 2
    J[5:10] = torch.tensor([[1.0, 1.0], [0.0, 1.0]])  # a repeated eigenvalue
    expected = torch.linalg.eigvals(J).abs().amax(-1)
    torch.testing.assert_close(spectral_radius(J), expected, rtol=1e-12, atol=1e-12)
    J3 = torch.randn(7, 3, 3, generator=g, dtype=torch.float64)
    torch.testing.assert_close(spectral_radius(J3), torch.linalg.eigvals(J3).abs().amax(-1))


def test_solution_tensors_are_ordinary_tensors():
    # The pass runs in inference mode; what it returns must be usable outside it (in place, with autograd).
    _, problem, basis, _ = problems.point_mass(grid_n=5, horizon=0.05)
    solution = solve(problem, basis)
    tensors = [solution.policy.weights, solution.clamp_removed, *solution.diagnostics.values()]
    assert not any(t.is_inference() for t in tensors)
    solution.diagnostics["residual"].mul_(2)


def test_stiffness_beyond_the_substep_limit_is_an_error():
    # v = -1e6 x^2 at the terminal time: the closed loop's dt rho(J_f) = 2e4 is beyond what sub-steps may fix.
    from torchgc import MixtureBasis, grid

    f64 = dict(dtype=torch.float64)
    problem = problems.integrator(lambda x: -1e6 * x[:, 0] ** 2, horizon=0.1)
    basis = MixtureBasis(grid([-1.0], [1.0], [9], **f64), torch.tensor([[25.0]], **f64))
    with pytest.raises(DivergenceError, match="stiffness number") as info:
        solve(problem, basis)
    assert info.value.step == problem.n_steps - 1


def test_flow_jacobian_is_the_closed_loop_flows_derivative():
    # The cart-pole has drift and a state-dependent b: J_f of f(x) = a(x) + b q^-1 b'(x) p(x), for a smooth field
    # p, against forward-mode derivatives of f itself.
    from torchgc.derivatives import jet

    problem = build_problem("cartpole", {})
    g = torch.Generator().manual_seed(1)
    X = torch.rand(16, 4, generator=g, dtype=torch.float64) * 2 - 1
    A = torch.randn(4, 4, generator=g, dtype=torch.float64)

    def field(x):
        return x @ A.mT + torch.sin(x).flip(-1)

    def flow(x):
        M = problem.control_matrix(x) @ torch.linalg.inv(problem.control_cost) @ problem.control_matrix(x).mT
        return problem.drift(x) + (M @ field(x)[:, :, None]).squeeze(-1)

    p0, p1, p2 = jet(field, X, 2)
    terms = HJBTerms(problem, X)
    Jf = terms.gradient(p0, p1, p2, None, 0).flow_jacobian
    torch.testing.assert_close(Jf, jet(flow, X, 1)[1], rtol=1e-12, atol=1e-12)
