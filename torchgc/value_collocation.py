"""Value collocation (paper eqs. 12-13 and the variant of Sec. V): the baseline gradient collocation is compared with.

Notation (problem.py for the problem's, solver.py for the Hamiltonian's terms):

    m      collocation points X: (m, d)
    L      local features per centre: 1 + d + d(d+1)/2  ([1, x - mu_k, products], basis.py, degree 2)
    K      basis size k L;   w_n: (K,) the weights at t_n;   v_n(x) = Phi(x) @ w_n
    V0     v at X: (m,)      P0 = grad v: (m, d)    P1 = Hess v: (m, d, d)    P2, P3: third and fourth derivatives
    T      the target at t_n from v_s, s = t_n + dt (explicit Euler in time, as eq. 13):
           T(x) = (1 - dt/tau) v_s(x) + dt h(x),   h = g_s + 1/2 p_s' M p_s + a' p_s + 1/2 Tr[D Hess v_s]

Two fits, selected by ``residual``:

    "hjb"          eq. 13: v_t(X) ~ T(X) only (and v_T(X) ~ g_T(X), eq. 12)
    "derivatives"  Sec. V: also grad v_t(X) ~ grad T(X) and w_j Hess v_t(X) ~ w_j Hess T(X) (upper triangle),
                   the value-model counterpart of gradient collocation's rows

Both add the solver's curvature rows (w_c times the third derivatives of v, i.e. the second derivatives of
grad v, pulled to 0) when settings.curvature_weight > 0 and its neighbour-agreement rows (neighbouring local
quadratic models agree at the midpoints) when settings.agreement_weight > 0, and the "derivatives" fit
clamps the target Hessian like gradient collocation (settings.hessian_clamp), so the two methods are
compared with the same stabilisation. On a linear-quadratic problem v is quadratic (every local model the
same), its third derivatives vanish and its Hessian is negative definite, so none of them changes the exact
answer.

The "hjb" fit has m rows for K = k L unknowns: with the collocation points at the centres it is
underdetermined (L = 6 times for d = 2). Without agreement rows only the ridge picks a solution and it needs
m >= K points; with them it is exact on LQ at m = k (benchmarks/results/compare_solvers.md).
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable
from typing import Any, Literal

import torch
from torch import Tensor

from .basis import MixtureBasis
from .derivatives import jet
from .policy import MixturePolicy
from .problem import Problem
from .solver import (
    DivergenceError,
    Solution,
    SolverSettings,
    _backward_pass,
    _check_inputs,
    _clamped_hessian,
    _Design,
    _HJBTerms,
    _solution,
)

__all__ = ["ValuePolicy", "solve_value"]

Residual = Literal["hjb", "derivatives"]


class ValuePolicy(MixturePolicy):
    """The value-collocation policy: v_n(x) = Phi(x) @ weights[n], p = grad v in closed form.

    Args:
        basis: the mixture basis, degree 2.
        weights: (N + 1, K), one fit per time step t_n = n dt.
        control_matrix, control_cost, dt, system, domain: as for MixturePolicy (``domain`` clamps x before the
            model is evaluated, holding v and p at their values on the box's boundary).

    With alpha_k = softmax_k(-(x - mu_k)' S (x - mu_k)) and the local quadratic l_k(x) = c_k + b_k' e + e' Q_k e,
    e = x - mu_k, the gradient is sum_k alpha_k [(s_k - sum_j alpha_j s_j) l_k + b_k + 2 Q_k e] with
    s_k = -2 S e: plain tensor arithmetic, so the policy exports like the gradient policy.
    """

    @staticmethod
    def _check(basis: MixtureBasis, weights: Tensor) -> None:
        if basis.degree != 2 or weights.ndim != 2 or weights.shape[1] != basis.n_features:
            raise ValueError(
                f"ValuePolicy: needs a degree-2 basis and weights of shape (N+1, {basis.n_features}), got degree "
                f"{basis.degree} and weights {tuple(weights.shape)}"
            )

    def __init__(self, basis: MixtureBasis, weights: Tensor, *args: Any, **kwargs: Any):
        super().__init__(basis, weights, *args, **kwargs)
        d = basis.dim
        # pair p = (i, j), i <= j, of the local features -> its symmetric matrix, so that the product
        # coefficient c_p e_i e_j equals e' (c_p pair_matrix[p]) e.
        rows, cols = torch.triu_indices(d, d)
        pair = weights.new_zeros(len(rows), d, d)
        for p, (i, j) in enumerate(zip(rows.tolist(), cols.tolist())):
            pair[p, i, j] += 0.5
            pair[p, j, i] += 0.5
        self.register_buffer("pair_matrix", pair, persistent=False)

    def value(self, t: Tensor, x: Tensor) -> Tensor:
        """v(t, x): (B,)."""
        x = self._in_domain(x)
        return (self.basis.features(x) * self.weights[self.step_index(t)]).sum(-1)

    def value_gradient(self, t: Tensor, x: Tensor) -> Tensor:
        """p(t, x) = grad_x v: (B, d)."""
        x = self._in_domain(x)
        d, k = self.basis.dim, self.basis.n_centres
        w = self.weights[self.step_index(t)].reshape(x.shape[0], k, -1)  # (B, k, L)
        c, b = w[..., 0], w[..., 1 : 1 + d]
        Q = torch.einsum("bkp,pij->bkij", w[..., 1 + d :], self.pair_matrix)
        e = x[:, None, :] - self.basis.centres  # (B, k, d)
        alpha = self.basis.responsibilities(x)  # (B, k)
        s = -2.0 * e @ self.basis.precision  # S is symmetric
        s_bar = torch.einsum("bk,bkd->bd", alpha, s)
        Qe = torch.einsum("bkij,bkj->bki", Q, e)
        local = c + (b * e).sum(-1) + (e * Qe).sum(-1)  # (B, k)
        grad_local = b + 2.0 * Qe
        return torch.einsum("bk,bkd->bd", alpha, (s - s_bar[:, None, :]) * local[..., None] + grad_local)


def _unique_triples(d: int) -> Tensor:
    """(n, 3) sorted index triples i <= j <= l: the distinct third derivatives."""
    return torch.tensor(list(itertools.combinations_with_replacement(range(d), 3)), dtype=torch.long)


def solve_value(
    problem: Problem,
    basis: MixtureBasis,
    collocation_points: Tensor | None = None,
    settings: SolverSettings | None = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    residual: Residual = "hjb",
) -> Solution:
    """Run the value-collocation backward pass and return its policy.

    Args:
        problem, collocation_points, settings, callback: as for ``torchgc.solver.solve``.
        basis: a MixtureBasis; a degree-1 basis is promoted to degree 2 with the same centres and precision
            (the same kernels, local quadratic features), so that a config's basis serves both solvers.
        residual: "hjb" (eq. 13) or "derivatives" (Sec. V), see the module docstring.

    Raises:
        ProblemShapeError: a problem callable breaks the shape contract.
        DivergenceError: the pass diverged or a fit failed; no policy is returned.
    """
    if residual not in ("hjb", "derivatives"):
        raise ValueError(f"solve_value: residual must be 'hjb' or 'derivatives', got {residual!r}")
    settings = settings or SolverSettings()
    if settings.targets != "eulerian":
        raise ValueError(
            "solve_value: value collocation implements the Eulerian targets of eq. 13 only, got solver.targets="
            f"{settings.targets!r}; set solver.targets: eulerian"
        )
    start = time.perf_counter()
    if basis.degree == 1:
        basis = MixtureBasis(basis.centres, basis.precision, degree=2, truncation=basis.truncation)
    X = _check_inputs(problem, basis, collocation_points, "solve_value")
    method = f"value collocation ({residual})"

    m, d = X.shape
    dt = problem.dt
    stochastic = problem.stochastic
    decay = 1.0 if problem.discount is None else 1.0 - dt / problem.discount
    derivatives = residual == "derivatives"
    curvature = settings.curvature_weight > 0

    # The target needs v_s, grad v_s and (noise) Hess v_s; its derivatives one and two orders more.
    need = 2 if stochastic else 1
    if derivatives:
        need += 2
    order = max(need, 3 if curvature else 2)
    Phi = basis.features_jet(X, order)
    rows, cols = torch.triu_indices(d, d, device=X.device)
    triples = _unique_triples(d).to(X.device)
    blocks = [Phi[0]]
    if derivatives:
        blocks += [
            Phi[1].reshape(m * d, -1),
            settings.jacobian_weight * Phi[2][:, rows, cols].reshape(m * len(rows), -1),
        ]
    if curvature:
        third = Phi[3][:, triples[:, 0], triples[:, 1], triples[:, 2]]
        blocks.append(settings.curvature_weight * third.reshape(m * len(triples), -1))
    if settings.agreement_weight > 0:
        blocks.append(settings.agreement_weight * basis.neighbour_agreement())
    design = _Design(blocks, settings)
    n_target_rows = m * (1 + d + len(rows)) if derivatives else m
    zeros_curv = X.new_zeros(design.A.shape[0] - n_target_rows)
    terms = _HJBTerms(problem, X, settings)

    def fit(n: int, T0: Tensor, T1: Tensor | None, T2: Tensor | None, hessian: Tensor) -> tuple[Tensor, dict]:
        """Fit v_n to the target's value T0 (m,) and, for "derivatives", gradient T1 and Hessian T2; ``hessian``
        is the Hessian that the diagnostics report (the target's, or for "hjb" the previous fit's)."""
        t_n = n * dt
        targets = [T0] + ([T1, T2] if derivatives else [])
        if not all(torch.isfinite(T).all() for T in targets):
            raise DivergenceError(
                n, t_n, "non-finite targets: the dynamics, rewards or the previous fit gave NaN/inf", method
            )
        if derivatives:
            T2, info = _clamped_hessian(T2, settings)
            Y = [T0, T1.reshape(-1), settings.jacobian_weight * T2[:, rows, cols].reshape(-1)]
        else:
            info = {
                "max_hessian_eigenvalue": float(torch.linalg.eigvalsh(0.5 * (hessian + hessian.mT))[:, -1].max()),
                "clamped_fraction": 0.0,
            }
            Y = [T0]
        W, fit_info = design.fit(torch.cat(Y + [zeros_curv])[:, None], n_target_rows, n, t_n, method)
        return W[:, 0], info | fit_info

    def model(w: Tensor, orders: int) -> list[Tensor]:
        """v and its x-derivatives at X up to ``orders``: V0 (m,), P0 (m, d), P1 (m, d, d), ..."""
        return [Phi[i] @ w for i in range(orders + 1)]

    def step_fit(n: int, w: Tensor) -> tuple[Tensor, dict]:
        V = model(w, need)
        P1 = V[2] if len(V) > 2 else None
        h = terms.value(V[1], P1, n)
        if not derivatives:
            return fit(n, decay * V[0] + dt * h, None, None, Phi[2] @ w)
        grad_h, H = terms.gradient(V[1], V[2], V[3], V[4] if stochastic else None, n)
        return fit(n, decay * V[0] + dt * h, decay * V[1] + dt * grad_h, decay * V[2] + dt * H, None)

    def terminal_fit() -> tuple[Tensor, dict]:
        g = jet(problem.terminal_reward, X, 2)
        return fit(problem.n_steps, g[0], g[1], g[2], g[2])

    setup_seconds = time.perf_counter() - start
    weights, diag, removed = _backward_pass(
        problem, (basis.n_features,), terminal_fit, step_fit, settings, callback, X, method
    )
    return _solution(ValuePolicy, problem, basis, X, weights, diag, removed, design, settings, start, setup_seconds)
