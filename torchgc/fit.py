"""The least-squares fit every collocation scheme shares: its options, the fixed design and its solve.

Notation: problem.py. A scheme stacks the rows of its fit at the fixed collocation points into one design
A (R, K): the first rows carry the targets Y (n_target_rows, n_out), the rest (curvature, agreement) pull
to zero. Each step's fit is the ridge least-squares solve

    W = argmin |A W - [Y; 0]|^2 + rho |W|^2,   rho = ridge * lambda_max(A'A),

and the design is the same at every step, so it is factored once (paper Sec. V) and each fit is one matrix
product. A design given as one sparse matrix (a compact-support basis, sparse.py) is solved by
linear_solvers.SparseRidgeSolver instead: its normal matrix factored once by a sparse Cholesky.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from ._checks import MAX_WEIGHT, check_ranges, ranged
from ._rounding import drop_negligible_, drop_negligible_gram_
from .linear_solvers import SparseRidgeSolver
from .sparse import quiet_csr

__all__ = ["DivergenceError", "FitOptions", "check_number", "ranged", "MAX_WEIGHT", "FixedMatrix", "Design"]


class DivergenceError(RuntimeError):
    """The backward pass diverged or a fit failed; ``step`` is the time index n of the failed fit and
    ``method`` the scheme (or method) that failed."""

    def __init__(self, step: int, time: float, cause: str, method: str):
        super().__init__(f"{method} failed at step {step} (t = {time:.4g}): {cause}")
        self.step = step
        self.time = time
        self.cause = cause
        self.method = method


def check_number(
    options: object,
    name: str,
    low: float | None,
    strict: bool = True,
    high: float | None = None,
    optional: bool = False,
) -> None:
    """The field ``name`` of a scheme's options is a finite number above ``low`` (at least ``low`` unless
    ``strict``; None: any), at most ``high``, or None where ``optional``; ValueError naming the options' class
    and the field otherwise."""
    value = getattr(options, name)
    if optional and value is None:
        return
    bad = isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value)
    if not bad and low is not None:
        bad = value <= low if strict else value < low
    if bad or (high is not None and value > high):
        bounds = [] if low is None else [f"{'>' if strict else '>='} {low:g}"]
        bounds += [] if high is None else [f"<= {high:g}"]
        want = " ".join(["a finite number", " and ".join(bounds), "or None" if optional else ""]).split()
        raise ValueError(f"{type(options).__name__}: {name} must be {' '.join(want)}, got {value!r}")


@dataclass(frozen=True)
class FitOptions:
    """What the backward loop and every fit read; each scheme's options dataclass adds its own fields. Each
    numeric field's range is written at its definition (``ranged``) and checked here for every subclass."""

    ridge: float = ranged(1e-12, 0.0, strict=False, high=1.0)
    """Tikhonov regularisation of each fit, relative to the largest eigenvalue of the normal matrix"""
    max_growth: float = ranged(1e6, 1.0)
    """divergence when the weight norm exceeds this multiple of the larger norm of the first two fits"""
    max_residual: float = ranged(0.9, 0.0)
    """a failed fit when the relative residual of its target rows exceeds this"""

    def __post_init__(self) -> None:
        check_ranges(self)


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
    rows. ``ridge``: rho relative to the largest eigenvalue of A'A. ``columns``: the right-hand sides'
    columns (FixedMatrix).
    """

    def __init__(
        self,
        blocks: list[Tensor],
        n_target_rows: int,
        ridge: float,
        gram: Tensor | None = None,
        columns: int = 1,
    ):
        self.n_target_rows = n_target_rows
        self.sparse_solver = None
        if len(blocks) == 1 and blocks[0].is_sparse:
            self.A = blocks[0]
            self.sparse_solver = SparseRidgeSolver(self.A, ridge, n_target_rows)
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
        rho = ridge * top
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
