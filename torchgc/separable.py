"""The dense basis and its x-derivatives at a tensor grid of points, applied to weights one axis at a time.

Notation: basis.py, and r = (r_1, .., r_d) a multi-index of derivative counts per axis.

With a diagonal precision S and centres on a tensor grid (every combination of per-axis values mu^1 x .. x
mu^d, row-major as ``basis.grid`` returns them, the spacings free), the normaliser of the kernels is a product
of one-dimensional sums, so the responsibilities factorise,

    alpha_k(x) = prod_j u^j_{k_j}(x_j),     u^j_c(y) = softmax_c( -S_jj (y - mu^j_c)^2 ),

and every local feature is a monomial prod_j (x_j - mu_kj)^{s_j}. A basis function and each of its derivatives
d^r is then a product over the axes of the one-dimensional factors

    E^j[r_j, s_j]_{i c} = d^{r_j} / dy^{r_j} [ u^j_c(y) (y - mu^j_c)^{s_j} ]   at y = x^j_i,

when the points too are a tensor grid X = x^1 x .. x x^d. Phi_r(X) W for every r with each r_j <= the order
is then d products of small one-dimensional factors with the weights, one axis at a time (the last also sums
over the local features): of order R n_j K per column of W for the axis j, instead of the dense stack's
P K, and the same sums as ``features_jet`` to rounding (R^d multi-indices are formed, of which those with
|r| <= the order are kept). The normal matrix of such rows
is likewise a sum of Kronecker products of the axes' (c_j, c_j) Gram matrices (``SeparableJet.gram``).
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import Tensor

from ._rounding import drop_negligible_
from .basis import MixtureBasis, axes_product

__all__ = ["SeparableJet", "tensor_axes"]


def tensor_axes(points: Tensor) -> list[Tensor] | None:
    """The per-axis values of ``points`` (n, d) if they are exactly their tensor grid in row-major order
    (``basis.grid``'s layout, any spacings), else None."""
    axes = [torch.unique(points[:, j]) for j in range(points.shape[1])]
    if math.prod(len(a) for a in axes) != points.shape[0]:
        return None
    return axes if torch.equal(axes_product(axes), points) else None


class SeparableJet:
    """``Phi_stack @ W`` for the dense ``basis`` at tensor-grid points X, without Phi_stack (module docstring).

    The rows are GradientCollocation's Phi_stack layout: derivative-order blocks n = 0 .. order, point-major
    within each, the derivatives of block n those of the flat indices ``distinct[n]`` (into the d^n entries of
    ``features_jet``, row-major). ``build`` returns None where the basis or the points do not factorise.
    """

    def __init__(self, axes: list[Tensor], multi_indices: list[Tensor], index: list[Tensor]):
        self.axes = axes  # per axis j, each feature's 1-D factors E^j[r, s_j(l)]: (L, R, n_j, c_j)
        self.multi_indices = multi_indices  # per order k, the r of each row's derivative: (E_k, d)
        self.index = index  # each row's position on the last axis and on the others (``build``)
        L = axes[0].shape[0]
        self.n_local, self.centres = L, [F.shape[-1] for F in axes]
        self.factors = [F.reshape(L, -1, F.shape[-1]) for F in axes]  # (L, R n_j, c_j)
        # the last axis's product also sums over the local features: one (R n_d, L c_d) matrix
        self.factors[-1] = self.factors[-1].permute(1, 0, 2).reshape(self.factors[-1].shape[1], -1)

    @classmethod
    def build(cls, basis: MixtureBasis, X: Tensor, order: int, distinct: list[Tensor]) -> SeparableJet | None:
        S = basis.precision
        if basis.truncated or not torch.equal(S, torch.diag_embed(torch.diagonal(S))):
            return None
        mu_axes, x_axes = tensor_axes(basis.centres), tensor_axes(X)
        if mu_axes is None or x_axes is None:
            return None
        d, R = X.shape[1], order + 1
        # each local feature's monomial powers s (L, d), in basis._local's order: 1, x - mu, pair products
        eye = torch.eye(d, dtype=torch.long)
        powers = [torch.zeros(d, dtype=torch.long), *eye]
        if basis.degree == 2:
            powers += [eye[a] + eye[b] for a, b in zip(basis._pair_rows.tolist(), basis._pair_cols.tolist())]
        axes = []
        for j, (y, c) in enumerate(zip(x_axes, mu_axes)):
            E = _axis_factors(y, c, S[j, j], basis.degree, order)  # (R, degree + 1, n_j, c_j)
            E = drop_negligible_(E)  # each row of the axis's product over its centres (_rounding.py)
            axes.append(torch.stack([E[:, int(s[j])] for s in powers]))  # (L, R, n_j, c_j)
        n = [len(y) for y in x_axes]
        # ``__call__`` leaves the products in the layout (R n_d, n_out, R n_1, .., R n_{d-1}); a row (point i,
        # multi-index r) has a_j = r_j n_j + i_j on axis j, and m = its row-major position over axes 1 .. d-1.
        point = axes_product([torch.arange(nj) for nj in n])  # each point's index per axis (P, d)
        strides = [math.prod(R * nj for nj in n[j + 1 : d - 1]) for j in range(d - 1)]
        last, middle, multi_indices = [], [], []
        for k, flat in enumerate(distinct):
            counts = torch.tensor(
                [[m.count(j) for j in range(d)] for m in itertools.product(range(d), repeat=k)], dtype=torch.long
            ).reshape(-1, d)[flat.cpu()]  # (E_k, d): r of each distinct derivative of order k
            multi_indices.append(counts)
            a = counts[None] * torch.tensor(n) + point[:, None]  # (P, E_k, d), point-major
            last.append(a[..., -1].reshape(-1))
            middle.append(sum((a[..., j] * strides[j] for j in range(d - 1)), torch.zeros_like(a[..., 0])).reshape(-1))
        index = [torch.cat(t).to(X.device) for t in (last, middle)]
        return cls(axes, multi_indices, index)

    def gram(self, weights: list[float]) -> Tensor:
        """The normal matrix sum_k weights[k]^2 Phi_k' Phi_k (K, K) of the rows of orders k < len(weights) (each
        order's distinct derivatives at every point, as in ``__call__``), from Kronecker products of the axes'
        (c_j, c_j) Gram matrices E^j[r_j, s]' E^j[r_j, s'] instead of a (rows, K) x (rows, K) product."""
        if len(weights) > len(self.multi_indices):
            raise ValueError(
                f"SeparableJet.gram: weights for {len(weights)} row orders, but it was built up to order "
                f"{len(self.multi_indices) - 1}"
            )
        L = self.n_local
        total = 0.0
        for k, weight in enumerate(weights):
            for r in self.multi_indices[k].tolist() if weight != 0 else []:
                T = None
                for F, r_j in zip(self.axes, r):
                    G = torch.einsum("lic,mie->lmce", F[:, r_j], F[:, r_j])  # (L, L, c_j, c_j): features l, m
                    if T is not None:  # the Kronecker product over the axes so far, centres row-major
                        G = (T[:, :, :, None, :, None] * G[:, :, None, :, None, :]).reshape(
                            L, L, T.shape[2] * G.shape[2], -1
                        )
                    T = G
                total = total + weight**2 * T
        C = math.prod(self.centres)
        return total.permute(2, 0, 3, 1).reshape(C * L, C * L)  # feature index (centre, local feature)

    def __call__(self, W: Tensor) -> Tensor:
        """Phi_stack @ W for weights W (K, n_out): (n_rows, n_out)."""
        n_out, L = W.shape[1], self.n_local
        A = W.reshape(*self.centres, L, n_out).movedim(-2, 0).contiguous()  # (L, c_1, .., c_d, n_out)
        for factor in self.factors[:-1]:
            # contract the leading centre axis c_j, and rotate its result axis R n_j to the end
            A = (factor @ A.reshape(L, factor.shape[-1], -1)).transpose(1, 2).contiguous()
        # (L, c_d, n_out, R n_1, ..) summed over the features: (R n_d, n_out, R n_1 .. R n_{d-1})
        A = self.factors[-1] @ A.reshape(self.factors[-1].shape[1], -1)
        last, middle = self.index
        return A.reshape(A.shape[0], n_out, -1)[last, :, middle]


def _axis_factors(y: Tensor, c: Tensor, s_jj: Tensor, degree: int, order: int) -> Tensor:
    """E[r, s, i, k] = d^r / dy^r [u_k(y) (y - c_k)^s] at y = y_i, u = softmax(-s_jj (y - c)^2) over the axis's
    centres c: (order + 1, degree + 1, len(y), len(c)), in closed form.

    With the logits' derivative g = -2 s_jj (y - c), u' = u q for q = g - u.g. Since g' = -2 s_jj is the same for
    every centre, u sums to 1 and its derivatives u^(i), i >= 1, sum to 0, and g'' = 0: q^(j) = -u^(j).g for
    j >= 1. Leibniz's rule gives u^(r+1) = sum_i C(r, i) u^(i) q^(r-i), and then the derivatives of u times
    the monomial (y - c)^s."""
    diff = y[:, None] - c  # (n, c_j)
    g = -2.0 * s_jj * diff
    u = [torch.softmax(-s_jj * diff * diff, dim=-1)]
    q = [g - (u[0] * g).sum(-1, keepdim=True)]
    for r in range(order):
        u.append(sum(math.comb(r, i) * u[i] * q[r - i] for i in range(r + 1)))
        q.append(-(u[-1] * g).sum(-1, keepdim=True))
    return torch.stack(
        [
            torch.stack(
                [
                    sum(math.comb(r, i) * math.perm(s, i) * u[r - i] * diff ** (s - i) for i in range(min(r, s) + 1))
                    for s in range(degree + 1)
                ]
            )
            for r in range(order + 1)
        ]
    )
