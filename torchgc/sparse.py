"""The basis and its x-derivatives at a fixed set of points as sparse matrices: the sparse backward pass's design.

Notation (basis.py for the basis's):

    X      fixed points: (m, d)           E_n = d^n derivative entries of order n, row-major
    Phi_n  the n-th x-derivatives of the basis at X as a sparse (m E_n, K) matrix: row i E_n + e holds
           d^n Phi(X_i) / dx_e, the row layout of ``MixtureBasis.features_jet(X, n)[n].reshape(m E_n, K)``

A point's nonzeros are its kept neighbours' local features (``MixtureBasis.neighbourhood``), so Phi_n has
m E_n n_kept L nonzeros instead of m E_n K entries. Derivatives are taken by ``jet`` on the small
(points, neighbours, features) tensors with the neighbourhood held fixed, in chunks of points so that memory
stays bounded. Which targets are fitted is the caller's: these are the rows it stacks.
"""

from __future__ import annotations

import warnings
from contextlib import contextmanager

import torch
from torch import Tensor

from .basis import MixtureBasis
from .derivatives import jet

__all__ = ["Triplets", "features_jet", "gradient_design", "to_sparse", "chunk_size", "quiet_csr"]

Triplets = tuple[Tensor, Tensor, Tensor, Tensor]  # (point i, derivative entry e, column, value), each (nnz,)


def chunk_size(entries_per_point: int, budget: int = 2**22) -> int:
    """Points per chunk so that a chunk holds about ``budget`` tensor entries."""
    return max(1, budget // max(1, entries_per_point))


def features_jet(basis: MixtureBasis, X: Tensor, order: int) -> list[Triplets]:
    """The nonzeros of Phi_0 .. Phi_order at X (module notation), as (i, e, column, value) triplets.

    Entries of centres the truncation drops are left out; the dense basis keeps all k centres per point.
    """
    m, d = X.shape
    L = basis.n_local_features
    width = basis.n_window
    out: list[list[Tensor]] = [[] for _ in range(order + 1)]
    step = chunk_size(width * L * d**order * (order + 1))
    for start in range(0, m, step):
        x = X[start : start + step]
        B = x.shape[0]
        idx, keep = basis.neighbourhood(x)
        jets = jet(lambda y, idx=idx, keep=keep: basis.local_features(y, idx, keep).reshape(y.shape[0], -1), x, order)
        point, slot = torch.nonzero(keep, as_tuple=True)  # kept (point, neighbour) pairs
        centre = idx[point, slot]
        local = torch.arange(L, device=X.device)
        for n, J in enumerate(jets):
            E = d**n
            J = J.reshape(B, width, L, E)[point, slot]  # (pairs, L, E)
            i = (point + start)[:, None, None].expand(-1, L, E)
            e = torch.arange(E, device=X.device).expand(len(point), L, E)
            col = (centre[:, None] * L + local)[:, :, None].expand(-1, L, E)
            out[n].append([i.reshape(-1), e.reshape(-1), col.reshape(-1), J.reshape(-1)])
    return [tuple(torch.cat(parts) for parts in zip(*chunks)) for chunks in out]


def gradient_design(
    basis: MixtureBasis,
    X: Tensor,
    order: int,
    jacobian_weight: float,
    curvature_weight: float,
    agreement_weight: float,
    distinct: list[Tensor],
) -> tuple[Tensor, Tensor]:
    """Gradient collocation's design [Phi; w_j dPhi; w_c d2Phi; w_a D] at X as one sparse (R, K) COO matrix (a
    weight of 0 leaves its rows out, as ClampedOptions' do), and the stacked basis derivatives Phi_stack up to
    ``order``, sparse CSR, the derivatives of order n those of the flat indices ``distinct[n]``
    (derivatives.distinct_derivatives): the row layouts of the dense ClampedScheme
    (gradient_collocation.py)."""
    m, d = X.shape
    K = basis.n_features
    jets = features_jet(basis, X, order)  # order n: (point i, entry e, column, value)
    stack, offset = [], 0
    for n, ((i, e, col, v), flat) in enumerate(zip(jets, distinct)):
        position = torch.full((d**n,), -1, dtype=torch.long, device=X.device)  # entry e -> its distinct row
        position[flat] = torch.arange(len(flat), device=X.device)
        keep = position[e] >= 0
        stack.append((offset + i[keep] * len(flat) + position[e[keep]], col[keep], v[keep]))
        offset += m * len(flat)
    Phi_stack = to_sparse(*(torch.cat(parts) for parts in zip(*stack)), (offset, K), csr=True)
    (i0, _, c0, v0), (i1, e1, c1, v1) = jets[0], jets[1]
    rows, cols, values = [i0, m + i1 * d + e1], [c0, c1], [v0, jacobian_weight * v1]
    n_design = m * (1 + d)
    if curvature_weight > 0:
        upper_r, upper_c = torch.triu_indices(d, d, device=X.device)
        pair = torch.full((d * d,), -1, dtype=torch.long, device=X.device)
        pair[upper_r * d + upper_c] = torch.arange(len(upper_r), device=X.device)
        i2, e2, c2, v2 = jets[2]
        upper = pair[e2] >= 0
        rows.append(n_design + i2[upper] * len(upper_r) + pair[e2[upper]])
        cols.append(c2[upper])
        values.append(curvature_weight * v2[upper])
        n_design += m * len(upper_r)
    if agreement_weight > 0:
        D = basis.neighbour_agreement(sparse=True)
        rows.append(n_design + D.indices()[0])
        cols.append(D.indices()[1])
        values.append(agreement_weight * D.values())
        n_design += D.shape[0]
    return to_sparse(torch.cat(rows), torch.cat(cols), torch.cat(values), (n_design, K)), Phi_stack


def to_sparse(rows: Tensor, cols: Tensor, values: Tensor, shape: tuple[int, int], csr: bool = False) -> Tensor:
    """A coalesced sparse COO matrix from triplets (duplicates are summed), or CSR (faster products) if ``csr``."""
    A = torch.sparse_coo_tensor(torch.stack([rows, cols]), values, shape, check_invariants=False).coalesce()
    if not csr:
        return A
    with quiet_csr():
        return A.to_sparse_csr()


@contextmanager
def quiet_csr():
    """Silence torch's one-time warning that its sparse CSR kernels are in beta."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta", category=UserWarning)
        yield
