import math

import pytest
import torch

from torchgc import solve
from torchgc.basis import MixtureBasis, grid
from torchgc.derivatives import distinct_derivatives
from torchgc.gradient_collocation import ClampedOptions, ClampedScheme
from torchgc.separable import SeparableJet, tensor_axes

from .problems import lqr

F64 = dict(dtype=torch.float64)


def stacked(basis, X, order):
    """The dense Phi_stack of ClampedScheme: derivative blocks, point-major, distinct derivatives."""
    d = X.shape[1]
    Phi = basis.features_jet(X, order)
    blocks = []
    for k, T in enumerate(Phi):
        flat, _ = distinct_derivatives(d, k)
        blocks.append(T.reshape(X.shape[0], d**k, -1)[:, flat].reshape(-1, T.shape[-1]))
    return torch.cat(blocks)


def uneven_axes(n, d, generator):
    return [torch.sort(torch.rand(n, generator=generator, **F64) * 4 - 2).values for _ in range(d)]


def product(axes):
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, len(axes))


@pytest.mark.parametrize("degree", [1, 2])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_separable_products_equal_the_dense_stack(d, degree):
    # uneven centre and point axes (not the same sets), a diagonal precision, orders 0 .. 3, several columns
    g = torch.Generator().manual_seed(10 * d + degree)
    centres = product(uneven_axes(5 if d < 3 else 3, d, g))
    X = product([torch.linspace(-2.5, 2.5, n, **F64) for n in (6, 4, 3)[:d]])
    basis = MixtureBasis(centres, torch.diag(torch.rand(d, generator=g, **F64) + 0.5), degree)
    W = torch.randn(basis.n_features, 3, generator=g, **F64)
    for order in range(4):
        jet = SeparableJet.build(basis, X, order, [distinct_derivatives(d, k)[0] for k in range(order + 1)])
        reference = stacked(basis, X, order) @ W
        torch.testing.assert_close(jet(W), reference, rtol=1e-11, atol=1e-11 * float(reference.abs().max()))


def test_separable_needs_grids_and_a_diagonal_precision():
    centres = grid([-1.0, -1.0], [1.0, 1.0], [3, 4], **F64)
    X = grid([-1.0, -1.0], [1.0, 1.0], [5, 5], **F64)
    S = torch.diag(torch.tensor([2.0, 1.0], **F64))
    flats = [distinct_derivatives(2, k)[0] for k in range(3)]
    assert SeparableJet.build(MixtureBasis(centres, S), X, 2, flats) is not None
    assert SeparableJet.build(MixtureBasis(centres, S + 0.1 * torch.ones(2, 2, **F64)), X, 2, flats) is None
    assert SeparableJet.build(MixtureBasis(centres, S, truncation=1e-3), X, 2, flats) is None
    assert SeparableJet.build(MixtureBasis(centres.flip(0), S), X, 2, flats) is None  # not row-major
    assert SeparableJet.build(MixtureBasis(centres, S), X[1:], 2, flats) is None  # not a full grid
    assert SeparableJet.build(MixtureBasis(centres, S), X.flip(0), 2, flats) is None
    assert tensor_axes(X) is not None and tensor_axes(torch.randn(6, 2, **F64)) is None


def test_solve_is_the_same_with_and_without_the_separable_products():
    # The collocation points in another order are no tensor grid: the dense stack; the fit is the same.
    case = lqr()
    X = case.basis.centres
    assert isinstance(ClampedScheme(case.problem, case.basis, X, ClampedOptions()).Phi_stack, SeparableJet)
    order = torch.randperm(X.shape[0], generator=torch.Generator().manual_seed(0))
    assert not isinstance(ClampedScheme(case.problem, case.basis, X[order], ClampedOptions()).Phi_stack, SeparableJet)
    a = solve(case.problem, case.basis, collocation_points=X)
    b = solve(case.problem, case.basis, collocation_points=X[order])
    for n in (0, case.problem.n_steps // 2):
        ua, ub = a.policy.control_at_step(n, case.starts), b.policy.control_at_step(n, case.starts)
        torch.testing.assert_close(ua, ub, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("goals", [1, 2])
@pytest.mark.parametrize("noise", [None, [[[0.4, 0.0], [0.1, 0.3]], [[0.0, 0.2], [-0.3, 0.1]]]], ids=["plain", "noise"])
def test_stencil_fields_equal_the_dense_basis(monkeypatch, noise, goals):
    # The Rusanov stencils (X shifted along each axis) take the separable products; the dense basis gives the same.
    from torchgc import numerical_hamiltonian

    case = lqr(grid_n=7, G=noise)
    X, spacing = numerical_hamiltonian.refined_grid(case.basis.centres, 2)
    W = torch.randn(case.basis.n_features, 2 * goals, generator=torch.Generator().manual_seed(1), **F64)
    fast = numerical_hamiltonian.StencilHamiltonian(case.problem, case.basis, X, spacing, goals)
    monkeypatch.setattr(numerical_hamiltonian.SeparableJet, "build", classmethod(lambda cls, *args: None))
    dense = numerical_hamiltonian.StencilHamiltonian(case.problem, case.basis, X, spacing, goals)
    assert fast.jet is not None and dense.jet is None and fast.stochastic == (noise is not None)
    for a, b in zip(fast.evaluate(W), dense.evaluate(W)):
        torch.testing.assert_close(a, b, rtol=1e-11, atol=1e-11 * float(b.abs().max()))


@pytest.mark.parametrize("d", [1, 2, 3])
def test_separable_gram_equals_the_dense_normal_matrix(d):
    g = torch.Generator().manual_seed(d)
    centres = product(uneven_axes(4 if d < 3 else 3, d, g))
    X = product([torch.linspace(-2.5, 2.5, n, **F64) for n in (5, 4, 3)[:d]])
    basis = MixtureBasis(centres, torch.diag(torch.rand(d, generator=g, **F64) + 0.5))
    flats = [distinct_derivatives(d, k)[0] for k in range(3)]
    jet = SeparableJet.build(basis, X, 2, flats)
    rows = [stacked(basis, X, k)[-X.shape[0] * len(flats[k]) :] for k in range(3)]  # order k's rows alone
    for weights in ([1.0], [1.0, 0.5], [1.0, 0.5, 0.15], [1.0, 0.0, 0.3]):
        A = torch.cat([w * R for w, R in zip(weights, rows)])
        normal = A.mT @ A
        torch.testing.assert_close(jet.gram(weights), normal, rtol=1e-11, atol=1e-12 * float(normal.abs().max()))


def test_float32_stencils_take_the_separable_products():
    # a float32 grid's spacings differ by rounding; the stencils still see a uniform grid
    from torchgc import numerical_hamiltonian
    from torchgc.systems import build_problem

    case = lqr(grid_n=21)
    basis = MixtureBasis(case.basis.centres.float() * math.pi, case.basis.precision.float())
    X, spacing = numerical_hamiltonian.refined_grid(basis.centres, 2)
    problem = build_problem("linear", case.config, dtype=torch.float32)
    assert numerical_hamiltonian.StencilHamiltonian(problem, basis, X, spacing).jet is not None
