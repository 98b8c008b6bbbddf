"""The mixture of local polynomial models (paper eqs. 17-19): normalised Gaussian kernels times local features.

Notation: problem.py, and

    mu     the C centres: (C, d)
    S      kernel precision (the paper's sigma): (d, d), SPD
    alpha  alpha_c(x) = softmax_c( -(x - mu_c)' S (x - mu_c) ): (B, C)
    phi    local features of degree 1: [1, x - mu_c]               (L = d + 1 per centre)
                          of degree 2: [1, x - mu_c, products]     (L = 1 + d + d(d+1)/2 per centre)
    Phi    basis values alpha_c(x) phi_l(x), flattened: (B, K), K = C L

A model is linear in its weights W: (K, n_out), so ``features(x) @ W`` is (B, n_out). Features are written
in the local coordinates x - mu_k: per centre they span the same space as the paper's [1, x], but the fit
is far better conditioned on domains away from the origin.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .derivatives import jet

__all__ = ["MixtureBasis", "grid"]


def grid(low: Sequence[float], high: Sequence[float], n: Sequence[int], *, dtype=None, device=None) -> Tensor:
    """The points of ``meshgrid(linspace(low_i, high_i, n_i)..., indexing="ij")`` flattened row-major: (prod n, d)."""
    if not (len(low) == len(high) == len(n)):
        raise ValueError(f"grid: low, high and n must have the same length, got {len(low)}, {len(high)}, {len(n)}")
    if any(int(ni) < 1 for ni in n):
        raise ValueError(f"grid: every n must be at least 1, got {list(n)}")
    axes = [torch.linspace(lo, hi, int(ni), dtype=dtype, device=device) for lo, hi, ni in zip(low, high, n)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(axes))


class MixtureBasis(nn.Module):
    """Normalised Gaussian kernels over ``centres`` with precision ``precision``, times local features.

    Args:
        centres: (C, d).
        precision: (d, d) SPD kernel precision S.
        degree: 1 for local linear features (the gradient model), 2 for local quadratic (value model).
    """

    def __init__(self, centres: Tensor, precision: Tensor, degree: int = 1):
        super().__init__()
        if centres.ndim != 2:
            raise ValueError(f"MixtureBasis: centres must have shape (C, d), got {tuple(centres.shape)}")
        d = centres.shape[1]
        if precision.shape != (d, d):
            raise ValueError(f"MixtureBasis: precision must have shape ({d}, {d}), got {tuple(precision.shape)}")
        if not torch.allclose(precision, precision.mT) or torch.linalg.eigvalsh(precision).min() <= 0:
            raise ValueError("MixtureBasis: precision must be symmetric positive definite")
        if degree not in (1, 2):
            raise ValueError(f"MixtureBasis: degree must be 1 or 2, got {degree}")
        self.degree = degree
        self.register_buffer("centres", centres)
        self.register_buffer("precision", precision.to(centres))
        # Separate storages: torch.export saves buffers that share one storage badly.
        rows, cols = torch.triu_indices(d, d, device=centres.device)
        self.register_buffer("_pair_rows", rows.clone(), persistent=False)
        self.register_buffer("_pair_cols", cols.clone(), persistent=False)

    @property
    def n_centres(self) -> int:
        return self.centres.shape[0]

    @property
    def dim(self) -> int:
        return self.centres.shape[1]

    @property
    def n_local_features(self) -> int:
        d = self.dim
        return 1 + d + (d * (d + 1) // 2 if self.degree == 2 else 0)

    @property
    def n_features(self) -> int:
        return self.n_centres * self.n_local_features

    def responsibilities(self, x: Tensor) -> Tensor:
        """alpha(x): (B, C). A softmax over log-weights, so points far from every centre stay finite.

        -(x - mu)'S(x - mu) = -x'Sx + 2 x'S mu - mu'S mu, and the softmax ignores the per-row -x'Sx, so the
        logits are one (B, d) x (d, k) product.
        """
        Smu = self.centres @ self.precision  # (C, d); S is symmetric
        logits = 2.0 * (x @ Smu.mT) - (Smu * self.centres).sum(-1)
        return torch.softmax(logits, dim=-1)

    def neighbour_agreement(self) -> Tensor:
        """A (R, K) matrix D with D @ W = 0 when neighbouring local models agree.

        Centres closer than 1.5 times the median nearest-neighbour spacing h are neighbours (on a grid: the
        8-neighbourhood in 2-D). Per pair, rows compare the two local models at the midpoint: their values,
        and their derivatives up to the features' degree, the n-th times h^n so that every row is in units
        of the model's values. Every global polynomial of the features' degree satisfies D @ W = 0, so a
        penalty on it leaves linear-quadratic problems exact; it removes the combinations of overlapping
        kernels that cancel at the collocation points.
        """
        mu = self.centres
        k, d = mu.shape
        if k < 2:
            raise ValueError("MixtureBasis.neighbour_agreement: needs at least two centres")
        dist = (mu[:, None] - mu[None]).norm(dim=-1)  # not cdist: its matmul form is inexact for equal points
        h = dist.fill_diagonal_(torch.inf).amin(1).median()
        i, j = torch.nonzero(torch.triu(dist <= 1.5 * h, diagonal=1), as_tuple=True)
        mid, P, L = 0.5 * (mu[i] + mu[j]), len(i), self.n_local_features
        pairs, rows = torch.arange(P, device=mu.device), []
        jets = [jet(self._local, mid - mu[c], self.degree) for c in (i, j)]  # entry n: (P, L, *(d,) * n)
        for n, (di, dj) in enumerate(zip(*jets)):
            di, dj = (t.reshape(P, L, -1).transpose(1, 2) * h**n for t in (di, dj))  # derivative axes to rows
            block = mu.new_zeros(P, di.shape[1], k, L)
            block[pairs, :, i] = di
            block[pairs, :, j] = -dj
            rows.append(block.reshape(-1, k * L))
        return torch.cat(rows)

    def _local(self, diff: Tensor) -> Tensor:
        """phi(x - mu_k) for rows of differences (..., d): (..., n_local_features)."""
        local = [torch.ones_like(diff[..., :1]), diff]
        if self.degree == 2:
            local.append(diff[..., self._pair_rows] * diff[..., self._pair_cols])
        return torch.cat(local, dim=-1)

    def features(self, x: Tensor) -> Tensor:
        """Phi(x): (B, K)."""
        alpha = self.responsibilities(x)
        phi = self._local(x[:, None, :] - self.centres)
        return (alpha[..., None] * phi).reshape(x.shape[0], -1)

    def features_jet(self, x: Tensor, order: int) -> list[Tensor]:
        """Phi and its x-derivatives at x: entry n has shape (B, *(d,) * n, K), derivative axes before K."""
        out = jet(self.features, x, order)
        return [t.movedim(1, -1) for t in out]

    def forward(self, x: Tensor, weights: Tensor) -> Tensor:
        """The model ``Phi(x) @ weights``: (B, n_out) for weights (K, n_out).

        Degree 1 never forms Phi: sum_k alpha_k (w0_k + w1_k'(x - mu_k)) = alpha @ (w0 - w1'mu) + x'(alpha @ w1),
        two (B, C) products instead of a (B, K) basis.
        """
        if self.degree != 1:
            return self.features(x) @ weights
        k, d = self.centres.shape
        w = weights.reshape(k, d + 1, -1)
        alpha = self.responsibilities(x)
        offset = w[:, 0] - torch.einsum("ki,kio->ko", self.centres, w[:, 1:])
        slope = (alpha @ w[:, 1:].reshape(k, -1)).reshape(x.shape[0], d, -1)
        return alpha @ offset + (x.unsqueeze(-1) * slope).sum(1)
