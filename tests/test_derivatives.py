import torch

from torchgc.baselines.ilqr import step_jacobian
from torchgc.derivatives import jacobian_of, jet
from torchgc.systems import cartpole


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


def test_jacobian_of_matches_the_closed_form_and_is_exact_on_a_linear_map():
    x = torch.randn(7, 2, dtype=torch.float64)
    J = jacobian_of(f, x)
    a, b = x[:, 0], x[:, 1]
    e = torch.exp(0.3 * a * b)
    exact = torch.stack(
        [torch.stack([torch.cos(a) * b**2, 2 * torch.sin(a) * b], -1), torch.stack([0.3 * b * e, 0.3 * a * e], -1)], 1
    )
    assert J.shape == (7, 2, 2) and torch.allclose(J, exact, rtol=1e-8, atol=1e-9)
    A = torch.randn(3, 2, dtype=torch.float64)
    assert torch.allclose(jacobian_of(lambda y: y @ A.T, x), A.expand(7, 3, 2), rtol=0, atol=1e-9)


def test_step_jacobian_keeps_each_rows_control():
    """The Euler step's f_x by differences equals forward mode on the cart-pole, whose b(x) u depends on x."""
    problem = cartpole.build(cartpole.Config())
    x = torch.randn(9, 4, dtype=torch.float64) * torch.tensor([1.0, 3.0, 2.0, 5.0], dtype=torch.float64)
    u = torch.randn(9, 1, dtype=torch.float64) * 5

    def step(y):
        return y + problem.dt * (problem.drift(y) + (problem.control_matrix(y) @ u.unsqueeze(-1)).squeeze(-1))

    assert torch.allclose(step_jacobian(problem, x, u), jet(step, x, 1)[1], rtol=1e-8, atol=1e-9)
