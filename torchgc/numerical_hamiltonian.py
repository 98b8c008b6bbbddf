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
S = 2d + 1 stencils; stencil tensors carry the component first, then s: p (d, S, m), h (S, m), f (d, S, m).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .basis import MixtureBasis, axes_product
from .derivatives import distinct_derivatives
from .problem import Problem, ProblemShapeError
from .separable import SeparableJet, tensor_axes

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
    return axes_product(fine), spacing


def stencil_offsets(spacing: Tensor) -> Tensor:
    """(2d + 1, d): 0, +delta_j e_j, -delta_j e_j (module notation)."""
    step = torch.diag(spacing)
    return torch.cat([torch.zeros_like(step[:1]), step, -step])


def rusanov_gradient(p: Tensor, h: Tensor, f: Tensor, spacing: Tensor) -> tuple[Tensor, Tensor]:
    """The Rusanov estimate of grad_x h at the stencil centres, and each centre's CFL rate.

    Args:
        p: (d, 2d+1, m) the gradient field's components on the stencils; h: (2d+1, m) the Hamiltonian's
        p-dependent part there; f: (d, 2d+1, m) the flow dH/dp there; spacing: (d,) delta_j. Components lead,
        so that every operation below runs over the points, contiguous.

    Returns:
        (d, m) the central difference of h plus the dissipation (module docstring), and (m,) the rate
        sum_j alpha_j / delta_j, so that dt * rate is the local CFL number.
    """
    d = spacing.shape[0]
    plus, minus, axes = slice(1, 1 + d), slice(1 + d, 1 + 2 * d), torch.arange(d, device=p.device)
    delta = spacing[:, None]
    central = (h[plus] - h[minus]) / (2 * delta)  # (d, m): component i differenced along axis i
    # alpha_j = max |f_j| over the stencil along axis j (x, x + delta_j e_j, x - delta_j e_j): (j, m)
    alpha = torch.maximum(f[:, 0].abs(), torch.maximum(f[axes, 1 + axes].abs(), f[axes, 1 + d + axes].abs()))
    second = p[:, plus] - 2 * p[:, :1] + p[:, minus]  # (a, j, m): delta_j^2 times d_j^2 p_a
    dissipation = ((alpha / (2 * delta))[None] * second).sum(1)
    return central + dissipation, (alpha / delta).sum(0)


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

        # Stencil points outside X's bounding box are ghosts (see _ghosts): no row fits the model there. They
        # lie on multiples of the spacing: half of it separates inside from outside in any dtype.
        low, high = X.amin(0), X.amax(0)
        outside = ((Y < low - spacing / 2) | (Y > high + spacing / 2)).any(-1).reshape(S, m)
        self.ghost_stencil, self.ghost_point = torch.nonzero(outside, as_tuple=True)  # (stencil, point) pairs
        self.stochastic = problem.stochastic
        self.rows = 1 + d if self.stochastic else 1  # model rows per stencil point: p, and J_p with noise
        # the problem's terms at the stencils, shared by the goals, components first and a goal axis of 1:
        # M and D (d, d, S, m, 1), a (d, S, m, 1) (``evaluate``'s layout)
        q_inv = torch.linalg.inv(problem.control_cost)
        M = problem.control_matrix(Y) @ q_inv @ problem.control_matrix(Y).mT
        self.M = M.reshape(S, m, d, d).permute(2, 3, 0, 1)[..., None].contiguous()
        self.a = problem.drift(Y).reshape(S, m, d).permute(2, 0, 1)[..., None].contiguous()
        if self.stochastic:
            D = problem.diffusion(Y) @ problem.diffusion(Y).mT
            self.D = D.reshape(S, m, d, d).permute(2, 3, 0, 1)[..., None].contiguous()
        # p (and J_p with noise) on the stencils. On a uniform tensor grid the stencil points are grid points
        # or one spacing beyond it, so where the basis factorises, one product over the grid extended by a
        # point each side gives every stencil as a window of it (separable.py); else the dense basis there.
        self.jet, self.Phi = None, None
        axes = tensor_axes(X)
        eps = torch.finfo(X.dtype).eps  # uniform up to the rounding of the grid's coordinates, in any dtype
        if axes is not None and all(
            len(a) > 1 and bool(((a.diff() - h).abs() <= 64 * eps * a.abs().max()).all()) for a, h in zip(axes, spacing)
        ):
            extended = [torch.cat([a[:1] - h, a, a[-1:] + h]) for a, h in zip(axes, spacing)]
            order = 1 if self.stochastic else 0
            flats = [distinct_derivatives(d, k, X.device)[0] for k in range(order + 1)]
            self.jet = SeparableJet.build(basis, axes_product(extended), order, flats)
            # each stencil's points in the extended grid: x, x + delta_j e_j, x - delta_j e_j, (S, m) indices
            shape = [len(a) for a in extended]
            strides = torch.tensor([math.prod(shape[j + 1 :]) for j in range(d)], device=X.device)
            cells = axes_product([torch.arange(1, n - 1, device=X.device) for n in shape])  # X's, (m, d)
            shifts = torch.cat(
                [torch.zeros(1, d, dtype=torch.long), torch.eye(d, dtype=torch.long), -torch.eye(d, dtype=torch.long)]
            ).to(X.device)
            self.windows = ((cells.reshape(1, -1, d) + shifts[:, None]) * strides).sum(-1).reshape(-1)
        if self.jet is None:
            if self.stochastic:
                Phi = basis.features_jet(Y, 1)
                self.Phi = torch.cat([Phi[0][:, None], Phi[1]], 1).reshape(-1, basis.n_features)  # (S m (1+d), K)
            else:
                self.Phi = basis.features(Y)

    def fields(self, W: Tensor) -> Tensor:
        """The model on the stencils, Phi @ W for W (K, G d), laid out (row, component, stencil, point, goal):
        (rows, d, S, m, G), row 0 p and with noise rows 1 + j its derivatives d_j; stencil 0 is X."""
        S, m, d, G, rows = 2 * self.d + 1, self.m, self.d, self.goals, self.rows
        if self.jet is None:
            return (self.Phi @ W).reshape(S, m, rows, G, d).permute(2, 4, 0, 1, 3).contiguous()
        F = self.jet(W)  # the value rows, then with noise the derivative rows, on the extended grid
        P = F.shape[0] // rows
        F = F.reshape(P, 1, G, d) if rows == 1 else torch.cat([F[:P].reshape(P, 1, G, d), F[P:].reshape(P, d, G, d)], 1)
        return F.permute(1, 3, 0, 2).index_select(2, self.windows).reshape(rows, d, S, m, G)

    def _ghosts(self, P: Tensor) -> None:
        """Set, in place, the stencil points outside the box of P (rows, d, S, m, G), the rows at the stencils
        (p, and J_p with noise; stencil 0 at X), to boundary values: where the flow f_j(x) enters the box at x
        (the upwind side is inside), the field extrapolated linearly, p(x -+ delta e_j) = 2 p(x) - p(x +- delta
        e_j), exact on a linear field; where it leaves, p(x) itself, since no information comes from outside:
        the one-sided upwind scheme of transport, stable under the CFL bound, where linear extrapolation would
        be downwind and grow. Only the outside (stencil, point) pairs are computed."""
        d, s, i = self.d, self.ghost_stencil, self.ghost_point
        if len(s) == 0:
            return
        axis = (s - 1) % d  # the stencil's axis and side
        side = torch.where(s <= d, 1.0, -1.0).to(P.dtype)
        opposite = torch.where(s <= d, s + d, s - d)
        centre = P[:, :, 0, i]  # (rows, d, k, G)
        f0 = self.a[:, 0, i] + self.M[:, 0, 0, i] * centre[0, 0]  # the flow at x: (d, k, G)
        for j in range(1, d):
            f0 = f0 + self.M[:, j, 0, i] * centre[0, j]
        leaves = side[:, None] * f0[axis, torch.arange(len(s), device=P.device)] > 0  # (k, G)
        P[:, :, s, i] = torch.where(leaves, centre, 2 * centre - P[:, :, opposite, i])

    def evaluate(self, W: Tensor, fields: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """For the fields p = Phi @ W of G goals (W: (K, G d), column g d + i goal g's component i): p at X
        (m, G d), the Rusanov grad h there (m, G d) and each goal's largest CFL rate over X,
        max sum_j alpha_j / delta_j (G,). The tensors are laid out (component, stencil, point, goal), so
        that the goals share the problem's terms and every operation runs over contiguous points and goals.
        ``fields``: W's ``fields``, where the caller has them; its ghost points are set in place."""
        S, m, d, G = 2 * self.d + 1, self.m, self.d, self.goals
        P = self.fields(W) if fields is None else fields
        self._ghosts(P)
        p = P[0]  # (d, S, m, G)
        Mp = self.M[:, 0] * p[0]
        for j in range(1, d):
            Mp = Mp + self.M[:, j] * p[j]
        h = (p * torch.add(self.a, Mp, alpha=0.5)).sum(0)  # p' (M p / 2 + a): (S, m, G)
        if self.stochastic:  # + 1/2 Tr[D J_p], J_p[a, b] = d_b p_a = P[1 + b, a]
            h = h + 0.5 * (self.D * P[1:].transpose(0, 1)).sum((0, 1))
        f = self.a + Mp
        # rusanov_gradient is pointwise: the (point, goal) pairs are its points
        grad_h, rate = rusanov_gradient(p.reshape(d, S, -1), h.reshape(S, -1), f.reshape(d, S, -1), self.spacing)

        def columns(t: Tensor) -> Tensor:  # (d, m, G) -> (m, G d)
            return t.reshape(d, m, G).permute(1, 2, 0).reshape(m, G * d)

        return columns(p[:, 0]), columns(grad_h), rate.reshape(m, G).amax(0)
