"""Scenario A of SCENARIOS.md (the sideways U), as the point-mass system's config block, for tests."""

from __future__ import annotations

import torch

from torchgc.basis import MixtureBasis, grid
from torchgc.systems import build_problem

_COV = [[0.5, 0.0], [0.0, 0.5]]
PROBLEM = {
    "goal": [8.0, 3.0],
    "goal_weight": [[10.0, 0.0], [0.0, 10.0]],
    "control_cost": [[1.0, 0.0], [0.0, 1.0]],
    "obstacles": [
        {"start": [5.5, -0.5], "end": [5.5, 6.5], "spacing": 0.25, "alpha": 150.0, "covariance": _COV},
        {"start": [0.5, -0.5], "end": [5.25, -0.5], "spacing": 0.25, "alpha": 150.0, "covariance": _COV},
        {"start": [0.5, 6.5], "end": [5.25, 6.5], "spacing": 0.25, "alpha": 150.0, "covariance": _COV},
    ],
    "horizon": 5.0,
    "dt": 0.01,
}
GOAL = torch.tensor(PROBLEM["goal"], dtype=torch.float64)


def problem(dtype=torch.float64, **overrides):
    return build_problem("point_mass", {**PROBLEM, **overrides}, dtype=dtype)


def basis(n: int = 13, dtype=torch.float64) -> MixtureBasis:
    """The paper's basis: n x n centres on [-3, 9]^2 with S = I / 2.5."""
    return MixtureBasis(grid([-3.0, -3.0], [9.0, 9.0], [n, n], dtype=dtype), torch.eye(2, dtype=dtype) / 2.5)
