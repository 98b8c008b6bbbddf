"""Obstacle and goal rewards (paper eq. 11, docs/method.md §4), batched and differentiable by torch.func.

Notation:

    n      obstacles, in a w-dimensional world (w = 2 for the plane)
    z      world points per state (psi_j(x), e.g. segment centres along an arm): points (B, z, w)
    bump   exp(-(p - mu)' Sigma^{-1} (p - mu))                      (no factor 1/2)
    g(t, x)   = - sum_i alpha_i mean_j bump_i(psi_j(x))               obstacle reward, (B,)
    g_T(x)    = - (psi(x) - x*)' Lambda (psi(x) - x*)                  goal reward, (B,)

Obstacle centres may move: mu_i(t) = mu_i + v_i t.

The exponent is evaluated as one matrix product, -q = C f(t, p) with quadratic features
f = [vec(p p'), p, 1, t p, t, t^2] of p taken about the centres' mean and C (n, F) collecting P_i, P_i mu_i,
mu_i' P_i mu_i and their velocity terms. The features are laid out component-major, (F, B z), so that the
long dimension is innermost whatever the shape: an arm has few obstacles and many points per state
(n = 2, z = 500), scenario A many obstacles and one point (n = 109, z = 1). Broadcasting the differences
p - mu_i instead, or the features point-major, was several times slower on one of the two, and the
potential-field search, iLQR and every rollout evaluate the reward at each step.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence

import torch
from torch import Tensor

from .derivatives import by_rows
from .problem import Problem, ProblemShapeError

# GaussianObstacles evaluates at most this many (row, point, obstacle) bumps at once (``_in_chunks``).
_BUMPS = 2**18
# Up to this many obstacles the gradient and Hessian are summed obstacle by obstacle (``_one_by_one``), a few
# whole-array operations each; above it the coefficient products cost less (benchmarks of the arm's two
# obstacles against four and more put the crossover between two and four).
_FEW = 2

__all__ = [
    "GaussianObstacles",
    "QuadraticGoal",
    "BoundaryPenalty",
    "bump_line",
    "gaussian_quadrature",
    "smoothed",
    "with_goals",
]


def bump_line(start: Sequence[float], end: Sequence[float] | None, spacing: float) -> list[list[float]]:
    """Centres from ``start`` to ``end`` (both included) every ``spacing``; just ``start`` without ``end``."""
    start_t = torch.as_tensor(start, dtype=torch.float64)
    if end is None:
        return [start_t.tolist()]
    end_t = torch.as_tensor(end, dtype=torch.float64)
    length = float((end_t - start_t).norm())
    if spacing <= 0:
        raise ValueError(f"bump_line: spacing must be positive, got {spacing}")
    count = round(length / spacing)
    if abs(count * spacing - length) > 1e-9 * max(1.0, length):
        raise ValueError(
            f"bump_line: the distance {length:g} from start to end is not a multiple of spacing {spacing:g}"
        )
    s = torch.linspace(0.0, 1.0, count + 1, dtype=torch.float64)[:, None]
    return (start_t + s * (end_t - start_t)).tolist()


class GaussianObstacles:
    """Gaussian-bump obstacles in world coordinates.

    Args:
        centres: (n, w) centres at t = 0.
        alphas: (n,) positive penalties.
        covariances: (n, w, w) SPD Sigma_i.
        velocities: (n, w) constant velocities, or None for static obstacles.
    """

    def __init__(self, centres: Tensor, alphas: Tensor, covariances: Tensor, velocities: Tensor | None = None):
        n, w = centres.shape
        if alphas.shape != (n,) or covariances.shape != (n, w, w):
            raise ValueError(
                f"GaussianObstacles: expected alphas ({n},) and covariances ({n}, {w}, {w}), "
                f"got {tuple(alphas.shape)} and {tuple(covariances.shape)}"
            )
        if (alphas <= 0).any():
            raise ValueError("GaussianObstacles: every alpha must be positive (it is a penalty)")
        if velocities is not None and velocities.shape != (n, w):
            raise ValueError(f"GaussianObstacles: velocities must be ({n}, {w}), got {tuple(velocities.shape)}")
        self.centres = centres
        self.alphas = alphas
        self.precisions = torch.linalg.inv(covariances)
        self.velocities = velocities
        # Features about the centres' mean keep |p| small, so the expanded quadratic loses little to
        # cancellation (float32 included).
        self.origin = centres.mean(dim=0)
        P, c = self.precisions, centres - self.origin
        Pc = torch.einsum("nij,nj->ni", P, c)
        columns = [P.reshape(n, w * w), -2.0 * Pc, (c * Pc).sum(-1, keepdim=True)]
        if self.moving:
            Pv = torch.einsum("nij,nj->ni", P, velocities)
            columns += [-2.0 * Pv, 2.0 * (c * Pv).sum(-1, keepdim=True), (velocities * Pv).sum(-1, keepdim=True)]
        # Negated, so the exponent is one product with no extra pass over the (n, M) array.
        self.neg_coefficients = -torch.cat(columns, dim=1)  # (n, F)
        # the gradient's rows of C' (those of vec(p p'), p [, t p]) in one product with the weights
        rows = [*range(w * w + w)] + ([*range(w * w + w + 1, w * w + 2 * w + 1)] if self.moving else [])
        self.gradient_coefficients = self.neg_coefficients[:, rows].mT.contiguous()
        self.hessian_coefficients = self._hessian_terms()

    @property
    def moving(self) -> bool:
        return self.velocities is not None and bool((self.velocities != 0).any())

    def centres_at(self, t: Tensor) -> Tensor:
        """Centres at times t: (B,) -> (B, n, w)."""
        c = self.centres.expand(t.shape[0], *self.centres.shape)
        if self.velocities is None:
            return c
        return c + t[:, None, None] * self.velocities

    def bumps(self, t: Tensor, points: Tensor) -> Tensor:
        """bump_i(p_j) for points (B, z, w): (B, z, n)."""
        return self._bumps(t, points)[1].mT.reshape(*points.shape[:-1], -1)

    def _bumps(self, t: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """p about the centres' mean, component-major (w, M), and bump_i at each of the M = B z points (B, z, w)
        at times t (B,), (n, M): one product of the coefficients with the exponent's features (F, M)."""
        z, w = points.shape[-2], points.shape[-1]
        p = (points - self.origin).reshape(-1, w).T
        # few operations on whole rows: a batch of one step's states is small, and each operation costs its call
        rows = [(p[:, None] * p[None]).reshape(w * w, -1), p, p.new_ones(1, p.shape[1])]
        if self.moving:
            tz = t.repeat_interleave(z)[None]
            rows += [tz * p, tz, tz * tz]
        return p, torch.exp(self.neg_coefficients @ torch.cat(rows))

    def _weighted(self, t: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """p (w, M) and alpha_i bump_i at every point, (n, M)."""
        p, bumps = self._bumps(t, points)
        return p, bumps * self.alphas[:, None]

    def _in_chunks(self, fn: Callable[[Tensor, Tensor], Tensor | tuple[Tensor, ...]], t: Tensor, points: Tensor):
        """``fn(t, points)`` on chunks of rows whose (rows, z, n) bumps hold at most _BUMPS entries: a larger
        array is allocated afresh on every call, and the reward is called at every step of every rollout."""
        rows = max(1, _BUMPS // (points.shape[-2] * self.alphas.shape[0]))
        return by_rows(fn, t.expand(points.shape[0]), points, rows=rows)

    def __call__(self, t: Tensor, points: Tensor) -> Tensor:
        """g = -sum_i alpha_i mean_j bump_i(p_j): (B,)."""
        return self._in_chunks(self._value, t, points)

    def _value(self, t: Tensor, points: Tensor) -> Tensor:
        return -(self.alphas @ self._bumps(t, points)[1]).reshape(points.shape[:-1]).mean(-1)

    def gradient(self, t: Tensor, points: Tensor) -> Tensor:
        """dg / dp_j for points (B, z, w): (B, z, w), in closed form from the exponent's coefficients.

        Controllers that need the gradient at every step (the potential field) avoid a reverse-mode pass,
        which cost more than the reward itself.
        """
        if self.alphas.shape[0] <= _FEW:
            return self._in_chunks(lambda t, x: self._one_by_one(t, x, hessian=False)[0], t, points)
        return self._in_chunks(lambda t, x: self._gradient(t, x.shape, *self._weighted(t, x)), t, points)

    def derivatives(self, t: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        """dg / dp_j and d^2 g / dp_j^2 for points (B, z, w) from one evaluation of the bumps: (B, z, w) and
        (B, z, w, w) (g couples no two points).

        With r_i = P_i (p - c_i(t)) and bump_i = exp(-(p - c_i)' P_i (p - c_i)):
        d^2 g / dp^2 = sum_i alpha_i bump_i (2 P_i - 4 r_i r_i') / z. The sum over i is a few products of the
        (n, M) weights with per-obstacle coefficients (r r' expanded in p and t, r = P p - a - t b with
        a = P (c - origin), b = P v), as in ``gradient``.
        """
        return self._in_chunks(self._derivatives, t, points)

    def _derivatives(self, t: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
        if self.alphas.shape[0] <= _FEW:
            return self._one_by_one(t, points, hessian=True)
        p, weighted = self._weighted(t, points)
        return self._gradient(t, points.shape, p, weighted), self._hessian(t, points.shape, p, weighted)

    def _one_by_one(self, t: Tensor, points: Tensor, hessian: bool) -> tuple[Tensor, Tensor | None]:
        """The gradient (B, z, w) and, with ``hessian``, the Hessian (B, z, w, w) summed over the obstacles one
        at a time: with r_i = P_i (p - c_i(t)) and e_i = alpha_i bump_i / z, sum_i 2 e_i r_i and
        sum_i e_i (2 P_i - 4 r_i r_i') (``derivatives``)."""
        z, w = points.shape[-2], points.shape[-1]
        p = points.reshape(-1, w).T  # (w, M), component-major as in ``_bumps``
        tz = t.repeat_interleave(z) if self.moving else None
        grad = torch.zeros_like(p)
        H = p.new_zeros(w, w, p.shape[1]) if hessian else None
        for i in range(self.alphas.shape[0]):
            diff = p - self.centres[i][:, None]
            if tz is not None:
                diff = diff - self.velocities[i][:, None] * tz
            r = self.precisions[i] @ diff
            e = torch.exp(-(diff * r).sum(0)) * (self.alphas[i] / z)
            grad += (2.0 * e) * r
            if H is not None:
                H += e * (2.0 * self.precisions[i][:, :, None] - 4.0 * r[:, None] * r[None])
        hess = None if H is None else H.permute(2, 0, 1).reshape(*points.shape, w)
        return grad.T.reshape(points.shape), hess

    def _gradient(self, t: Tensor, shape: torch.Size, p: Tensor, weighted: Tensor) -> Tensor:
        """The gradient (B, z, w) from p (w, M) and the weighted bumps (n, M)."""
        z, w = shape[-2], shape[-1]
        Y = self.gradient_coefficients @ weighted  # rows: sum_i w_i C_i for vec(p p'), p [, t p]
        quadratic = Y[: w * w].reshape(w, w, -1)
        slope = ((quadratic + quadratic.transpose(0, 1)) * p[None]).sum(1) + Y[w * w : w * w + w]
        if self.moving:
            slope = slope + t.repeat_interleave(z) * Y[w * w + w :]
        return (-slope.T / z).reshape(shape)

    def _hessian(self, t: Tensor, shape: torch.Size, p: Tensor, weighted: Tensor) -> Tensor:
        """The Hessian (B, z, w, w) from p (w, M) and the weighted bumps (n, M)."""
        z, w = shape[-2], shape[-1]
        quad, cross_a, const, cross_b, mixed, square = (c @ weighted for c in self.hessian_coefficients)
        pp = p[:, None] * p[None]  # (w, w, M)

        def by_p(X: Tensor) -> Tensor:  # sum_c p_c X[c, a, b]: (w, w, M)
            return (p[:, None, None] * X.reshape(w, w, w, -1)).sum(0)

        H = const.reshape(w, w, -1) - 4.0 * (pp[:, :, None, None] * quad.reshape(w, w, w, w, -1)).sum((0, 1))
        Pa = by_p(cross_a)
        H = H + 4.0 * (Pa + Pa.transpose(0, 1))
        if self.moving:
            tz = t.repeat_interleave(z)
            Pb = by_p(cross_b)
            H = H + tz * (4.0 * (Pb + Pb.transpose(0, 1)) - mixed.reshape(w, w, -1))
            H = H - tz**2 * square.reshape(w, w, -1)
        return (H / z).permute(2, 0, 1).reshape(*shape, w)

    def _hessian_terms(self) -> tuple[Tensor, ...]:
        """Per-obstacle coefficients of the Hessian (``derivatives``), each (rows, n): vec(P p p' P) by
        vec(p p'), (P p) a' and (P p) b' by p, 2 P - 4 a a', 4 (a b' + b a') and 4 b b'."""
        P = self.precisions
        n, w = P.shape[0], P.shape[1]
        a = torch.einsum("nij,nj->ni", P, self.centres - self.origin)
        v = self.velocities if self.moving else torch.zeros_like(a)
        b = torch.einsum("nij,nj->ni", P, v)
        quad = torch.einsum("nac,ndb->ncdab", P, P).reshape(n, w**4)
        cross_a = torch.einsum("nac,nb->ncab", P, a).reshape(n, w**3)
        cross_b = torch.einsum("nac,nb->ncab", P, b).reshape(n, w**3)
        outer = lambda x, y: (x[:, :, None] * y[:, None, :]).reshape(n, w * w)  # noqa: E731
        const = (2.0 * P).reshape(n, w * w) - 4.0 * outer(a, a)
        terms = quad, cross_a, const, cross_b, 4.0 * (outer(a, b) + outer(b, a)), 4.0 * outer(b, b)
        return tuple(c.mT.contiguous() for c in terms)


class QuadraticGoal:
    """g_T = -(p - target)' Lambda (p - target) for end points p: (B, w) -> (B,); for G targets (G, w) at
    once, (B, G) (the terminal rewards of a problem with n_goals = G)."""

    def __init__(self, target: Tensor, weight: Tensor):
        w = target.shape[-1]
        if target.ndim not in (1, 2) or weight.shape != (w, w):
            raise ValueError(
                f"QuadraticGoal: target must be (w,) or (G, w) and weight Lambda (w, w), got {tuple(target.shape)} "
                f"and {tuple(weight.shape)}"
            )
        self.target = target
        self.weight = weight

    def __call__(self, points: Tensor) -> Tensor:
        e = (points if self.target.ndim == 1 else points[:, None, :]) - self.target
        return -((e @ self.weight) * e).sum(-1)

    def gradient(self, points: Tensor) -> Tensor:
        """d g_T / dp: (B, w) (one target only)."""
        if self.target.ndim != 1:
            raise ValueError("QuadraticGoal.gradient: defined for one target; several goals take reverse mode")
        return -(points - self.target) @ (self.weight + self.weight.mT)


class BoundaryPenalty:
    """Virtual obstacles just outside a box [low, high] on state coordinates (joint limits):

    -weight * sum_i [exp(-((x_i - low_i + offset) / width)^2) + exp(-((x_i - high_i - offset) / width)^2)]
    """

    def __init__(self, low: Tensor, high: Tensor, offset: float, width: float, weight: float):
        if width <= 0 or weight < 0:
            raise ValueError(f"BoundaryPenalty: width must be positive and weight non-negative, got {width}, {weight}")
        self.low, self.high = low, high
        self.offset, self.width, self.weight = offset, width, weight

    def _scaled(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """x about the low and the high bumps' centres, in widths: (B, d) each."""
        return (x - self.low + self.offset) / self.width, (x - self.high - self.offset) / self.width

    def __call__(self, x: Tensor) -> Tensor:
        a, b = self._scaled(x)
        return -self.weight * (torch.exp(-(a**2)) + torch.exp(-(b**2))).sum(-1)

    def gradient(self, x: Tensor) -> Tensor:
        """d penalty / dx: (B, d)."""
        a, b = self._scaled(x)
        return 2.0 * self.weight / self.width * (a * torch.exp(-(a**2)) + b * torch.exp(-(b**2)))

    def hessian(self, x: Tensor) -> Tensor:
        """d^2 penalty / dx^2: (B, d, d), diagonal."""
        a, b = self._scaled(x)
        curvature = (1 - 2 * a**2) * torch.exp(-(a**2)) + (1 - 2 * b**2) * torch.exp(-(b**2))
        return torch.diag_embed(2.0 * self.weight / self.width**2 * curvature)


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


def smoothed(problem: Problem, std: Sequence[float], nodes: int = 3) -> Problem:
    """The problem with its state reward filtered by a Gaussian: g~(t, x) = E[g(t, x + z)], z ~ N(0, diag(std^2)).

    A collocation scheme samples g at its points, so a feature narrower than their spacing aliases (a wall
    seen steeply by one column and hardly by the next); solving the filtered problem spreads it over its
    neighbours. Evaluate policies on the original problem. The filter is Gauss-Hermite quadrature with
    ``nodes`` per dimension (the reward is evaluated nodes^d times as often); it is exact for polynomials up
    to degree 2 nodes - 1, so quadratic rewards, and LQ solutions, are unchanged.

    Args:
        std: one standard deviation for every state dimension, or one per dimension, each >= 0.
        nodes: Gauss-Hermite nodes per dimension, >= 1.
    """
    d = problem.state_dim
    std = list(std)
    if len(std) not in (1, d) or min(std) < 0:
        raise ProblemShapeError(
            f"smoothed: std must be one standard deviation >= 0 or one per state dimension ({d}), got {std}"
        )
    if nodes < 1:
        raise ValueError(f"smoothed: nodes must be >= 1, got {nodes}")
    z, w = gaussian_quadrature(torch.as_tensor(std, dtype=problem.dtype, device=problem.device).expand(d), nodes)
    reward, gradient, derivatives = (
        problem.state_reward,
        problem.state_reward_gradient,
        problem.state_reward_derivatives,
    )

    def filtered(fn):
        def mean(t: Tensor, x: Tensor) -> Tensor | tuple[Tensor, ...]:
            B = x.shape[0]
            out = fn(t.repeat(len(w)), (x[None] + z[:, None]).reshape(-1, d))
            average = lambda v: torch.einsum("n,nb...->b...", w, v.reshape(len(w), B, *v.shape[1:]))  # noqa: E731
            return tuple(map(average, out)) if isinstance(out, tuple) else average(out)

        return mean

    return dataclasses.replace(
        problem,
        state_reward=filtered(reward),
        state_reward_gradient=None if gradient is None else filtered(gradient),
        state_reward_derivatives=None if derivatives is None else filtered(derivatives),
        name=f"{problem.name} (reward filtered, std {std})",
    )


def with_goals(
    problem: Problem,
    goals: Sequence[Sequence[float]],
    weight: Tensor,
    end_point: Callable[[Tensor], Tensor] | None = None,
) -> Problem:
    """``problem`` with G terminal rewards -(psi(x) - x*_g)' Lambda (psi(x) - x*_g), one per goal x*_g of
    ``goals`` (G, w), in place of its own: G problems sharing dynamics and state reward, solved in one backward
    pass (``Problem.n_goals``). ``end_point`` is psi, (B, d) -> (B, w); None: the state itself."""
    f = dict(dtype=problem.dtype, device=problem.device)
    goal = QuadraticGoal(torch.tensor(goals, **f), weight.to(**f))
    psi = end_point or (lambda x: x)
    return dataclasses.replace(
        problem,
        terminal_reward=lambda x: goal(psi(x)),
        terminal_reward_gradient=None,
        n_goals=len(goals),
        name=f"{problem.name} ({len(goals)} goals)",
    )
