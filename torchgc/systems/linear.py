"""Linear dynamics with quadratic rewards: the problem with an exact answer (baselines/riccati.py).

dx = A x dt + B u dt + c(x) dB,   c(x) = [C | G_1 x | ... | G_k x]   (additive and state-dependent noise)
g(x) = -1/2 x'Qx,   g_T(x) = -1/2 x'Qf x,   control cost q = R
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .._checks import matrix
from ..problem import Problem

Matrix = list[list[float]]


@dataclass
class Config:
    """The ``problem:`` block of a linear-quadratic config."""

    A: Matrix
    """d x d, the drift A x (its rows set the state dimension d)"""
    B: Matrix
    """d x m, the control matrix"""
    Q: Matrix
    """d x d, the state reward -1/2 x'Qx; symmetric, and positive semidefinite in a run"""
    R: Matrix
    """m x m, the control cost q (cost 1/2 u'Ru), symmetric positive definite"""
    Qf: Matrix
    """d x d, the terminal reward -1/2 x'Qf x; symmetric, and positive semidefinite in a run"""
    C: Matrix | None = None
    """d x k additive noise, or `null`"""
    G: list[Matrix] | None = None
    """d x d matrices G_i of state-dependent noise, the noise columns G_i x beside `C`'s; `null` or `[]`: none"""
    horizon: float = 1.0
    """T, seconds"""
    dt: float = 0.01
    """the time step; T/dt must be an integer"""
    discount: float | None = None
    """the discount time constant tau (rewards weighted by e^(-t/tau)), > 0; `null`: no discounting"""


def matrices(config: Config, dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
    """A, B, C (or None), Q, R, Qf as tensors, with their shapes checked against each other.

    Q, Qf must be symmetric and R symmetric positive definite: the rewards are quadratic forms, and the
    Riccati baseline reads the matrices as given while the solver sees only their symmetric part, so a
    non-symmetric one would make the two disagree silently. An indefinite Q or Qf (a reward for leaving the
    origin) is a valid problem here, which may escape in finite time; a run requires ``well_posed``.
    """
    f = dict(dtype=dtype, device=device)
    A = matrix("problem.A", config.A, **f)
    d = A.shape[0]
    if A.shape != (d, d):  # its rows set the state dimension d
        raise ValueError(f"problem.A must be square (d x d, d the state dimension), got shape {tuple(A.shape)}")
    A = matrix("problem.A", config.A, (d, d), **f)
    B = matrix("problem.B", config.B, (d, None), **f)
    m = B.shape[1]
    out = {
        "A": A,
        "B": B,
        "Q": matrix("problem.Q", config.Q, (d, d), definite="symmetric", **f),
        "R": matrix("problem.R", config.R, (m, m), definite="positive", **f),
        "Qf": matrix("problem.Qf", config.Qf, (d, d), definite="symmetric", **f),
        "C": None if config.C is None else matrix("problem.C", config.C, (d, None), **f),
        "G": None
        if not config.G
        else torch.stack([matrix(f"problem.G[{i}]", g, (d, d), **f) for i, g in enumerate(config.G)]),
    }
    return out


def well_posed(config: Config) -> None:
    """What a run asks beyond ``matrices``: Q and Qf positive semidefinite, so that with R > 0 the Riccati
    solution (the value) exists on every horizon and the run's methods are compared on a finite answer."""
    for key in ("Q", "Qf"):
        matrix(f"problem.{key}", getattr(config, key), definite="semidefinite")


def build(config: Config, dtype=torch.float64, device="cpu") -> Problem:
    mats = matrices(config, dtype, device)
    A, B, C, G, Q, Qf = mats["A"], mats["B"], mats["C"], mats["G"], mats["Q"], mats["Qf"]
    d = A.shape[0]

    def diffusion(x: torch.Tensor) -> torch.Tensor:
        columns = [] if C is None else [C.expand(x.shape[0], *C.shape)]
        if G is not None:
            columns.append(torch.einsum("kij,bj->bik", G, x))
        return torch.cat(columns, dim=-1)

    return Problem(
        state_dim=d,
        drift=lambda x: x @ A.mT,
        control_matrix=lambda x: B.expand(x.shape[0], *B.shape),
        control_cost=mats["R"],
        state_reward=lambda t, x: -0.5 * ((x @ Q) * x).sum(-1),
        terminal_reward=lambda x: -0.5 * ((x @ Qf) * x).sum(-1),
        diffusion=None if C is None and G is None else diffusion,
        horizon=config.horizon,
        dt=config.dt,
        discount=config.discount,
        name="linear",
    )
