"""Per-row derivatives of batched, row-independent functions, by forward-mode ``torch.func.jvp``.

For f: (B, d) -> (B, *S) whose row b depends only on x[b], the derivative along the j-th coordinate for
all rows at once is one jvp with the tangent e_j in every row. Nesting gives higher orders. This needs no
vmap, so it also works through code that vmap rejects (pytorch-kinematics writes in place).

    jet(f, x, 2) -> [f(x): (B, *S), Df: (B, *S, d), D2f: (B, *S, d, d)]

Where a first derivative is all that is needed and d is small (iLQR's dynamics and Hessians of a gradient),
central differences of all 2d shifted copies in one call are several times faster (``jacobian_of``,
``hessian_of``).
"""

from __future__ import annotations

import itertools
from collections.abc import Callable

import torch
from torch import Tensor
from torch.func import jvp

__all__ = ["jet", "distinct_derivatives", "jacobian_of", "hessian_of", "by_rows", "ROWS"]

# by_rows's default chunk: a whole-batch call of a reward over (rows x obstacles), say, allocates intermediates
# too large for the allocator to reuse, paid in fresh pages on every call; chunks this size reuse memory and
# stay in cache.
ROWS = 8192


def _partial(f: Callable[[Tensor], Tensor], j: int) -> Callable[[Tensor], Tensor]:
    def df(x: Tensor) -> Tensor:
        tangent = torch.zeros_like(x)
        tangent[:, j] = 1.0
        return jvp(f, (x,), (tangent,))[1]

    return df


def jet(f: Callable[[Tensor], Tensor], x: Tensor, order: int) -> list[Tensor]:
    """Values and per-row derivatives of ``f`` at ``x`` up to ``order`` (0..4).

    Returns a list whose entry n has shape ``f(x).shape + (d,) * n``. Mixed partials are computed once
    per sorted multi-index and mirrored, since they are symmetric for smooth f.
    """
    if not 0 <= order <= 4:
        raise ValueError(f"jet: order must be 0..4, got {order}")
    d = x.shape[1]
    value = f(x)
    out = [value]
    for n in range(1, order + 1):
        dn = value.new_empty(value.shape + (d,) * n)
        for idx in itertools.combinations_with_replacement(range(d), n):
            g = f
            for j in idx:
                g = _partial(g, j)
            v = g(x)
            for perm in set(itertools.permutations(idx)):
                dn[(...,) + perm] = v
        out.append(dn)
    return out


def distinct_derivatives(d: int, n: int, device=None) -> tuple[Tensor, Tensor]:
    """The distinct n-th derivatives of a smooth function of d variables (sorted multi-indices i_1 <= .. <=
    i_n): their flat indices into the d^n derivatives of ``jet`` (row-major), and for each of those d^n the
    position of its distinct one, so that ``full = distinct[..., expand]``."""
    combos = list(itertools.combinations_with_replacement(range(d), n))
    position = {c: k for k, c in enumerate(combos)}
    flat = [sum(i * d ** (n - 1 - t) for t, i in enumerate(c)) for c in combos]
    expand = [position[tuple(sorted(m))] for m in itertools.product(range(d), repeat=n)]
    return torch.tensor(flat, device=device), torch.tensor(expand, device=device)


def jacobian_of(f: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """Per-row Jacobians (B, e, d) of a row-independent f: (B, d) -> (B, e), by central differences, all 2d
    shifted copies of x in one call, stacked copy-major (rows k B .. (k+1) B - 1 are copy k), so that a function
    whose rows carry a time or a control can tile them. The step eps^(1/3) (1 + |x_j|) balances truncation
    against rounding; on a linear f the difference is exact up to rounding. For the small d of a state, one
    call on 2d B rows is several times faster than d forward-mode passes (``jet``), and it also runs through
    code that forward mode cannot (a gradient computed by reverse mode)."""
    B, d = x.shape
    h = torch.finfo(x.dtype).eps ** (1 / 3) * (1 + x.abs())  # (B, d)
    shift = torch.diag_embed(h).movedim(1, 0)  # (d, B, d): copy j shifts coordinate j
    y = f(torch.cat([x + shift, x - shift]).reshape(2 * d * B, d))
    y = y.reshape(2, d, B, -1)
    return ((y[0] - y[1]) / (2 * h.T[..., None])).permute(1, 2, 0)  # J[b, :, j] = d f / d x_j


def hessian_of(gradient: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """Per-row Hessians (B, d, d) of a function whose per-row gradient is ``gradient``: (B, d) -> (B, d), the
    symmetrised ``jacobian_of`` that gradient (so a gradient whose rows carry a time tiles its times). Nested
    automatic differentiation is several times slower and cannot run through a reverse-mode gradient."""
    H = jacobian_of(gradient, x)
    return 0.5 * (H + H.mT)


def by_rows(fn: Callable[..., Tensor | tuple[Tensor, ...]], *tensors: Tensor, rows: int = ROWS):
    """``fn(*tensors)`` for a row-independent ``fn``, computed on chunks of ``rows`` rows (the tensors' first
    dimension) and concatenated: a tensor, or a tuple of tensors where ``fn`` returns one."""
    n = tensors[0].shape[0]
    if n <= rows:
        return fn(*tensors)
    parts = [fn(*chunk) for chunk in zip(*(t.split(rows) for t in tensors))]
    if isinstance(parts[0], tuple):
        return tuple(torch.cat(p) for p in zip(*parts))
    return torch.cat(parts)
