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

__all__ = ["drop_negligible"]


def drop_negligible(T: Tensor, scale: Tensor) -> Tensor:
    """T with the entries below eps^2 * scale (broadcast against T: the largest magnitude of each entry's row,
    or sqrt(N_ii N_jj) for a Gram matrix N) set to zero, in T's dtype."""
    eps = torch.finfo(T.dtype).eps
    return T.masked_fill(T.abs() < eps * eps * scale, 0.0)
