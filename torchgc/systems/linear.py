"""Linear dynamics with quadratic rewards: the problem with an exact answer (baselines/riccati.py).

dx = A x dt + B u dt + c(x) dB,   c(x) = [C | G_1 x | ... | G_k x]   (additive and state-dependent noise)
g(x) = -1/2 x'Qx,   g_T(x) = -1/2 x'Qf x,   control cost q = R
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..problem import Problem

Matrix = list[list[float]]


@dataclass
class Config:
    A: Matrix
    B: Matrix
    Q: Matrix
    R: Matrix
    Qf: Matrix
    C: Matrix | None = None
    G: list[Matrix] | None = None
    horizon: float = 1.0
    dt: float = 0.01
    discount: float | None = None


def _matrix(name: str, value: Matrix, shape: tuple[int | None, int | None], dtype, device) -> torch.Tensor:
    t = torch.as_tensor(value, dtype=dtype, device=device)
    if t.ndim != 2 or any(s is not None and s != n for s, n in zip(shape, t.shape)):
        want = "x".join("?" if s is None else str(s) for s in shape)
        raise ValueError(f"problem.{name} must be a {want} matrix, got shape {tuple(t.shape)}")
    return t


def matrices(config: Config, dtype=torch.float64, device="cpu") -> dict[str, torch.Tensor]:
    """A, B, C (or None), Q, R, Qf as tensors, with their shapes checked against each other."""
    A = _matrix("A", config.A, (None, None), dtype, device)
    d = A.shape[0]
    A = _matrix("A", config.A, (d, d), dtype, device)
    B = _matrix("B", config.B, (d, None), dtype, device)
    m = B.shape[1]
    out = {
        "A": A,
        "B": B,
        "Q": _matrix("Q", config.Q, (d, d), dtype, device),
        "R": _matrix("R", config.R, (m, m), dtype, device),
        "Qf": _matrix("Qf", config.Qf, (d, d), dtype, device),
        "C": None if config.C is None else _matrix("C", config.C, (d, None), dtype, device),
        "G": None
        if not config.G
        else torch.stack([_matrix(f"G[{i}]", g, (d, d), dtype, device) for i, g in enumerate(config.G)]),
    }
    return out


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
