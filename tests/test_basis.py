import pytest
import torch

from torchgc.basis import MixtureBasis, grid


def test_grid_is_ij_row_major():
    g = grid([0.0, 10.0], [1.0, 12.0], [2, 3], dtype=torch.float64)
    assert g.tolist() == [[0, 10], [0, 11], [0, 12], [1, 10], [1, 11], [1, 12]]


@pytest.mark.parametrize("degree", [1, 2])
def test_feature_derivatives_match_finite_differences(degree):
    torch.manual_seed(0)
    centres = grid([-1.0, -1.0], [1.0, 1.0], [3, 3], dtype=torch.float64)
    S = torch.tensor([[2.0, 0.5], [0.5, 1.5]], dtype=torch.float64)
    basis = MixtureBasis(centres, S, degree)
    x = torch.randn(4, 2, dtype=torch.float64)
    Phi, D1, D2, D3 = basis.features_jet(x, 3)
    assert Phi.shape == (4, basis.n_features) and D3.shape == (4, 2, 2, 2, basis.n_features)
    h = 1e-5
    for j in range(2):
        e = torch.zeros(2, dtype=torch.float64)
        e[j] = h
        fd = (basis.features(x + e) - basis.features(x - e)) / (2 * h)
        assert torch.allclose(D1[:, j], fd, atol=1e-8)
        fd2 = (basis.features_jet(x + e, 1)[1] - basis.features_jet(x - e, 1)[1]) / (2 * h)
        assert torch.allclose(D2[:, :, j], fd2, atol=1e-7)
        fd3 = (basis.features_jet(x + e, 2)[2] - basis.features_jet(x - e, 2)[2]) / (2 * h)
        assert torch.allclose(D3[:, :, :, j], fd3, atol=1e-6)


@pytest.mark.parametrize("degree", [1, 2])
@pytest.mark.parametrize("d", [1, 2, 3])
def test_closed_form_feature_derivatives_equal_forward_mode(d, degree):
    # features_jet up to order 2 is closed-form on the dense basis; derivatives.jet differentiates features()
    from torchgc.derivatives import jet

    g = torch.Generator().manual_seed(10 * d + degree)
    centres = torch.rand(5 ** min(d, 2), d, generator=g, dtype=torch.float64) * 4 - 2
    A = torch.randn(d, d, generator=g, dtype=torch.float64)
    basis = MixtureBasis(centres, A @ A.mT + d * torch.eye(d, dtype=torch.float64), degree)
    x = torch.cat([torch.randn(6, d, generator=g, dtype=torch.float64), torch.full((1, d), 40.0, dtype=torch.float64)])
    reference = [t.movedim(1, -1) for t in jet(basis.features, x, 2)]
    for order in range(3):
        closed = basis.features_jet(x, order)
        assert len(closed) == order + 1
        for c, r in zip(closed, reference):
            torch.testing.assert_close(c, r, rtol=1e-10, atol=1e-10)


def test_model_reproduces_linear_fields_and_is_finite_far_away():
    centres = grid([0.0, 0.0], [1.0, 1.0], [4, 4], dtype=torch.float64)
    basis = MixtureBasis(centres, 10 * torch.eye(2, dtype=torch.float64))
    # Equal local models in local coordinates: (1.7 + w.mu_k) + w.(x - mu_k) = 1.7 + w.x for every k
    w = torch.tensor([0.3, -2.0], dtype=torch.float64)
    W = torch.cat([(1.7 + centres @ w)[:, None], w.expand(16, 2)], 1).reshape(-1, 1)
    x = torch.tensor([[0.2, 0.9], [1e3, -1e3]], dtype=torch.float64)
    assert torch.allclose(basis(x, W).squeeze(-1), 1.7 + x @ w)


def test_neighbour_agreement_vanishes_exactly_on_affine_fields():
    centres = grid([0.0, 0.0], [2.0, 1.0], [3, 2], dtype=torch.float64)  # spacing 1 in both axes
    basis = MixtureBasis(centres, torch.eye(2, dtype=torch.float64))
    D = basis.neighbour_agreement()
    # 3x2 grid: 7 axis-aligned and 4 diagonal neighbour pairs, each one value row and d = 2 slope rows
    assert D.shape == (11 * 3, basis.n_features)
    A, c = torch.tensor([[0.3, -2.0], [1.5, 0.7]], dtype=torch.float64), torch.tensor([1.7, -0.4], dtype=torch.float64)
    affine = torch.cat([(c + centres @ A.mT)[:, None, :], A.mT.expand(6, 2, 2)], 1).reshape(-1, 2)  # (K, 2)
    assert (D @ affine).abs().max() < 1e-13
    # Centre 2, (1, 0), has 5 neighbours: offsetting its model's value is seen by exactly their 5 value rows,
    # changing its slope by exactly their 5 slope rows, as slope change times the spacing.
    for entry, size, rows in (((2, 0, 0), 1.0, 5), ((2, 2, 1), 2.0, 5)):
        bent = affine.reshape(6, 3, 2).clone()
        bent[entry] += size
        residual = (D @ bent.reshape(-1, 2)).abs()
        assert residual.max() == pytest.approx(size) and int((residual > 1e-12).sum()) >= rows
        assert int((residual > size - 1e-9).sum()) == rows
    # Local quadratic models: values, gradients and Hessians at the midpoints; a global quadratic agrees.
    quadratic = MixtureBasis(centres, torch.eye(2, dtype=torch.float64), degree=2)
    Dq = quadratic.neighbour_agreement()
    assert Dq.shape == (11 * (1 + 2 + 4), quadratic.n_features)
    Q = torch.tensor([[2.0, 0.5], [0.5, -1.0]], dtype=torch.float64)
    v = lambda x: 0.3 + x @ torch.tensor([1.0, -2.0], dtype=torch.float64) + 0.5 * ((x @ Q) * x).sum(-1)  # noqa: E731
    grad = centres @ Q + torch.tensor([1.0, -2.0], dtype=torch.float64)
    # local coordinates: v(mu_k) + grad_k.(x - mu_k) + 1/2 (x - mu_k)' Q (x - mu_k); features [1, dx, dx_r dx_c]
    local = torch.cat([v(centres)[:, None], grad, torch.tensor([1.0, 0.5, -0.5]).to(Q).expand(6, 3)], 1)
    assert (Dq @ local.reshape(-1, 1)).abs().max() < 1e-12
    assert (Dq @ torch.randn(quadratic.n_features, 1, dtype=torch.float64)).abs().max() > 0.1


def test_bad_precision_is_rejected():
    with pytest.raises(ValueError, match="symmetric positive definite"):
        MixtureBasis(torch.zeros(3, 2), -torch.eye(2))
    with pytest.raises(ValueError, match="precision must have shape"):
        MixtureBasis(torch.zeros(3, 2), torch.eye(3))


def test_fast_model_equals_features_times_weights():
    centres = grid([-1.0, 0.0], [2.0, 3.0], [4, 3], dtype=torch.float64)
    basis = MixtureBasis(centres, torch.tensor([[1.5, 0.3], [0.3, 0.8]], dtype=torch.float64))
    W = torch.randn(basis.n_features, 3, dtype=torch.float64)
    x = 3 * torch.randn(50, 2, dtype=torch.float64)
    assert torch.allclose(basis(x, W), basis.features(x) @ W, rtol=1e-12, atol=1e-12)


def test_closed_form_feature_derivatives_in_chunks_of_points():
    # 1000 points of a 4-D basis with 1280 features exceed one chunk of the closed form's temporaries
    basis = MixtureBasis(
        grid([-1.0] * 4, [1.0] * 4, [4] * 4, dtype=torch.float64), 2.0 * torch.eye(4, dtype=torch.float64)
    )
    x = torch.randn(1000, 4, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    whole = basis.features_jet(x, 2)
    for rows in (slice(0, 7), slice(-7, None)):  # in the first chunk and in the last
        for part, full in zip(basis.features_jet(x[rows], 2), whole):
            torch.testing.assert_close(full[rows], part, rtol=1e-13, atol=1e-13)
    assert [t.shape for t in whole] == [(1000, 1280), (1000, 4, 1280), (1000, 4, 4, 1280)]


@pytest.mark.parametrize("truncation", [0.0, 1e-3])
@pytest.mark.parametrize("degree", [1, 2])
def test_an_empty_batch_gives_empty_features_and_values(degree, truncation):
    basis = MixtureBasis(
        grid([0.0, 0.0], [1.0, 1.0], [3, 3], dtype=torch.float64), torch.eye(2, dtype=torch.float64), degree, truncation
    )
    x, K = torch.zeros(0, 2, dtype=torch.float64), basis.n_features
    assert basis.features(x).shape == (0, K)
    for order in (2, 3):
        assert [t.shape for t in basis.features_jet(x, order)] == [(0, *[2] * n, K) for n in range(order + 1)]
    assert basis(x, torch.ones(K, 3, dtype=torch.float64)).shape == (0, 3)
