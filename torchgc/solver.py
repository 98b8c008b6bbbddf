"""Solve a control problem by collocation of the HJB equation, backwards in time: ``solve`` and its schemes.

Notation: problem.py. The optimal control is u = q^{-1} b(x)' p(x), p = grad_x v (eq. 7), so only p is
needed. Gradient collocation (eqs. 14-19) models it per step as a mixture of local linear functions,

    p_n,i(x) = sum_k alpha_k(x) (W_n,i[k] . phi_k(x)),   alpha = softmax_k(-(x - mu_k)' S (x - mu_k))   (basis.py)

and steps backwards from p_N = grad g_T: given p_{n+1}, the HJB equation (hjb.py) gives targets for p_n at
fixed collocation points X, and one linear least-squares fit (fit.py), shared by the d components and
factored once, gives W_n. A scheme decides the targets and the rows of that fit; ``SCHEMES`` holds them by
name, each a class with its own options dataclass (``Scheme.Options``):

    clamped                         fit p and its Jacobian to pointwise targets, the target Hessian clamped
                                    (gradient_collocation.py; eqs. 14-17)
    rusanov                         fit p to Rusanov targets on stencils of the fitted field
                                    (gradient_collocation.py, numerical_hamiltonian.py; docs/scheme.md)
    value_collocation               fit v to the HJB residual (eq. 13), the paper's comparison (value_collocation.py)
    value_collocation_derivatives   fit v, its gradient and its Hessian (Sec. V)

A scheme supplies its design rows, its terminal fit and its step (``Scheme``), and ``backward_pass`` runs

    W_N = fit(terminal()),   W_n = fit(step(n, evaluate(W_{n+1})))   for n = N-1 .. 0,

checking each fit and watching the weights for divergence. Adding a scheme is one class and one line of
``SCHEMES`` (docs/method.md has a complete small example).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Protocol

import torch
from torch import Tensor

from .basis import MixtureBasis
from .fit import Design, DivergenceError, FitOptions
from .gradient_collocation import ClampedScheme, RusanovScheme
from .policy import MixturePolicy
from .problem import Problem, ProblemShapeError
from .value_collocation import ValueCollocationDerivativesScheme, ValueCollocationScheme

__all__ = [
    "Scheme",
    "GradientScheme",
    "SCHEMES",
    "scheme_options",
    "backward_pass",
    "Solution",
    "DivergenceError",
    "solve",
]


class Scheme(Protocol):
    """Everything ``solve`` and ``backward_pass`` read of a scheme.

    A scheme is built as ``cls(problem, basis, collocation_points, options)`` and holds its design at its own
    points ``X``; the loop calls ``terminal()`` once, then ``evaluate(W)`` on every fit's weights and
    ``step(n, evaluated)`` for the targets of the next, and the policies are ``policy_class(basis, weights,
    ...)``.
    """

    name: ClassVar[str]  # its key in SCHEMES: solver.method, and the method a DivergenceError names
    method: ClassVar[str]  # the collocation method it belongs to: the key of a run's own results in metrics.json
    Options: ClassVar[type[FitOptions]]  # its options dataclass: FitOptions' fields and its own
    policy_class: ClassVar[type[MixturePolicy]]  # the policy its weights parametrise (a degree-1 or -2 model)
    options: FitOptions
    basis: MixtureBasis  # the basis of its weights (value collocation's has quadratic local features)
    X: Tensor  # (P, d): the points its fit's rows are at
    design: Design
    weight_shape: tuple[int, ...]  # one step's weights: (K, G d) for G goals of a gradient scheme, (K,) for v

    def terminal(self) -> tuple[Tensor, dict]:
        """The targets Y (R, n_out) of the fit at t_N, from g_T, and their diagnostics."""

    def evaluate(self, W: Tensor) -> tuple[Tensor, Any]:
        """The fitted target rows of A W (for the fit's residual) and what ``step`` needs of W."""

    def step(self, n: int, evaluated: Any) -> tuple[Tensor, dict]:
        """The targets at t_n from ``evaluate``'s second value for the weights of t_{n+1}, and their
        diagnostics."""


class GradientScheme(Scheme, Protocol):
    """A scheme whose model is the gradient field p: its rows can fit any field (the grid DP's projection,
    baselines.grid_dp.project_onto_basis)."""

    needs_jacobian: ClassVar[bool]  # whether field_targets takes the field's Jacobian

    def field_targets(self, F: Tensor, J: Tensor | None) -> Tensor:
        """The right-hand side for a field with values F and, where ``needs_jacobian``, Jacobians J at X."""


# name -> scheme class (Scheme), called as cls(problem, basis, points, options).
SCHEMES: dict[str, type[Scheme]] = {
    cls.name: cls for cls in (ClampedScheme, RusanovScheme, ValueCollocationScheme, ValueCollocationDerivativesScheme)
}


def _scheme(method: str, caller: str) -> type[Scheme]:
    if method not in SCHEMES:
        raise ValueError(f"{caller}: unknown method {method!r}; known: {', '.join(SCHEMES)}")
    return SCHEMES[method]


def scheme_options(method: str, options: Mapping[str, Any] | FitOptions | None = None) -> FitOptions:
    """The options of scheme ``method``: its ``Options`` built from a mapping of their fields (None: every
    default), or an ``Options`` instance as it is. ValueError naming a key the scheme does not read, or a
    value its options refuse."""
    cls = _scheme(method, "scheme_options")
    if type(options) is cls.Options:
        return options
    if isinstance(options, FitOptions):
        raise ValueError(
            f"scheme_options: method {method!r} takes {cls.Options.__name__}, got {type(options).__name__}"
        )
    known = [f.name for f in dataclasses.fields(cls.Options)]
    unknown = [key for key in options or {} if key not in known]
    if unknown:
        raise ValueError(
            f"scheme_options: method {method!r} does not read {', '.join(map(repr, unknown))}; its options: "
            f"{', '.join(known)}"
        )
    return cls.Options(**(options or {}))


def check_inputs(problem: Problem, basis_dim: int, X: Tensor, like: Tensor, caller: str) -> None:
    """The collocation points X against the problem, and against the basis's dimension and dtype (``like``)."""
    if X.ndim != 2 or X.shape[1] != problem.state_dim or basis_dim != problem.state_dim:
        raise ProblemShapeError(
            f"{caller}: collocation points must be (P, {problem.state_dim}) and the basis {problem.state_dim}-D, "
            f"got points {tuple(X.shape)} and basis dimension {basis_dim}"
        )
    problem.check(X)
    if like.dtype != X.dtype or like.device != X.device:
        raise ProblemShapeError(f"{caller}: basis and collocation points must share dtype and device")


def _fit(scheme: Scheme, Y: Tensor, info: dict, n: int, dt: float) -> tuple[Tensor, Any, dict]:
    """The checked fit of targets Y at step n: finite targets and weights, residual within max_residual.
    Returns the weights, the scheme's evaluation of them (for the next step) and the fit's diagnostics.

    Finiteness is read off the norms the diagnostics need anyway: a norm is finite exactly when every entry is
    (and the entries are below the square root of the dtype's largest number, beyond which the pass has
    diverged in any case)."""
    t_n, max_residual = n * dt, scheme.options.max_residual
    target_norm = float(torch.linalg.vector_norm(Y))
    if not math.isfinite(target_norm):
        raise DivergenceError(
            n, t_n, "non-finite targets: the dynamics, rewards or the previous fit gave NaN/inf", scheme.name
        )
    W = scheme.design.solve(Y)
    weight_norm = float(torch.linalg.vector_norm(W))
    if not math.isfinite(weight_norm):
        raise DivergenceError(n, t_n, "the least-squares fit returned non-finite weights", scheme.name)
    fitted, evaluated = scheme.evaluate(W)
    residual = float(torch.linalg.vector_norm(fitted - Y)) / max(target_norm, 1e-300)
    if residual > max_residual:
        raise DivergenceError(
            n,
            t_n,
            f"the fit explains too little of its targets (relative residual {residual:.3g} > max_residual "
            f"{max_residual}); the design is singular or the targets are not representable",
            scheme.name,
        )
    return W, evaluated, info | {"residual": residual, "weight_norm": weight_norm}


def backward_pass(
    problem: Problem, scheme: Scheme, callback: Callable[[int, dict[str, float]], None] | None = None
) -> tuple[Tensor, dict[str, Tensor], Tensor | None]:
    """Run the fits from n = N down to 0 and watch the weights for divergence.

    Returns the weights (N+1, *scheme.weight_shape), the (N+1,) diagnostics (residual, weight_norm and the
    scheme's own: max_hessian_eigenvalue and clamped_fraction for the clamp, the step number cfl and its
    substeps for the gradient schemes) and the per-point sum over the fits of what the Hessian clamp removed
    (None when the scheme's fits have no clamp step).
    """
    N, dt, max_growth = problem.n_steps, problem.dt, scheme.options.max_growth
    like = scheme.X  # dense, unlike a sparse design
    weights = like.new_empty(N + 1, *scheme.weight_shape)
    diag: dict[str, list[float]] = {}
    clamp_removed = None
    W, evaluated, info = _fit(scheme, *scheme.terminal(), N, dt)
    reference_norm = info["weight_norm"]
    for n in range(N, -1, -1):
        if n < N:
            W, evaluated, info = _fit(scheme, *scheme.step(n, evaluated), n, dt)
            if n == N - 1:
                reference_norm = max(reference_norm, info["weight_norm"])
            elif info["weight_norm"] > max_growth * max(reference_norm, torch.finfo(like.dtype).tiny):
                if "max_hessian_eigenvalue" in info:
                    hint = (
                        f"the largest target Hessian eigenvalue was {info['max_hessian_eigenvalue']:.3g}; enable or "
                        "lower solver.hessian_clamp, raise solver.curvature_weight, or use a smaller dt"
                    )
                else:
                    hint = f"the CFL number was {info.get('cfl', float('nan')):.3g}; use a smaller dt"
                raise DivergenceError(
                    n,
                    n * dt,
                    f"the weights grew by a factor {info['weight_norm'] / reference_norm:.3g} "
                    f"(max_growth {max_growth:g}); {hint}",
                    scheme.name,
                )
        weights[n] = W.reshape(scheme.weight_shape)
        removed = info.pop("clamp_removed", None)
        if removed is not None:
            clamp_removed = removed if clamp_removed is None else clamp_removed + removed
        for key, value in info.items():  # a key missing at some step (the terminal fit's cfl) reads 0 there
            if key not in diag:
                diag[key] = [0.0] * (N + 1)
            diag[key][n] = value
        if callback is not None:
            callback(n, info)
    diagnostics = {key: torch.tensor(values, dtype=torch.float64) for key, values in diag.items()}
    return weights, diagnostics, clamp_removed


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
    need the normal matrix's spectrum, so a sparse design (ClampedOptions.linear_solver) reports nan and None.
    ``clamp_removed`` (P,) sums over the pass and the goals what the Hessian clamp took off the target
    Hessian's eigenvalues at each of the ``collocation_points`` (P, d): where the stabiliser changed the
    problem (None when the fits have no clamp step). ``method`` is the scheme's name, ``options`` its options.
    """

    policy: MixturePolicy
    policies: list[MixturePolicy]
    diagnostics: dict[str, Tensor]
    collocation_points: Tensor
    clamp_removed: Tensor | None
    condition_number: float
    effective_rank: int | None
    n_parameters: int
    solve_seconds: float
    setup_seconds: float
    method: str
    options: FitOptions

    @property
    def domain(self) -> tuple[Tensor, Tensor]:
        """The box of the collocation points, (low, high) each (d,): the region the fit covers, outside which the
        policy is the model's extrapolation."""
        return self.collocation_points.amin(0), self.collocation_points.amax(0)


def solve(
    problem: Problem,
    basis: MixtureBasis,
    collocation_points: Tensor | None = None,
    method: str = "clamped",
    options: Mapping[str, Any] | FitOptions | None = None,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> Solution:
    """Run the backward pass of scheme ``method`` (a key of ``SCHEMES``) and return the policy.

    Args:
        problem: the control problem; its dtype and device must match the basis and points.
        basis: a MixtureBasis; degree 1 for the gradient schemes (value collocation promotes it to degree 2).
        collocation_points: (P, d); defaults to the basis centres.
        method: "clamped" (default), "rusanov", "value_collocation" or "value_collocation_derivatives".
        options: the scheme's options: a mapping of its ``Options`` fields (``scheme_options``) or an
            instance of them; None: the defaults.
        callback: called after each fit as ``callback(n, diagnostics)`` with n from N down to 0 and plain
            float diagnostics, for progress bars and logging.

    Raises:
        ValueError: an unknown method or option, or a basis or option value the scheme cannot use.
        ProblemShapeError: a problem callable breaks the shape contract (problem.py).
        DivergenceError: the pass diverged or a fit failed; no policy is returned.
    """
    cls = _scheme(method, "solve")
    options = scheme_options(method, options)
    start = time.perf_counter()
    X = basis.centres if collocation_points is None else collocation_points
    check_inputs(problem, basis.dim, X, basis.centres, "solve")
    scheme = cls(problem, basis, X, options)
    setup_seconds = time.perf_counter() - start
    # No autograd runs through the pass: inference mode spares each of its many small operations the
    # bookkeeping; the results are copied out of it as ordinary tensors.
    with torch.inference_mode():
        weights, diagnostics, removed = backward_pass(problem, scheme, callback)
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
        method=method,
        options=options,
    )
