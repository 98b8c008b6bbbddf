"""A reference optimum for 2-D problems: semi-Lagrangian dynamic programming on a fine grid.

Notation (problem.py for the problem's):

    n1, n2     nodes per axis of the grid over [low, high], spacing h = (high - low) / (n - 1)
    V_n        the value at the nodes at t_n: (n1, n2)
    C_n        its cubic B-spline coefficients: (n1 + 2, n2 + 2);  I[V_n](x) the spline at x
    backup     V_n(x) = max_u [ dt r_{t_n}(x, u) + e^{-dt/tau} I[V_{n+1}](x + dt (a(x) + b(x) u)) ],  V_N = g_T

This is the exact dynamic programme of the discrete-time problem that ``torchgc.rollout`` simulates (same
explicit Euler step, same left-point reward, same discount), up to the interpolation and the maximisation.

Interpolation: a not-a-knot cubic B-spline per axis (the coefficients are a fixed linear map of the values,
(n + 2, n), factored once), so cubic polynomials, and hence linear-quadratic values, are reproduced exactly,
and smooth values to O(h^4) (linear interpolation smears V by O(h^2) per step, O(h^2 / dt) over a horizon).
Outside the grid V is held at its value on the boundary (queries are clamped onto the grid): choose the grid
to contain the trajectories (the grid_dp method reports the share of states outside it).

Maximisation over the unbounded control: the maximiser satisfies q u = b' grad I[V](x'), x' the next state.
Candidates u = q^{-1} b' p come from p = the spline gradient at x and every combination of backward,
central and forward finite differences of V on the grid (9 in 2-D: where V has a kink, where optimal
trajectories part, the one-sided slopes give the controls of both sides), and u = 0; each is scored by the
true backup, and the best is refined by steps along the fixed-point direction q^{-1} b' grad I[V](x') - u
(an ascent direction of the backup; the full step is the fixed-point iteration of the optimality condition,
a quarter step keeps ascending where dt |Hess V| is too large for it), each scored again and kept only when
it improves. The maximisation is local: a maximiser far from every candidate (a step dt |u| spanning many
cells) can be missed; with dt = 0.01 the steps span about a cell.

The greedy policy does the same maximisation at any state, with I[V_{n+1}], so its average reward (measured
by ``torchgc.evaluate``) is the yardstick for every method's optimality gap.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..basis import MixtureBasis, axes_product
from ..fit import DivergenceError, FitOptions
from ..policy import GradientPolicy
from ..problem import Problem
from ..solver import SCHEMES, scheme_options

__all__ = ["CubicSpline2D", "GridDP", "GreedyPolicy", "Projection", "project_onto_basis", "solve_grid_dp"]


def _spline_matrix(n: int, dtype, device) -> Tensor:
    """G (n + 2, n): the not-a-knot B-spline coefficients c_{-1..n} of values at n uniform nodes."""
    if n < 5:
        raise ValueError(f"grid_dp: each axis needs at least 5 nodes for a not-a-knot cubic spline, got {n}")
    system = torch.zeros(n + 2, n + 2, dtype=torch.float64)
    for i in range(n):  # value at node i: (c_{i-1} + 4 c_i + c_{i+1}) / 6; column j holds c_{j-1}
        system[i + 1, i : i + 3] = torch.tensor([1.0, 4.0, 1.0], dtype=torch.float64) / 6.0
    # not-a-knot: the third derivative is continuous across the second and the second-to-last nodes,
    # i.e. the fourth difference of the coefficients vanishes there.
    fourth = torch.tensor([1.0, -4.0, 6.0, -4.0, 1.0], dtype=torch.float64)
    system[0, :5] = fourth
    system[n + 1, n - 3 :] = fourth
    return torch.linalg.inv(system)[:, 1 : n + 1].to(dtype=dtype, device=device)


def _bspline_weights(f: Tensor, order: int) -> list[Tensor]:
    """Uniform cubic B-spline weights of the 4 coefficients of a cell at fraction f (P,) and their f-derivatives
    up to ``order`` (at most 2): entry k (P, 4) is the k-th derivative."""
    g = 1 - f
    f2, f3 = f * f, f * f * f
    out = [torch.stack([g * g * g, 3 * f3 - 6 * f2 + 4, -3 * f3 + 3 * f2 + 3 * f + 1, f3], dim=-1) / 6.0]
    if order >= 1:
        out.append(torch.stack([-3 * g * g, 9 * f2 - 12 * f, -9 * f2 + 6 * f + 3, 3 * f2], dim=-1) / 6.0)
    if order >= 2:
        out.append(torch.stack([g, 3 * f - 2, 1 - 3 * f, f], dim=-1))
    return out


class CubicSpline2D:
    """Cubic B-spline interpolation of values on a uniform 2-D grid, for many coefficient sets at once.

    Args:
        low, high: the grid's corners (2,); n: nodes per axis (2,).
    """

    def __init__(self, low: Sequence[float], high: Sequence[float], n: Sequence[int], dtype, device):
        if not (len(low) == len(high) == len(n) == 2):
            raise ValueError(f"grid_dp: low, high and n must have 2 entries each, got {low}, {high}, {n}")
        if any(hi <= lo for lo, hi in zip(low, high)):
            raise ValueError(f"grid_dp: high must exceed low on both axes, got low {list(low)} high {list(high)}")
        self.n = [int(v) for v in n]
        self.low = torch.tensor(low, dtype=dtype, device=device)
        self.high = torch.tensor(high, dtype=dtype, device=device)
        self.h = (self.high - self.low) / torch.tensor([v - 1 for v in self.n], dtype=dtype, device=device)
        self.G = [_spline_matrix(v, dtype, device) for v in self.n]
        self._last_cell = torch.tensor([v - 2 for v in self.n], device=device)
        self.axes = [
            torch.linspace(float(lo), float(hi), v, dtype=dtype, device=device) for lo, hi, v in zip(low, high, n)
        ]

    @property
    def nodes(self) -> Tensor:
        """(n1 n2, 2), row-major like torchgc.basis.grid."""
        return axes_product(self.axes)

    def coefficients(self, values: Tensor) -> Tensor:
        """C (n1 + 2, n2 + 2) from node values (n1, n2)."""
        return self.G[0] @ values @ self.G[1].mT

    def patches(self, coefficients: Tensor) -> Tensor:
        """Each cell's 4 x 4 coefficients, contiguous: ((n1 - 1) (n2 - 1), 16), so that evaluating a point
        gathers one row instead of 16 scattered entries."""
        return coefficients.unfold(0, 4, 1).unfold(1, 4, 1).reshape(-1, 16)

    def __call__(self, patches: Tensor, x: Tensor, gradient: bool = True) -> tuple[Tensor, Tensor | None]:
        """The spline with cell ``patches`` (from ``patches``) and, when ``gradient``, its gradient at x (P, 2):
        (P,), (P, 2) or None."""
        out = self.jet(patches, x, 1 if gradient else 0)
        return out[0], out[1] if gradient else None

    def jet(self, patches: Tensor, x: Tensor, order: int) -> list[Tensor]:
        """The spline at x (P, 2) and its x-derivatives up to ``order`` (at most 2): (P,), (P, 2), (P, 2, 2)."""
        # Queries outside the grid are clamped onto it (V held at its boundary value along the outward normal):
        # extrapolating the boundary cells' cubics made the backup unstable where the flow enters the grid
        # (the pendulum's V reached 1e16 within 100 steps), and far-flung candidate controls would overflow.
        u = ((x - self.low) / self.h).clamp(min=0.0).minimum(self._last_cell.to(x.dtype) + 1.0)
        cell = torch.minimum(torch.floor(u).long().clamp_min(0), self._last_cell)
        f = u - cell.to(x.dtype)
        w1, w2 = _bspline_weights(f[:, 0], order), _bspline_weights(f[:, 1], order)
        c = patches[cell[:, 0] * (self.n[1] - 1) + cell[:, 1]].reshape(-1, 4, 4)  # (P, 4, 4)

        cw2 = [(c * w[:, None, :]).sum(-1) for w in w2]  # (P, 4) each: contracted along axis 2

        def term(i: int, j: int) -> Tensor:  # the f-derivative of order i along axis 1 and j along axis 2
            return (w1[i] * cw2[j]).sum(-1)

        out = [term(0, 0)]
        h1, h2 = self.h[0], self.h[1]
        if order >= 1:
            out.append(torch.stack([term(1, 0) / h1, term(0, 1) / h2], dim=-1))
        if order >= 2:
            cross = term(1, 1) / (h1 * h2)
            out.append(torch.stack([term(2, 0) / h1**2, cross, cross, term(0, 2) / h2**2], dim=-1).reshape(-1, 2, 2))
        return out


class _Backup:
    """Scores controls by the backup dt (-1/2 u'qu) + e^{-dt/tau} I[V_{n+1}](x + dt (a + b u)) (the state
    reward g is the same for every control, so the caller adds it) and maximises it."""

    STEPS = (1.0, 0.25)  # step lengths of each refinement along the fixed-point direction

    def __init__(self, problem: Problem, spline: CubicSpline2D, iterations: int):
        self.problem, self.spline, self.iterations = problem, spline, iterations
        self.decay = 1.0 if problem.discount is None else math.exp(-problem.dt / problem.discount)
        self.q_inv = torch.linalg.inv(problem.control_cost)

    def score(self, patches, x, drift, bmat, u, gradient=True) -> tuple[Tensor, Tensor | None]:
        """The backup's score of u (P,), and the spline gradient at the next state (when ``gradient``)."""
        dt = self.problem.dt
        nxt = x + dt * (drift + (bmat @ u.unsqueeze(-1)).squeeze(-1))
        value, grad = self.spline(patches, nxt, gradient)
        cost = 0.5 * ((u @ self.problem.control_cost) * u).sum(-1)
        return -dt * cost + self.decay * value, grad

    def control(self, p: Tensor, bmat: Tensor) -> Tensor:
        """u = q^{-1} b' p: (.., m)."""
        return (bmat.mT @ p.unsqueeze(-1)).squeeze(-1) @ self.q_inv

    def maximise(self, patches, x, drift, bmat, candidates: Tensor) -> tuple[Tensor, Tensor]:
        """The best control (P, m) and its score (P,) over gradient candidates (C, P, d), refined by
        fixed-point steps of q u = b' grad I[V](x')."""
        C, P = candidates.shape[:2]
        rows = torch.arange(P, device=x.device)
        u_all = self.control(candidates, bmat.expand(C, *bmat.shape))  # (C, P, m)
        rep = lambda t: t.expand(C, *t.shape).reshape(C * P, *t.shape[1:])  # noqa: E731
        scores = self.score(patches, rep(x), rep(drift), rep(bmat), u_all.reshape(C * P, -1), False)[0].reshape(C, P)
        best = scores.argmax(0)
        u, score = u_all[best, rows], scores[best, rows]
        _, grad = self.score(patches, x, drift, bmat, u)
        steps = torch.tensor(self.STEPS, dtype=x.dtype, device=x.device)[:, None, None]
        S = len(self.STEPS)
        rep = lambda t: t.expand(S, *t.shape).reshape(S * P, *t.shape[1:])  # noqa: E731
        for _ in range(self.iterations):
            # u_fp - u = q^{-1} grad_u J / dt: a preconditioned ascent direction; the full step is the
            # fixed-point iteration, the shorter ones keep ascending where dt |Hess V| is too large for it.
            trial = u + steps * (self.control(grad, bmat) - u)  # (S, P, m)
            trial_score, trial_grad = self.score(patches, rep(x), rep(drift), rep(bmat), trial.reshape(S * P, -1))
            trial_score = trial_score.reshape(S, P)
            pick = trial_score.argmax(0)
            best_score = trial_score[pick, rows]
            better = best_score > score
            u = torch.where(better[:, None], trial[pick, rows], u)
            grad = torch.where(better[:, None], trial_grad.reshape(S, P, -1)[pick, rows], grad)
            score = torch.where(better, best_score, score)
        return u, score


def _difference_gradients(V: Tensor, h: Tensor) -> Tensor:
    """The 9 combinations of backward, central and forward differences per axis of V (n1, n2): (9, n1 n2, 2).
    At an edge the missing one-sided difference is replaced by the other one."""

    def one_axis(dim: int) -> list[Tensor]:
        d = torch.diff(V, dim=dim) / h[dim]
        backward = torch.cat([d.narrow(dim, 0, 1), d], dim)
        forward = torch.cat([d, d.narrow(dim, -1, 1)], dim)
        return [backward, 0.5 * (backward + forward), forward]

    pairs = itertools.product(one_axis(0), one_axis(1))
    return torch.stack([torch.stack([g1, g2], dim=-1).reshape(-1, 2) for g1, g2 in pairs])


class GreedyPolicy:
    """u(t_n, x) = the maximiser of the backup with I[V_{n+1}] at any state x: a controller for rollout.

    Candidates: the spline gradient at x, the 9 finite-difference combinations of the spline at x +- h e_i
    (the grid's spacing, as in the backup), and u = 0, refined like the backup.
    """

    def __init__(self, dp: GridDP):
        self.dp = dp

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        dp = self.dp
        n = torch.clamp(torch.floor(t / dp.problem.dt + 1e-6), 0, dp.problem.n_steps - 1).long() + 1
        u = x.new_empty(x.shape[0], dp.problem.control_dim)
        for step in torch.unique(n).tolist():  # rollout passes one time for all rows
            rows = n == step
            u[rows] = self._control(dp.spline.patches(dp.coefficients[step]), x[rows])
        return u

    def _control(self, patches: Tensor, x: Tensor) -> Tensor:
        spline, h = self.dp.spline, self.dp.spline.h
        eye = torch.eye(2, dtype=x.dtype, device=x.device)
        v0, g0 = spline(patches, x)
        lo = [spline(patches, x - h[i] * eye[i], False)[0] for i in range(2)]
        hi = [spline(patches, x + h[i] * eye[i], False)[0] for i in range(2)]
        per_axis = [[(v0 - lo[i]) / h[i], (hi[i] - lo[i]) / (2 * h[i]), (hi[i] - v0) / h[i]] for i in range(2)]
        fd = [torch.stack([g1, g2], dim=-1) for g1, g2 in itertools.product(*per_axis)]
        candidates = torch.stack([g0, torch.zeros_like(x), *fd])
        problem = self.dp.problem
        return self.dp.backup.maximise(patches, x, problem.drift(x), problem.control_matrix(x), candidates)[0]


@dataclass
class GridDP:
    """The result of ``solve_grid_dp``: spline coefficients of V_n for n = 0..N and the greedy policy."""

    problem: Problem
    spline: CubicSpline2D
    coefficients: Tensor  # (N + 1, n1 + 2, n2 + 2)
    backup: _Backup
    solve_seconds: float

    @property
    def policy(self) -> GreedyPolicy:
        return GreedyPolicy(self)

    def value(self, step: int, x: Tensor) -> Tensor:
        """The DP's value estimate I[V_n](x) at t_n, n = step: (B,)."""
        return self.spline(self.spline.patches(self.coefficients[step]), x, False)[0]


def solve_grid_dp(
    problem: Problem, low: Sequence[float], high: Sequence[float], n: Sequence[int], iterations: int = 3
) -> GridDP:
    """Run the backward recursion on the grid {low, high, n} (2-D problems only).

    Args:
        problem: a deterministic 2-D problem (the backup has no expectation over noise).
        low, high, n: the grid; it must contain the trajectories that the greedy policy is evaluated on.
        iterations: fixed-point refinements of the best candidate control per node and step.

    Memory: (N + 1) (n1 + 2) (n2 + 2) coefficients (for N = 500 and 161 x 161 nodes, 107 MB in float64).
    """
    if problem.state_dim != 2:
        raise ValueError(
            f"grid_dp: the grid reference handles 2-D problems only; {problem.name} has state dimension "
            f"{problem.state_dim} (its cost grows as n^d)"
        )
    if problem.stochastic:
        raise ValueError(f"grid_dp: {problem.name} is stochastic; the grid backup here is for deterministic problems")
    start = time.perf_counter()
    spline = CubicSpline2D(low, high, n, problem.dtype, problem.device)
    X = spline.nodes
    problem.check(X)
    N, dt = problem.n_steps, problem.dt
    backup = _Backup(problem, spline, iterations)
    drift, bmat = problem.drift(X), problem.control_matrix(X)
    coefficients = X.new_empty(N + 1, spline.n[0] + 2, spline.n[1] + 2)
    V = problem.terminal_reward(X).reshape(spline.n)
    coefficients[N] = spline.coefficients(V)
    if not problem.reward_depends_on_time:
        g_const = problem.state_reward(X.new_zeros(X.shape[0]), X)
    for step in range(N - 1, -1, -1):
        t = X.new_full((X.shape[0],), step * dt)
        g = g_const if not problem.reward_depends_on_time else problem.state_reward(t, X)
        patches = spline.patches(coefficients[step + 1])
        spline_gradient = spline(patches, X)[1]
        candidates = torch.cat([spline_gradient[None], torch.zeros_like(X)[None], _difference_gradients(V, spline.h)])
        _, score = backup.maximise(patches, X, drift, bmat, candidates)
        V = (dt * g + score).reshape(spline.n)
        if not torch.isfinite(V).all():
            raise FloatingPointError(f"grid_dp: non-finite values at step {step}; check the problem's rewards")
        coefficients[step] = spline.coefficients(V)
    return GridDP(problem, spline, coefficients, backup, time.perf_counter() - start)


@dataclass
class Projection:
    """The result of ``project_onto_basis``: the projected policy, the relative residual of its value and
    Jacobian rows at each step (N + 1,), and the seconds the projection took."""

    policy: GradientPolicy
    residual: Tensor
    seconds: float


def project_onto_basis(
    dp: GridDP,
    basis: MixtureBasis,
    collocation_points: Tensor | None = None,
    method: str = "clamped",
    options: Mapping[str, Any] | FitOptions | None = None,
) -> Projection:
    """The representation's ceiling: the DP's gradient field fitted at every step with gradient collocation's
    model and rows (those of the gradient scheme ``method``, its ``field_targets``), as a GradientPolicy.

    At each t_n the value rows take p_n = grad I[V_n] at the scheme's points and the Jacobian rows (where the
    scheme has them) its Hessian (the spline's), with the regularising rows and weights of ``options`` and no
    Hessian clamp (the targets are the optimum's, not the recursion's). Rolled out, its average reward is what
    a fit of this model with these rows reaches when every target is the optimum's: GC's gap to the DP splits
    into the share the representation loses (the ceiling's gap) and the share the recursion loses (the rest).
    Linear-quadratic values are reproduced exactly (their p is linear).

    Args:
        dp: a solved grid DP; basis: a degree-1 MixtureBasis on the same 2-D state space;
        collocation_points: (P, 2), default the centres; method: a gradient scheme of torchgc.solver.SCHEMES;
        options: its options (row weights, ridge; max_residual is not applied), default its defaults.

    Raises:
        DivergenceError: a step's fit is non-finite.
    """
    start = time.perf_counter()
    cls = SCHEMES[method] if method in SCHEMES else None
    if cls is None or not hasattr(cls, "field_targets"):
        gradient = [name for name, c in SCHEMES.items() if hasattr(c, "field_targets")]
        raise ValueError(
            f"project_onto_basis: method must be a gradient scheme ({', '.join(gradient)}), got {method!r}"
        )
    options = scheme_options(method, options)
    X = basis.centres if collocation_points is None else collocation_points
    if basis.degree != 1 or X.ndim != 2 or X.shape[1] != 2 or basis.dim != 2:
        raise ValueError(
            f"project_onto_basis: needs a degree-1 2-D basis and points (P, 2), got degree {basis.degree}, "
            f"dimension {basis.dim} and points {tuple(X.shape)}"
        )
    problem = dp.problem
    scheme = cls(problem, basis, X, options)
    design, order = scheme.design, 2 if scheme.needs_jacobian else 1
    N = dp.coefficients.shape[0] - 1
    weights = X.new_empty(N + 1, basis.n_features, 2)
    # The residual is reported, not bounded: where p_DP jumps, its pointwise Hessian is a spike of the DP
    # grid's width that no smooth model fits, and how much of it the fit misses is part of the answer.
    residual = torch.zeros(N + 1, dtype=torch.float64)
    for n in range(N + 1):
        field = dp.spline.jet(dp.spline.patches(dp.coefficients[n]), scheme.X, order)
        Y = scheme.field_targets(field[1], field[2] if scheme.needs_jacobian else None)
        W = design.solve(Y)
        if not torch.isfinite(W).all():
            raise DivergenceError(n, n * problem.dt, "non-finite weights", "the projection of the grid DP")
        weights[n], residual[n] = W, design.residual(W, Y)
    policy = GradientPolicy(basis, weights, problem.control_matrix, problem.control_cost, problem.dt)
    return Projection(policy, residual, time.perf_counter() - start)
