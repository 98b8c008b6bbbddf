"""The mixture of local polynomial models (paper eqs. 17-19): normalised Gaussian kernels times local features.

Notation:

    k      number of centres mu: (k, d)
    S      kernel precision (the paper's sigma): (d, d), SPD
    alpha  alpha_k(x) = softmax_k( -(x - mu_k)' S (x - mu_k) ): (B, k)
    phi    local features of degree 1: [1, x - mu_k]               (d + 1 per centre)
                          of degree 2: [1, x - mu_k, products]     (1 + d + d(d+1)/2 per centre)
    Phi    basis values alpha_k(x) phi_l(x), flattened: (B, K), K = k * n_features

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
        centres: (k, d).
        precision: (d, d) SPD kernel precision S.
        degree: 1 for local linear features (the gradient model), 2 for local quadratic (value model).
    """

    def __init__(self, centres: Tensor, precision: Tensor, degree: int = 1):
        super().__init__()
        if centres.ndim != 2:
            raise ValueError(f"MixtureBasis: centres must have shape (k, d), got {tuple(centres.shape)}")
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
        """alpha(x): (B, k). A softmax over log-weights, so points far from every centre stay finite."""
        diff = x[:, None, :] - self.centres
        logits = -((diff @ self.precision) * diff).sum(-1)
        return torch.softmax(logits, dim=-1)

    def features(self, x: Tensor) -> Tensor:
        """Phi(x): (B, K)."""
        alpha = self.responsibilities(x)
        diff = x[:, None, :] - self.centres
        local = [torch.ones_like(diff[..., :1]), diff]
        if self.degree == 2:
            local.append(diff[..., self._pair_rows] * diff[..., self._pair_cols])
        phi = torch.cat(local, dim=-1)
        return (alpha[..., None] * phi).reshape(x.shape[0], -1)

    def features_jet(self, x: Tensor, order: int) -> list[Tensor]:
        """Phi and its x-derivatives at x: entry n has shape (B, *(d,) * n, K), derivative axes before K."""
        out = jet(self.features, x, order)
        return [t.movedim(1, -1) for t in out]

    def forward(self, x: Tensor, weights: Tensor) -> Tensor:
        """The model ``Phi(x) @ weights``: (B, n_out) for weights (K, n_out)."""
        return self.features(x) @ weights
