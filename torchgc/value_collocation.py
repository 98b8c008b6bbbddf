"""Value collocation (paper eqs. 12-13 and the variant of Sec. V): the schemes gradient collocation is compared with.

Notation: problem.py; HJBTerms (hjb.py) for the Hamiltonian's terms. v_n(x) = Phi(x) @ w_n with a
degree-2 basis (local quadratic features, L = 1 + d + d(d+1)/2 per centre), w_n: (K,). The target at t_n from
v_s, s = t_n + dt (explicit Euler in time, as eq. 13):

    T(x) = (1 - dt/tau) v_s(x) + dt h(x),   h = g_s + 1/2 p_s' M p_s + a' p_s + 1/2 Tr[D Hess v_s]

Two schemes:

    value_collocation              eq. 13: v_t(X) ~ T(X) only (and v_T(X) ~ g_T(X), eq. 12)
    value_collocation_derivatives  Sec. V: also grad v_t(X) ~ grad T(X) and w_j Hess v_t(X) ~ w_j clamp(Hess T(X))
                                   (upper triangle), the value-model counterpart of the clamped scheme's rows

Both add the curvature rows (w_c times the third derivatives of v, i.e. the second derivatives of grad v,
pulled to 0) and the neighbour-agreement rows, and the second clamps the target Hessian like the clamped
scheme, so the methods are compared with the same stabilisation. On a linear-quadratic problem v is
quadratic (every local model the same), its third derivatives vanish and its Hessian is negative definite,
so none of them changes the exact answer.

The eq. 13 fit has one row per point for K = C L unknowns: with the points at the centres only the
regularising rows determine the rest (without agreement rows it needs P >= K points).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import Tensor

from ._rounding import drop_negligible_
from .basis import MixtureBasis
from .derivatives import jet
from .fit import MAX_WEIGHT, Design, FitOptions, ranged
from .hjb import HJBTerms, clamp_hessian
from .policy import ValuePolicy
from .problem import Problem

__all__ = [
    "ValueCollocationOptions",
    "ValueCollocationScheme",
    "ValueCollocationDerivativesOptions",
    "ValueCollocationDerivativesScheme",
]


@dataclass(frozen=True)
class ValueCollocationOptions(FitOptions):
    """The value_collocation scheme's options (and FitOptions')."""

    curvature_weight: float = ranged(0.15, 0.0, strict=False, high=MAX_WEIGHT)
    """weight of the rows that pull the fitted value's third derivatives to 0 (0: none)"""
    agreement_weight: float = ranged(0.02, 0.0, strict=False, high=MAX_WEIGHT)
    """weight of the rows that pull neighbouring local models together at their midpoints (0: none)"""


@dataclass(frozen=True)
class ValueCollocationDerivativesOptions(ValueCollocationOptions):
    """The value_collocation_derivatives scheme's options (and ValueCollocationOptions')."""

    jacobian_weight: float = ranged(0.5, 0.0, high=MAX_WEIGHT)
    """weight of the Hessian rows against the value and gradient rows"""
    hessian_clamp: float | None = ranged(5.0, 0.0, strict=False, optional=True)
    """upper bound on the eigenvalues of the target value Hessian (hjb.clamp_hessian; None: no clamp)"""


def _unique_triples(d: int) -> Tensor:
    """(n, 3) sorted index triples i <= j <= l: the distinct third derivatives."""
    return torch.tensor(list(itertools.combinations_with_replacement(range(d), 3)), dtype=torch.long)


class ValueCollocationScheme:
    """The value_collocation scheme (eq. 13) at collocation points X (P, d).

    ``basis`` may be degree 1: it is promoted to degree 2 with the same centres and precision (the same
    kernels, local quadratic features), so that one basis serves every scheme.
    """

    name = "value_collocation"
    method = "value_collocation"
    Options = ValueCollocationOptions
    policy_class = ValuePolicy
    derivatives = False  # the gradient and Hessian rows of Sec. V

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, options: FitOptions):
        if problem.n_goals > 1:
            raise ValueError("value collocation solves one goal at a time; pass problem.for_goal(g)")
        if basis.degree == 1:
            basis = MixtureBasis(basis.centres, basis.precision, degree=2, truncation=basis.truncation)
        self.problem, self.basis, self.X, self.options = problem, basis, X, options
        self.weight_shape = (basis.n_features,)
        self.decay = 1.0 if problem.discount is None else 1.0 - problem.dt / problem.discount
        P, d = X.shape
        # The target needs v_s, grad v_s and (noise) Hess v_s; its derivatives one and two orders more.
        self.need = (2 if problem.stochastic else 1) + (2 if self.derivatives else 0)
        curvature = options.curvature_weight > 0
        # each step's products Phi @ w sum the rows over the features (_rounding.py)
        Phi = basis.features_jet(X, max(self.need, 3 if curvature else 2))
        self.Phi = [drop_negligible_(T) for T in Phi]
        self.pairs = torch.triu_indices(d, d, device=X.device)
        blocks = [self.Phi[0]]
        if self.derivatives:
            blocks += [
                self.Phi[1].reshape(P * d, -1),
                options.jacobian_weight
                * self.Phi[2][:, self.pairs[0], self.pairs[1]].reshape(P * d * (d + 1) // 2, -1),
            ]
        if curvature:
            i, j, l = _unique_triples(d).to(X.device).unbind(1)
            blocks.append(options.curvature_weight * self.Phi[3][:, i, j, l].reshape(-1, basis.n_features))
        if options.agreement_weight > 0:
            blocks.append(options.agreement_weight * basis.neighbour_agreement(sparse=True))
        self.design = Design(blocks, P * (1 + d + d * (d + 1) // 2) if self.derivatives else P, options.ridge)
        self.terms = HJBTerms(problem, X)

    def _targets(self, T0: Tensor, T1: Tensor, T2: Tensor) -> tuple[Tensor, dict]:
        """The right-hand side for the target's value T0 (P,), gradient T1 (P, d) and Hessian T2 (P, d, d);
        eq. 13 fits T0 only and reports T2, the previous fit's Hessian, in the diagnostics."""
        clamped = clamp_hessian(T2, self.options.hessian_clamp if self.derivatives else None)
        if not self.derivatives:
            return self.design.targets(T0)[:, None], clamped.info() | {"clamp_removed": None}
        H = self.options.jacobian_weight * clamped.hessian[:, self.pairs[0], self.pairs[1]]
        return self.design.targets(T0, T1.reshape(-1), H.reshape(-1))[:, None], clamped.info()

    def terminal(self) -> tuple[Tensor, dict]:
        return self._targets(*jet(self.problem.terminal_reward, self.X, 2))

    def evaluate(self, W: Tensor) -> tuple[Tensor, Tensor]:
        """The fitted target rows of the fit's weights W (K, 1), and for ``step`` the weights w (K,)."""
        return self.design.fitted(W), W[:, 0]

    def step(self, n: int, w: Tensor) -> tuple[Tensor, dict]:
        dt, decay, stochastic = self.problem.dt, self.decay, self.problem.stochastic
        V = [self.Phi[i] @ w for i in range(max(self.need, 2) + 1)]  # v, grad v, Hess v, ... at X
        h = self.terms.value(V[1], V[2], n)
        if not self.derivatives:
            return self._targets(decay * V[0] + dt * h, V[1], V[2])
        grad_h, H, _ = self.terms.gradient(V[1], V[2], V[3], V[4] if stochastic else None, n)
        return self._targets(decay * V[0] + dt * h, decay * V[1] + dt * grad_h, decay * V[2] + dt * H)


class ValueCollocationDerivativesScheme(ValueCollocationScheme):
    """The value_collocation_derivatives scheme (Sec. V): value collocation with gradient and Hessian rows."""

    name = "value_collocation_derivatives"
    method = "value_collocation_derivatives"
    Options = ValueCollocationDerivativesOptions
    derivatives = True
