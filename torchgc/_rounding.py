"""Entries of fixed matrices too small to change any sum they enter, set to exactly zero.

The kernels' softmax factors and the Gram matrices of distant kernels hold entries down to exp(-700) and
below, and a factorisation or product of them makes subnormal numbers, whose arithmetic is several times
slower on x86 CPUs than that of normal numbers (docs/stack.md). An entry smaller than eps^2 times the scale
of the sum it enters changes that sum by less than eps times its rounding error for any sum of fewer than
1 / eps terms, so dropping it leaves the results to rounding, and the products and factorisations of the
matrix run at full speed.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["drop_negligible_", "drop_negligible_gram_"]

# Elements of the temporary magnitudes at a time: the matrices are dropped in chunks of leading rows, so that
# no temporary of the matrix's size is formed (a dense design can be a large share of memory).
CHUNK = 2**22


def _chunks(T: Tensor) -> tuple[Tensor, ...]:
    """Views of T in chunks of its leading axis of about CHUNK elements each."""
    per_row = max(1, T[:1].numel())
    return T.split(max(1, CHUNK // per_row)) if T.shape[0] else ()


def drop_negligible_(T: Tensor) -> Tensor:
    """Set, in place, the entries of T below eps^2 times the largest magnitude of their row (the last axis:
    the one each product with T sums over) to zero, and return T."""
    eps = torch.finfo(T.dtype).eps
    for chunk in _chunks(T):
        magnitude = chunk.abs()
        chunk.masked_fill_(magnitude < eps * eps * magnitude.amax(-1, keepdim=True), 0.0)
    return T


def drop_negligible_gram_(N: Tensor) -> Tensor:
    """``drop_negligible_`` for a Gram matrix N, where the scale of N_ij is sqrt(N_ii N_jj) (Cauchy-Schwarz),
    so that a row of small entries against a large diagonal elsewhere is judged by its own diagonal."""
    eps = torch.finfo(N.dtype).eps
    root = N.diagonal().clamp_min(0.0).sqrt()  # a copy, taken before any entry changes
    start = 0
    for rows in _chunks(N):
        ratio = rows.abs().div_(root[start : start + len(rows), None]).div_(root)  # 0 / 0 (zero diagonal): NaN, kept
        rows.masked_fill_(ratio < eps * eps, 0.0)
        start += len(rows)
    return N
