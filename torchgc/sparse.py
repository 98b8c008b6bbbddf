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

__all__ = ["Triplets", "features_jet", "to_sparse", "chunk_size", "quiet_csr"]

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
