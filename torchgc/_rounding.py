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

__all__ = ["drop_negligible", "drop_negligible_gram"]


def drop_negligible(T: Tensor) -> Tensor:
    """T with the entries below eps^2 times the largest magnitude of their row (the last axis: the one each
    product with T sums over) set to zero, in T's dtype."""
    eps = torch.finfo(T.dtype).eps
    magnitude = T.abs()
    return T.masked_fill(magnitude < eps * eps * magnitude.amax(-1, keepdim=True), 0.0)


def drop_negligible_gram(N: Tensor) -> Tensor:
    """``drop_negligible`` for a Gram matrix N, where the scale of N_ij is sqrt(N_ii N_jj) (Cauchy-Schwarz),
    so that a row of small entries against a large diagonal elsewhere is judged by its own diagonal. The
    (K, K) scale is never formed: |N_ij| / sqrt(N_ii) / sqrt(N_jj) in place of one temporary."""
    eps = torch.finfo(N.dtype).eps
    root = N.diagonal().clamp_min(0.0).sqrt()
    ratio = N.abs().div_(root[:, None]).div_(root)  # 0 / 0 where a diagonal is 0: NaN, so nothing is dropped
    return N.masked_fill(ratio < eps * eps, 0.0)
