"""The artificial potential field, the paper's baseline (docs/method.md §5), and its vectorised weight search.

Notation (problem.py for the problem's):

    w_o, w_g   obstacle and goal weights; the search grids hold n_o and n_g values, P = n_o * n_g pairs
    B          start states, S Monte-Carlo draws per start (1 for a deterministic problem)
    u(t, x) = grad_x( w_o g_t(x) + w_g g_T(x) )                  (B, d): a velocity, for kinematic systems

The search simulates every pair from every start with the same simulator and metric as every other method
(rollout.py). Rows are pair-major: row r holds pair r // (S B). They are simulated in chunks of whole pairs,
``max_rows`` rows at a time: chunks of a few thousand rows keep their per-step tensors in the CPU cache,
where one batch of all P * S * B rows does not, and is slower per row. The chunks are independent
(a stochastic problem draws each chunk's noise from its own generator, seeded by ``seed`` and the chunk's
first pair), so ``map_chunks`` may run them in parallel, e.g. as Ray tasks (experiment.tasks.map_runs),
with the same numbers as in one process.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from ..problem import Problem
from ..rollout import Evaluation, evaluate, rollout

__all__ = ["PotentialField", "PotentialFieldSearch", "search", "weight_grid"]


def weight_grid(low: int, high: int, per_decade: int, zero: bool = False, dtype=torch.float64, device=None) -> Tensor:
    """{10^(k / per_decade): k = low..high}, with 0 first when ``zero``: the grids of docs/scenarios.md."""
    if high < low or per_decade < 1:
        raise ValueError(f"weight_grid: need low <= high and per_decade >= 1, got {low}, {high}, {per_decade}")
    k = torch.arange(low, high + 1, dtype=dtype, device=device)
    powers = 10.0 ** (k / per_decade)
    return torch.cat([powers.new_zeros(1), powers]) if zero else powers


class PotentialField:
    """The controller u = grad_x(w_o g_t(x) + w_g g_T(x)).

    Args:
        problem: a kinematic problem (b(x) = I), so that a gradient of the rewards is a control.
        obstacle_weight, goal_weight: floats, or (B,) tensors with one weight per row of the states the
            controller will see (the vectorised search).
    """

    def __init__(self, problem: Problem, obstacle_weight: float | Tensor, goal_weight: float | Tensor):
        self.problem = problem
        self.obstacle_weight = obstacle_weight
        self.goal_weight = goal_weight

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        grad_g, grad_g_T = self.problem.reward_gradients(t, x)
        f = dict(dtype=x.dtype, device=x.device)
        w_o, w_g = (torch.as_tensor(w, **f)[..., None] for w in (self.obstacle_weight, self.goal_weight))
        return w_o * grad_g + w_g * grad_g_T


@dataclass
class PotentialFieldSearch:
    """The grid search's result.

    ``avg_rewards[i, j]`` is the average reward of (obstacle_weights[i], goal_weights[j]); ``evaluation`` is the
    winner's, re-run by ``evaluate`` over the starts alone (with its trajectories, for figures).
    """

    obstacle_weights: Tensor
    goal_weights: Tensor
    avg_rewards: Tensor
    obstacle_weight: float
    goal_weight: float
    evaluation: Evaluation
    controller: PotentialField
    search_seconds: float

    @property
    def avg_reward(self) -> float:
        return self.evaluation.avg_reward


def _serial(fn: Callable, items: list) -> list:
    return [fn(item) for item in items]


def check_kinematic(problem: Problem, states: Tensor) -> None:
    """Raise unless b(x) = I at ``states``: a potential field's gradient is a velocity command."""
    b = problem.control_matrix(states)
    eye = torch.eye(problem.state_dim, dtype=b.dtype, device=b.device)
    if b.shape[-2:] != eye.shape or not torch.allclose(b, eye.expand_as(b)):
        raise ValueError(
            f"potential field: {problem.name} is not kinematic (b(x) must be the {problem.state_dim}x"
            f"{problem.state_dim} identity, got shape {tuple(b.shape[1:])}); u = grad(w_o g + w_g g_T) is a velocity"
        )


@torch.no_grad()
def _chunk_averages(chunk: tuple[Problem, Tensor, Tensor, Tensor, int | None]) -> Tensor:
    """Average returns (k,) of k weight pairs (w_o, w_g each (k,)) over the rows of ``block`` (the S * B rows of
    one pair); a stochastic problem's noise seeded by the last entry."""
    problem, block, w_o, w_g, seed = chunk
    rows, k = block.shape[0], len(w_o)
    generator = None if seed is None else torch.Generator(device=block.device).manual_seed(seed)
    controller = PotentialField(problem, w_o.repeat_interleave(rows), w_g.repeat_interleave(rows))
    returns = rollout(problem, controller, block.repeat(k, 1), generator).returns
    return returns.reshape(k, rows).mean(dim=1)


@torch.no_grad()
def search(
    problem: Problem,
    starts: Tensor,
    obstacle_weights: Tensor,
    goal_weights: Tensor,
    samples: int = 1,
    seed: int = 0,
    max_rows: int = 4096,
    evaluation_samples: int | None = None,
    map_chunks: Callable[[Callable, list], list] | None = None,
) -> PotentialFieldSearch:
    """Evaluate u = grad(w_o g + w_g g_T) for every pair of the two weight grids from every start; return the best.

    Args:
        problem: a kinematic problem.
        starts: (B, d) start states.
        obstacle_weights: (n_o,) values of w_o; goal_weights: (n_g,) values of w_g.
        samples, seed: Monte-Carlo draws per start in the search and their seed, for a stochastic problem.
        max_rows: rows simulated at once (at least one pair's S * B rows).
        evaluation_samples: draws per start for the winner's reported evaluation (default: ``samples``); the
            search costs P times an evaluation, so it may use fewer draws than the reported number.
        map_chunks: ``map_chunks(fn, chunks) -> [fn(c) for c in chunks]``, run in any order or in parallel
            (``functools.partial(experiment.tasks.map_runs, use_ray=None)`` makes each chunk a Ray task);
            None: one chunk after another here.
    """
    if obstacle_weights.ndim != 1 or goal_weights.ndim != 1 or not len(obstacle_weights) or not len(goal_weights):
        raise ValueError("potential field search: the weight grids must be non-empty 1-D tensors")
    check_kinematic(problem, starts)
    begin = time.perf_counter()
    f = dict(dtype=starts.dtype, device=starts.device)
    w_o, w_g = torch.meshgrid(obstacle_weights.to(**f), goal_weights.to(**f), indexing="ij")
    w_o, w_g = w_o.reshape(-1), w_g.reshape(-1)
    S = samples if problem.stochastic else 1
    block = starts.repeat(S, 1)  # the S * B rows of one pair, draw-major as in evaluate
    rows = block.shape[0]
    per_chunk = max(1, max_rows // rows)
    chunks = [
        (problem, block, w_o[i : i + per_chunk], w_g[i : i + per_chunk], seed + i if problem.stochastic else None)
        for i in range(0, len(w_o), per_chunk)
    ]
    averages = (map_chunks or _serial)(_chunk_averages, chunks)
    avg = torch.cat(averages).reshape(len(obstacle_weights), len(goal_weights))
    best = int(torch.argmax(torch.nan_to_num(avg, nan=-torch.inf)))
    i, j = divmod(best, len(goal_weights))
    winner = PotentialField(problem, float(obstacle_weights[i]), float(goal_weights[j]))
    search_seconds = time.perf_counter() - begin
    return PotentialFieldSearch(
        obstacle_weights=obstacle_weights,
        goal_weights=goal_weights,
        avg_rewards=avg,
        obstacle_weight=winner.obstacle_weight,
        goal_weight=winner.goal_weight,
        evaluation=evaluate(problem, winner, starts, evaluation_samples or samples, seed),
        controller=winner,
        search_seconds=search_seconds,
    )
