"""Gradient collocation (paper eqs. 14-17): fit p_t = grad_x v_t, a degree-1 mixture, step by step.

Notation: problem.py. With s = t + dt and p_s known, the targets at the collocation points X are

    F(x)   = (1 - dt/tau) p_s(x) + dt grad_x h(x)                                   (HJBTerms: h, grad h)
    grad h = J_ps' f + src,   f = a + M p_s the optimal flow,   src = g1 + 1/2 p_s' dM p_s + J_a' p_s + noise
    semi-Lagrangian targets:  F(x) = p_s(x + dt f) - dt/tau p_s(x) + dt src(x)

and the fit of step n matches, for every component i of p at every point,

    p_t(X) ~ F(X)                                   value rows                       (eq. 14)
    w_j J_pt(X) ~ w_j clamp(J_F(X))                 Jacobian rows, the clamped value Hessian (eq. 15)
    w_c d2 p_t(X) ~ 0                               curvature rows (SolverSettings.curvature_weight)
    w_a D W_t ~ 0                                   neighbouring local models agree (agreement_weight)

The design [Phi; w_j dPhi; w_c d2Phi; w_a D] is the same for every component, every step and every goal:
G goals (a problem with n_goals = G) are fitted at once, with weights (K, G d) whose column g d + i is goal
g's component i, and their targets computed together by folding the goals into the batch of points. On
linear-quadratic problems p is linear (every local model the same affine map) and the value Hessian negative
definite, so neither the curvature and agreement rows nor the clamp change the exact answer; elsewhere the
rows remove combinations of overlapping kernels that cancel at the points, and the clamp keeps the Riccati
growth of the Hessian at a kink finite (docs/method.md). The step is explicit in time: where the closed loop
is stiff, dt max rho(J_f) > solver.cfl, it is taken in equal sub-steps (docs/scheme.md).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from . import sparse
from ._collocation import Design, DivergenceError, HJBTerms, RewardJets, SolverSettings, clamp_hessian
from .basis import MixtureBasis
from .derivatives import jet
from .linear_solvers import use_sparse
from .numerical_hamiltonian import StencilHamiltonian, refined_grid
from .policy import GradientPolicy
from .problem import Problem

__all__ = ["GradientCollocation", "RusanovCollocation", "gradient_scheme"]

# Beyond this many sub-steps of one step the fitted field's flow speed, not the scheme, is the problem.
MAX_SUBSTEPS = 1000


class GradientCollocation:
    """The gradient-collocation scheme on a degree-1 ``basis`` at collocation points X (P, d)."""

    method = "gradient collocation"
    policy_class = GradientPolicy

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, settings: SolverSettings):
        if basis.degree != 1:
            raise ValueError("solve: gradient collocation needs a degree-1 basis (local linear features)")
        self.problem, self.basis, self.X, self.settings = problem, basis, X, settings
        P, d = X.shape
        self.goals = G = problem.n_goals
        if G > 1 and settings.targets != "eulerian":
            raise ValueError("solve: several goals are solved with solver.targets: eulerian only")
        self.weight_shape = (basis.n_features, G * d)
        stochastic = problem.stochastic
        order = 3 if stochastic else 2
        self.n_derivatives = 1 + d + d * d + (d**3 if stochastic else 0)
        # The basis and its x-derivatives at the fixed points, stacked so that one product gives p and its
        # derivatives up to d2 p (d3 p with noise) at X; sparse matrices for a compact-support basis.
        if use_sparse(basis, settings.linear_solver):
            weights = settings.jacobian_weight, settings.curvature_weight, settings.agreement_weight
            A, self.Phi_stack = sparse.gradient_design(basis, X, order, *weights)
            blocks = [A]
        else:
            Phi = basis.features_jet(X, order)
            rows, cols = torch.triu_indices(d, d, device=X.device)
            blocks = [Phi[0], settings.jacobian_weight * Phi[1].reshape(P * d, -1)]
            if settings.curvature_weight > 0:
                blocks.append(settings.curvature_weight * Phi[2][:, rows, cols].reshape(P * len(rows), -1))
            if settings.agreement_weight > 0:
                blocks.append(settings.agreement_weight * basis.neighbour_agreement())
            stack = [Phi[0][:, None], Phi[1]] + [T.reshape(P, d**k, -1) for k, T in enumerate(Phi) if k >= 2]
            self.Phi_stack = torch.cat(stack, 1).reshape(P * self.n_derivatives, -1)
        self.design = Design(blocks, P * (1 + d), settings)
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
        return self.design.targets(values, self.settings.jacobian_weight * jacobian)

    def _targets(self, F: Tensor, JF: Tensor) -> tuple[Tensor, dict]:
        """``field_targets`` of the targets F and JF with JF's symmetric part clamped (clamp_hessian)."""
        clamped = clamp_hessian(JF, self.settings.hessian_clamp)
        info = clamped.info() | {"clamp_removed": clamped.removed.reshape(self.goals, -1).sum(0)}
        return self.field_targets(F, clamped.hessian), info

    def terminal(self) -> tuple[Tensor, dict]:
        _, g1, g2 = jet(self.problem.terminal_reward, self.X, 2)
        if self.goals > 1:  # (P, G, ...) -> goal-major rows
            g1, g2 = (g.transpose(0, 1).reshape(-1, *g.shape[2:]) for g in (g1, g2))
        return self._targets(g1, g2)

    def step(self, n: int, W: Tensor) -> tuple[Tensor, dict]:
        """The targets of step n from the weights W of step n + 1, in equal sub-steps where the step number
        ``stiffness`` exceeds ``settings.cfl`` (each sub-step one fit of the same factored design)."""
        dt = self.problem.dt
        p = self._field(W)
        number = dt * self.stiffness(p)
        substeps = max(1, math.ceil(number / self.settings.cfl - 1e-9)) if math.isfinite(number) else math.inf
        if substeps > MAX_SUBSTEPS:
            raise DivergenceError(
                n,
                n * dt,
                f"stiffness number {number:.3g} = dt * max rho(J_f) would need {substeps} sub-steps (more than "
                f"{MAX_SUBSTEPS}) to stay below solver.cfl = {self.settings.cfl}: the fitted field's closed-loop flow "
                "exploded, or dt is far too large for the problem's control authority",
                self.method,
            )
        k = dt / substeps
        removed = None
        for _ in range(substeps - 1):  # the intermediate sub-steps; backward_pass fits the last
            Y, info = self._sub_step(n, W, p, k)
            removed = info["clamp_removed"] if removed is None else removed + info["clamp_removed"]
            W = self.design.solve(Y)
            if not torch.isfinite(W).all():
                raise DivergenceError(
                    n,
                    n * dt,
                    f"the weights grew without bound within one step of {substeps} sub-steps (the field's closed-loop "
                    "flow stiffened faster than the sub-steps); enable or lower solver.hessian_clamp",
                    self.method,
                )
            p = self._field(W)
        Y, info = self._sub_step(n, W, p, k)
        if removed is not None:
            info["clamp_removed"] = info["clamp_removed"] + removed
        return Y, info | {"cfl": number, "substeps": float(substeps)}

    def _field(self, W: Tensor) -> Tensor:
        """p and its derivatives at X for every goal: (G P, i, derivative index)."""
        G, (P, d) = self.goals, self.X.shape
        return (self.Phi_stack @ W).reshape(P, self.n_derivatives, G, d).permute(2, 0, 3, 1).reshape(G * P, d, -1)

    def stiffness(self, p: Tensor) -> float:
        """max_x rho(J_f(x)), J_f the Jacobian of the optimal flow f = a + M p at the points: the explicit
        step's amplification of the value Hessian, 1 + k (lambda_i + lambda_j) for real eigenvalues lambda of a
        stable closed loop's J_f, stays in [-1, 1] when k times this rate is at most 1 (the stability bound)."""
        d = self.X.shape[1]
        _, Jf = self.terms.flow(p[:, :, 0], p[:, :, 1 : 1 + d])
        return float(torch.linalg.eigvals(Jf).abs().max())

    def _sub_step(self, n: int, W: Tensor, p: Tensor, k: float) -> tuple[Tensor, dict]:
        """The targets of one sub-step of length k from the field p (``_field``) of the weights W."""
        P, d = p.shape[0], self.X.shape[1]
        decay = 1.0 if self.problem.discount is None else 1.0 - k / self.problem.discount
        p0, p1 = p[:, :, 0], p[:, :, 1 : 1 + d]
        p2 = p[:, :, 1 + d : 1 + d + d * d].reshape(P, d, d, d)
        p3 = p[:, :, 1 + d + d * d :].reshape(P, d, d, d, d) if self.problem.stochastic else None
        grad_h, H = self.terms.gradient(p0, p1, p2, p3, n)
        if self.settings.targets == "eulerian":
            F, JF = decay * p0 + k * grad_h, decay * p1 + k * H
        else:
            # Semi-Lagrangian: p_s is read at the foot of the characteristic y = x + k f(x) instead of advected,
            # and the sources stay at x. The discount stays at x too, so that the step is the Riccati recursion
            # exactly on linear-quadratic problems.
            f, Jf = self.terms.flow(p0, p1)
            src = grad_h - (p1.mT @ f[:, :, None]).squeeze(-1)
            Jsrc = H - torch.einsum("Pijl,Pi->Pjl", p2, f) - p1.mT @ Jf
            Py = self.basis.features_jet(self.X + k * f, 1)
            py0, py1 = Py[0] @ W, torch.einsum("PjK,Ki->Pij", Py[1], W)
            F = py0 - (1.0 - decay) * p0 + k * src
            JF = py1 + k * py1 @ Jf - (1.0 - decay) * p1 + k * Jsrc
        try:  # the clamp's eigendecomposition fails on non-finite or overflowing Hessians
            return self._targets(F, JF)
        except torch.linalg.LinAlgError:
            cause = "non-finite targets: the dynamics, rewards or the previous fit gave NaN/inf"
            if torch.isfinite(JF).all():
                cause = f"the target Hessians overflow (largest entry {float(JF.abs().max()):.3g}): the field diverged"
            raise DivergenceError(n, n * self.problem.dt, cause, self.method) from None


class RusanovCollocation:
    """The same model fitted to Rusanov targets (numerical_hamiltonian.py, docs/scheme.md): value rows on the
    collocation grid X refined ``settings.refinement`` times per axis (the points ``self.X``), with the
    agreement rows below them, and no Jacobian rows, curvature rows or clamp. A step whose CFL number
    exceeds ``settings.cfl`` is split into equal sub-steps, each one fit of the same factored design."""

    method = "gradient collocation (lax_friedrichs)"
    policy_class = GradientPolicy

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, settings: SolverSettings):
        if basis.degree != 1:
            raise ValueError("solve: gradient collocation needs a degree-1 basis (local linear features)")
        if problem.n_goals > 1:
            raise ValueError("solve: the lax_friedrichs scheme solves one goal at a time; pass problem.for_goal(g)")
        self.problem, self.basis, self.settings = problem, basis, settings
        self.X, spacing = refined_grid(X, settings.refinement)
        P, d = self.X.shape
        self.weight_shape = (basis.n_features, d)
        blocks = [basis.features(self.X)]
        if settings.agreement_weight > 0:
            blocks.append(settings.agreement_weight * basis.neighbour_agreement())
        self.design = Design(blocks, P, settings)
        self.rewards = RewardJets(problem, self.X, order=1)  # the stencils hold the rest of the Hamiltonian
        self.stencils = StencilHamiltonian(problem, basis, self.X, spacing)

    needs_jacobian = False  # value rows only

    def field_targets(self, F: Tensor, J: Tensor | None = None) -> Tensor:
        """The right-hand side for a field with values F (P, d) at the refined points ``self.X``."""
        return self.design.targets(F)

    def terminal(self) -> tuple[Tensor, dict]:
        return self.field_targets(jet(self.problem.terminal_reward, self.X, 1)[1]), {}

    def step(self, n: int, W: Tensor) -> tuple[Tensor, dict]:
        dt, tau = self.problem.dt, self.problem.discount
        g1 = self.rewards(n)[1]
        p, grad_h, rate = self.stencils.evaluate(W)
        cfl = float(dt * rate)
        substeps = max(1, math.ceil(cfl / self.settings.cfl - 1e-9))
        if substeps > MAX_SUBSTEPS:
            raise DivergenceError(
                n,
                n * dt,
                f"CFL number {cfl:.3g} = dt * max sum_j |f_j| / delta_j would need {substeps} sub-steps (more than "
                f"{MAX_SUBSTEPS}) to stay below solver.cfl = {self.settings.cfl}: the fitted flow speed exploded, "
                "or dt is far too large for the grid spacing",
                self.method,
            )
        k = dt / substeps
        decay = 1.0 if tau is None else 1.0 - k / tau
        for _ in range(substeps - 1):  # the intermediate sub-steps; backward_pass fits the last
            W = self.design.solve(self.field_targets(decay * p + k * (g1 + grad_h)))
            p, grad_h, _ = self.stencils.evaluate(W)
        return self.field_targets(decay * p + k * (g1 + grad_h)), {"cfl": cfl, "substeps": float(substeps)}


def gradient_scheme(problem: Problem, basis: MixtureBasis, X: Tensor, settings: SolverSettings):
    """The gradient-collocation scheme that ``settings.scheme`` names (the entry of solver.SOLVERS)."""
    cls = RusanovCollocation if settings.scheme == "lax_friedrichs" else GradientCollocation
    return cls(problem, basis, X, settings)
