"""Solve a control problem by collocation of the HJB equation, backwards in time: ``solve`` and its methods.

Notation: problem.py. The optimal control is u = q^{-1} b(x)' p(x), p = grad_x v (eq. 7), so only p is
needed. Gradient collocation (eqs. 14-19, the default) models it per step as a mixture of local linear
functions,

    p_n,i(x) = sum_k alpha_k(x) (W_n,i[k] . phi_k(x)),   alpha = softmax_k(-(x - mu_k)' S (x - mu_k))   (basis.py)

and steps backwards from p_N = grad g_T: given p_{n+1}, the HJB equation gives targets for p_n and its
Jacobian at fixed collocation points X, and one linear least-squares fit, shared by the d components and
factored once, gives W_n (gradient_collocation.py; the shared loop, design and HJB terms in _collocation.py).

The methods of ``SOLVERS``, by name:

    gradient_collocation            fit p (eqs. 14-17)
    value_collocation               fit v to the HJB residual (eq. 13), the paper's comparison
    value_collocation_derivatives   fit v, its gradient and its Hessian (Sec. V)
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

from ._collocation import DivergenceError, SolverSettings, backward_pass, check_inputs, clamp_hessian
from .basis import MixtureBasis
from .gradient_collocation import gradient_scheme
from .policy import MixturePolicy
from .problem import Problem
from .value_collocation import ValueCollocation

__all__ = ["SOLVERS", "SolverSettings", "Solution", "DivergenceError", "clamp_hessian", "solve"]

# method name -> scheme class, called as cls(problem, basis, points, settings) (_collocation.Scheme).
SOLVERS: dict[str, Callable] = {
    "gradient_collocation": gradient_scheme,
    "value_collocation": functools.partial(ValueCollocation, residual="hjb"),
    "value_collocation_derivatives": functools.partial(ValueCollocation, residual="derivatives"),
}


@dataclass
class Solution:
    """The result of ``solve``: the policy and the per-step diagnostics of its fit.

    ``policies`` holds one policy per goal of the problem (``Problem.n_goals``), ``policy`` the first (the
    only one of a single-goal problem). ``diagnostics`` holds (N+1,) tensors indexed by step n: ``residual``
    (relative residual of the target rows), ``weight_norm``, ``max_hessian_eigenvalue`` (before the clamp)
    and ``clamped_fraction`` (share of collocation points whose target Hessian was clamped), and the step number
    ``cfl`` with the ``substeps`` it took (the stiffness dt max rho(J_f) for the clamped scheme, the CFL number
    for the Rusanov scheme; its largest over the goals).
    ``condition_number`` is that of the ridge-regularised fit (the square root of the normal matrix's, with
    the ridge added), ``effective_rank`` the number of design directions the ridge does not suppress; both
    need the normal matrix's spectrum, so a sparse design (SolverSettings.linear_solver) reports nan and None.
    ``clamp_removed`` (P,) sums over the pass and the goals what the Hessian clamp took off the target
    Hessian's eigenvalues at each of the ``collocation_points`` (P, d): where the stabiliser changed the
    problem (None when the fits have no clamp step).
    """

    policy: MixturePolicy
    diagnostics: dict[str, Tensor]
    collocation_points: Tensor
    clamp_removed: Tensor | None
    condition_number: float
    effective_rank: int | None
    n_parameters: int
    solve_seconds: float
    setup_seconds: float = 0.0
    settings: SolverSettings = field(default_factory=SolverSettings)
    method: str = "gradient_collocation"
    policies: list[MixturePolicy] = field(default_factory=list)

    @property
    def domain(self) -> tuple[Tensor, Tensor]:
        """The box of the collocation points, (low, high) each (d,): the region the fit covers, outside which the
        policy is the model's extrapolation."""
        return self.collocation_points.amin(0), self.collocation_points.amax(0)


def solve(
    problem: Problem,
    basis: MixtureBasis,
    collocation_points: Tensor | None = None,
    settings: SolverSettings | None = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
    method: str = "gradient_collocation",
) -> Solution:
    """Run the backward pass of ``method`` (a key of ``SOLVERS``) and return the policy.

    Args:
        problem: the control problem; its dtype and device must match the basis and points.
        basis: a MixtureBasis; degree 1 for gradient collocation (value collocation promotes it to degree 2).
        collocation_points: (P, d); defaults to the basis centres.
        settings: SolverSettings; defaults to SolverSettings().
        callback: called after each fit as ``callback(n, diagnostics)`` with n from N down to 0 and plain
            float diagnostics, for progress bars and logging.
        method: "gradient_collocation" (default), "value_collocation" or "value_collocation_derivatives".

    Raises:
        ValueError: an unknown method, or a basis or setting the method cannot use.
        ProblemShapeError: a problem callable breaks the shape contract (problem.py).
        DivergenceError: the pass diverged or a fit failed; no policy is returned.
    """
    if method not in SOLVERS:
        raise ValueError(f"solve: unknown method {method!r}; known: {', '.join(sorted(SOLVERS))}")
    settings = settings or SolverSettings()
    start = time.perf_counter()
    X = basis.centres if collocation_points is None else collocation_points
    check_inputs(problem, basis.dim, X, basis.centres, "solve")
    scheme = SOLVERS[method](problem, basis, X, settings)
    setup_seconds = time.perf_counter() - start
    # No autograd runs through the pass: inference mode spares each of its many small operations the
    # bookkeeping; the results are copied out of it as ordinary tensors.
    with torch.inference_mode():
        weights, diagnostics, removed = backward_pass(problem, scheme, settings, callback)
    weights, removed = weights.clone(), None if removed is None else removed.clone()
    diagnostics = {key: value.clone() for key, value in diagnostics.items()}
    goal_weights = weights.chunk(problem.n_goals, dim=-1) if problem.n_goals > 1 else [weights]
    policies = [
        scheme.policy_class(scheme.basis, w.contiguous(), problem.control_matrix, problem.control_cost, problem.dt)
        for w in goal_weights
    ]
    return Solution(
        policy=policies[0],
        policies=policies,
        diagnostics=diagnostics,
        collocation_points=scheme.X,
        clamp_removed=removed,
        condition_number=scheme.design.condition_number,
        effective_rank=scheme.design.effective_rank,
        n_parameters=weights[0].numel() // problem.n_goals,
        solve_seconds=time.perf_counter() - start,
        setup_seconds=setup_seconds,
        settings=settings,
        method=method,
    )
