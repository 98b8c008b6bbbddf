"""torchgc: optimal feedback control by gradient collocation of the Hamilton-Jacobi-Bellman equation.

What a user calls; everything else is importable from its module (torchgc.policy, torchgc.hjb, ...)."""

from .basis import MixtureBasis, grid
from .policy import load_policy
from .problem import Problem, ProblemShapeError
from .rewards import smoothed
from .rollout import evaluate, rollout
from .solver import SCHEMES, DivergenceError, Solution, solve

__all__ = [
    "Problem",
    "ProblemShapeError",
    "smoothed",
    "MixtureBasis",
    "grid",
    "SCHEMES",
    "solve",
    "Solution",
    "DivergenceError",
    "rollout",
    "evaluate",
    "load_policy",
]
