"""torchgc: optimal feedback control by gradient collocation of the Hamilton-Jacobi-Bellman equation."""

from .basis import MixtureBasis, grid
from .derivatives import jet
from .policy import FeedbackPolicy, GradientPolicy, load_policy
from .problem import Problem, ProblemShapeError
from .rollout import Evaluation, Trajectories, evaluate, rollout
from .solver import DivergenceError, Solution, SolverSettings, solve

__all__ = [
    "Problem",
    "ProblemShapeError",
    "MixtureBasis",
    "grid",
    "jet",
    "SolverSettings",
    "Solution",
    "DivergenceError",
    "solve",
    "FeedbackPolicy",
    "GradientPolicy",
    "load_policy",
    "Trajectories",
    "Evaluation",
    "rollout",
    "evaluate",
]
