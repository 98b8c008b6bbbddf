"""The machinery every collocation scheme shares: settings, the fixed design and its solve, the HJB terms at
the points, the Hessian post-processing and the backward loop (paper eqs. 14-19, Sec. V).

Notation: problem.py. A scheme (gradient_collocation.py, value_collocation.py) supplies

    design         the stacked rows of its least-squares fit at the fixed collocation points X: (P, d)
    terminal()     the targets Y (R, n_out) of the fit at t_N, from g_T
    evaluate(W)    the fitted target rows of A W, for the fit's residual, and what ``step`` needs of W (the
                   fitted field at the points: one product serves both)
    step(n, E)     the targets at t_n from the evaluation E of the weights W of t_{n+1}

and ``backward_pass`` runs W_N = fit(terminal()), W_n = fit(step(n, evaluate(W_{n+1}))) for n = N-1 .. 0,
checking each fit and watching the weights for divergence. The design is the same at every step, so it is factored
once (Sec. V) and each fit is one matrix product. A design given as one sparse matrix (a compact-support basis,
sparse.py) is solved by linear_solvers.SparseRidgeSolver instead: its normal matrix factored once by a sparse
Cholesky (SolverSettings.linear_solver).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import NamedTuple, Protocol

import torch
from torch import Tensor

from ._rounding import drop_negligible_, drop_negligible_gram_
from .derivatives import jet
from .linear_solvers import LINEAR_SOLVERS, SparseRidgeSolver
from .problem import Problem, ProblemShapeError
from .sparse import quiet_csr

__all__ = [
    "SolverSettings",
    "DivergenceError",
    "FixedMatrix",
    "Design",
    "HJBTerms",
    "HamiltonianGradient",
    "RewardJets",
    "Scheme",
    "ClampedHessian",
    "clamp_hessian",
    "check_inputs",
    "backward_pass",
]


class DivergenceError(RuntimeError):
    """The backward pass diverged or a fit failed; ``step`` is the time index n of the failed fit and
    ``method`` the scheme that failed."""

    def __init__(self, step: int, time: float, cause: str, method: str = "gradient collocation"):
        super().__init__(f"{method} failed at step {step} (t = {time:.4g}): {cause}")
        self.step = step
        self.time = time
        self.cause = cause
        self.method = method


@dataclass(frozen=True)
class SolverSettings:
    """Settings of the backward pass.

    Args:
        ridge: Tikhonov regularisation, relative to the largest eigenvalue of the normal matrix.
        jacobian_weight: weight of the Jacobian rows against the value rows.
        curvature_weight: weight of the rows that pull the fitted field's second derivatives to zero;
            0 disables them.
        agreement_weight: weight of the rows that pull neighbouring local models together (their values
            and derivatives at the midpoint, MixtureBasis.neighbour_agreement); 0 disables them.
        hessian_clamp: upper bound on the eigenvalues of the symmetrised target Jacobian (the value
            Hessian, ``clamp_hessian``), or None for the paper's unclamped scheme.
        max_growth: divergence when the weight norm exceeds this multiple of the largest norm of the
            first two fits.
        max_residual: a failed fit when the relative residual of the target rows exceeds it.
        scheme: "clamped_jacobian" fits p and its Jacobian to the pointwise targets, kept finite by the
            Hessian clamp; "lax_friedrichs" fits p alone, by value rows on the collocation grid refined
            ``refinement`` times per axis, to Rusanov targets on stencils of the fitted field
            (numerical_hamiltonian.py; no Jacobian or curvature rows, no clamp), sub-stepping dt where the CFL
            number exceeds ``cfl`` (docs/scheme.md).
        refinement: value rows per centre spacing and axis of the "lax_friedrichs" scheme (its stencil
            spacing is the collocation spacing / refinement).
        cfl: the largest step number of one sub-step (1: the bound named below); a step above it is split
            into equal sub-steps, each one fit. "lax_friedrichs": the CFL number dt sum_j alpha_j / delta_j
            (at 1 the monotonicity bound);
            "clamped_jacobian": the stiffness number dt max_x rho(J_f), J_f the Jacobian of the optimal flow
            f = a + M p, at which the explicit step's amplification 1 + dt (lambda_i + lambda_j) of the value
            Hessian reaches -1, the stability bound (cheap control makes it large: M = b q^-1 b').
        linear_solver: how the design is solved: "dense" (the regularised normal matrix factored by
            Cholesky, its eigenvalues for the diagnostics), "sparse" (the design as a sparse matrix, its normal
            matrix factored once by a sparse Cholesky), or "auto": sparse for a truncated basis above the size
            where it is faster (linear_solvers.use_sparse). The sparse path needs the "clamped_jacobian" scheme.
    """

    ridge: float = 1e-12
    jacobian_weight: float = 0.5
    curvature_weight: float = 0.15
    agreement_weight: float = 0.02
    hessian_clamp: float | None = 5.0
    max_growth: float = 1e6
    max_residual: float = 0.9
    scheme: str = "clamped_jacobian"
    refinement: int = 2
    cfl: float = 1.0
    linear_solver: str = "auto"

    def __post_init__(self) -> None:
        # One message per field, naming it first (the experiment layer maps it to the config key solver.<field>).
        bounds = {  # field: (lower bound, bound included)
            "ridge": (0.0, True),
            "jacobian_weight": (0.0, False),
            "curvature_weight": (0.0, True),
            "agreement_weight": (0.0, True),
            "max_growth": (1.0, False),
            "max_residual": (0.0, False),
            "cfl": (0.0, False),
        }
        for name, (low, included) in bounds.items():
            value = getattr(self, name)
            if not math.isfinite(value) or (value < low if included else value <= low):
                raise ValueError(
                    f"SolverSettings: {name} must be a finite number {'>=' if included else '>'} {low:g}, got {value}"
                )
        if self.hessian_clamp is not None and not math.isfinite(self.hessian_clamp):
            raise ValueError(f"SolverSettings: hessian_clamp must be a finite number or None, got {self.hessian_clamp}")
        if self.scheme not in ("clamped_jacobian", "lax_friedrichs"):
            raise ValueError(
                f"SolverSettings: scheme must be 'clamped_jacobian' or 'lax_friedrichs', got {self.scheme!r}"
            )
        if self.cfl > 1:
            raise ValueError(
                f"SolverSettings: cfl must be in (0, 1] (1: lax_friedrichs' monotonicity bound, the clamped step's "
                f"stability bound), got {self.cfl}"
            )
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(
                f"SolverSettings: linear_solver must be one of {', '.join(LINEAR_SOLVERS)}, got {self.linear_solver!r}"
            )
        if self.linear_solver == "sparse" and self.scheme != "clamped_jacobian":
            raise ValueError(
                f"SolverSettings: linear_solver {self.linear_solver!r} needs scheme 'clamped_jacobian' (the "
                f"{self.scheme} scheme has a dense design only), got scheme {self.scheme!r}; use dense or auto"
            )
        if isinstance(self.refinement, bool) or not isinstance(self.refinement, int) or self.refinement < 1:
            raise ValueError(f"SolverSettings: refinement must be an integer >= 1, got {self.refinement!r}")


# Below this many right-hand-side columns a dense FixedMatrix is applied from its transpose (FixedMatrix).
FEW_COLUMNS = 8


class FixedMatrix:
    """A fixed matrix M (R, K), dense or sparse, applied at every step to right-hand sides W (K, n) of
    ``columns`` columns: ``M(W)`` is M @ W. For fewer than FEW_COLUMNS a dense M is held as M' (row-major) and
    applied as (W' M')', which reads M' row by row: with a few columns the CPU's BLAS does that faster than
    M @ W (the same sums); with many (several goals) the plain product is the faster one."""

    def __init__(self, M: Tensor, columns: int = 1):
        self.sparse = M.layout != torch.strided  # COO or CSR
        if not self.sparse:  # each row is one sum of the product (_rounding.py); M is taken over
            M = drop_negligible_(M)
        self.transposed = not self.sparse and columns < FEW_COLUMNS
        self.matrix = M.mT.contiguous() if self.transposed else M

    def __call__(self, W: Tensor) -> Tensor:
        return (W.mT @ self.matrix).mT if self.transposed else self.matrix @ W


class Design:
    """The stacked design matrix A (R, K) at fixed collocation points and its ridge-regularised solve.

    The first ``n_target_rows`` rows carry the fit's targets; the rest (curvature, agreement) are
    regularising rows with target 0, so the solve keeps only the target rows' columns of its (K, R)
    solve matrix: less to form and to multiply each step. ``blocks`` may be one sparse (R, K) matrix
    (sparse.py): it is then solved by a SparseRidgeSolver, which reports no spectrum (condition_number nan,
    effective_rank None). Otherwise the design is dense, and a sparse block among several (the agreement
    rows, MixtureBasis.neighbour_agreement(sparse=True)) adds its share of the normal matrix A'A at the cost
    of its nonzeros. ``gram``, where the caller forms the dense rows' share of A'A without them
    (separable.py; the Design takes it over): the blocks then need hold only the target rows and the sparse
    rows. ``columns``: the right-hand sides' columns (FixedMatrix).
    """

    def __init__(
        self,
        blocks: list[Tensor],
        n_target_rows: int,
        settings: SolverSettings,
        gram: Tensor | None = None,
        columns: int = 1,
    ):
        self.n_target_rows = n_target_rows
        self.sparse_solver = None
        if len(blocks) == 1 and blocks[0].is_sparse:
            self.A = blocks[0]
            self.sparse_solver = SparseRidgeSolver(self.A, settings.ridge, n_target_rows)
            self.condition_number, self.effective_rank = float("nan"), None
            return
        A = torch.cat([B.to_dense() if B.is_sparse else B for B in blocks])
        self.A = drop_negligible_(A)  # each product of A sums its rows (_rounding.py)
        with quiet_csr():
            shares = [(B.mT @ B).to_dense() if B.is_sparse else B.mT @ B for B in blocks if gram is None or B.is_sparse]
            normal = sum(shares, gram if gram is not None else 0.0)
        normal = drop_negligible_gram_(normal)  # the blocks' shares and the gram are the Design's own
        evals = torch.linalg.eigvalsh(normal)
        top = evals[-1]
        rho = settings.ridge * top
        # The conditioning of what is solved: the ridge-regularised normal equations. The design itself is
        # often rank-deficient (wide kernels), where its own condition number is infinite.
        self.condition_number = float(torch.sqrt((top + rho) / (evals[0].clamp_min(0.0) + rho)))
        rounding = float(top) * torch.finfo(top.dtype).eps  # eigenvalues below it are A'A's rounding
        self.effective_rank = int((evals > max(float(rho), rounding)).sum())
        A_target = self.A[:n_target_rows]
        # (A'A + rho I)^-1 A_target' by Cholesky. Where A'A + rho I has eigenvalues at the rounding of A'A
        # (ridge 0, or a ridge under float32's rounding, on a singular design), or the factorisation fails, by
        # the eigendecomposition: 1 / (e + rho) on the directions above that rounding and 0 on the rest, the
        # minimum-norm fit that lstsq gives, where 1 / e would amplify rounding noise without bound. Where no
        # eigenvalue is that small, the two are the same solve, and Cholesky's is the more accurate.
        failed = True
        if max(float(rho), float(evals[0])) > rounding:
            regularised = normal + rho * torch.eye(normal.shape[0], dtype=normal.dtype, device=normal.device)
            factor, failed = torch.linalg.cholesky_ex(regularised)
        if not failed:
            solve_matrix = torch.cholesky_solve(A_target.mT, factor)
        else:
            evals, evecs = torch.linalg.eigh(normal)
            inverse = torch.where(evals > rounding, 1.0 / (evals + rho), torch.zeros_like(evals))
            solve_matrix = (evecs * inverse) @ (evecs.mT @ A_target.mT)
        self.solve_matrix = FixedMatrix(solve_matrix, columns)  # (K, n_target_rows)

    def targets(self, *target_rows: Tensor) -> Tensor:
        """The right-hand side's target rows stacked, (n_target_rows, n_out); the regularising rows' targets
        are zero and never formed."""
        Y = torch.cat(target_rows)
        if Y.shape[0] != self.n_target_rows:
            raise ValueError(f"Design.targets: {Y.shape[0]} target rows for a design with {self.n_target_rows}")
        return Y

    def solve(self, Y: Tensor) -> Tensor:
        """W (K, n_out) minimising |A W - [Y; 0]|^2 + ridge |W|^2 for the target rows Y (``targets``)."""
        if self.sparse_solver is not None:
            return self.sparse_solver.solve(Y)
        return self.solve_matrix(Y)

    def fitted(self, W: Tensor) -> Tensor:
        """The target rows of A W, (n_target_rows, n_out)."""
        r = self.n_target_rows
        return self.sparse_solver.product(W, r) if self.sparse_solver is not None else self.A[:r] @ W

    def residual(self, W: Tensor, Y: Tensor) -> float:
        """The relative residual of the target rows."""
        return float((self.fitted(W) - Y).norm() / Y.norm().clamp_min(1e-300))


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


class Scheme(Protocol):
    """What a collocation scheme gives the backward loop (module docstring)."""

    method: str
    X: Tensor
    design: Design
    weight_shape: tuple[int, ...]

    def terminal(self) -> tuple[Tensor, dict]: ...

    def evaluate(self, W: Tensor) -> tuple[Tensor, object]: ...

    def step(self, n: int, evaluated: object) -> tuple[Tensor, dict]: ...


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


def _fit(scheme: Scheme, Y: Tensor, info: dict, n: int, dt: float, max_residual: float) -> tuple[Tensor, object, dict]:
    """The checked fit of targets Y at step n: finite targets and weights, residual within max_residual.
    Returns the weights, the scheme's evaluation of them (for the next step) and the fit's diagnostics.

    Finiteness is read off the norms the diagnostics need anyway: a norm is finite exactly when every entry is
    (and the entries are below the square root of the dtype's largest number, beyond which the pass has
    diverged in any case)."""
    t_n = n * dt
    target_norm = float(torch.linalg.vector_norm(Y))
    if not math.isfinite(target_norm):
        raise DivergenceError(
            n, t_n, "non-finite targets: the dynamics, rewards or the previous fit gave NaN/inf", scheme.method
        )
    W = scheme.design.solve(Y)
    weight_norm = float(torch.linalg.vector_norm(W))
    if not math.isfinite(weight_norm):
        raise DivergenceError(n, t_n, "the least-squares fit returned non-finite weights", scheme.method)
    fitted, evaluated = scheme.evaluate(W)
    residual = float(torch.linalg.vector_norm(fitted - Y)) / max(target_norm, 1e-300)
    if residual > max_residual:
        raise DivergenceError(
            n,
            t_n,
            f"the fit explains too little of its targets (relative residual {residual:.3g} > max_residual "
            f"{max_residual}); the design is singular or the targets are not representable",
            scheme.method,
        )
    return W, evaluated, info | {"residual": residual, "weight_norm": weight_norm}


def backward_pass(
    problem: Problem,
    scheme: Scheme,
    settings: SolverSettings,
    callback: Callable[[int, dict[str, float]], None] | None = None,
) -> tuple[Tensor, dict[str, Tensor], Tensor | None]:
    """Run the fits from n = N down to 0 and watch the weights for divergence.

    Returns the weights (N+1, *scheme.weight_shape), the (N+1,) diagnostics (residual, weight_norm and the
    scheme's own: max_hessian_eigenvalue and clamped_fraction for the clamp, the step number cfl and its
    substeps for both schemes) and the per-point sum over the fits of what the Hessian clamp removed (None when
    the scheme's fits have no clamp step).
    """
    N, dt = problem.n_steps, problem.dt
    like = scheme.X  # dense, unlike a sparse design
    weights = like.new_empty(N + 1, *scheme.weight_shape)
    diag: dict[str, list[float]] = {}
    clamp_removed = None
    W, evaluated, info = _fit(scheme, *scheme.terminal(), N, dt, settings.max_residual)
    reference_norm = info["weight_norm"]
    for n in range(N, -1, -1):
        if n < N:
            W, evaluated, info = _fit(scheme, *scheme.step(n, evaluated), n, dt, settings.max_residual)
            if n == N - 1:
                reference_norm = max(reference_norm, info["weight_norm"])
            elif info["weight_norm"] > settings.max_growth * max(reference_norm, torch.finfo(like.dtype).tiny):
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
                    f"(max_growth {settings.max_growth:g}); {hint}",
                    scheme.method,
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
