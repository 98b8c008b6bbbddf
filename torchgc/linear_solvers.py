"""Ridge least squares with a sparse design, factored once: the sparse backward pass's linear algebra.

Notation:

    A      the stacked design: (R, K), a torch sparse COO matrix (sparse.py builds it)
    N      the ridge normal matrix A'A + rho I: (K, K), sparse, symmetric positive definite
    rho    ridge * lambda_max(A'A), lambda_max by power iteration (the dense path takes it from eigvalsh)
    Y      targets: (R, n_out)           W = N^{-1} A'Y: (K, n_out)

The design is the same at every step of the backward pass, so N is factored once, by a sparse Cholesky
(cholespy, CPU and CUDA; several right-hand sides at once): each step is one sparse product A'Y and two
triangular solves, on the device of A. Products use torch's CSR kernels (beta; their warning is silenced).
"""

from __future__ import annotations

import torch
from torch import Tensor

from .sparse import quiet_csr

__all__ = [
    "SparseRidgeSolver",
    "largest_eigenvalue",
    "use_sparse",
    "LINEAR_SOLVERS",
    "SPARSE_MIN_FEATURES",
    "CHOLESPY_CUDA_COLUMNS",
]

LINEAR_SOLVERS = ("auto", "dense", "sparse")
# cholespy's CUDA back-substitution takes at most this many right-hand sides at once (its solve's docstring).
CHOLESPY_CUDA_COLUMNS = 128
# "auto" goes sparse from this basis size on, for a truncated basis: it lies between the sizes where
# benchmarks/speed.py measured the dense solve faster and where it measured the sparse one faster (results there).
SPARSE_MIN_FEATURES = 1000


def use_sparse(basis, linear_solver: str) -> bool:
    """Whether the design of ``basis`` (a MixtureBasis) is built and solved sparse under ``linear_solver``."""
    if linear_solver == "auto":
        return basis.truncated and basis.n_features >= SPARSE_MIN_FEATURES
    return linear_solver == "sparse"


def largest_eigenvalue(matvec, size: int, like: Tensor, iterations: int = 50, rtol: float = 1e-4) -> float:
    """lambda_max of a symmetric positive semi-definite operator ``matvec`` on R^size, by power iteration from
    the all-ones vector (deterministic), stopped when the Rayleigh quotient changes by less than rtol."""
    v = torch.ones(size, 1, dtype=like.dtype, device=like.device) / size**0.5
    estimate = 0.0
    for _ in range(iterations):
        w = matvec(v)
        new = float((v * w).sum())
        norm = w.norm()
        if norm == 0:
            return 0.0
        v = w / norm
        if abs(new - estimate) <= rtol * abs(new):
            return new
        estimate = new
    return estimate


class SparseRidgeSolver:
    """W = (A'A + rho I)^{-1} A'Y for a fixed sparse design A (R, K), factored once (module docstring).

    Args:
        A: (R, K) sparse COO design.
        ridge: rho relative to the largest eigenvalue of A'A.
        target_rows: targets beyond this row are always zero: A'Y is formed from the first target_rows only.
    """

    def __init__(self, A: Tensor, ridge: float, target_rows: int | None = None):
        from cholespy import CholeskySolverD, CholeskySolverF, MatrixType

        K = A.shape[1]
        with quiet_csr():  # CSR: its products are an order of magnitude faster than COO's
            self.A = A.coalesce().to_sparse_csr()
            self.At = A.t().coalesce().to_sparse_csr()
            self.target_rows = A.shape[0] if target_rows is None else target_rows
            self.At_target = self.At if target_rows is None else self._rows(target_rows).t().to_sparse_csr()
            top = largest_eigenvalue(self._normal_product, K, A)
            normal = (self.At @ self.A).to_sparse_coo().coalesce()
        self.rho = ridge * top
        eye = torch.arange(K, device=A.device)
        idx = torch.cat([normal.indices(), torch.stack([eye, eye])], 1)
        vals = torch.cat([normal.values(), normal.values().new_full((K,), self.rho)])
        normal = torch.sparse_coo_tensor(idx, vals, (K, K), check_invariants=False).coalesce()
        factor = CholeskySolverD if A.dtype == torch.float64 else CholeskySolverF
        rows, cols = normal.indices().to(torch.int32)
        values = normal.values().to(torch.float64).contiguous()  # either solver factors float64 entries
        self._factor = factor(K, rows.contiguous(), cols.contiguous(), values, MatrixType.COO)

    def _rows(self, rows: int) -> Tensor:
        """The first ``rows`` rows of A, a CSR slice."""
        A = self.A
        crow = A.crow_indices()[: rows + 1]
        end = int(crow[-1])
        with quiet_csr():
            shape = (rows, A.shape[1])
            return torch.sparse_csr_tensor(crow, A.col_indices()[:end], A.values()[:end], shape, check_invariants=False)

    def product(self, W: Tensor, rows: int | None = None) -> Tensor:
        """A @ W (R, n_out), or only its first ``rows`` rows (no work for the others)."""
        A = self.A if rows is None or rows >= self.A.shape[0] else self._rows(rows)
        with quiet_csr():
            return A @ W

    def _normal_product(self, v: Tensor) -> Tensor:
        with quiet_csr():
            return self.At @ (self.A @ v)

    def solve(self, Y: Tensor) -> Tensor:
        """W (K, n_out) for targets Y (R, n_out)."""
        with quiet_csr():
            rhs = self.At_target @ Y[: self.target_rows]
        # cholespy takes C-contiguous (K, n) right-hand sides and solutions, on CUDA n <= CHOLESPY_CUDA_COLUMNS
        blocks = [self._back_substitution(b.contiguous()) for b in rhs.split(CHOLESPY_CUDA_COLUMNS, dim=1)]
        return blocks[0] if len(blocks) == 1 else torch.cat(blocks, 1)

    def _back_substitution(self, rhs: Tensor) -> Tensor:
        """The factor's solve of C-contiguous right-hand sides rhs (K, n), into a new C-contiguous tensor."""
        W = torch.empty_like(rhs)
        self._factor.solve(rhs, W)
        return W
