"""Gradient collocation (paper eqs. 14-19): the backward pass that fits p_t = grad_x v_t step by step.

Notation (problem.py for the problem's):

    m      collocation points X: (m, d)      K   basis size (basis.py)
    W_n    weights at t_n: (K, d)            p_n(x) = Phi(x) @ W_n
    P0     p at X: (m, a)                    P1[m, a, j] = d_j p_a      P2[m, a, j, l]   P3[m, a, j, l, r]
    M      b q^{-1} b': (m, a, b) and its derivatives M1 (.., j), M2 (.., j, l)
    A0     drift a(X): (m, a), A1 (.., j), A2 (.., j, l);   D = c c' (m, a, b) and D1, D2
    g1, g2 gradient and Hessian of the state reward at X

Step (s = t + dt, p_s known), SPEC section 2:

    F(x)   = (1 - dt/tau) p_s(x) + dt grad_x h(x)
    h(x)   = g_s(x) + 1/2 p_s' M p_s + a' p_s + 1/2 Tr[D J_ps]
    grad h = J_ps' f + N,   f = a + M p_s (the optimal flow),   N = g1 + 1/2 p_s' dM p_s + J_a' p_s + noise
    semi-Lagrangian variant (targets="semi_lagrangian"):  F(x) = p_s(x + dt f) - dt/tau p_s(x) + dt N(x)
    fit    p_t(X) ~ F(X),   J_pt(X) ~ J_F(X),   w_c * d2 p_t(X) ~ 0   (curvature rows)
           and  w_a * D W_t ~ 0   (neighbouring local models agree: MixtureBasis.neighbour_agreement)
    g1, g2 may be those of the state reward filtered by a Gaussian (reward_smoothing, below)

The design matrix [Phi; w_j dPhi; w_c d2Phi; w_a D] at the fixed points is the same at every step, so it is
factored once (a ridge-regularised eigendecomposition of its normal matrix) and each step is a handful of
einsums and one matrix product. With a compact-support basis (MixtureBasis truncation) the design and the
stacked basis derivatives are sparse matrices (sparse.py), the normal matrix is factored once by a sparse
Cholesky or solved by warm-started CG (linear_solvers.py), and each step is sparse products
(settings.linear_solver).

Stabilisation (SPEC section 7): the fitted field's curvature is penalised (curvature_weight), neighbouring
local models are pulled together (agreement_weight, the smoothness prior SPEC section 7 suggests), and the
eigenvalues of the symmetrised target Jacobian, the value Hessian, are clamped from above
(hessian_clamp). All three leave linear-quadratic problems exact: their p is linear (every local model the
same affine function) and their value Hessian negative definite. With overlapping kernels and m = k the
value and Jacobian rows leave combinations of neighbouring models that cancel at the points (effective rank
417 of 507 on scenario A); grown by the advection term they are what diverges, and the agreement rows
remove them (full rank, weight norm 2e3 instead of 5e6 there).

Reward smoothing (reward_smoothing): the targets sample g at the collocation points, so a feature narrower than
their spacing aliases. The arm's joint-limit wall (width 0.15 against spacing 0.157) is seen by the edge
column at slope 150 and by the next column at slope 5. Filtering g with a Gaussian of standard deviation
below the spacing before sampling it spreads the wall over both columns. The evaluation and every other
method keep the true reward. The filter is Gauss-Hermite quadrature (n nodes per dimension, exact for
polynomials up to degree 2n - 1), so a quadratic reward's gradient and Hessian, and LQ solutions, are unchanged.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from . import sparse
from .basis import MixtureBasis
from .derivatives import jet
from .linear_solvers import LINEAR_SOLVERS, SparseRidgeSolver, use_sparse
from .policy import FeedbackPolicy, GradientPolicy
from .problem import Problem, ProblemShapeError

__all__ = ["SolverSettings", "Solution", "DivergenceError", "gaussian_quadrature", "solve"]


class DivergenceError(RuntimeError):
    """The backward pass diverged or the fit failed; ``step`` is the time index n of the failed fit."""

    def __init__(self, step: int, time: float, cause: str, method: str = "gradient collocation"):
        super().__init__(f"{method} failed at step {step} (t = {time:.4g}): {cause}")
        self.step = step
        self.time = time
        self.cause = cause


@dataclass(frozen=True)
class SolverSettings:
    """Settings of the backward pass.

    The stabilisers' defaults were chosen by measured average reward on scenario A over 369 combinations of
    agreement, curvature and Jacobian weights and clamp levels (benchmarks/point_mass_settings.py): -31.7
    against -37.1 without the agreement rows (curvature 0.2, clamp 1).

    Args:
        ridge: Tikhonov regularisation, relative to the largest eigenvalue of the normal matrix.
        jacobian_weight: weight of the Jacobian rows against the value rows.
        curvature_weight: weight of the rows that pull the fitted field's second derivatives to zero;
            0 disables them.
        hessian_clamp: upper bound on the eigenvalues of the symmetrised target Jacobian (the value
            Hessian), or None for the paper's unclamped scheme.
        max_growth: divergence when the weight norm exceeds this multiple of the largest norm of the
            first two fits.
        max_residual: a failed fit when the relative residual of the value and Jacobian rows exceeds it.
        factorization: "cached" factors the design once; "lstsq" solves each step with
            ``torch.linalg.lstsq`` (driver gelsd), for collocation points that change between steps.
        targets: "eulerian" differentiates the advection term J_p' f at the points (SPEC section 2);
            "semi_lagrangian" evaluates p_s and J_ps at x + dt f(x) instead, which needs the basis at moved
            points each step but no second derivatives of the fitted field in the advection.
        clamp_to_domain: the returned policy evaluates its model at x clamped to the bounding box of the
            collocation points (GradientPolicy's ``domain``), holding p constant outside the fitted region.
        agreement_weight: weight of the rows that pull neighbouring local models together (their values
            and derivatives at the midpoint, MixtureBasis.neighbour_agreement); 0 disables them.
        reward_smoothing: standard deviations (one per state dimension, or one for all) of the Gaussian
            filter applied to the state reward g in the targets (module docstring); None: the raw reward.
        reward_smoothing_nodes: Gauss-Hermite nodes per dimension of that filter: the reward's derivatives
            are evaluated nodes^d times as often.
        linear_solver: "dense" (the eigendecomposition above), "sparse" (the design as a sparse matrix, its
            normal matrix factored once by a sparse Cholesky), "cg" (sparse, warm-started conjugate gradients,
            no factor), or "auto": sparse for a truncated basis above the size where it is faster
            (linear_solvers.use_sparse). The sparse paths need factorization "cached".
    """

    ridge: float = 1e-12
    jacobian_weight: float = 0.5
    curvature_weight: float = 0.15
    hessian_clamp: float | None = 5.0
    max_growth: float = 1e6
    max_residual: float = 0.9
    factorization: str = "cached"
    targets: str = "eulerian"
    clamp_to_domain: bool = False
    agreement_weight: float = 0.02
    reward_smoothing: list[float] | None = None
    reward_smoothing_nodes: int = 3
    linear_solver: str = "auto"

    def __post_init__(self) -> None:
        if self.ridge < 0 or self.jacobian_weight <= 0 or self.curvature_weight < 0 or self.agreement_weight < 0:
            raise ValueError(
                "SolverSettings: ridge, curvature_weight and agreement_weight must be >= 0, jacobian_weight > 0"
            )
        if self.factorization not in ("cached", "lstsq"):
            raise ValueError(f"SolverSettings: factorization must be 'cached' or 'lstsq', got {self.factorization!r}")
        if self.targets not in ("eulerian", "semi_lagrangian"):
            raise ValueError(f"SolverSettings: targets must be 'eulerian' or 'semi_lagrangian', got {self.targets!r}")
        if self.max_growth <= 1 or not 0 < self.max_residual:
            raise ValueError("SolverSettings: max_growth must be > 1 and max_residual > 0")
        if self.reward_smoothing is not None and (len(self.reward_smoothing) == 0 or min(self.reward_smoothing) < 0):
            raise ValueError(
                f"SolverSettings: reward_smoothing must be None or a non-empty list of standard deviations >= 0, "
                f"got {self.reward_smoothing!r}"
            )
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"SolverSettings: linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}"
            )
        if self.linear_solver in ("sparse", "cg") and self.factorization != "cached":
            raise ValueError(f"SolverSettings: linear_solver {self.linear_solver!r} needs factorization 'cached'")
        if self.reward_smoothing_nodes < 1:
            raise ValueError(f"SolverSettings: reward_smoothing_nodes must be >= 1, got {self.reward_smoothing_nodes}")


@dataclass
class Solution:
    """The result of ``solve``: the policy and the per-step diagnostics of its fit.

    ``diagnostics`` holds (N+1,) tensors indexed by step n: ``residual`` (relative residual of the value
    and Jacobian rows), ``weight_norm``, ``max_hessian_eigenvalue`` (before the clamp) and
    ``clamped_fraction`` (share of collocation points whose target Hessian was clamped).
    ``condition_number`` is that of the ridge-regularised fit (the square root of the normal matrix's, with
    the ridge added), ``effective_rank`` the number of design directions the ridge does not suppress; both
    need the normal matrix's spectrum, so the sparse solvers report nan and None.
    ``clamp_removed`` (m,) sums over the pass what the Hessian clamp took off the target Hessian's
    eigenvalues at each of the ``collocation_points`` (m, d): it marks where the stabiliser changed the
    problem (None when the fits have no clamp step: value collocation without derivative rows).
    """

    policy: FeedbackPolicy
    diagnostics: dict[str, Tensor]
    collocation_points: Tensor
    clamp_removed: Tensor | None
    condition_number: float
    effective_rank: int | None
    n_parameters: int
    solve_seconds: float
    setup_seconds: float = 0.0
    settings: SolverSettings = field(default_factory=SolverSettings)


class _Design:
    """The stacked design matrix at fixed collocation points and its ridge-regularised solve.

    ``target_rows``: the rows from this one on (the stabilisers') always have zero targets, so the cached solve
    keeps only the first target_rows columns of the (K, R) solve matrix: less to form and to multiply each step.
    """

    def __init__(self, blocks: list[Tensor], settings: SolverSettings, target_rows: int | None = None):
        self.A = torch.cat(blocks, dim=0)  # (R, K)
        self.settings = settings
        self.target_rows = self.A.shape[0] if target_rows is None else target_rows
        self.sparse_solver = None
        if self.A.is_sparse:  # linear_solvers.py: factored once, no spectrum
            method = "cg" if settings.linear_solver == "cg" else "sparse"
            self.sparse_solver = SparseRidgeSolver(self.A, settings.ridge, method, self.target_rows)
            self.condition_number, self.effective_rank = float("nan"), None
            return
        normal = self.A.mT @ self.A
        evals, evecs = torch.linalg.eigh(normal)
        top = evals[-1]
        rho = settings.ridge * top
        # The conditioning of what is solved: the ridge-regularised normal equations. The design itself is
        # often rank-deficient (wide kernels), where its own condition number is infinite.
        self.condition_number = float(torch.sqrt((top + rho) / (evals[0].clamp_min(0.0) + rho)))
        self.effective_rank = int((evals > max(float(rho), float(top) * torch.finfo(top.dtype).eps)).sum())
        if settings.factorization == "cached":
            self.solve_matrix = (evecs / (evals + rho)) @ (evecs.mT @ self.A[: self.target_rows].mT)  # (K, rows)
        else:
            eye = torch.eye(self.A.shape[1], dtype=self.A.dtype, device=self.A.device)
            self.A_ridge = torch.cat([self.A, torch.sqrt(rho) * eye])

    def solve(self, Y: Tensor) -> Tensor:
        if self.sparse_solver is not None:
            return self.sparse_solver.solve(Y)
        if self.settings.factorization == "cached":
            return self.solve_matrix @ Y[: self.target_rows]
        Y_ridge = torch.cat([Y, Y.new_zeros(self.A.shape[1], Y.shape[1])])
        return torch.linalg.lstsq(self.A_ridge, Y_ridge, driver="gelsd" if Y.device.type == "cpu" else None).solution

    def fit(self, Y: Tensor, n_target_rows: int, n: int, t_n: float, method: str) -> tuple[Tensor, dict[str, float]]:
        """Weights for targets Y (R, n_out), checked: finite, and explaining the first n_target_rows rows
        (the ones with nonzero targets) to within settings.max_residual."""
        W = self.solve(Y)
        fitted = self.sparse_solver.product(W, n_target_rows) if self.sparse_solver else self.A[:n_target_rows] @ W
        residual = float((fitted - Y[:n_target_rows]).norm() / Y[:n_target_rows].norm().clamp_min(1e-300))
        info = {"residual": residual, "weight_norm": float(W.norm())}
        if not torch.isfinite(W).all():
            raise DivergenceError(n, t_n, "the least-squares fit returned non-finite weights", method)
        if residual > self.settings.max_residual:
            raise DivergenceError(
                n,
                t_n,
                f"the fit explains too little of its targets (relative residual {residual:.3g} > "
                f"max_residual {self.settings.max_residual}); the design is singular or the targets are not "
                "representable",
                method,
            )
        return W, info


def gaussian_quadrature(std: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """Nodes (n^d, d) and weights (n^d,) of the tensor-product Gauss-Hermite rule for E[f(x + z)],
    z ~ N(0, diag(std^2)): exact for polynomials of degree up to 2n - 1 in each coordinate.

    The one-dimensional rule comes from the eigendecomposition of the probabilists' Hermite Jacobi matrix
    (Golub-Welsch), so dtype and device follow ``std``.
    """
    off = torch.arange(1, n, dtype=std.dtype, device=std.device).sqrt()
    nodes_1d, vecs = torch.linalg.eigh(torch.diag(off, 1) + torch.diag(off, -1))
    weights_1d = vecs[0] ** 2
    d = std.shape[0]
    nodes = torch.cartesian_prod(*[nodes_1d] * d).reshape(-1, d) * std
    weights = torch.cartesian_prod(*[weights_1d] * d).reshape(-1, d).prod(-1)
    return nodes, weights


class _HJBTerms:
    """The problem's terms at fixed collocation points X (m, d), and the Hamiltonian

        h(x) = g_s(x) + 1/2 p' M p + a' p + 1/2 Tr[D J_p]

    with its x-derivatives, as contractions of p = grad v and its derivatives P0..P3 at X (module notation).
    Time-invariant terms are evaluated once; the state reward's, filtered when settings.reward_smoothing is set.
    """

    def __init__(self, problem: Problem, X: Tensor, settings: SolverSettings):
        self.problem, self.X = problem, X
        self.stochastic = problem.stochastic
        m, d = X.shape
        N, dt = problem.n_steps, problem.dt
        q_inv = torch.linalg.inv(problem.control_cost)
        self.A0, self.A1, self.A2 = jet(problem.drift, X, 2)
        self.M0, self.M1, self.M2 = jet(
            lambda x: problem.control_matrix(x) @ q_inv @ problem.control_matrix(x).mT, X, 2
        )
        if self.stochastic:
            self.D0, self.D1, self.D2 = jet(lambda x: problem.diffusion(x) @ problem.diffusion(x).mT, X, 2)

        nodes, node_weights = X.new_zeros(1, d), X.new_ones(1)
        if settings.reward_smoothing is not None:
            std = torch.as_tensor(settings.reward_smoothing, dtype=X.dtype, device=X.device)
            if std.shape[0] not in (1, d):
                raise ProblemShapeError(
                    f"solver.reward_smoothing: one standard deviation or one per state dimension ({d}), "
                    f"got {len(settings.reward_smoothing)}"
                )
            nodes, node_weights = gaussian_quadrature(std.expand(d), settings.reward_smoothing_nodes)

        def reward_jets(times: Tensor) -> list[Tensor]:
            """g, its gradient and Hessian at (s, X) for each s in times: (T, m), (T, m, d), (T, m, d, d),
            each the quadrature-weighted mean over the filter's nodes."""
            ts = times.repeat_interleave(m)
            jets = [0.0, 0.0, 0.0]
            for node, weight in zip(nodes, node_weights):
                parts = jet(lambda x: problem.state_reward(ts, x), (X + node).repeat(times.shape[0], 1), 2)
                jets = [acc + weight * part for acc, part in zip(jets, parts)]
            return [jets[0].reshape(-1, m), jets[1].reshape(-1, m, d), jets[2].reshape(-1, m, d, d)]

        if problem.reward_depends_on_time:
            # Row n holds g at s = t_{n+1}, the time the fit of step n reads; times are batched in chunks of
            # about 20000 rows so that a time-varying reward costs a few calls, not one per step.
            s_times = (torch.arange(N, dtype=X.dtype, device=X.device) + 1) * dt
            chunks = [reward_jets(c) for c in s_times.split(max(1, 20000 // m))]
            self.G = [torch.cat(parts) for parts in zip(*chunks)]
        else:
            self.G = reward_jets(X.new_zeros(1))
        # Terms whose coefficients vanish at every point (zero drift, constant b) are skipped.
        self.has_drift = bool(self.A0.any() or self.A1.any() or self.A2.any())
        self.varying_b = bool(self.M1.any() or self.M2.any())

    def reward(self, n: int) -> list[Tensor]:
        """[g_s(X): (m,), its gradient (m, d), its Hessian (m, d, d)] for the fit of step n (s = t_{n+1})."""
        i = n if self.problem.reward_depends_on_time else 0
        return [G[i] for G in self.G]

    def value(self, P0: Tensor, P1: Tensor, n: int) -> Tensor:
        """h(X) for the fit of step n: (m,)."""
        h = self.reward(n)[0] + 0.5 * torch.einsum("ma,mab,mb->m", P0, self.M0, P0) + (self.A0 * P0).sum(-1)
        if self.stochastic:
            h = h + 0.5 * torch.einsum("mab,mab->m", self.D0, P1)
        return h

    def flow(self, P0: Tensor, P1: Tensor) -> tuple[Tensor, Tensor]:
        """The optimal flow f = a + M p at X (m, d) and its Jacobian (m, d, d)."""
        f = (self.M0 @ P0[:, :, None]).squeeze(-1)
        Jf = self.M0 @ P1
        if self.varying_b:
            Jf = Jf + torch.einsum("ma,mabj->mbj", P0, self.M1)
        if self.has_drift:
            f, Jf = f + self.A0, Jf + self.A1
        return f, Jf

    def gradient(self, P0: Tensor, P1: Tensor, P2: Tensor, P3: Tensor | None, n: int) -> tuple[Tensor, Tensor]:
        """grad_x h (m, d) and its Jacobian, the Hessian of h (m, d, d), for the fit of step n; P3 is needed
        only with noise."""
        _, g1, g2 = self.reward(n)
        A0, A1, A2, M0, M1, M2 = self.A0, self.A1, self.A2, self.M0, self.M1, self.M2
        MP1 = M0 @ P1
        pM0 = (P0[:, None, :] @ M0).squeeze(1)
        grad_h = g1 + (P0[:, None, :] @ MP1).squeeze(1)
        H = g2 + P1.mT @ MP1 + torch.einsum("mb,mbjl->mjl", pM0, P2)
        if self.varying_b:
            pM1 = torch.einsum("ma,mabj->mbj", P0, M1)
            T = pM1.mT @ P1
            grad_h = grad_h + 0.5 * (P0[:, None, :] @ pM1).squeeze(1)
            H = H + T + T.mT + 0.5 * torch.einsum("mb,mbjl->mjl", P0, torch.einsum("ma,mabjl->mbjl", P0, M2))
        if self.has_drift:
            grad_h = grad_h + (P0[:, None, :] @ A1).squeeze(1) + (A0[:, None, :] @ P1).squeeze(1)
            AP = A1.mT @ P1
            H = H + torch.einsum("majl,ma->mjl", A2, P0) + AP + AP.mT + torch.einsum("ma,majl->mjl", A0, P2)
        if self.stochastic:
            D0, D1, D2 = self.D0, self.D1, self.D2
            grad_h = grad_h + 0.5 * (torch.einsum("mabj,mab->mj", D1, P1) + torch.einsum("mab,mabj->mj", D0, P2))
            D1P2 = torch.einsum("mabj,mabl->mjl", D1, P2)
            H = H + 0.5 * (
                torch.einsum("mabjl,mab->mjl", D2, P1) + D1P2 + D1P2.mT + torch.einsum("mab,mabjl->mjl", D0, P3)
            )
        return grad_h, H


def _clamped_hessian(J: Tensor, settings: SolverSettings) -> tuple[Tensor, dict]:
    """The symmetrised target Hessian (m, d, d) with its eigenvalues clamped at settings.hessian_clamp.

    info["clamp_removed"] (m,) is what the clamp took off each point's eigenvalues, sum_k max(0, e_k - clamp).
    """
    Js = 0.5 * (J + J.mT)
    evals, evecs = torch.linalg.eigh(Js)
    top = evals[:, -1]
    info = {"max_hessian_eigenvalue": float(top.max()), "clamped_fraction": 0.0, "clamp_removed": torch.zeros_like(top)}
    if settings.hessian_clamp is not None:
        over = top > settings.hessian_clamp
        info["clamped_fraction"] = float(over.to(J.dtype).mean())
        info["clamp_removed"] = (evals - settings.hessian_clamp).clamp_min(0.0).sum(-1)
        Js = (evecs * evals.clamp_max(settings.hessian_clamp)[:, None, :]) @ evecs.mT
    return Js, info


def _check_inputs(problem: Problem, basis: MixtureBasis, collocation_points: Tensor | None, caller: str) -> Tensor:
    """The collocation points (default: the centres), checked against the problem and the basis."""
    X = basis.centres if collocation_points is None else collocation_points
    if X.ndim != 2 or X.shape[1] != problem.state_dim or basis.dim != problem.state_dim:
        raise ProblemShapeError(
            f"{caller}: collocation points must be (m, {problem.state_dim}) and the basis {problem.state_dim}-D, "
            f"got points {tuple(X.shape)} and basis dimension {basis.dim}"
        )
    problem.check(X)
    if basis.centres.dtype != X.dtype or basis.centres.device != X.device:
        raise ProblemShapeError(f"{caller}: basis and collocation points must share dtype and device")
    return X


def _backward_pass(
    problem: Problem,
    weight_shape: tuple[int, ...],
    terminal_fit: Callable[[], tuple[Tensor, dict[str, float]]],
    step_fit: Callable[[int, Tensor], tuple[Tensor, dict[str, float]]],
    settings: SolverSettings,
    callback: Callable[[int, dict[str, float]], None] | None,
    like: Tensor,
    method: str,
) -> tuple[Tensor, dict[str, Tensor]]:
    """Run the fits from n = N down to 0, watch the weights for divergence, collect diagnostics.

    ``step_fit(n, W_next)`` returns the weights at t_n from those at t_{n+1}. Returns the weights
    (N+1, *weight_shape), the (N+1,) diagnostics and the per-point sum over the fits of info["clamp_removed"]
    (None when the fits report none).
    """
    N, dt = problem.n_steps, problem.dt
    weights = like.new_empty(N + 1, *weight_shape)
    diag = {
        key: torch.zeros(N + 1, dtype=torch.float64)
        for key in ("residual", "weight_norm", "max_hessian_eigenvalue", "clamped_fraction")
    }
    clamp_removed = None
    W, info = terminal_fit()
    reference_norm = info["weight_norm"]
    for n in range(N, -1, -1):
        if n < N:
            W, info = step_fit(n, weights[n + 1])
            if n == N - 1:
                reference_norm = max(reference_norm, info["weight_norm"])
            elif info["weight_norm"] > settings.max_growth * max(reference_norm, torch.finfo(like.dtype).tiny):
                raise DivergenceError(
                    n,
                    n * dt,
                    f"the weights grew by a factor {info['weight_norm'] / reference_norm:.3g} "
                    f"(max_growth {settings.max_growth:g}); the largest target Hessian eigenvalue was "
                    f"{info['max_hessian_eigenvalue']:.3g}; enable or lower solver.hessian_clamp, raise "
                    "solver.curvature_weight, or use a smaller dt",
                    method,
                )
        weights[n] = W
        removed = info.pop("clamp_removed", None)
        if removed is not None:
            clamp_removed = removed if clamp_removed is None else clamp_removed + removed
        for key, value in info.items():
            diag[key][n] = value
        if callback is not None:
            callback(n, info)
    return weights, diag, clamp_removed


def _solution(
    policy_class: type,
    problem: Problem,
    basis: MixtureBasis,
    X: Tensor,
    weights: Tensor,
    diagnostics: dict[str, Tensor],
    clamp_removed: Tensor | None,
    design: _Design,
    settings: SolverSettings,
    start: float,
    setup_seconds: float,
) -> Solution:
    """The Solution of a finished backward pass (gradient or value collocation): its policy and figures."""
    domain = (X.amin(0), X.amax(0)) if settings.clamp_to_domain else None
    policy = policy_class(basis, weights, problem.control_matrix, problem.control_cost, problem.dt, domain=domain)
    return Solution(
        policy=policy,
        diagnostics=diagnostics,
        collocation_points=X,
        clamp_removed=clamp_removed,
        condition_number=design.condition_number,
        effective_rank=design.effective_rank,
        n_parameters=weights[0].numel(),
        solve_seconds=time.perf_counter() - start,
        setup_seconds=setup_seconds,
        settings=settings,
    )


def _sparse_design(basis: MixtureBasis, X: Tensor, order: int, settings: SolverSettings) -> tuple[list[Tensor], Tensor]:
    """The design [Phi; w_j dPhi; w_c d2Phi; w_a D] as one sparse (R, K) block and the stacked basis derivatives
    Phi_stack (m n_rows, K), sparse, in the row layouts of the dense path of ``solve``."""
    m, d = X.shape
    K = basis.n_features
    jets = sparse.features_jet(basis, X, order)  # order n: (point i, entry e, column, value)
    offsets = [0, 1, 1 + d, 1 + d + d * d]
    n_rows = offsets[order + 1] if order < 3 else offsets[3] + d**3
    stack = [(i * n_rows + offsets[n] + e, col, v) for n, (i, e, col, v) in enumerate(jets)]
    Phi_stack = sparse.to_sparse(*(torch.cat(parts) for parts in zip(*stack)), (m * n_rows, K), csr=True)
    (i0, _, c0, v0), (i1, e1, c1, v1) = jets[0], jets[1]
    rows, cols, values = [i0, m + i1 * d + e1], [c0, c1], [v0, settings.jacobian_weight * v1]
    n_design = m * (1 + d)
    if settings.curvature_weight > 0:
        upper_r, upper_c = torch.triu_indices(d, d, device=X.device)
        pair = torch.full((d * d,), -1, dtype=torch.long, device=X.device)
        pair[upper_r * d + upper_c] = torch.arange(len(upper_r), device=X.device)
        i2, e2, c2, v2 = jets[2]
        upper = pair[e2] >= 0
        rows.append(n_design + i2[upper] * len(upper_r) + pair[e2[upper]])
        cols.append(c2[upper])
        values.append(settings.curvature_weight * v2[upper])
        n_design += m * len(upper_r)
    if settings.agreement_weight > 0:
        D = basis.neighbour_agreement(sparse=True)
        rows.append(n_design + D.indices()[0])
        cols.append(D.indices()[1])
        values.append(settings.agreement_weight * D.values())
        n_design += D.shape[0]
    A = sparse.to_sparse(torch.cat(rows), torch.cat(cols), torch.cat(values), (n_design, K))
    return [A], Phi_stack


def solve(
    problem: Problem,
    basis: MixtureBasis,
    collocation_points: Tensor | None = None,
    settings: SolverSettings | None = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> Solution:
    """Run the gradient-collocation backward pass and return the policy.

    Args:
        problem: the control problem; its dtype and device must match the basis and points.
        basis: a degree-1 MixtureBasis (the gradient model).
        collocation_points: (m, d); defaults to the basis centres.
        settings: SolverSettings; defaults to SolverSettings().
        callback: called after each fit as ``callback(n, diagnostics)`` with n from N down to 0 and plain
            float diagnostics, for progress bars and logging.

    Raises:
        ProblemShapeError: a problem callable breaks the shape contract (problem.py).
        DivergenceError: the pass diverged or a fit failed; no policy is returned.
    """
    settings = settings or SolverSettings()
    start = time.perf_counter()
    if basis.degree != 1:
        raise ValueError("solve: gradient collocation needs a degree-1 basis (local linear features)")
    X = _check_inputs(problem, basis, collocation_points, "solve")

    m, d = X.shape
    dt = problem.dt
    stochastic = problem.stochastic
    decay = 1.0 if problem.discount is None else 1.0 - dt / problem.discount
    method = "gradient collocation"

    # Constants at the fixed points: basis derivatives and time-invariant problem terms.
    order = 3 if stochastic else 2
    n_rows = 1 + d + d * d + (d**3 if stochastic else 0)
    if use_sparse(basis, settings.linear_solver):
        blocks, Phi_stack = _sparse_design(basis, X, order, settings)
    else:
        Phi = basis.features_jet(X, order)
        rows, cols = torch.triu_indices(d, d, device=X.device)
        blocks = [Phi[0], settings.jacobian_weight * Phi[1].reshape(m * d, -1)]
        if settings.curvature_weight > 0:
            blocks.append(settings.curvature_weight * Phi[2][:, rows, cols].reshape(m * len(rows), -1))
        if settings.agreement_weight > 0:
            blocks.append(settings.agreement_weight * basis.neighbour_agreement())
        # Basis values and derivatives stacked, so that one product gives p, J_p, d2 p (and d3 p) at X.
        stack = [Phi[0][:, None], Phi[1]] + [P.reshape(m, d**k, -1) for k, P in enumerate(Phi) if k >= 2]
        Phi_stack = torch.cat(stack, 1).reshape(m * n_rows, -1)
    n_target_rows = m * (1 + d)
    design = _Design(blocks, settings, n_target_rows)
    zeros_curv = X.new_zeros(design.A.shape[0] - n_target_rows, d)
    terms = _HJBTerms(problem, X, settings)

    def fit(n: int, F: Tensor, JF: Tensor) -> tuple[Tensor, dict[str, float]]:
        t_n = n * dt
        if not (torch.isfinite(F).all() and torch.isfinite(JF).all()):
            raise DivergenceError(
                n, t_n, "non-finite targets: the dynamics, rewards or the previous fit gave NaN/inf", method
            )
        Js, info = _clamped_hessian(JF, settings)
        Y = torch.cat([F, settings.jacobian_weight * Js.permute(0, 2, 1).reshape(m * d, d), zeros_curv])
        W, fit_info = design.fit(Y, n_target_rows, n, t_n, method)
        return W, info | fit_info

    def step_fit(n: int, W: Tensor) -> tuple[Tensor, dict[str, float]]:
        P = (Phi_stack @ W).reshape(m, n_rows, d).transpose(1, 2)  # (m, a, derivative index)
        P0, P1 = P[:, :, 0], P[:, :, 1 : 1 + d]
        P2 = P[:, :, 1 + d : 1 + d + d * d].reshape(m, d, d, d)
        P3 = P[:, :, 1 + d + d * d :].reshape(m, d, d, d, d) if stochastic else None
        grad_h, H = terms.gradient(P0, P1, P2, P3, n)
        if settings.targets == "eulerian":
            return fit(n, decay * P0 + dt * grad_h, decay * P1 + dt * H)
        # Semi-Lagrangian: grad h = J_p' f + N with the optimal flow f = a + M p; p_s is read at the foot of
        # the characteristic y = x + dt f(x) instead of advected, and the sources N stay at x. The discount
        # stays at x too, so that the step is the Riccati recursion exactly on linear-quadratic problems.
        f, Jf = terms.flow(P0, P1)
        N = grad_h - (P1.mT @ f[:, :, None]).squeeze(-1)
        JN = H - torch.einsum("majl,ma->mjl", P2, f) - P1.mT @ Jf
        Py = basis.features_jet(X + dt * f, 1)
        Py0, Py1 = Py[0] @ W, torch.einsum("mjK,Ka->maj", Py[1], W)
        F = Py0 - (1.0 - decay) * P0 + dt * N
        return fit(n, F, Py1 + dt * Py1 @ Jf - (1.0 - decay) * P1 + dt * JN)

    def terminal_fit() -> tuple[Tensor, dict[str, float]]:
        g_T = jet(problem.terminal_reward, X, 2)
        return fit(problem.n_steps, g_T[1], g_T[2])

    setup_seconds = time.perf_counter() - start
    weights, diag, removed = _backward_pass(
        problem, (basis.n_features, d), terminal_fit, step_fit, settings, callback, X, method
    )
    return _solution(GradientPolicy, problem, basis, X, weights, diag, removed, design, settings, start, setup_seconds)
