"""The gradient-collocation schemes: fit p_t = grad_x v_t, a degree-1 mixture, step by step.

``clamped`` (paper eqs. 14-17, ClampedScheme) fits p and its Jacobian to pointwise targets with the target
value Hessian clamped; ``rusanov`` (RusanovScheme) fits p alone to Rusanov targets on stencils of the fitted
field (numerical_hamiltonian.py, docs/scheme.md).

Notation: problem.py. With s = t + dt and p_s known, the targets at the collocation points X are

    F(x)   = (1 - dt/tau) p_s(x) + dt grad_x h(x)                                   (HJBTerms: h, grad h)
    grad h = J_ps' f + src,   f = a + M p_s the optimal flow,   src = g1 + 1/2 p_s' dM p_s + J_a' p_s + noise

and the clamped scheme's fit of step n matches, for every component i of p at every point,

    p_t(X) ~ F(X)                                   value rows                       (eq. 14)
    w_j J_pt(X) ~ w_j clamp(J_F(X))                 Jacobian rows, the clamped value Hessian (eq. 15)
    w_c d2 p_t(X) ~ 0                               curvature rows (ClampedOptions.curvature_weight)
    w_a D W_t ~ 0                                   neighbouring local models agree (agreement_weight)

The design [Phi; w_j dPhi; w_c d2Phi; w_a D] is the same for every component, every step and every goal:
G goals (a problem with n_goals = G) are fitted at once, with weights (K, G d) whose column g d + i is goal
g's component i, and their targets computed together by folding the goals into the batch of points. On
linear-quadratic problems p is linear (every local model the same affine map) and the value Hessian negative
definite, so neither the curvature and agreement rows nor the clamp change the exact answer; elsewhere the
rows remove combinations of overlapping kernels that cancel at the points, and the clamp keeps the Riccati
growth of the Hessian at a kink finite (docs/method.md). The step is explicit in time: where the closed loop
is stiff, dt max rho(J_f) > cfl, it is taken in equal sub-steps (docs/scheme.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from . import sparse
from .basis import MixtureBasis
from .derivatives import distinct_derivatives, jet
from .fit import MAX_WEIGHT, Design, DivergenceError, FitOptions, FixedMatrix, ranged
from .hjb import HamiltonianGradient, HJBTerms, RewardJets, clamp_hessian
from .linear_solvers import LINEAR_SOLVERS, use_sparse
from .numerical_hamiltonian import StencilHamiltonian, refined_grid
from .policy import GradientPolicy
from .problem import Problem
from .separable import SeparableJet

__all__ = ["ClampedOptions", "ClampedScheme", "RusanovOptions", "RusanovScheme", "spectral_radius"]

# Beyond this many sub-steps of one step the fitted field's flow speed, not the scheme, is the problem.
MAX_SUBSTEPS = 1000


class SubSteps(NamedTuple):
    """``substep_counts``: each goal's count (G,) floats >= 1, their largest (the loop's length) and the
    largest step number, as Python numbers for the diagnostics."""

    counts: Tensor
    most: int
    worst: float


def substep_counts(numbers: Tensor, cfl: float, n: int, dt: float, method: str, what: str, hint: str) -> SubSteps:
    """The equal sub-steps each goal's step takes so that its step number (``numbers``, (G,): dt times the
    rate ``what`` names) stays at most ``cfl``; a DivergenceError beyond MAX_SUBSTEPS or for a non-finite
    number, with ``hint`` as the likely cause."""
    counts = torch.ceil(numbers / cfl - 1e-9).clamp_min_(1)
    worst = float(numbers.max())
    most = float(counts.max())
    if not math.isfinite(worst) or most > MAX_SUBSTEPS:
        raise DivergenceError(
            n,
            n * dt,
            f"{what} {worst:.3g} would need more than {MAX_SUBSTEPS} sub-steps to stay below cfl = {cfl}: {hint}",
            method,
        )
    return SubSteps(counts, int(most), worst)


@dataclass(frozen=True)
class ClampedOptions(FitOptions):
    """The clamped scheme's options (and FitOptions')."""

    jacobian_weight: float = ranged(0.5, 0.0, high=MAX_WEIGHT)
    """weight of the Jacobian rows against the value rows"""
    curvature_weight: float = ranged(0.15, 0.0, strict=False, high=MAX_WEIGHT)
    """weight of the rows that pull the fitted field's second derivatives to 0 (0: none)"""
    agreement_weight: float = ranged(0.02, 0.0, strict=False, high=MAX_WEIGHT)
    """weight of the rows that pull neighbouring local models together at their midpoints (0: none)"""
    hessian_clamp: float | None = ranged(5.0, 0.0, strict=False, optional=True)
    """upper bound on the eigenvalues of the target value Hessian (hjb.clamp_hessian; None: no clamp)"""
    cfl: float = ranged(1.0, 0.0, high=1.0)
    """the largest stiffness number dt max rho(J_f) of one sub-step, in (0, 1]; a step above it is sub-stepped"""
    linear_solver: str = "auto"
    """dense (Cholesky of the normal matrix), sparse (a sparse Cholesky; a truncated basis), or auto"""

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"ClampedOptions: linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, got {self.linear_solver!r}"
            )


class ClampedScheme:
    """The clamped gradient-collocation scheme on a degree-1 ``basis`` at collocation points X (P, d)."""

    name = "clamped"
    method = "gradient_collocation"
    Options = ClampedOptions
    policy_class = GradientPolicy

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, options: ClampedOptions):
        if basis.degree != 1:
            raise ValueError("solve: gradient collocation needs a degree-1 basis (local linear features)")
        self.problem, self.basis, self.X, self.options = problem, basis, X, options
        P, d = X.shape
        self.goals = G = problem.n_goals
        self.weight_shape = (basis.n_features, G * d)
        stochastic = problem.stochastic
        order = 3 if stochastic else 2
        # The basis and its x-derivatives at the fixed points, stacked so that one product gives p and its
        # derivatives up to d2 p (d3 p with noise) at X; sparse matrices for a compact-support basis. The
        # stack's rows are derivative-order blocks, point-major within each: [Phi; dPhi; d2Phi (; d3Phi)],
        # so that its first P (1 + d) rows are the design's target rows without the Jacobian weight; the
        # higher blocks hold the distinct derivatives only (derivatives.distinct_derivatives).
        self.distinct = [distinct_derivatives(d, k, X.device) for k in range(order + 1)]
        # _field's layout: each block's rows, and the map from its distinct derivatives to all d^k of them
        # (None where every derivative is distinct: orders 0 and 1, and every order for d = 1)
        self._field_sizes = [P * len(flat) for flat, _ in self.distinct]
        self._expand = [None if len(flat) == d**k else expand for k, (flat, expand) in enumerate(self.distinct)]
        gram = None  # the dense design's normal matrix where it is formed without the dense rows (below)
        if use_sparse(basis, options.linear_solver):
            weights = options.jacobian_weight, options.curvature_weight, options.agreement_weight
            A, Phi_stack = sparse.gradient_design(basis, X, order, *weights, [f for f, _ in self.distinct])
            blocks = [A]
        else:
            # At a tensor grid of points, with a diagonal precision, the stack's product is taken one axis at a
            # time without forming it, and the normal matrix of the value, Jacobian and curvature rows comes from
            # the axes' Gram matrices, so that only the target rows are formed (separable.py).
            separable = SeparableJet.build(basis, X, order, [f for f, _ in self.distinct])
            if separable is not None:
                gram = separable.gram([1.0, options.jacobian_weight, options.curvature_weight])
            # The basis derivatives formed: the dense stack's (all orders) without the separable products, else the
            # design's rows: the target rows (order 1), and the curvature rows (order 2) unless the gram has them.
            formed = order if separable is None else 1 if gram is not None else 2
            Phi = basis.features_jet(X, formed)
            blocks = [Phi[0], options.jacobian_weight * Phi[1].reshape(P * d, -1)]
            if options.curvature_weight > 0 and gram is None:
                rows, cols = torch.triu_indices(d, d, device=X.device)
                blocks.append(options.curvature_weight * Phi[2][:, rows, cols].reshape(P * len(rows), -1))
            if options.agreement_weight > 0:
                blocks.append(options.agreement_weight * basis.neighbour_agreement(sparse=True))
            Phi_stack = separable
            if separable is None:
                Phi_stack = torch.cat(
                    [
                        T.reshape(P, d**k, -1)[:, f].reshape(-1, T.shape[-1])
                        for k, (T, (f, _)) in enumerate(zip(Phi, self.distinct))
                    ]
                )
        columns = self.weight_shape[1]
        self.Phi_stack = Phi_stack if isinstance(Phi_stack, SeparableJet) else FixedMatrix(Phi_stack, columns)
        self.design = Design(blocks, P * (1 + d), options.ridge, gram, columns)
        # the target rows' weights: 1 on the value rows, the Jacobian weight on the Jacobian rows
        self.row_weights = X.new_full((P * (1 + d), 1), options.jacobian_weight)
        self.row_weights[:P] = 1.0
        self.terms = HJBTerms(problem, X, copies=G)

    needs_jacobian = True  # field_targets takes the field's Jacobian too

    def field_targets(self, F: Tensor, J: Tensor) -> Tensor:
        """The right-hand side for a field with values F (G P, d) and Jacobians J[G P, i, j] = d_j F_i at the
        points ``self.X``, the goals' rows goal-major; the rows of the fit hold every goal's targets side by
        side, (P, G d). The step's targets are those of the clamped target field; any other field (the
        optimum's, for the representation's ceiling) is fitted with the same rows through it."""
        G, (P, d) = self.goals, self.X.shape
        values = F.reshape(G, P, d).permute(1, 0, 2).reshape(P, G * d)
        jacobian = J.reshape(G, P, d, d).permute(1, 3, 0, 2).reshape(P * d, G * d)
        return self.design.targets(values, self.options.jacobian_weight * jacobian)

    def _targets(self, F: Tensor, JF: Tensor) -> tuple[Tensor, dict]:
        """``field_targets`` of the targets F and JF with JF's symmetric part clamped (clamp_hessian); the
        info's clamp_removed is per goal, (G, P)."""
        clamped = clamp_hessian(JF, self.options.hessian_clamp)
        info = clamped.info() | {"clamp_removed": clamped.removed.reshape(self.goals, -1)}
        return self.field_targets(F, clamped.hessian), info

    def terminal(self) -> tuple[Tensor, dict]:
        _, g1, g2 = jet(self.problem.terminal_reward, self.X, 2)
        if self.goals > 1:  # (P, G, ...) -> goal-major rows
            g1, g2 = (g.transpose(0, 1).reshape(-1, *g.shape[2:]) for g in (g1, g2))
        Y, info = self._targets(g1, g2)
        return Y, info | {"clamp_removed": info["clamp_removed"].sum(0)}

    def evaluate(self, W: Tensor) -> tuple[Tensor, Tensor]:
        """The fitted target rows A W (for the residual) and, for ``step``, the field's values and derivatives
        at X, Phi_stack @ W: one product gives both."""
        fields = self.Phi_stack(W)
        return self.row_weights * fields[: self.design.n_target_rows], fields

    def step(self, n: int, fields: Tensor) -> tuple[Tensor, dict]:
        """The targets of step n from the field of step n + 1 at the points (``evaluate``), in equal sub-steps where the
        stiffness number dt max_x rho(J_f(x)) exceeds ``options.cfl`` (each sub-step one fit of the same
        factored design). J_f is the Jacobian of the optimal flow f = a + M p at the points: linearised, the
        explicit step amplifies the value Hessian by 1 + k (lambda_i + lambda_j) for the eigenvalues lambda of
        J_f, which stays in [-1, 1] for a stable closed loop while k rho(J_f) <= 1 (the stability bound).
        Each goal is sub-stepped at its own count, so that it equals its single-goal solve: the sub-steps run for
        every goal at once, and a goal's field stops changing after its own count. The clamp's
        max_hessian_eigenvalue and clamped_fraction describe the last sub-step, clamp_removed sums them all."""
        dt, P = self.problem.dt, self.X.shape[0]
        p = self._field(fields)
        grad = self.terms.gradient(*p, n)
        sub = substep_counts(
            dt * spectral_radius(grad.flow_jacobian).reshape(self.goals, -1).amax(1),  # (G,)
            self.options.cfl,
            n,
            dt,
            self.name,
            "stiffness number dt * max rho(J_f)",
            "the fitted field's closed-loop flow exploded, or dt is far too large for the problem's control authority",
        )
        k = dt / sub.counts
        removed = 0.0
        for j in range(1, sub.most):  # the intermediate sub-steps; backward_pass fits the last
            Y, info = self._sub_step(n, p, grad, k)
            going = sub.counts > j  # (G,): the goals still sub-stepping
            removed = removed + info["clamp_removed"] * going[:, None]
            W_next = self.design.solve(Y)
            if not torch.isfinite(W_next).all():
                raise DivergenceError(
                    n,
                    n * dt,
                    f"the weights grew without bound within one step of {sub.most} sub-steps (the field's "
                    "closed-loop flow stiffened faster than the sub-steps); enable or lower solver.hessian_clamp",
                    self.name,
                )
            rows = going.repeat_interleave(P)  # goal-major rows of the field
            p = tuple(
                None if old is None else torch.where(rows.reshape(-1, *[1] * (old.ndim - 1)), new, old)
                for new, old in zip(self._field(self.Phi_stack(W_next)), p)
            )
            grad = self.terms.gradient(*p, n)
        Y, info = self._sub_step(n, p, grad, k)
        if sub.most > 1:
            info["clamp_removed"] = info["clamp_removed"] + removed
        info["clamp_removed"] = info["clamp_removed"].sum(0)
        return Y, info | {"cfl": sub.worst, "substeps": float(sub.most)}

    def _field(self, fields: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor | None]:
        """p and its derivatives at X for every goal, goal-major, from Phi_stack @ W: p0 (G P, i), p1 (G P, i, j),
        p2 (G P, i, j, l), and p3 with noise (else None)."""
        G, (P, d) = self.goals, self.X.shape
        p0, p1, p2, *p3 = (
            (T if expand is None else T[..., expand]).reshape(G * P, d, *[d] * k)
            for k, (T, expand) in enumerate(
                zip((F.reshape(P, -1, G, d).permute(2, 0, 3, 1) for F in fields.split(self._field_sizes)), self._expand)
            )
        )
        return p0, p1, p2, p3[0] if p3 else None

    def _sub_step(
        self, n: int, p: tuple[Tensor, ...], grad: HamiltonianGradient, lengths: Tensor
    ) -> tuple[Tensor, dict]:
        """The targets of one sub-step from the field p (``_field``) and the Hamiltonian's gradient there
        (``HJBTerms.gradient``), each goal's of its own length (``lengths``, (G,))."""
        p0, p1 = p[0], p[1]
        tau = self.problem.discount
        grad_h, H, _ = grad
        if self.goals > 1:  # a length per goal-major row
            k = lengths.repeat_interleave(self.X.shape[0])[:, None]
            decay = torch.ones_like(k) if tau is None else 1.0 - k / tau
            F, JF = decay * p0 + k * grad_h, decay[..., None] * p1 + k[..., None] * H
            return self._clamped_targets(n, F, JF)
        k = float(lengths[0])
        F, JF = p0.add(grad_h, alpha=k), p1.add(H, alpha=k)
        if tau is not None:  # the discount's decay 1 - k / tau of the previous field
            F.sub_(p0, alpha=k / tau)
            JF.sub_(p1, alpha=k / tau)
        return self._clamped_targets(n, F, JF)

    def _clamped_targets(self, n: int, F: Tensor, JF: Tensor) -> tuple[Tensor, dict]:
        """``_targets``, with a failed eigendecomposition of the clamp (d > 2) reported as a divergence."""
        try:  # the clamp's eigendecomposition fails on non-finite or overflowing Hessians
            return self._targets(F, JF)
        except torch.linalg.LinAlgError:
            cause = "non-finite targets: the dynamics, rewards or the previous fit gave NaN/inf"
            if torch.isfinite(JF).all():
                cause = f"the target Hessians overflow (largest entry {float(JF.abs().max()):.3g}): the field diverged"
            raise DivergenceError(n, n * self.problem.dt, cause, self.name) from None


def spectral_radius(J: Tensor) -> Tensor:
    """max_i |lambda_i| of each real square matrix J (..., d, d): in closed form for d = 2 (the modulus of a
    complex pair is sqrt(det); real roots tr/2 +- sqrt(disc) have the larger modulus |tr|/2 + sqrt(disc)),
    from torch.linalg.eigvals otherwise."""
    if J.shape[-1] != 2:
        return torch.linalg.eigvals(J).abs().amax(-1)
    a, b, c, d = J.flatten(-2).unbind(-1)
    half_trace = 0.5 * (a + d)
    det = a * d - b * c
    disc = half_trace.square() - det
    return torch.where(disc >= 0, half_trace.abs() + disc.clamp_min(0).sqrt(), det.clamp_min(0).sqrt())


@dataclass(frozen=True)
class RusanovOptions(FitOptions):
    """The Rusanov scheme's options (and FitOptions')."""

    agreement_weight: float = ranged(0.02, 0.0, strict=False, high=MAX_WEIGHT)
    """weight of the rows that pull neighbouring local models together at their midpoints (0: none)"""
    refinement: int = ranged(2, 1, strict=False, integer=True)
    """value rows per centre spacing and axis: the stencil spacing is the collocation spacing / refinement"""
    cfl: float = ranged(1.0, 0.0, high=1.0)
    """the largest CFL number dt sum_j alpha_j / delta_j of one sub-step, in (0, 1]; a larger step is sub-stepped"""


class RusanovScheme:
    """The same model fitted to Rusanov targets (numerical_hamiltonian.py, docs/scheme.md): value rows on the
    collocation grid X refined ``options.refinement`` times per axis (the points ``self.X``), with the
    agreement rows below them, and no Jacobian rows, curvature rows or clamp. A step whose CFL number
    exceeds ``options.cfl`` is split into equal sub-steps, each one fit of the same factored design. G goals
    (a problem with n_goals = G) share the design, with weights (K, G d) as in ClampedScheme; each
    goal is sub-stepped at its own CFL number, so its policy is its single-goal solve's."""

    name = "rusanov"
    method = "gradient_collocation"
    Options = RusanovOptions
    policy_class = GradientPolicy

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, options: RusanovOptions):
        if basis.degree != 1:
            raise ValueError("solve: gradient collocation needs a degree-1 basis (local linear features)")
        self.problem, self.basis, self.options = problem, basis, options
        self.X, spacing = refined_grid(X, options.refinement)
        P, d = self.X.shape
        self.goals = problem.n_goals
        self.weight_shape = (basis.n_features, self.goals * d)
        self.stencils = StencilHamiltonian(problem, basis, self.X, spacing, self.goals)
        blocks = [basis.features(self.X)]
        if options.agreement_weight > 0:
            blocks.append(options.agreement_weight * basis.neighbour_agreement(sparse=True))
        gram = None  # the value rows' normal matrix from the axes' Gram matrices, where the basis factorises
        values = SeparableJet.build(basis, self.X, 0, [distinct_derivatives(d, 0, self.X.device)[0]])
        if values is not None:
            gram = values.gram([1.0])
        self.design = Design(blocks, P, options.ridge, gram, self.weight_shape[1])
        self.rewards = RewardJets(problem, self.X, order=1)  # the stencils hold the rest of the Hamiltonian

    needs_jacobian = False  # value rows only

    def field_targets(self, F: Tensor, J: Tensor | None = None) -> Tensor:
        """The right-hand side for a field with values F (P, G d) at the refined points ``self.X`` (column
        g d + i: goal g's component i)."""
        return self.design.targets(F)

    def terminal(self) -> tuple[Tensor, dict]:
        g1 = jet(self.problem.terminal_reward, self.X, 1)[1]  # (P, d), or (P, G, d) for G goals
        return self.field_targets(g1.reshape(self.X.shape[0], -1)), {}

    def evaluate(self, W: Tensor) -> tuple[Tensor, tuple[Tensor, Tensor]]:
        """The fitted target rows (the value rows at X: the model on the stencils' centres), and for ``step`` W
        with the model on the stencils."""
        fields = self.stencils.fields(W)  # (rows, d, *extended grid, goal)
        return self.stencils.at_points(fields[0]), (W, fields)

    def step(self, n: int, evaluated: tuple[Tensor, Tensor]) -> tuple[Tensor, dict]:
        # Goals share the design and the state reward. Each goal is sub-stepped at its own CFL number, so that
        # its policy is that of its own single-goal solve: the sub-steps run for every goal at once, and a
        # goal's field stops changing after its own count.
        dt, tau, d = self.problem.dt, self.problem.discount, self.X.shape[1]
        g1 = self.rewards(n)[1]  # (P, d): the goals share the state reward
        if self.goals > 1:
            g1 = g1.repeat(1, self.goals)
        W, fields = evaluated
        p, grad_h, rate = self.stencils.evaluate(W, fields)
        sub = substep_counts(
            dt * rate,  # (G,)
            self.options.cfl,
            n,
            dt,
            self.name,
            "CFL number dt * max sum_j |f_j| / delta_j",
            "the fitted flow speed exploded, or dt is far too large for the grid spacing",
        )
        per_column = sub.counts.repeat_interleave(d)  # (G d,)
        k = dt / per_column
        decay = 1.0 if tau is None else 1.0 - k / tau
        for j in range(1, sub.most):  # the intermediate sub-steps; backward_pass fits the last
            W = self.design.solve(self.field_targets(decay * p + k * (g1 + grad_h)))
            p_next, grad_h_next, _ = self.stencils.evaluate(W)
            going = per_column > j
            p, grad_h = torch.where(going, p_next, p), torch.where(going, grad_h_next, grad_h)
        info = {"cfl": sub.worst, "substeps": float(sub.most)}
        return self.field_targets(decay * p + k * (g1 + grad_h)), info
