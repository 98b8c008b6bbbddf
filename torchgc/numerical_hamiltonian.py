"""A monotone, consistent numerical Hamiltonian for the gradient p = grad v (Rusanov / local Lax-Friedrichs).

Backward in time p obeys the conservation law  -dp/dt = grad_x H(x, p),

    H(x, p) = g(x) + h(x, p),   h = 1/2 p' M p + a' p + 1/2 Tr[D J_p],   f = dH/dp = a + M p (the optimal flow).

Where optimal motions part (left or right of an obstacle) v has a convex kink and p jumps; backward in time
the characteristics run into the jump, a shock. Differentiating h pointwise through the fitted p there gives
the Riccati term J_p' M J_p, a delta function squared. A Rusanov flux on stencils of the fitted field replaces
it: with the stencil points y = x +- delta_j e_j (delta_j the point spacing along axis j),

    grad h (x) ~ sum_j e_j [h(x + delta_j e_j) - h(x - delta_j e_j)] / (2 delta_j)               (central)
                 + sum_j alpha_j [p(x + delta_j e_j) - 2 p(x) + p(x - delta_j e_j)] / (2 delta_j)

with alpha_j = max |f_j| over the stencil along axis j, the local characteristic speed: the dissipation is
alpha_j delta_j / 2 times the second derivative of p, which vanishes as delta -> 0. One alpha for both sides
of a point keeps it exact on a linear p (an interface alpha would leave (alpha^+ - alpha^-) d_j p). The target
of one step is F = decay p_s + dt (grad g + that), a monotone scheme when the CFL number dt sum_j alpha_j / delta_j <= 1
(Crandall-Lions, Osher-Shu), consistent because every term is a difference in the grid's own units.

On linear-quadratic problems p is linear and h quadratic, so the central differences are exact and the
second differences vanish: the target is the Euler step of the Riccati equation. At the box's boundary the
stencil reads ghost values (StencilHamiltonian._ghosts): linear extrapolation where the flow enters the box,
which keeps LQ exact, and the boundary value where it leaves, which is stable but not exact on LQ there (no
information comes from outside the fitted box).

Notation: m points X (m, d); stencil index s = 0 (x), 1..d (x + delta_j e_j), d+1..2d (x - delta_j e_j);
stencil tensors carry s first: p (S, m, d), h (S, m), f (S, m, d), S = 2d + 1.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .basis import MixtureBasis
from .derivatives import distinct_derivatives
from .problem import Problem, ProblemShapeError
from .separable import SeparableJet

__all__ = ["refined_grid", "rusanov_gradient", "StencilHamiltonian"]


def refined_grid(X: Tensor, refinement: int) -> tuple[Tensor, Tensor]:
    """The tensor grid over X's bounding box with ``refinement`` times as many intervals per axis, and its
    spacing: (prod (r (n_j - 1) + 1), d) points (row-major, like basis.grid) and (d,) spacings.

    X must be a tensor grid (its points the product of their unique coordinates per axis), as the stencils
    need a spacing per axis.
    """
    m, d = X.shape
    axes = [torch.unique(X[:, j]) for j in range(d)]
    counts = [len(a) for a in axes]
    if int(torch.tensor(counts).prod()) != m or min(counts) < 2:
        raise ProblemShapeError(
            f"solver.scheme 'lax_friedrichs' needs collocation points on a tensor grid with at least 2 values per "
            f"axis (its stencil spacing is the grid's); got {m} points with {counts} distinct values per axis"
        )
    fine = [
        torch.linspace(float(a[0]), float(a[-1]), refinement * (n - 1) + 1, dtype=X.dtype, device=X.device)
        for a, n in zip(axes, counts)
    ]
    spacing = torch.stack([a[1] - a[0] for a in fine])
    return torch.stack(torch.meshgrid(*fine, indexing="ij"), dim=-1).reshape(-1, d), spacing


def stencil_offsets(spacing: Tensor) -> Tensor:
    """(2d + 1, d): 0, +delta_j e_j, -delta_j e_j (module notation)."""
    step = torch.diag(spacing)
    return torch.cat([torch.zeros_like(step[:1]), step, -step])


def rusanov_gradient(p: Tensor, h: Tensor, f: Tensor, spacing: Tensor) -> tuple[Tensor, Tensor]:
    """The Rusanov estimate of grad_x h at the stencil centres, and each centre's CFL rate.

    Args:
        p: (2d+1, m, d) the gradient field on the stencils; h: (2d+1, m) the Hamiltonian's p-dependent part
        there; f: (2d+1, m, d) the flow dH/dp there; spacing: (d,) delta_j.

    Returns:
        (m, d) the central difference of h plus the dissipation (module docstring), and (m,) the rate
        sum_j alpha_j / delta_j, so that dt * rate is the local CFL number.
    """
    d = spacing.shape[0]
    plus, minus = slice(1, 1 + d), slice(1 + d, 1 + 2 * d)
    central = (h[plus] - h[minus]).mT / (2 * spacing)  # (m, d): component i differenced along axis i
    # alpha_j = max |f_j| over the stencil along axis j (x, x + delta_j e_j, x - delta_j e_j): (m, j)
    alpha = torch.maximum(f[0].abs(), torch.maximum(f[plus].abs(), f[minus].abs()).diagonal(dim1=0, dim2=2))
    second = (p[plus] - 2 * p[0] + p[minus]).permute(1, 2, 0)  # (m, a, j): delta_j^2 times d_j^2 p_a
    dissipation = (alpha[:, None] * second / (2 * spacing)).sum(-1)
    rate = (alpha / spacing).sum(-1)
    return central + dissipation, rate


class StencilHamiltonian:
    """The stencils of points X (m, d) at spacing (d,), with the basis and the problem's terms there
    precomputed, so that a step's targets are a few matrix products of the weights.

    ``evaluate(W)`` reads p_s = Phi @ W on the stencils; the target of a step of length k is then
    F = (1 - k / tau) p_s(X) + k (grad g + the Rusanov grad h), monotone while k * rate <= 1.
    """

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, spacing: Tensor, goals: int = 1):
        m, d = X.shape
        self.m, self.d, self.spacing, self.goals = m, d, spacing, goals
        Y = (X[None] + stencil_offsets(spacing)[:, None]).reshape(-1, d)  # ((2d+1) m, d)
        S = 2 * d + 1

        def per_goal(t: Tensor) -> Tensor:
            """A term at the stencil points, (S m, ...), laid out for G goals' fields: (S G m, ...) goal-major."""
            t = t.reshape(S, 1, m, *t.shape[1:])
            return t.expand(S, goals, *t.shape[2:]).reshape(S * goals * m, *t.shape[3:])

        # Stencil points outside X's bounding box are ghosts (see evaluate): no row fits the model there.
        low, high = X.amin(0), X.amax(0)
        # stencil points lie on multiples of the spacing: half of it separates inside from outside in any dtype
        outside = ((Y < low - spacing / 2) | (Y > high + spacing / 2)).any(-1)
        self.outside = per_goal(outside).reshape(S, goals * m)
        self.stochastic = problem.stochastic
        self.rows = 1 + d if self.stochastic else 1  # model rows per stencil point: p, and J_p with noise
        q_inv = torch.linalg.inv(problem.control_cost)
        self.M = per_goal(problem.control_matrix(Y) @ q_inv @ problem.control_matrix(Y).mT)  # (S G m, d, d)
        self.a = per_goal(problem.drift(Y))
        if self.stochastic:
            self.D = per_goal(problem.diffusion(Y) @ problem.diffusion(Y).mT)
        # p (and J_p with noise) on the stencils: each stencil is X shifted along one axis, so where X is a tensor
        # grid and the basis factorises, one axis at a time (separable.py); else the dense (S m rows, K) basis
        order = 1 if self.stochastic else 0
        flats = [distinct_derivatives(d, k, X.device)[0] for k in range(order + 1)]
        self.jets = [SeparableJet.build(basis, Ys, order, flats) for Ys in Y.reshape(S, m, d)]
        self.Phi = None
        if any(jet is None for jet in self.jets):
            self.jets = None
            if self.stochastic:
                Phi = basis.features_jet(Y, 1)
                self.Phi = torch.cat([Phi[0][:, None], Phi[1]], 1).reshape(-1, basis.n_features)  # (S m (1+d), K)
            else:
                self.Phi = basis.features(Y)

    def fields(self, W: Tensor) -> Tensor:
        """The model on the stencils, Phi @ W: (S m rows, n_out), rows = 1 (p) or 1 + d (p, then J_p's columns)
        per stencil point, stencil-major: its first m rows (of p) are the model's values at X."""
        if self.jets is None:
            return self.Phi @ W
        m, d, n = self.m, self.d, W.shape[1]
        blocks = [jet(W) for jet in self.jets]  # (m, n) or (m (1 + d), n): the value rows, then the derivatives
        if self.stochastic:
            blocks = [torch.cat([b[:m].reshape(m, 1, n), b[m:].reshape(m, d, n)], 1) for b in blocks]
        return torch.cat(blocks).reshape(-1, n)

    def _ghosts(self, P: Tensor) -> Tensor:
        """Boundary values for the stencil points outside the box, from the rows P (S, G m, n) at the stencils
        (p, and J_p with noise; P[0] at X): where the flow f_j(x) enters the box at x (the upwind side is
        inside), the field extrapolated linearly, p(x -+ delta e_j) = 2 p(x) - p(x +- delta e_j), exact on a
        linear field; where it leaves, p(x) itself, since no information comes from outside: the one-sided
        upwind scheme of transport, stable under the CFL bound, where linear extrapolation would be
        downwind and grow."""
        m, d = self.goals * self.m, self.d
        f0 = self.a[:m] + (self.M[:m] @ P[0, :, :d, None]).squeeze(-1)  # (G m, d) flow at X (P[0, :, :d] is p)
        opposite = torch.cat([torch.arange(d + 1, 2 * d + 1), torch.arange(1, d + 1)]).to(P.device)
        sign = torch.cat([f0.new_ones(d), -f0.new_ones(d)])  # the side of stencils 1..2d
        leaves = (sign[:, None] * f0.mT.repeat(2, 1)) > 0  # (2d, G m): the flow at x points at that ghost
        ghost = torch.where(leaves[:, :, None], P[0], 2 * P[0] - P[opposite])
        return torch.cat([P[:1], ghost])

    def evaluate(self, W: Tensor, fields: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """For the fields p = Phi @ W of G goals (W: (K, G d), column g d + i goal g's component i): p at X
        (m, G d), the Rusanov grad h there (m, G d) and each goal's largest CFL rate over X,
        max sum_j alpha_j / delta_j (G,). The goals are folded into the points, goal-major. ``fields``: W's
        ``fields``, where the caller has them."""
        S, m, d, G = 2 * self.d + 1, self.m, self.d, self.goals
        P = (self.fields(W) if fields is None else fields).reshape(S, m, self.rows, G, d)
        P = P.permute(0, 3, 1, 2, 4).reshape(S, G * m, self.rows * d)
        m = G * m
        P = torch.where(self.outside[:, :, None], self._ghosts(P), P).reshape(S * m, -1)
        if self.stochastic:
            P = P.reshape(S * m, 1 + d, d)
            p, J = P[:, 0], P[:, 1:].mT  # J[y, a, j] = d_j p_a
        else:
            p = P
        Mp = (self.M @ p[:, :, None]).squeeze(-1)
        h = 0.5 * (p * Mp).sum(-1) + (self.a * p).sum(-1)
        if self.stochastic:
            h = h + 0.5 * torch.einsum("yab,yab->y", self.D, J)
        f = self.a + Mp
        p, h, f = p.reshape(S, m, d), h.reshape(S, m), f.reshape(S, m, d)
        grad_h, rate = rusanov_gradient(p, h, f, self.spacing)

        def columns(t: Tensor) -> Tensor:  # (G m, d) -> (m, G d)
            return t.reshape(G, self.m, d).permute(1, 0, 2).reshape(self.m, G * d)

        return columns(p[0]), columns(grad_h), rate.reshape(G, self.m).amax(1)
