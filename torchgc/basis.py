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

Compact support (``truncation`` = tol > 0, centres on a grid): a kernel is dropped where its unnormalised
weight exp(-(x - mu)'S(x - mu)) is below tol, i.e. outside the ellipsoid (x - mu)'S(x - mu) <= -ln tol, and the
softmax runs over the centres that remain (always at least the nearest one, so that alpha stays defined far
from the grid). The ellipsoid's bounding box spans a fixed number of grid cells per axis, so the candidates of
a point are a fixed window of n_window centres located in closed form from its cell index: evaluation costs
O(B n_window) instead of O(B C), and with a fixed window size it exports with torch.export (a gather, no
sparse tensors). tol = 0 keeps every centre: the dense basis.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .derivatives import jet

__all__ = ["MixtureBasis", "grid", "axes_product"]


def grid(low: Sequence[float], high: Sequence[float], n: Sequence[int], *, dtype=None, device=None) -> Tensor:
    """The points of ``meshgrid(linspace(low_i, high_i, n_i)..., indexing="ij")`` flattened row-major: (prod n, d)."""
    _check_grid(low, high, n, dtype)
    return axes_product(
        [torch.linspace(lo, hi, int(ni), dtype=dtype, device=device) for lo, hi, ni in zip(low, high, n)]
    )


def axes_product(axes: Sequence[Tensor]) -> Tensor:
    """Every combination of the per-axis values ``axes`` (1-D tensors), row-major (the last axis fastest):
    (prod len(a), d), the layout of ``grid``."""
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1).reshape(-1, len(axes))


def _check_grid(low: Sequence[float], high: Sequence[float], n: Sequence[int], dtype) -> None:
    """The arguments of ``grid``: equal non-zero lengths, finite corners, whole counts >= 1, a float dtype."""
    if not (len(low) == len(high) == len(n)) or len(n) == 0:
        raise ValueError(
            f"grid: low, high and n must be non-empty and of the same length, got {len(low)}, {len(high)}, {len(n)}"
        )
    try:
        finite = all(math.isfinite(float(v)) for v in (*low, *high))
    except (TypeError, ValueError):
        finite = False
    if not finite:
        raise ValueError(f"grid: low and high must be finite numbers, got {list(low)} and {list(high)}")
    try:
        counts = [operator.index(ni) for ni in n]  # ints (numpy's too); a float such as 2.7 is refused
    except TypeError:
        counts = [0]
    if min(counts) < 1:
        raise ValueError(f"grid: every n must be a whole number >= 1 (points per axis), got {list(n)}")
    if dtype is not None and not dtype.is_floating_point:
        raise ValueError(f"grid: dtype must be a floating-point dtype (the points are real), got {dtype}")


def _check_basis(centres: Tensor, precision: Tensor) -> None:
    """MixtureBasis' arguments: finite floating-point tensors, centres (C, d), precision (d, d) SPD and not in
    a narrower dtype than the centres (a float32 precision beside float64 centres: TypeError)."""
    for arg, t in (("centres", centres), ("precision", precision)):
        if not isinstance(t, Tensor) or not t.is_floating_point():
            got = f"a {t.dtype} tensor" if isinstance(t, Tensor) else type(t).__name__
            raise ValueError(f"MixtureBasis: {arg} must be a floating-point tensor, got {got}; pass torch.tensor(...)")
        if not torch.isfinite(t).all():
            raise ValueError(f"MixtureBasis: {arg} must be finite")
    if torch.finfo(precision.dtype).bits < torch.finfo(centres.dtype).bits:  # it would be rounded, unseen
        raise TypeError(
            f"MixtureBasis: precision is {precision.dtype} but centres are {centres.dtype}; pass "
            f"precision.to({centres.dtype})"
        )
    if centres.ndim != 2 or centres.shape[0] < 1:
        raise ValueError(f"MixtureBasis: centres must have shape (C, d) with C >= 1, got {tuple(centres.shape)}")
    d = centres.shape[1]
    if precision.shape != (d, d):
        raise ValueError(f"MixtureBasis: precision must have shape ({d}, {d}), got {tuple(precision.shape)}")
    if not torch.allclose(precision, precision.mT) or torch.linalg.eigvalsh(precision).min() <= 0:
        raise ValueError("MixtureBasis: precision must be symmetric positive definite")


class MixtureBasis(nn.Module):
    """Normalised Gaussian kernels over ``centres`` with precision ``precision``, times local features.

    Args:
        centres: (C, d).
        precision: (d, d) SPD kernel precision S.
        degree: 1 for local linear features (the gradient model), 2 for local quadratic (value model).
        truncation: tol of the compact support (module docstring); 0 keeps every kernel. tol > 0 needs
            centres on a grid (``grid(low, high, n)``).
    """

    def __init__(self, centres: Tensor, precision: Tensor, degree: int = 1, truncation: float = 0.0):
        super().__init__()
        _check_basis(centres, precision)
        d = centres.shape[1]
        if degree not in (1, 2):
            raise ValueError(f"MixtureBasis: degree must be 1 or 2, got {degree}")
        if not 0.0 <= truncation < 1.0:
            raise ValueError(f"MixtureBasis: truncation must be in [0, 1), got {truncation}")
        self.degree = degree
        self.truncation = float(truncation)
        self.register_buffer("centres", centres)
        self.register_buffer("precision", precision.to(centres))
        # Separate storages: torch.export saves buffers that share one storage badly.
        rows, cols = torch.triu_indices(d, d, device=centres.device)
        self.register_buffer("_pair_rows", rows.clone(), persistent=False)
        self.register_buffer("_pair_cols", cols.clone(), persistent=False)
        if self.truncation > 0:
            self._init_window()

    def _init_window(self) -> None:
        """The grid of the centres and the window of candidate neighbours of a point (module docstring)."""
        mu, S = self.centres, self.precision
        k, d = mu.shape
        axes = [torch.unique(mu[:, i]) for i in range(d)]
        n = [len(a) for a in axes]
        low = torch.stack([a[0] for a in axes])
        step = torch.stack([(a[-1] - a[0]) / max(len(a) - 1, 1) for a in axes])
        step = torch.where(step > 0, step, torch.ones_like(step))
        regular = grid(low.tolist(), [float(a[-1]) for a in axes], n, dtype=mu.dtype, device=mu.device)
        on_grid = math.prod(n) == k and torch.allclose(mu, regular)
        if not on_grid:
            raise ValueError(
                "MixtureBasis: truncation > 0 needs centres on a grid, as basis.grid(low, high, n) returns them "
                "(row-major); use truncation=0 for other centre sets"
            )
        radius2 = -math.log(self.truncation)  # kept where (x - mu)'S(x - mu) <= radius2
        half = torch.sqrt(radius2 * torch.diagonal(torch.linalg.inv(S)))  # the ellipsoid's bounding box
        width = [min(ni, int(math.floor(float(2 * hw / h))) + 1) for ni, hw, h in zip(n, half, step)]
        offsets = torch.cartesian_prod(*[torch.arange(w, device=mu.device) for w in width]).reshape(-1, d)
        strides = [math.prod(n[i + 1 :]) for i in range(d)]
        self.radius2 = radius2
        self.register_buffer("_grid_low", low.clone(), persistent=False)
        self.register_buffer("_grid_step", step.clone(), persistent=False)
        self.register_buffer("_window_half", half.to(mu).clone(), persistent=False)
        strides = torch.tensor(strides, device=mu.device)
        last = torch.tensor([ni - w for ni, w in zip(n, width)], device=mu.device)
        self.register_buffer("_window_last", last, persistent=False)
        self.register_buffer("_window_offsets", (offsets * strides).sum(-1), persistent=False)
        self.register_buffer("_grid_strides", strides.clone(), persistent=False)

    @property
    def truncated(self) -> bool:
        """True when kernels have compact support (truncation > 0)."""
        return self.truncation > 0

    @property
    def n_window(self) -> int:
        """Candidate neighbours per point: k for the dense basis, the window size when truncated."""
        return self._window_offsets.shape[0] if self.truncated else self.n_centres

    def neighbourhood(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """The candidate centres of each point and which of them the truncation keeps.

        Returns idx (B, n_window) long, centre indices (every centre, in order, for the dense basis), and
        keep (B, n_window) bool: weight >= tol, or the point's nearest candidate. Tensor operations only.
        """
        B = x.shape[0]
        if not self.truncated:
            idx = torch.arange(self.n_centres, device=x.device).expand(B, -1)
            return idx, torch.ones(idx.shape, dtype=torch.bool, device=x.device)
        first = torch.ceil((x - self._grid_low - self._window_half) / self._grid_step).long()
        first = torch.minimum(first.clamp_min(0), self._window_last)
        idx = (first * self._grid_strides).sum(-1, keepdim=True) + self._window_offsets  # (B, n_window)
        quad = self._quadratic_form(x, idx)
        keep = (quad <= self.radius2) | (quad == quad.amin(-1, keepdim=True))
        return idx, keep

    def _quadratic_form(self, x: Tensor, idx: Tensor) -> Tensor:
        """(x - mu_idx)'S(x - mu_idx): (B, n) for candidate indices idx (B, n)."""
        diff = x[:, None, :] - self.centres[idx]
        return ((diff @ self.precision) * diff).sum(-1)

    def local_features(self, x: Tensor, idx: Tensor, keep: Tensor) -> Tensor:
        """alpha_k(x) phi(x - mu_k) for the candidates idx (B, n) of ``neighbourhood``: (B, n, n_local_features).

        The neighbourhood is an argument, so that derivatives in x (``jet``) hold it fixed.
        """
        logits = torch.where(keep, -self._quadratic_form(x, idx), -torch.inf)
        alpha = torch.softmax(logits, dim=-1)
        return alpha[..., None] * self._local(x[:, None, :] - self.centres[idx])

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
        if self.truncated:
            idx, keep = self.neighbourhood(x)
            logits = torch.where(keep, -self._quadratic_form(x, idx), -torch.inf)
            alpha = x.new_zeros(x.shape[0], self.n_centres)
            return alpha.scatter_(1, idx, torch.softmax(logits, dim=-1))
        Smu = self.centres @ self.precision  # (C, d); S is symmetric
        logits = 2.0 * (x @ Smu.mT) - (Smu * self.centres).sum(-1)
        return torch.softmax(logits, dim=-1)

    def neighbour_agreement(self, sparse: bool = False) -> Tensor:
        """A (R, K) matrix D with D @ W = 0 when neighbouring local models agree (a sparse COO one if ``sparse``).

        Centres closer than 1.5 times the median nearest-neighbour spacing h are neighbours (on a grid: the
        8-neighbourhood in 2-D). Per pair, rows compare the two local models at the midpoint: their values,
        and their derivatives up to the features' degree, the n-th times h^n so that every row is in units
        of the model's values. Every global polynomial of the features' degree satisfies D @ W = 0, so a
        penalty on it leaves linear-quadratic problems exact; it removes the combinations of overlapping
        kernels that cancel at the collocation points. Each row has 2 n_local_features nonzeros.
        """
        mu = self.centres
        k, d = mu.shape
        if k < 2:
            raise ValueError("MixtureBasis.neighbour_agreement: needs at least two centres")
        i, j, h = self._neighbour_pairs(1.5)
        mid, P, L = 0.5 * (mu[i] + mu[j]), len(i), self.n_local_features
        local = torch.arange(L, device=mu.device)
        jets = [jet(self._local, mid - mu[c], self.degree) for c in (i, j)]  # entry n: (P, L, *(d,) * n)
        rows, cols, values, offset = [], [], [], 0
        for n, (di, dj) in enumerate(zip(*jets)):
            di, dj = (t.reshape(P, L, -1).transpose(1, 2) * h**n for t in (di, dj))  # (P, E, L): derivatives to rows
            E = di.shape[1]
            row = offset + (torch.arange(P * E, device=mu.device).reshape(P, E, 1)).expand(P, E, L)
            for c, v in ((i, di), (j, -dj)):
                rows.append(row.reshape(-1))
                cols.append((c[:, None, None] * L + local).expand(P, E, L).reshape(-1))
                values.append(v.reshape(-1))
            offset += P * E
        index = torch.stack([torch.cat(rows), torch.cat(cols)])
        D = torch.sparse_coo_tensor(index, torch.cat(values), (offset, k * L), check_invariants=False).coalesce()
        return D if sparse else D.to_dense()

    def _neighbour_pairs(self, factor: float) -> tuple[Tensor, Tensor, Tensor]:
        """Pairs i < j of centres closer than ``factor`` times the median nearest-neighbour distance h, and h.

        Distances are taken in chunks of rows (memory O(chunk k), not O(k^2)); not cdist, whose matmul form is
        inexact for equal points.
        """
        mu = self.centres
        k = mu.shape[0]
        chunk = max(1, 2**22 // (k * mu.shape[1]))

        def distances(start: int) -> Tensor:
            dist = (mu[start : start + chunk, None] - mu[None]).norm(dim=-1)
            rows = torch.arange(dist.shape[0], device=mu.device)
            dist[rows, start + rows] = torch.inf
            return dist

        h = torch.cat([distances(s).amin(1) for s in range(0, k, chunk)]).median()
        pairs = []
        for s in range(0, k, chunk):
            a, b = torch.nonzero(distances(s) <= factor * h, as_tuple=True)
            pairs.append(torch.stack([a + s, b])[:, a + s < b])
        i, j = torch.cat(pairs, 1)
        return i, j, h

    def _local(self, diff: Tensor) -> Tensor:
        """phi(x - mu_k) for rows of differences (..., d): (..., n_local_features)."""
        local = [torch.ones_like(diff[..., :1]), diff]
        if self.degree == 2:
            local.append(diff[..., self._pair_rows] * diff[..., self._pair_cols])
        return torch.cat(local, dim=-1)

    def features(self, x: Tensor) -> Tensor:
        """Phi(x): (B, K)."""
        if self.truncated:
            idx, keep = self.neighbourhood(x)
            local = self.local_features(x, idx, keep)
            Phi = x.new_zeros(x.shape[0], self.n_centres, local.shape[-1])
            return Phi.scatter_(1, idx[..., None].expand_as(local), local).reshape(x.shape[0], self.n_features)
        alpha = self.responsibilities(x)
        phi = self._local(x[:, None, :] - self.centres)
        return (alpha[..., None] * phi).reshape(x.shape[0], self.n_features)

    def features_jet(self, x: Tensor, order: int) -> list[Tensor]:
        """Phi and its x-derivatives at x: entry n has shape (B, *(d,) * n, K), derivative axes before K.

        Up to order 2 on the dense basis in closed form (``_features_jet2``); higher orders and the truncated
        basis by forward-mode derivatives (derivatives.jet)."""
        if order <= 2 and not self.truncated:
            # in chunks of points, so that the (points, centres, features, d, d) temporaries stay bounded
            per_point = self.n_features * self.dim**order
            pieces = x.split(max(1, 2**24 // per_point)) if x.shape[0] else (x,)  # an empty batch: one empty chunk
            chunks = [self._features_jet2(c, order) for c in pieces]
            return [torch.cat(parts) for parts in zip(*chunks)] if len(chunks) > 1 else chunks[0]
        out = jet(self.features, x, order)
        return [t.movedim(1, -1) for t in out]

    def _features_jet2(self, x: Tensor, order: int) -> list[Tensor]:
        """``features_jet`` up to order 2 in closed form, for the dense basis.

        The logits l_k = 2 x'S mu_k - mu_k'S mu_k are linear in x with gradient g_k = 2 S mu_k, so with
        c_k = g_k - sum_m alpha_m g_m the responsibilities' derivatives are d_i alpha_k = alpha_k c_ki and
        d_ij alpha_k = alpha_k (c_ki c_kj - sum_m alpha_m c_mi c_mj). Phi_kl = alpha_k phi_l(x - mu_k) then
        follows by the product rule, the local features phi being polynomials of degree <= 2.
        """
        B, (k, d) = x.shape[0], self.centres.shape
        alpha = self.responsibilities(x)  # (B, k)
        diff = x[:, None, :] - self.centres  # (B, k, d)
        phi = self._local(diff)  # (B, k, L)
        out = [(alpha[..., None] * phi).reshape(B, self.n_features)]
        if order == 0:
            return out
        g = 2.0 * self.centres @ self.precision  # (k, d): S is symmetric
        c = g - (alpha @ g)[:, None, :]  # (B, k, d)
        d_alpha = alpha[..., None] * c
        eye = torch.eye(d, dtype=x.dtype, device=x.device)
        one_hot = [eye[self._pair_rows], eye[self._pair_cols]] if self.degree == 2 else []  # (R, d) each
        # d phi_l / d x_i: (B, k, L, d)
        d_phi = [torch.zeros_like(diff)[:, :, None, :], eye.expand(B, k, d, d)]
        if self.degree == 2:
            a, b = one_hot
            d_phi.append(diff[..., self._pair_cols, None] * a + diff[..., self._pair_rows, None] * b)
        d_phi = torch.cat(d_phi, dim=2)
        d1 = d_alpha[:, :, None, :] * phi[..., None] + alpha[..., None, None] * d_phi  # (B, k, L, i)
        out.append(d1.reshape(B, self.n_features, d).movedim(-1, 1))
        if order == 1:
            return out
        cov = torch.einsum("bk,bki,bkj->bij", alpha, c, c)
        d2_alpha = alpha[..., None, None] * (c[..., :, None] * c[..., None, :] - cov[:, None])  # (B, k, i, j)
        d2 = d2_alpha[:, :, None] * phi[..., None, None]
        cross = d_alpha[:, :, None, :, None] * d_phi[..., None, :]  # d_i alpha d_j phi: (B, k, L, i, j)
        d2 = d2 + cross + cross.transpose(-1, -2)
        if self.degree == 2:  # d_ij of the pair (a, b): e_a e_b' + e_b e_a'
            a, b = one_hot
            pair = a[:, :, None] * b[:, None, :]
            d2[:, :, 1 + d :] += alpha[..., None, None, None] * (pair + pair.transpose(-1, -2))
        out.append(d2.reshape(B, self.n_features, d, d).movedim(1, -1))
        return out

    def forward(self, x: Tensor, weights: Tensor) -> Tensor:
        """The model ``Phi(x) @ weights``: (B, n_out) for weights (K, n_out).

        Degree 1 never forms Phi: sum_k alpha_k (w0_k + w1_k'(x - mu_k)) = alpha @ (w0 - w1'mu) + x'(alpha @ w1),
        two (B, C) products instead of a (B, K) basis.
        """
        k, d = self.centres.shape
        if self.truncated:  # O(B n_window): the window's local models, gathered
            idx, keep = self.neighbourhood(x)
            w = weights.reshape(k, self.n_local_features, -1)[idx]  # (B, n, L, n_out)
            return torch.einsum("bnl,bnlo->bo", self.local_features(x, idx, keep), w)
        if self.degree != 1:
            return self.features(x) @ weights
        w = weights.reshape(k, d + 1, -1)
        alpha = self.responsibilities(x)
        offset = w[:, 0] - torch.einsum("ki,kio->ko", self.centres, w[:, 1:])
        slope = (alpha @ w[:, 1:].reshape(k, -1)).reshape(x.shape[0], d, weights.shape[1])
        return alpha @ offset + (x.unsqueeze(-1) * slope).sum(1)
