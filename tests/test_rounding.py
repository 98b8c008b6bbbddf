"""Negligible entries of the fixed matrices (torchgc._rounding): dropped below eps^2 of their scale, so that
no subnormal number slows the setup's factorisations or the per-step products, with the results unchanged."""

import dataclasses
import math

import torch

from torchgc._rounding import drop_negligible_, drop_negligible_gram_
from torchgc.basis import MixtureBasis, grid
from torchgc.derivatives import distinct_derivatives, jet
from torchgc.fit import Design
from torchgc.hjb import RewardJets
from torchgc.separable import SeparableJet

from . import problems

F64 = dict(dtype=torch.float64)
TINY = torch.finfo(torch.float64).tiny


def subnormal_count(T: torch.Tensor) -> int:
    return int(((T != 0) & (T.abs() < TINY)).sum())


def test_drop_negligible_keeps_every_entry_above_eps_squared_of_its_scale():
    eps2 = torch.finfo(torch.float64).eps ** 2
    # relative to each row's own scale: a row of small numbers keeps them
    T = torch.tensor([[1.0, 0.5 * eps2, 2.0 * eps2, -0.5 * eps2], [1e-200, 1e-240, -1e-220, 0.0]], **F64)
    kept = torch.tensor([[1.0, 0.0, 2.0 * eps2, 0.0], [1e-200, 0.0, -1e-220, 0.0]], **F64)
    assert torch.equal(drop_negligible_(T), kept)


def test_a_gram_matrix_is_judged_by_its_own_diagonals():
    # rows 2 and 3 have diagonals 1e-200: their coupling 1e-240 is negligible against sqrt(N_22 N_33) = 1e-200,
    # their entries 1e-120 in row 1 are not against sqrt(N_11 N_22) = 1e-100 (though far below eps^2 of the
    # largest entry); a zero diagonal drops nothing
    N = torch.zeros(4, 4, **F64)
    N[0, 0], N[1, 1], N[2, 2] = 1.0, 1e-200, 1e-200
    N[0, 1] = N[1, 0] = N[0, 2] = N[2, 0] = 1e-120
    N[1, 2] = N[2, 1] = 1e-240
    kept = N.clone()
    kept[1, 2] = kept[2, 1] = 0.0
    assert torch.equal(drop_negligible_gram_(N), kept)


def test_dropping_in_chunks_of_rows_equals_dropping_at_once(monkeypatch):
    from torchgc import _rounding

    g = torch.Generator().manual_seed(2)
    T = torch.exp(-300 * torch.rand(7, 5, 9, generator=g, **F64))  # entries from 1 down to about 1e-130
    N = T.reshape(35, 9) @ T.reshape(35, 9).mT
    whole = [drop_negligible_(T.clone()), drop_negligible_gram_(N.clone())]
    monkeypatch.setattr(_rounding, "CHUNK", 20)  # chunks of two or three leading rows
    assert torch.equal(drop_negligible_(T.clone()), whole[0])
    assert torch.equal(drop_negligible_gram_(N.clone()), whole[1])
    assert (whole[0] == 0).any() and (whole[0] != T).any()  # something was dropped


def arm_like_basis() -> tuple[MixtureBasis, torch.Tensor]:
    """Scenario B's basis: 21 x 21 centres on [0, pi]^2 at S h^2 = 8, and the twice-refined point grid."""
    h = math.pi / 20
    basis = MixtureBasis(grid([0.0, 0.0], [math.pi, math.pi], [21, 21], **F64), 8.0 / h**2 * torch.eye(2, **F64))
    return basis, grid([0.0, 0.0], [math.pi, math.pi], [41, 41], **F64)


def test_fixed_operands_hold_no_subnormal_numbers_and_keep_their_products():
    basis, X = arm_like_basis()
    Phi = basis.features(X)
    assert subnormal_count(Phi) > 0  # distant kernels underflow: what the drop is for
    jet_ = SeparableJet.build(basis, X, 0, [distinct_derivatives(2, 0)[0]])
    assert all(subnormal_count(F) == 0 for F in jet_.factors)
    W = torch.randn(basis.n_features, 3, generator=torch.Generator().manual_seed(0), **F64)
    torch.testing.assert_close(jet_(W), Phi @ W, rtol=1e-12, atol=1e-12 * float((Phi @ W).abs().max()))
    # the design's solve (its normal matrix and target rows with the drop) fits as an lstsq of the same ridge
    ridge = 1e-12
    design = Design([Phi], X.shape[0], ridge)
    assert subnormal_count(design.solve_matrix.matrix) == 0
    normal = Phi.mT @ Phi
    rho = ridge * torch.linalg.eigvalsh(normal)[-1]
    Y = torch.randn(X.shape[0], 2, generator=torch.Generator().manual_seed(1), **F64)
    ridge_rows = torch.cat([Phi, rho.sqrt() * torch.eye(basis.n_features, **F64)])
    exact = torch.linalg.lstsq(ridge_rows, torch.cat([Y, Y.new_zeros(basis.n_features, 2)]), driver="gelsd").solution
    torch.testing.assert_close(Phi @ design.solve(Y), Phi @ exact, rtol=1e-8, atol=1e-8 * float(Y.abs().max()))


def test_reward_jets_from_a_closed_form_gradient_equal_forward_mode():
    # scenario A's problem gives grad g in closed form: the jets take it, one order of forward mode fewer
    _, problem, basis, _ = problems.point_mass(horizon=0.1)
    X, calls = basis.centres, []

    def gradient(t, x):
        calls.append(x.shape)
        return problem.state_reward_gradient(t, x)

    closed = RewardJets(dataclasses.replace(problem, state_reward_gradient=gradient), X, order=2)(0)
    assert calls  # the closed form was taken
    forward = jet(lambda x: problem.state_reward(X.new_zeros(X.shape[0]), x), X, 2)
    for a, b in zip(closed, forward):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12 * float(b.abs().max()))
