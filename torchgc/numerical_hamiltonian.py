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

Notation: X (m, d) a uniform tensor grid of n_1 x .. x n_d points; the stencils' points x and x +- delta_j e_j
are the points of the grid extended by one point each side, (n_1 + 2) x .. x (n_d + 2); fields there carry the
component first: p (d, n_1 + 2, .., n_d + 2, B), h (n_1 + 2, .., n_d + 2, B), f like p.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ._rounding import drop_negligible_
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
            f"solver.method 'rusanov' needs collocation points on a tensor grid with at least 2 values per "
            f"axis (its stencil spacing is the grid's); got {m} points with {counts} distinct values per axis"
        )
    fine = [
        torch.linspace(float(a[0]), float(a[-1]), refinement * (n - 1) + 1, dtype=X.dtype, device=X.device)
        for a, n in zip(axes, counts)
    ]
    spacing = torch.stack([a[1] - a[0] for a in fine])
    return axes_product(fine), spacing


def _inside(t: Tensor, lead: int, d: int, axis: int | None = None, at: slice | int | None = None) -> Tensor:
    """The view of t (*lead, n_1 + 2, .., n_d + 2, *rest), a field on a grid extended by one point each side,
    at the grid's own points along every axis but ``axis``, which is indexed by ``at``. ``lead``: the number
    of leading axes."""
    index = [slice(None)] * lead + [slice(1, -1)] * d
    if axis is not None:
        index[lead + axis] = at
    return t[tuple(index)]


def grid_window(t: Tensor, lead: int, d: int, axis: int | None = None, shift: int = 0) -> Tensor:
    """``_inside``'s view of t at the grid's own points shifted by ``shift`` (-1, 0 or 1) points along
    ``axis``: (*lead, n_1, .., n_d, *rest)."""
    if axis is None or not shift:
        return _inside(t, lead, d)
    return _inside(t, lead, d, axis, slice(1 + shift, t.shape[lead + axis] - 1 + shift))


def rusanov_gradient(p: Tensor, h: Tensor, f: Tensor, spacing: Tensor) -> tuple[Tensor, Tensor]:
    """The Rusanov estimate of grad_x h at the points of a uniform grid, and each point's CFL rate.

    Args:
        p: (d, n_1 + 2, .., n_d + 2, B) the gradient field's components on the grid extended by one point each
        side (the points its stencils read), B fields at once; h: (n_1 + 2, .., n_d + 2, B) the Hamiltonian's
        p-dependent part there; f: (d, n_1 + 2, .., n_d + 2, B) the flow dH/dp there; spacing: (d,) delta_j.
        Components lead, so that every operation runs over contiguous points.

    Returns:
        (d, n_1, .., n_d, B) the central difference of h plus the dissipation (module docstring) at the grid's
        points, and (n_1, .., n_d, B) the rate sum_j alpha_j / delta_j, so that dt * rate is the local CFL
        number. The extended grid's corners (outside along two axes) are read by no stencil.
    """
    d = spacing.shape[0]
    centre = grid_window(p, 1, d)
    central, dissipation, rate = [], 0.0, 0.0
    for j in range(d):
        delta = spacing[j]
        central.append((grid_window(h, 0, d, j, 1) - grid_window(h, 0, d, j, -1)) / (2 * delta))
        # alpha_j = max |f_j| over the stencil along axis j: x, x + delta_j e_j, x - delta_j e_j
        speed = f[j].abs()
        alpha = torch.maximum(
            grid_window(speed, 0, d), torch.maximum(grid_window(speed, 0, d, j, 1), grid_window(speed, 0, d, j, -1))
        )
        second = grid_window(p, 1, d, j, 1) - 2 * centre + grid_window(p, 1, d, j, -1)  # delta_j^2 d_j^2 p: (d, ..)
        dissipation = dissipation + (alpha / (2 * delta)) * second
        rate = rate + alpha / delta
    return torch.stack(central) + dissipation, rate


class StencilHamiltonian:
    """The stencils of the points X (m, d) of a uniform row-major tensor grid at spacing (d,)
    (``refined_grid``), with the basis and the problem's terms precomputed on the grid extended by one point
    each side. Every stencil point x +- delta_j e_j is a point of that extended grid, so each term is
    computed once per point, not once per stencil that reads it, and a stencil is a window of it
    (``grid_window``).

    ``evaluate(W)`` reads p = Phi @ W there; the target of a step of length k is then
    F = (1 - k / tau) p(X) + k (grad g + the Rusanov grad h), monotone while k * rate <= 1.
    """

    def __init__(self, problem: Problem, basis: MixtureBasis, X: Tensor, spacing: Tensor, goals: int = 1):
        m, d = X.shape
        self.m, self.d, self.spacing, self.goals = m, d, spacing, goals
        axes = tensor_axes(X)
        eps = torch.finfo(X.dtype).eps  # uniform up to the rounding of the grid's coordinates, in any dtype
        if axes is None or not all(
            len(a) > 1 and bool(((a.diff() - h).abs() <= 64 * eps * a.abs().max()).all()) for a, h in zip(axes, spacing)
        ):
            raise ProblemShapeError(
                "StencilHamiltonian: X must be a uniform tensor grid in row-major order at the given spacing, with "
                "at least 2 points per axis (numerical_hamiltonian.refined_grid returns one)"
            )
        extended = [torch.cat([a[:1] - h, a, a[-1:] + h]) for a, h in zip(axes, spacing)]
        self.shape = tuple(len(a) for a in extended)  # (n_1 + 2, .., n_d + 2)
        E = axes_product(extended)  # the stencils' points; those outside X's box are ghosts (_ghosts)
        self.stochastic = problem.stochastic
        self.rows = 1 + d if self.stochastic else 1  # model rows per point: p, and J_p with noise

        def on_grid(T: Tensor) -> Tensor:  # (points, *lead) -> (*lead, *shape, 1), contiguous
            return T.movedim(0, -1).reshape(*T.shape[1:], *self.shape, 1).contiguous()

        # the problem's terms, shared by the goals, components first and a goal axis of 1 (``evaluate``)
        B = problem.control_matrix(E)
        self.M = on_grid(B @ torch.linalg.inv(problem.control_cost) @ B.mT)  # (d, d, *shape, 1)
        self.a = on_grid(problem.drift(E))  # (d, *shape, 1)
        if self.stochastic:
            C = problem.diffusion(E)
            self.D = on_grid(C @ C.mT)
        # the model rows on the extended grid (value rows, then with noise the derivative rows, point-major):
        # separable products where the basis factorises (separable.py), else the dense basis there
        order = 1 if self.stochastic else 0
        flats = [distinct_derivatives(d, k, X.device)[0] for k in range(order + 1)]
        self.jet, self.Phi = SeparableJet.build(basis, E, order, flats), None
        if self.jet is None:
            Phi = basis.features_jet(E, order)
            Phi = torch.cat([Phi[0], Phi[1].reshape(-1, basis.n_features)]) if self.stochastic else Phi[0]
            self.Phi = drop_negligible_(Phi)  # each row of the product over the features (_rounding.py)

    def fields(self, W: Tensor) -> Tensor:
        """The model Phi @ W on the extended grid for W (K, G d), laid out (row, component, *shape, goal):
        row 0 p and with noise rows 1 + j its derivatives d_j."""
        rows, d, G = self.rows, self.d, self.goals
        F = self.jet(W) if self.jet is not None else self.Phi @ W
        n = F.shape[0] // rows
        F = F.reshape(n, 1, G, d) if rows == 1 else torch.cat([F[:n].reshape(n, 1, G, d), F[n:].reshape(n, d, G, d)], 1)
        return F.permute(1, 3, 0, 2).reshape(rows, d, *self.shape, G).contiguous()

    def at_points(self, t: Tensor) -> Tensor:
        """A field t (d, *shape, G) on the extended grid, at X as columns (m, G d): column g d + i is goal g's
        component i."""
        return self._columns(grid_window(t, 1, self.d))

    def _columns(self, t: Tensor) -> Tensor:  # (d, n_1, .., n_d, G) -> (m, G d)
        return t.reshape(self.d, self.m, self.goals).permute(1, 2, 0).reshape(self.m, -1)

    def _ghosts(self, P: Tensor) -> None:
        """Set, in place, the points of P (rows, d, *shape, G), the model rows on the extended grid, outside
        X's box to boundary values. Such a point y = x + s delta_j e_j (s = +-1, x on X's face) is read by x's
        stencil alone. Where the flow f_j(x) enters the box at x (the upwind side is inside), the field is
        extrapolated linearly, p(y) = 2 p(x) - p(x - s delta_j e_j), exact on a linear field; where it leaves,
        p(y) = p(x), since no information comes from outside: the one-sided upwind scheme of transport, stable
        under the CFL bound, where linear extrapolation would be downwind and grow."""
        d = self.d
        for j in range(d):
            for side, ghost, edge, inner in ((1.0, -1, -2, -3), (-1.0, 0, 1, 2)):
                # the face of X at index ``edge`` of axis j: (rows, d, *face, G) and its M (d, *face, 1)
                x, M = _inside(P, 2, d, j, edge), _inside(self.M, 2, d, j, edge)[j]
                flow = _inside(self.a, 1, d, j, edge)[j] + M[0] * x[0, 0]  # f_j(x) = a_j + sum_k M_jk p_k
                for k in range(1, d):
                    flow = flow + M[k] * x[0, k]
                leaves = side * flow > 0
                _inside(P, 2, d, j, ghost).copy_(torch.where(leaves, x, 2 * x - _inside(P, 2, d, j, inner)))

    def evaluate(self, W: Tensor, fields: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        """For the fields p = Phi @ W of G goals (W: (K, G d), column g d + i goal g's component i): p at X
        (m, G d), the Rusanov grad h there (m, G d) and each goal's largest CFL rate over X,
        max sum_j alpha_j / delta_j (G,). The tensors are laid out (component, *grid, goal), so that the goals
        share the problem's terms and every operation runs over contiguous points and goals. ``fields``: W's
        ``fields``, where the caller has them; its ghost points are set in place."""
        d = self.d
        P = self.fields(W) if fields is None else fields
        self._ghosts(P)
        p = P[0]  # (d, *shape, G)
        Mp = self.M[:, 0] * p[0]
        for j in range(1, d):
            Mp = Mp + self.M[:, j] * p[j]
        h = (p * torch.add(self.a, Mp, alpha=0.5)).sum(0)  # p' (M p / 2 + a): (*shape, G)
        if self.stochastic:  # + 1/2 Tr[D J_p], J_p[a, b] = d_b p_a = P[1 + b, a]
            h = h + 0.5 * (self.D * P[1:].transpose(0, 1)).sum((0, 1))
        grad_h, rate = rusanov_gradient(p, h, self.a + Mp, self.spacing)
        return self.at_points(p), self._columns(grad_h), rate.reshape(self.m, self.goals).amax(0)
