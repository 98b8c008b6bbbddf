"""The HJB equation's terms at fixed collocation points, and the post-processing of the target value Hessian.

Notation: problem.py. With p = grad_x v the value gradient and s = t_{n+1}, the Hamiltonian (docs/method.md §2)

    h(x) = g_s(x) + 1/2 p' M p + a' p + 1/2 Tr[D J_p],   M = b q^{-1} b',  D = c c'

and its x-derivatives are what every collocation scheme's targets are made of: ``RewardJets`` holds g_s and
its derivatives, ``HJBTerms`` the dynamics' terms and the contractions with p, and ``clamp_hessian`` caps the
eigenvalues of a target value Hessian (the clamped schemes' stabiliser).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import Tensor

from .derivatives import jet
from .problem import Problem

__all__ = ["RewardJets", "HamiltonianGradient", "HJBTerms", "ClampedHessian", "clamp_hessian"]


class RewardJets:
    """The state reward g_s and its x-derivatives up to ``order`` at fixed points X (P, d), for the fit of
    every step n (s = t_{n+1}): evaluated once, per step only when the reward moves with time.

    With ``copies`` G > 1 the rows are laid out G times over (goal-major, (G P, ...)).
    """

    def __init__(self, problem: Problem, X: Tensor, order: int = 2, copies: int = 1):
        self.moving = problem.reward_depends_on_time
        P, d = X.shape

        def jets(times: Tensor) -> list[Tensor]:
            """g and its derivatives at (s, X) for each s in times: (T, P), (T, P, d), (T, P, d, d). Where the
            problem gives the gradient in closed form (checked against reverse mode by Problem.check), the
            derivatives are its own, one order of forward mode fewer."""
            ts, Xs = times.repeat_interleave(P), X.repeat(times.shape[0], 1)
            if problem.state_reward_gradient is None or order == 0:
                out = jet(lambda x: problem.state_reward(ts, x), Xs, order)
            else:
                gradient = jet(lambda x: problem.state_reward_gradient(ts, x), Xs, order - 1)
                out = [problem.state_reward(ts, Xs), *gradient]
            return [g.reshape(-1, P, *[d] * k) for k, g in enumerate(out)]

        if self.moving:
            # Row n holds g at s = t_{n+1}; times are batched in chunks of about 20000 rows so that a
            # time-varying reward costs a few calls, not one per step.
            s_times = (torch.arange(problem.n_steps, dtype=X.dtype, device=X.device) + 1) * problem.dt
            chunks = [jets(c) for c in s_times.split(max(1, 20000 // P))]
            self.G = [torch.cat(parts) for parts in zip(*chunks)]
        else:
            self.G = jets(X.new_zeros(1))
        if copies > 1:
            self.G = [t.repeat(1, copies, *[1] * (t.ndim - 2)) for t in self.G]

    def __call__(self, n: int) -> list[Tensor]:
        """[g_s(X): (P,), its gradient (P, d), ...] for the fit of step n."""
        i = n if self.moving else 0
        return [G[i] for G in self.G]


class HamiltonianGradient(NamedTuple):
    """``HJBTerms.gradient``: grad_x h (P, d), the Hessian of h (P, d, d), and the optimal flow's Jacobian J_f
    (P, d, d), a by-product of the same products."""

    gradient: Tensor
    hessian: Tensor
    flow_jacobian: Tensor


class HJBTerms:
    """The problem's terms at fixed collocation points X (P, d), and the Hamiltonian (docs/method.md §2)

        h(x) = g_s(x) + 1/2 p' M p + a' p + 1/2 Tr[D J_p],   M = b q^{-1} b',  D = c c'

    with its x-derivatives, as contractions of p and its derivatives p0..p3 at X: p0 (P, d), p1[P, i, j] =
    d_j p_i, p2 (P, d, d, d), p3 (P, d, d, d, d). Time-invariant terms are evaluated once.

    With ``copies`` G > 1 every term is laid out G times over (goal-major rows, (G P, ...)), so that the
    fields of G goals that share dynamics and state reward are stepped by the same contractions.
    """

    def __init__(self, problem: Problem, X: Tensor, copies: int = 1):
        self.problem, self.X = problem, X
        self.stochastic = problem.stochastic
        q_inv = torch.linalg.inv(problem.control_cost)
        self.a0, self.a1, self.a2 = jet(problem.drift, X, 2)
        self.M0, self.M1, self.M2 = jet(
            lambda x: problem.control_matrix(x) @ q_inv @ problem.control_matrix(x).mT, X, 2
        )
        if self.stochastic:
            self.D0, self.D1, self.D2 = jet(lambda x: problem.diffusion(x) @ problem.diffusion(x).mT, X, 2)
        self.reward = RewardJets(problem, X, 2, copies)
        # Terms whose coefficients vanish at every point (zero drift, constant b) are skipped.
        self.has_drift = bool(self.a0.any() or self.a1.any() or self.a2.any())
        self.varying_b = bool(self.M1.any() or self.M2.any())
        if copies > 1:
            names = ["a0", "a1", "a2", "M0", "M1", "M2"] + (["D0", "D1", "D2"] if self.stochastic else [])
            for name in names:
                t = getattr(self, name)
                setattr(self, name, t.repeat(copies, *[1] * (t.ndim - 1)))

    def value(self, p0: Tensor, p1: Tensor | None, n: int) -> Tensor:
        """h(X) for the fit of step n: (P,); p1 is needed only with noise."""
        h = self.reward(n)[0] + 0.5 * torch.einsum("Pi,Pij,Pj->P", p0, self.M0, p0) + (self.a0 * p0).sum(-1)
        if self.stochastic:
            h = h + 0.5 * torch.einsum("Pij,Pij->P", self.D0, p1)
        return h

    def gradient(self, p0: Tensor, p1: Tensor, p2: Tensor, p3: Tensor | None, n: int) -> HamiltonianGradient:
        """grad_x h (P, d), its Jacobian, the Hessian of h (P, d, d), and the Jacobian J_f of the optimal flow
        f = a + M p, from the same products, for the fit of step n; p3 is needed only with noise."""
        _, g1, g2 = self.reward(n)
        a0, a1, a2, M0, M1, M2 = self.a0, self.a1, self.a2, self.M0, self.M1, self.M2
        P, d = p0.shape
        Mp1 = M0 @ p1
        pM0 = p0[:, None, :] @ M0  # (P, 1, d)
        grad_h = g1 + (p0[:, None, :] @ Mp1).squeeze(1)
        H = g2 + p1.mT @ Mp1 + (pM0 @ p2.reshape(P, d, d * d)).reshape(P, d, d)  # sum_i (p'M)_i d_j d_l p_i
        pM1 = None
        if self.varying_b:
            pM1 = torch.einsum("Pi,Pilj->Plj", p0, M1)
            T = pM1.mT @ p1
            grad_h = grad_h + 0.5 * (p0[:, None, :] @ pM1).squeeze(1)
            H = H + T + T.mT + 0.5 * torch.einsum("Pi,Pijl->Pjl", p0, torch.einsum("Pr,Prijl->Pijl", p0, M2))
        if self.has_drift:
            grad_h = grad_h + (p0[:, None, :] @ a1).squeeze(1) + (a0[:, None, :] @ p1).squeeze(1)
            ap = a1.mT @ p1
            a2p = (p0[:, None, :] @ a2.reshape(P, d, d * d)).reshape(P, d, d)
            H = H + a2p + ap + ap.mT + (a0[:, None, :] @ p2.reshape(P, d, d * d)).reshape(P, d, d)
        if self.stochastic:
            D0, D1, D2 = self.D0, self.D1, self.D2
            grad_h = grad_h + 0.5 * (torch.einsum("Pilj,Pil->Pj", D1, p1) + torch.einsum("Pil,Pilj->Pj", D0, p2))
            D1p2 = torch.einsum("Pirj,Pirl->Pjl", D1, p2)
            H = H + 0.5 * (
                torch.einsum("Pirjl,Pir->Pjl", D2, p1) + D1p2 + D1p2.mT + torch.einsum("Pir,Pirjl->Pjl", D0, p3)
            )
        Jf = Mp1 if pM1 is None else Mp1 + pM1  # J_f = M J_p + sum_i p_i dM_i + J_a
        return HamiltonianGradient(grad_h, H, Jf + a1 if self.has_drift else Jf)


class ClampedHessian(NamedTuple):
    """The result of ``clamp_hessian``: the symmetrised, clamped Hessian (P, d, d), what the clamp removed
    at each point, sum_k max(0, e_k - upper) (P,), and each point's largest eigenvalue before it (P,)."""

    hessian: Tensor
    removed: Tensor
    top: Tensor

    def info(self) -> dict:
        """The fit's diagnostics: largest eigenvalue, share of points changed, per-point removal."""
        return {
            "max_hessian_eigenvalue": float(self.top.max()),
            "clamped_fraction": int(torch.count_nonzero(self.removed)) / self.removed.shape[0],
            "clamp_removed": self.removed,
        }


def clamp_hessian(J: Tensor, upper: float | None) -> ClampedHessian:
    """Symmetrise the Hessians J (P, d, d) and clamp their eigenvalues from above at ``upper`` (None: only
    symmetrise).

    The target value Hessian grows like a Riccati equation where the value has a convex kink; capping its
    eigenvalues keeps the pass finite, at the price of the curvature it removes (reported per point).
    Negative definite Hessians, e.g. every linear-quadratic one, are returned unchanged. In 2-D the
    eigenvalues and the clamp are closed-form (``_clamp_2x2``), elsewhere from ``torch.linalg.eigh``.
    """
    Js = 0.5 * (J + J.mT)
    if Js.shape[-1] == 2:
        return _clamp_2x2(Js, upper)
    evals, evecs = torch.linalg.eigh(Js)
    if upper is None:
        return ClampedHessian(Js, evals.new_zeros(evals.shape[0]), evals[:, -1])
    removed = (evals - upper).clamp_min(0.0).sum(-1)
    return ClampedHessian((evecs * evals.clamp_max(upper)[:, None, :]) @ evecs.mT, removed, evals[:, -1])


def _clamp_2x2(Js: Tensor, upper: float | None) -> ClampedHessian:
    """``clamp_hessian`` of symmetric 2 x 2 matrices Js = [[a, b], [b, c]] in closed form.

    The eigenvalues are m -+ r, m = (a + c) / 2, r = hypot((a - c) / 2, b); with e_k = max(0, lambda_k -
    upper) the clamped matrix is Js - e_1 v_1 v_1' - e_2 v_2 v_2' = Js - e_1 I - (e_2 - e_1) v_2 v_2', and
    v_2 v_2' = (Js - lambda_1 I) / (2 r), so it is (1 - coef) Js + (coef lambda_1 - e_1) I with coef = (e_2 -
    e_1) / (2 r). Where e_2 > e_1 the eigenvalues differ (r > 0); where r = 0, Js = m I and the result is
    (m - e_1) I whatever coef is. The error is a round-off of the entries' size, eigenvectors never formed, and
    a point with nothing to clamp keeps Js exactly (coef = e_1 = 0).
    """
    a, b, _, c = Js.reshape(-1, 4).unbind(1)
    m = 0.5 * (a + c)
    r = torch.hypot(0.5 * (a - c), b)
    low, top = m - r, m + r
    if upper is None:
        return ClampedHessian(Js, m.new_zeros(m.shape[0]), top)
    e_low, e_top = (low - upper).clamp_min_(0.0), (top - upper).clamp_min_(0.0)
    coef = (e_top - e_low).div_((2 * r).clamp_min_(torch.finfo(r.dtype).tiny))
    keep, shift = 1.0 - coef, coef.mul_(low).sub_(e_low)
    off = keep * b
    hessian = torch.stack([keep * a + shift, off, off, keep * c + shift], 1).reshape(-1, 2, 2)
    return ClampedHessian(hessian, e_low.add_(e_top), top)
