"""The exact answer for linear-quadratic problems: the Riccati recursion with the solver's time step.

With v_n(x) = -1/2 x' P_n x (+ const), gradient collocation's step on a linear problem is exactly the explicit
Euler step of the Riccati equation -dP/dt = A'P + PA - P B R^{-1} B' P + Q - P/tau, so the recursion

    P_N = Qf,   P_n = (1 - dt/tau) P_{n+1} + dt (A'P + PA - P B R^{-1} B' P + Q)|_{P_{n+1}}

is the oracle GC must match to rounding. Additive noise adds only a constant to v, so P is unchanged;
state-dependent noise columns G_l x add sum_l G_l' P G_l to the bracket (the trace term of the HJB).
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..policy import FeedbackPolicy
from ..problem import Problem


def riccati_matrices(
    A: Tensor,
    B: Tensor,
    Q: Tensor,
    R: Tensor,
    Qf: Tensor,
    dt: float,
    n_steps: int,
    discount: float | None = None,
    G: Tensor | None = None,
) -> Tensor:
    """P_n for n = 0..N: (N+1, d, d). ``G``: (k, d, d) state-dependent noise columns, or None."""
    decay = 1.0 if discount is None else 1.0 - dt / discount
    M = B @ torch.linalg.solve(R, B.mT)
    P = Qf.new_empty(n_steps + 1, *Qf.shape)
    P[n_steps] = Qf
    for n in range(n_steps - 1, -1, -1):
        Ps = P[n + 1]
        noise = 0.0 if G is None else (G.mT @ Ps @ G).sum(0)
        P[n] = decay * Ps + dt * (A.mT @ Ps + Ps @ A - Ps @ M @ Ps + Q + noise)
    return P


class RiccatiPolicy(FeedbackPolicy):
    """u = R^{-1} B' p_n(x) with p_n(x) = -P_n x."""

    def __init__(self, problem: Problem, P: Tensor):
        super().__init__(problem.control_matrix, problem.control_cost, problem.dt, problem.n_steps)
        self.register_buffer("P", P)

    def value_gradient(self, t: Tensor, x: Tensor) -> Tensor:
        return -(self.P[self.step_index(t)] @ x.unsqueeze(-1)).squeeze(-1)


def linear_riccati_policy(problem: Problem, config) -> RiccatiPolicy:
    """The exact policy of a ``linear`` system built from ``config`` (torchgc.systems.linear.Config)."""
    from ..systems.linear import matrices

    m = matrices(config, problem.dtype, problem.device)
    P = riccati_matrices(m["A"], m["B"], m["Q"], m["R"], m["Qf"], problem.dt, problem.n_steps, problem.discount, m["G"])
    return RiccatiPolicy(problem, P)
