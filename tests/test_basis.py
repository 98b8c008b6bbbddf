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


def test_model_reproduces_linear_fields_and_is_finite_far_away():
    centres = grid([0.0, 0.0], [1.0, 1.0], [4, 4], dtype=torch.float64)
    basis = MixtureBasis(centres, 10 * torch.eye(2, dtype=torch.float64))
    # Equal local models in local coordinates: (1.7 + w.mu_k) + w.(x - mu_k) = 1.7 + w.x for every k
    w = torch.tensor([0.3, -2.0], dtype=torch.float64)
    W = torch.cat([(1.7 + centres @ w)[:, None], w.expand(16, 2)], 1).reshape(-1, 1)
    x = torch.tensor([[0.2, 0.9], [1e3, -1e3]], dtype=torch.float64)
    assert torch.allclose(basis(x, W).squeeze(-1), 1.7 + x @ w)


def test_bad_precision_is_rejected():
    with pytest.raises(ValueError, match="symmetric positive definite"):
        MixtureBasis(torch.zeros(3, 2), -torch.eye(2))
    with pytest.raises(ValueError, match="precision must have shape"):
        MixtureBasis(torch.zeros(3, 2), torch.eye(3))
