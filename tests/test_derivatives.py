import torch

from torchgc.derivatives import jet


def f(x):
    # row-independent, non-polynomial, vector-valued
    return torch.stack([torch.sin(x[:, 0]) * x[:, 1] ** 2, torch.exp(0.3 * x[:, 0] * x[:, 1])], -1)


def test_jet_matches_closed_form():
    x = torch.randn(6, 2, dtype=torch.float64)
    v, d1, d2, d3 = jet(f, x, 3)
    a, b = x[:, 0], x[:, 1]
    e = torch.exp(0.3 * a * b)
    assert torch.allclose(v, f(x))
    assert torch.allclose(d1[:, 0, 0], torch.cos(a) * b**2)
    assert torch.allclose(d1[:, 0, 1], 2 * torch.sin(a) * b)
    assert torch.allclose(d1[:, 1, 1], 0.3 * a * e)
    assert torch.allclose(d2[:, 0, 0, 1], 2 * torch.cos(a) * b)
    assert torch.allclose(d2[:, 0, 1, 0], 2 * torch.cos(a) * b)
    assert torch.allclose(d2[:, 1, 0, 1], 0.3 * e + 0.09 * a * b * e)
    assert torch.allclose(d3[:, 0, 0, 0, 0], -torch.cos(a) * b**2)
    assert torch.allclose(d3[:, 0, 0, 1, 1], 2 * torch.cos(a))
    assert torch.allclose(d3[:, 0, 1, 0, 1], 2 * torch.cos(a))


def test_jet_matches_finite_differences_in_3d():
    g = lambda x: (x[:, :1] * torch.tanh(x[:, 1:]) * x[:, 2:3]).sum(-1) + x.pow(3).sum(-1)
    x = torch.randn(5, 3, dtype=torch.float64)
    _, d1, d2 = jet(g, x, 2)
    h = 1e-6
    for j in range(3):
        e = torch.zeros(3, dtype=torch.float64)
        e[j] = h
        fd1 = (g(x + e) - g(x - e)) / (2 * h)
        assert torch.allclose(d1[:, j], fd1, atol=1e-8)
        _, g1p = jet(g, x + e, 1)[:2]
        _, g1m = jet(g, x - e, 1)[:2]
        assert torch.allclose(d2[:, :, j], (g1p - g1m) / (2 * h), atol=1e-7)
