"""Batched iLQR (iterative LQR, Li and Todorov 2004; line search and regularisation after Tassa et al. 2012).

One independent iLQR per start state, all solved at once: every tensor carries the batch of starts, and each
start has its own regularisation, line-search step and convergence flag.

Notation (problem.py for the problem's):

    B      start states                         N steps of length dt, t_n = n dt
    X      nominal states: (N+1, B, d)          U   nominal controls: (N, B, m)
    w_n    discount e^{-t_n/tau} (1 without discounting)

    f(x, u)   = x + dt (a(x) + b(x) u)                    the explicit Euler step of torchgc.rollout
    l_n(x, u) = -w_n dt (g(t_n, x) - 1/2 u' q u)          running cost (minus the left-point reward)
    l_N(x)    = -w_N g_T(x)                                terminal cost
    J         = sum_n l_n(x_n, u_n) + l_N(x_N) = -return  (so J is exactly minus rollout's return)

    fx: (N, B, d, d)   fu: (N, B, d, m)   lx: (N, B, d)   lxx: (N, B, d, d)   lu = w dt q u, luu = w dt q
    k:  (N, B, m) feedforward step        K:  (N, B, m, d) feedback gains

Backward pass (Gauss-Newton: the dynamics' second derivatives are dropped, which is what makes it iLQR and
not DDP), with Levenberg-Marquardt regularisation mu per start on Quu (raised within the pass at a step where
Quu + mu s I is not positive definite, ``_backward``):

    Qx = lx + fx'Vx      Qu = lu + fu'Vx      Qxx = lxx + fx'Vxx fx      Quu = luu + fu'Vxx fu      Qux = fu'Vxx fx
    k = -(Quu + mu s I)^{-1} Qu,   K = -(Quu + mu s I)^{-1} Qux,   s = dt tr(q)/m   (mu is dimensionless)

Forward pass: u_n = U_n + alpha k_n + K_n (x_n - X_n), every alpha of the line search simulated in one batch
by torchgc.rollout; per start the largest alpha whose actual cost decrease is at least ``armijo`` times the
decrease the quadratic model predicts, alpha dV1 + alpha^2 dV2, is accepted.

On a linear-quadratic problem the model is exact, so from any initial controls one iteration with alpha = 1
and mu = 0 lands on the discrete-time LQR solution (tests/test_ilqr.py checks this against the Riccati
recursion of the Euler-discretised system).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass
from typing import NamedTuple

import torch
from torch import Tensor

from ..derivatives import by_rows, hessian_of, jacobian_of
from ..policy import FeedbackPolicy
from ..problem import Problem, time_grid
from ..rollout import rollout

__all__ = ["ILQRSettings", "ILQRResult", "TrackingController", "ilqr", "step_jacobian"]


@dataclass(frozen=True)
class ILQRSettings:
    """Settings of ``ilqr``; mu is the Levenberg-Marquardt regularisation of each start."""

    max_iterations: int = 100
    """the most backward/forward passes per start; >= 1"""
    tolerance: float = 1e-7
    """a start has converged when the predicted or the achieved cost decrease of an iteration is below tolerance
    (1 + |J|); > 0"""
    line_search_steps: int = 10
    """alpha tries 1, 1/2, ..., 2^-(steps-1), all simulated in one batch; >= 1"""
    armijo: float = 1e-4
    """the accepted alpha must achieve at least this fraction of the predicted decrease; in (0, 1)"""
    mu_initial: float = 0.0
    """the starting mu, >= 0; 0, so that a linear-quadratic problem is solved exactly"""
    mu_min: float = 1e-6
    """a mu reduced below this becomes 0; in (0, mu_max)"""
    mu_max: float = 1e10
    """a start whose mu would exceed this stops (not converged)"""
    mu_factor: float = 10.0
    """mu is multiplied by it after a failure and divided by it after a success; > 1"""

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.line_search_steps < 1:
            raise ValueError("ILQRSettings: max_iterations and line_search_steps must be >= 1")
        if self.tolerance <= 0 or not 0 < self.armijo < 1:
            raise ValueError("ILQRSettings: tolerance must be > 0 and armijo in (0, 1)")
        if self.mu_initial < 0 or not 0 < self.mu_min < self.mu_max or self.mu_factor <= 1:
            raise ValueError("ILQRSettings: need mu_initial >= 0, 0 < mu_min < mu_max and mu_factor > 1")


class TrackingController(FeedbackPolicy):
    """u = U_n + K_n (x - X_n) for the start in each row: open loop when ``gains`` is None.

    Row r of a batch belongs to start r mod B, so the controller also serves ``starts.repeat(S, 1)`` (the
    layout of torchgc.rollout.evaluate's Monte-Carlo draws). Subclasses FeedbackPolicy for its time-to-step
    mapping and rollout's per-step path; it is not a value-gradient policy, so both control entry points
    (``forward`` and ``control_at_step``) are overridden.
    """

    def __init__(self, problem: Problem, controls: Tensor, states: Tensor | None = None, gains: Tensor | None = None):
        super().__init__(problem.control_matrix, problem.control_cost, problem.dt, problem.n_steps)
        if (states is None) != (gains is None):
            raise ValueError("TrackingController: pass both states and gains for feedback, or neither for open loop")
        self.register_buffer("controls", controls)  # (N, B, m)
        self.register_buffer("states", states)  # (N+1, B, d) or None
        self.register_buffer("gains", gains)  # (N, B, m, d) or None

    def _repeats(self, x: Tensor) -> int:
        B = self.controls.shape[1]
        if x.shape[0] % B:
            raise ValueError(
                f"TrackingController: it holds controls for {B} starts but got a batch of {x.shape[0]} rows; "
                "call it with the starts it was computed for (or S repeats of them)"
            )
        return x.shape[0] // B

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        N, B = self.controls.shape[:2]
        self._repeats(x)
        n = self.step_index(t).clamp_max(N - 1)  # t = T has no control step; hold the last one
        rows = torch.arange(x.shape[0], device=x.device) % B
        u = self.controls[n, rows]
        if self.gains is not None:
            u = u + (self.gains[n, rows] @ (x - self.states[n, rows]).unsqueeze(-1)).squeeze(-1)
        return u

    def control_at_step(self, n: int, x: Tensor) -> Tensor:
        """``forward`` at t = n dt: one slice per step instead of a per-row gather (rollout's hot path)."""
        r = self._repeats(x)
        n = min(max(n, 0), self.controls.shape[0] - 1)
        u = self.controls[n] if r == 1 else self.controls[n].repeat(r, 1)
        if self.gains is not None:
            X, K = (
                (self.states[n], self.gains[n])
                if r == 1
                else (self.states[n].repeat(r, 1), self.gains[n].repeat(r, 1, 1))
            )
            u = u + (K @ (x - X).unsqueeze(-1)).squeeze(-1)
        return u


@dataclass
class ILQRResult:
    """The outcome of ``ilqr`` for B starts.

    states (N+1, B, d), controls (N, B, m), gains (N, B, m, d): the final nominal trajectory, its controls and
    the feedback gains of the last backward pass. cost (B,): J = -return. iterations (B,): accepted updates
    per start. converged (B,): the convergence test passed (False: max_iterations or mu_max reached).
    regularisation (B,): the final mu. history: the mean cost over starts after each iteration.
    """

    states: Tensor
    controls: Tensor
    gains: Tensor
    cost: Tensor
    iterations: Tensor
    converged: Tensor
    regularisation: Tensor
    history: list[float]
    seconds: float
    problem: Problem = dataclasses.field(repr=False)

    def open_loop(self) -> TrackingController:
        """The controls replayed regardless of the state."""
        return TrackingController(self.problem, self.controls)

    def feedback(self) -> TrackingController:
        """u = u_n + K_n (x - x_n): the time-varying LQR tracking law around the trajectory."""
        return TrackingController(self.problem, self.controls, self.states, self.gains)


class _Derivatives(NamedTuple):
    """The expansion of dynamics and cost along B trajectories (the shapes of the module's notation)."""

    fx: Tensor  # (N, B, d, d)
    fu: Tensor  # (N, B, d, m)
    lx: Tensor  # (N, B, d)
    lxx: Tensor  # (N, B, d, d)
    VxT: Tensor  # (B, d)
    VxxT: Tensor  # (B, d, d)
    w: Tensor  # (N, B, 1)


def step_jacobian(problem: Problem, x: Tensor, u: Tensor) -> Tensor:
    """f_x (B, d, d) of the Euler step f(x, u) = x + dt (a(x) + b(x) u) at the rows x (B, d), u (B, m), by
    central differences (``jacobian_of``: the 2d shifted copies of each row keep its control)."""
    copies = 2 * x.shape[1]
    u = u.repeat(copies, 1).unsqueeze(-1)

    def rate(y: Tensor) -> Tensor:
        return problem.drift(y) + (problem.control_matrix(y) @ u).squeeze(-1)

    eye = torch.eye(x.shape[1], dtype=x.dtype, device=x.device)
    return eye + problem.dt * jacobian_of(rate, x)


def _running_terms(problem: Problem, t: Tensor, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """f_x, f_u, grad g and its Hessian at the rows (t, x, u): both from the problem's state_reward_derivatives
    where it has them (one call), else the gradient and central differences of it (``hessian_of``)."""

    def state_gradient(y: Tensor) -> Tensor:
        return problem.state_reward_grad(t.repeat(y.shape[0] // t.shape[0]), y)

    g, H = problem.state_reward_grad_hess(t, x)
    return (
        step_jacobian(problem, x, u),
        problem.dt * problem.control_matrix(x),
        g,
        hessian_of(state_gradient, x) if H is None else H,
    )


def _derivatives(problem: Problem, X: Tensor, U: Tensor) -> _Derivatives:
    """fx, fu, lx, lxx along the trajectory and the terminal cost's gradient and Hessian.

    All N steps are one batch of N*B rows, in chunks (``by_rows``): the problem's callables are
    row-independent, so central differences (``jacobian_of``) give every per-row derivative at once.
    """
    N, B, d = X.shape[0] - 1, X.shape[1], X.shape[2]
    m = U.shape[-1]
    dt = problem.dt
    x = X[:-1].reshape(N * B, d)
    u = U.reshape(N * B, m)
    t = time_grid(problem)[:-1].repeat_interleave(B)
    w = problem.discount_factor(t)[:, None]
    fx, fu, g, H = by_rows(functools.partial(_running_terms, problem), t, x, u)
    wT = problem.discount_factor(X.new_full((B,), problem.horizon))[:, None]
    return _Derivatives(
        fx.reshape(N, B, d, d),
        fu.reshape(N, B, d, m),
        (-w * dt * g).reshape(N, B, d),
        (-(w * dt)[..., None] * H).reshape(N, B, d, d),
        -wT * problem.terminal_reward_grad(X[-1]),
        -wT[..., None] * hessian_of(problem.terminal_reward_grad, X[-1]),
        w.reshape(N, B, 1),
    )


# Up to this many controls the backward pass factors Quu by hand (a few whole-batch operations per entry);
# LAPACK's batched Cholesky and solve cost far more than that on a batch of tiny matrices. Up to _INVERSE
# controls the "factor" is the inverse itself, in closed form, and a solve is one product.
_SMALL = 4
_INVERSE = 2


def _factor(A: Tensor) -> tuple[Tensor, Tensor]:
    """A factor F (B, m, m) of a batch of symmetric matrices for ``_factor_solve`` (the inverse for m <= 2, the
    Cholesky factor above), and a (B,) flag: not positive definite (the factor of such a row is meaningless,
    but finite)."""
    m = A.shape[-1]
    if m == 1:
        a = A[:, 0, 0]
        ok = a > 0  # NaN fails
        return (1 / torch.where(ok, a, torch.ones_like(a)))[:, None, None], ~ok
    if m == 2:
        # [a, b, b, d] reversed and signed is the adjugate [d, -b, -b, a]; det = a d - b^2 from both
        flat = A.reshape(-1, 4)
        adjugate = flat.flip(-1)  # a copy
        adjugate[:, 1:3] *= -1.0
        det = (flat[:, :2] * adjugate[:, ::2]).sum(-1)
        ok = (flat[:, 0] > 0) & (det > 0)
        return (adjugate / torch.where(ok, det, 1.0)[:, None]).view(-1, 2, 2), ~ok
    if m > _SMALL:
        L, info = torch.linalg.cholesky_ex(A)
        return L, info != 0
    L = torch.zeros_like(A)
    failed = torch.zeros(A.shape[0], dtype=torch.bool, device=A.device)
    for j in range(m):
        s = A[:, j, j] - (L[:, j, :j] ** 2).sum(-1)
        failed |= ~(s > 0)  # NaN included
        L[:, j, j] = torch.where(s > 0, s, torch.ones_like(s)).sqrt()
        for i in range(j + 1, m):
            L[:, i, j] = (A[:, i, j] - (L[:, i, :j] * L[:, j, :j]).sum(-1)) / L[:, j, j]
    return L, failed


def _factor_solve(R: Tensor, F: Tensor) -> Tensor:
    """X with A X = R for R (B, m, c), F = ``_factor(A)``: a product, or forward and back substitution."""
    m = F.shape[-1]
    if m <= _INVERSE:
        return F @ R
    if m > _SMALL:
        return torch.cholesky_solve(R, F)
    Y = torch.empty_like(R)
    for i in range(m):
        Y[:, i] = (R[:, i] - (F[:, i, :i, None] * Y[:, :i]).sum(1)) / F[:, i, i, None]
    X = torch.empty_like(R)
    for i in range(m - 1, -1, -1):
        X[:, i] = (Y[:, i] - (F[:, i + 1 :, i, None] * X[:, i + 1 :]).sum(1)) / F[:, i, i, None]
    return X


def _backward(
    problem: Problem, U: Tensor, derivs: _Derivatives, mu: Tensor, settings: ILQRSettings
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """k (N, B, m), K (N, B, m, d), dV1 (B,), dV2 (B,), mu (B,) and two (B,) flags: the start gave up at mu_max,
    and its mu was raised (the k, K of either are meaningless).

    At the first step where Quu + mu s I is not positive definite, a start's mu is raised (by mu_factor, from
    at least mu_min) until it is; ``_regularised_backward`` then repeats the pass with that mu at every step,
    as Tassa et al. do. Raising at the failing step finds the mu that step needs in one pass, where raising by
    one factor per pass costs a pass per factor.

    x and u are stacked, z = (x, u), and so are gradient and Hessian: with fz = [fx | fu] one product
    fz' [Vx | Vxx fz] gives [Qz | Qzz], Qz = (Qx, Qu), Qzz = [[Qxx, Qxu], [Qux, Quu]], and V = [Vx | Vxx] is
    updated as one block. The loop is overhead-bound (small matrices, N steps), so fewer, larger operations
    are what makes it fast.
    """
    fx, fu, lx, lxx, VxT, VxxT, w = derivs
    N, B, m = U.shape
    d = fx.shape[-1]
    q = problem.control_cost
    luu = (w * problem.dt)[..., None] * q  # (N, B, m, m)
    fz = torch.cat([fx, fu], dim=-1)  # (N, B, d, d+m)
    fzT = fz.mT.contiguous()
    # l = [lz | lzz] (N, B, d+m, 1+d+m): one product per step gives Z = [Qz | Qzz]
    l = U.new_zeros(N, B, d + m, 1 + d + m)
    l[..., :d, 0] = lx
    l[..., d:, 0] = (luu @ U.unsqueeze(-1)).squeeze(-1)
    l[..., :d, 1 : 1 + d] = lxx
    l[..., d:, 1 + d :] = luu
    eye = torch.eye(m, dtype=U.dtype, device=U.device)
    s = problem.dt * torch.diagonal(q).mean()
    mu = mu.clone()
    reg = (mu * s)[:, None, None] * eye  # mu s I, (B, m, m)
    sol = U.new_empty(N, B, m, 1 + d)  # [k | K] per step
    dV = U.new_zeros(B, 1, 2)  # (dV1, 2 dV2)
    stalled = torch.zeros(B, dtype=torch.bool, device=U.device)
    raised = torch.zeros_like(stalled)
    V = torch.cat([VxT.unsqueeze(-1), VxxT], dim=-1)  # [Vx | Vxx], (B, d, 1+d)
    for n in range(N - 1, -1, -1):
        Z = torch.baddbmm(l[n], fzT[n], torch.cat([V[..., :1], V[..., 1:] @ fz[n]], dim=-1))  # [Qz | Qzz]
        R, Quu = Z[:, d:, : 1 + d], Z[:, d:, 1 + d :]  # R = [Qu | Qux]
        L, bad = _factor(Quu + reg)
        if bad.any():  # raise mu where this step's Quu + mu s I is not positive definite
            todo = torch.nonzero(bad & ~stalled & ~raised).squeeze(1)
            raised[todo] = True
            while todo.numel():
                mu[todo] = torch.clamp_min(mu[todo] * settings.mu_factor, settings.mu_min)
                over = mu[todo] > settings.mu_max
                stalled[todo[over]] = True
                todo = todo[~over]
                reg[todo] = (mu[todo] * s)[:, None, None] * eye
                L_todo, bad_todo = _factor(Quu[todo] + reg[todo])
                L[todo] = L_todo
                todo = todo[bad_todo]
        S = -_factor_solve(R, L)  # (B, m, 1+d) = [k | K]
        sol[n] = S
        QuuS = Quu @ S
        # V = Q(x, u(x)) with u = k + K dx, quadratic in dx (Tassa et al.'s form, valid for regularised k, K):
        # [Vx | Vxx] = [Qx | Qxx] + K' (Quu [k | K] + [Qu | Qux]) + Qux' [k | K]
        V = torch.baddbmm(torch.baddbmm(Z[:, :d, : 1 + d], S[..., 1:].mT, QuuS + R), R[..., 1:].mT, S)
        V = torch.cat([V[..., :1], 0.5 * (V[..., 1:] + V[..., 1:].mT)], dim=-1)
        dV = torch.baddbmm(dV, S[..., :1].mT, torch.cat([R[..., :1], QuuS[..., :1]], dim=-1))  # (k'Qu, k'Quu k)
    return sol[..., 0], sol[..., 1:], dV[:, 0, 0], 0.5 * dV[:, 0, 1], mu, stalled, raised


@dataclass
class _Step:
    """One iteration's outcome for a subset of starts (the shapes of ``ilqr``'s tensors, restricted)."""

    states: Tensor
    controls: Tensor
    gains: Tensor
    cost: Tensor
    mu: Tensor
    accepted: Tensor  # an update was taken
    converged: Tensor
    stalled: Tensor  # mu went past mu_max


def _regularised_backward(
    problem: Problem, U: Tensor, derivs: _Derivatives, mu: Tensor, settings: ILQRSettings
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor, Tensor]:
    """``_backward`` repeated, for the starts whose mu it raised, with that mu at every step, until a pass
    raises none: the k, K of one uniform mu per start (Tassa et al.'s). Only those starts are passed again."""
    k, K, dV1, dV2, mu, stalled, raised = _backward(problem, U, derivs, mu, settings)
    todo = torch.nonzero(raised & ~stalled).squeeze(1)
    while todo.numel():
        sub = _Derivatives(*(v[:, todo] for v in derivs[:4]), derivs.VxT[todo], derivs.VxxT[todo], derivs.w[:, todo])
        k[:, todo], K[:, todo], dV1[todo], dV2[todo], mu[todo], stalled[todo], again = _backward(
            problem, U[:, todo], sub, mu[todo], settings
        )
        todo = todo[again & ~stalled[todo]]
    return k, K, dV1, dV2, mu, stalled


def _line_search(
    problem: Problem,
    starts: Tensor,
    X: Tensor,
    U: Tensor,
    k: Tensor,
    K: Tensor,
    J: Tensor,
    dV1: Tensor,
    dV2: Tensor,
    settings: ILQRSettings,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Per start the largest alpha in 1, 1/2, ... whose actual decrease is at least ``armijo`` times the predicted
    alpha dV1 + alpha^2 dV2: (accepted (b,), states, controls, cost) of the accepted trials (the inputs where
    none was; X, U and J are the caller's copies, updated in place). The alphas are tried in groups, largest
    first, each group in one batch of rollouts (row a*b' + i is start i with step alphas[a]); only the starts
    no earlier group accepted try the next."""
    N, b, m = U.shape
    all_alphas = 0.5 ** torch.arange(settings.line_search_steps, dtype=U.dtype, device=U.device)
    accepted = torch.zeros(b, dtype=torch.bool, device=U.device)
    todo = torch.arange(b, device=U.device)
    # alpha = 1, then 1/2 and 1/4, then the rest: most accepted steps are in the first groups, and a group's
    # rollouts cost in proportion to its size
    steps = settings.line_search_steps
    for alphas in all_alphas.split([1, min(2, steps - 1), max(0, steps - 3)]):
        A, c = alphas.shape[0], todo.numel()
        if A == 0 or c == 0:
            break
        U_try = U[:, todo].unsqueeze(0) + alphas[:, None, None, None] * k[:, todo].unsqueeze(0)
        U_try = U_try.transpose(0, 1).reshape(N, A * c, m)
        controller = TrackingController(problem, U_try, X[:, todo].repeat(1, A, 1), K[:, todo].repeat(1, A, 1, 1))
        trial = rollout(problem, controller, starts[todo].repeat(A, 1))
        J_try = -trial.returns.reshape(A, c)
        predicted = -(alphas[:, None] * dV1[todo] + alphas[:, None] ** 2 * dV2[todo])  # (A, c), positive
        accept = ((J[todo] - J_try) >= settings.armijo * predicted) & torch.isfinite(J_try)
        ok = accept.any(dim=0)
        first = torch.argmax(accept.to(torch.int8), dim=0)  # the largest accepted alpha per start
        rows = (first * c + torch.arange(c, device=U.device))[ok]
        hit = todo[ok]
        X[:, hit], U[:, hit], J[hit] = trial.states[:, rows], trial.controls[:, rows], J_try[first[ok], ok]
        accepted[hit] = True
        todo = todo[~ok]
    return accepted, X, U, J


def _iterate(
    problem: Problem, starts: Tensor, X: Tensor, U: Tensor, K: Tensor, J: Tensor, mu: Tensor, settings: ILQRSettings
) -> _Step:
    """One backward pass and line search for the starts (b,) still running; X and U are the caller's copies
    (its rows of those starts) and come back updated."""
    threshold = settings.tolerance * (1.0 + J.abs())
    derivs = _derivatives(problem, X, U)
    k, K_new, dV1, dV2, mu, stalled = _regularised_backward(problem, U, derivs, mu, settings)
    K = torch.where(stalled[None, :, None, None], K, K_new)
    # dV1 = sum k'Qu < 0 is the model's first-order decrease: nothing left to gain means converged.
    converged = ~stalled & (-(dV1 + dV2) < threshold)
    searching = torch.nonzero(~(stalled | converged)).squeeze(1)
    accepted = torch.zeros_like(converged)
    J_new = J.clone()
    if searching.numel():
        ok, Xs, Us, Js = _line_search(
            problem,
            starts[searching],
            X[:, searching],
            U[:, searching],
            k[:, searching],
            K_new[:, searching],
            J[searching],
            dV1[searching],
            dV2[searching],
            settings,
        )
        accepted[searching] = ok
        X[:, searching], U[:, searching], J_new[searching] = Xs, Us, Js
    converged |= accepted & (J - J_new < threshold)
    # Success relaxes the regularisation towards Gauss-Newton; failure stiffens it.
    relaxed = mu / settings.mu_factor
    relaxed = torch.where(relaxed < settings.mu_min, torch.zeros_like(relaxed), relaxed)
    stiffened = torch.clamp_min(mu * settings.mu_factor, settings.mu_min)
    is_searching = torch.zeros_like(converged)
    is_searching[searching] = True
    mu = torch.where(accepted, relaxed, torch.where(is_searching, stiffened, mu))
    stalled |= is_searching & ~accepted & (mu > settings.mu_max)
    return _Step(
        states=X,
        controls=U,
        gains=K,
        cost=J_new,
        mu=mu,
        accepted=accepted,
        converged=converged,
        stalled=stalled,
    )


def ilqr(
    problem: Problem,
    starts: Tensor,
    settings: ILQRSettings | None = None,
    initial_controls: Tensor | None = None,
) -> ILQRResult:
    """Run one iLQR per row of ``starts`` (B, d), all at once.

    Args:
        problem: the control problem; a diffusion is ignored (iLQR plans on the noise-free dynamics).
        starts: (B, d) start states, in the problem's dtype and device.
        settings: ILQRSettings; defaults to ILQRSettings().
        initial_controls: (N, B, m); zeros (the paper's choice) when None.
    """
    settings = settings or ILQRSettings()
    begin = time.perf_counter()
    if problem.stochastic:
        problem = dataclasses.replace(problem, diffusion=None)
    if starts.ndim != 2 or starts.shape[1] != problem.state_dim:
        raise ValueError(f"ilqr: starts must have shape (B, {problem.state_dim}), got {tuple(starts.shape)}")
    problem.check(starts)
    N, B, d, m = problem.n_steps, starts.shape[0], problem.state_dim, problem.control_dim
    if initial_controls is None:
        initial_controls = starts.new_zeros(N, B, m)
    elif initial_controls.shape != (N, B, m):
        raise ValueError(f"ilqr: initial_controls must have shape ({N}, {B}, {m}), got {tuple(initial_controls.shape)}")

    traj = rollout(problem, TrackingController(problem, initial_controls), starts)
    X, U, J = traj.states, traj.controls, -traj.returns
    K = starts.new_zeros(N, B, m, d)
    mu = starts.new_full((B,), settings.mu_initial)
    iterations = torch.zeros(B, dtype=torch.long, device=starts.device)
    converged = torch.zeros(B, dtype=torch.bool, device=starts.device)
    stalled = torch.zeros_like(converged)
    history = [float(J.mean())]
    for _ in range(settings.max_iterations):
        # Only the starts still running are computed: late iterations are cheap once most have converged.
        idx = torch.nonzero(~(converged | stalled)).squeeze(1)
        if idx.numel() == 0:
            break
        step = _iterate(problem, starts[idx], X[:, idx], U[:, idx], K[:, idx], J[idx], mu[idx], settings)
        X[:, idx], U[:, idx], K[:, idx], J[idx], mu[idx] = step.states, step.controls, step.gains, step.cost, step.mu
        iterations[idx] += step.accepted.long()
        converged[idx] = step.converged
        stalled[idx] = step.stalled
        history.append(float(J.mean()))

    return ILQRResult(
        states=X,
        controls=U,
        gains=K,
        cost=J,
        iterations=iterations,
        converged=converged,
        regularisation=mu,
        history=history,
        seconds=time.perf_counter() - begin,
        problem=problem,
    )
