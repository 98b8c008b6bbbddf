"""torchgc: optimal feedback control by gradient collocation of the Hamilton-Jacobi-Bellman equation."""

from .basis import MixtureBasis, grid
from .derivatives import jet
from .policy import FeedbackPolicy, GradientPolicy, ValuePolicy, load_policy
from .problem import Problem, ProblemShapeError
from .rewards import smoothed
from .rollout import Evaluation, Trajectories, evaluate, rollout
from .solver import SOLVERS, DivergenceError, Solution, SolverSettings, clamp_hessian, solve

__all__ = [
    "Problem",
    "ProblemShapeError",
    "smoothed",
    "MixtureBasis",
    "grid",
    "jet",
    "SolverSettings",
    "Solution",
    "DivergenceError",
    "SOLVERS",
    "solve",
    "clamp_hessian",
    "FeedbackPolicy",
    "GradientPolicy",
    "ValuePolicy",
    "load_policy",
    "Trajectories",
    "Evaluation",
    "rollout",
    "evaluate",
]
