"""Euler / Euler-Maruyama simulation of any feedback controller, and the average-reward metric (docs/method.md §5).

A controller is any callable ``(t: (B,), x: (B, d)) -> u: (B, m)``: a policy module, a baseline, a lambda.

    x_{n+1} = x_n + dt (a(x_n) + b(x_n) u_n) [+ c(x_n) sqrt(dt) xi_n],   xi_n ~ N(0, I_k)
    return  = sum_{n<N} e^{-t_n/tau} dt (g(t_n, x_n) - 1/2 u_n' q u_n) + e^{-T/tau} g_T(x_N)
    average reward = mean over starts of the (Monte-Carlo mean) return
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import torch
from torch import Tensor

from .derivatives import by_rows
from .policy import FeedbackPolicy
from .problem import Problem, time_grid

__all__ = ["Trajectories", "Evaluation", "rollout", "evaluate"]

Controller = Callable[[Tensor, Tensor], Tensor]


@dataclass
class Trajectories:
    """states: (N+1, B, d); controls: (N, B, m); returns: (B,)."""

    states: Tensor
    controls: Tensor
    returns: Tensor


@dataclass
class Evaluation:
    """The metric over a grid of starts.

    ``returns`` is (S, B) for S Monte-Carlo draws (S = 1 when deterministic) and B starts; trajectories are
    ordered draw-major, so the draw s of start b is column ``s * B + b``.
    """

    avg_reward: float
    stderr: float
    returns: Tensor
    trajectories: Trajectories
    seconds: float

    @property
    def final_states(self) -> Tensor:
        return self.trajectories.states[-1]

    def outside_fraction(self, low: Tensor, high: Tensor) -> float:
        """The share of the trajectories' states (every step, draw and start) with a coordinate outside the box
        [low, high] (each (d,)): where a policy fitted or gridded on that box is extrapolated."""
        states = self.trajectories.states
        low, high = low.to(states), high.to(states)
        return float(((states < low) | (states > high)).any(-1).to(states.dtype).mean())


def _check_inputs(caller: str, problem: Problem, controller: Controller, starts: Tensor) -> None:
    """TypeError or ValueError naming the argument unless ``problem`` is a Problem, ``controller`` a callable
    and ``starts`` a non-empty, finite (B, d) tensor in the problem's dtype and on its device."""
    if not isinstance(problem, Problem):
        raise TypeError(f"{caller}: problem must be a torchgc.Problem, got {type(problem).__name__}")
    if not callable(controller):
        raise TypeError(
            f"{caller}: controller must be a callable (t: (B,), x: (B, d)) -> u: (B, m), got {controller!r}"
        )
    d = problem.state_dim
    if not isinstance(starts, Tensor):
        raise TypeError(f"{caller}: starts must be a (B, {d}) tensor, got {type(starts).__name__}")
    if starts.ndim != 2 or starts.shape[1] != d or starts.shape[0] == 0:
        raise ValueError(f"{caller}: starts must have shape (B, {d}) with B >= 1, got {tuple(starts.shape)}")
    if starts.dtype != problem.dtype or starts.device != problem.device:
        raise TypeError(
            f"{caller}: starts are {starts.dtype} on {starts.device} but the problem is {problem.dtype} on "
            f"{problem.device}; pass starts.to(dtype={problem.dtype}, device='{problem.device}')"
        )
    if not torch.isfinite(starts).all():
        bad = int((~torch.isfinite(starts)).any(1).sum())
        raise ValueError(f"{caller}: starts must be finite; {bad} of its {starts.shape[0]} rows hold NaN or inf")


def rollout(
    problem: Problem,
    controller: Controller,
    starts: Tensor,
    generator: torch.Generator | None = None,
) -> Trajectories:
    """Simulate ``controller`` from each row of ``starts`` (B, d) over the problem's horizon.

    With a stochastic problem, ``generator`` seeds the Brownian increments (required, so runs repeat).
    """
    _check_inputs("rollout", problem, controller, starts)
    if generator is not None and not isinstance(generator, torch.Generator):
        raise TypeError(f"rollout: generator must be a torch.Generator or None, got {type(generator).__name__}")
    if problem.stochastic and generator is None:
        raise ValueError("rollout: the problem is stochastic; pass a seeded torch.Generator")
    if problem.n_goals > 1:
        raise ValueError(f"rollout: the problem has {problem.n_goals} goals; roll out one with problem.for_goal(g)")
    N, dt = problem.n_steps, problem.dt
    B = starts.shape[0]
    states = starts.new_empty(N + 1, B, problem.state_dim)
    controls = starts.new_empty(N, B, problem.control_dim)
    x = states[0] = starts
    sqrt_dt = math.sqrt(dt)
    for n in range(N):
        # A FeedbackPolicy computes the same control on the time grid without a per-row weight gather.
        if isinstance(controller, FeedbackPolicy):
            u = controller.control_at_step(n, x)
        else:
            u = controller(starts.new_full((B,), n * dt), x)
        if u.shape != (B, problem.control_dim):
            raise ValueError(
                f"rollout: the controller returned shape {tuple(u.shape)}, expected ({B}, {problem.control_dim})"
            )
        dx = problem.drift(x) + (problem.control_matrix(x) @ u.unsqueeze(-1)).squeeze(-1)
        x = x + dt * dx
        if problem.stochastic:
            c = problem.diffusion(states[n])
            xi = torch.randn(B, c.shape[-1], 1, generator=generator, dtype=x.dtype, device=x.device)
            x = x + sqrt_dt * (c @ xi).squeeze(-1)
        states[n + 1] = x
        controls[n] = u
    # The running rewards of all steps in one batched call, after the loop (the controller never sees them): a
    # reward with a fixed cost per call (an arm's forward kinematics) pays it per chunk instead of per step.
    times = time_grid(problem)[:-1].repeat_interleave(B)
    rates = by_rows(problem.reward_rate, times, states[:N].reshape(N * B, -1), controls.reshape(N * B, -1))
    running = (problem.discount_factor(times) * dt * rates).reshape(N, B).sum(0)
    tT = starts.new_full((B,), problem.horizon)
    return Trajectories(
        states=states, controls=controls, returns=running + problem.discount_factor(tT) * problem.terminal_reward(x)
    )


@torch.no_grad()
def evaluate(
    problem: Problem,
    controller: Controller,
    starts: Tensor,
    samples: int = 1,
    seed: int = 0,
) -> Evaluation:
    """The average reward of ``controller`` over ``starts`` (B, d), with ``samples`` seeded Monte-Carlo draws
    per start for a stochastic problem (ignored, 1, for a deterministic one).

    ``stderr`` is the standard error of the average over the draws (0 for a deterministic problem).
    """
    _check_inputs("evaluate", problem, controller, starts)
    for name, value, low in (("samples", samples, 1), ("seed", seed, 0)):
        if isinstance(value, bool) or not isinstance(value, int):
            raise TypeError(f"evaluate: {name} must be an int, got {type(value).__name__} {value!r}")
        if value < low:
            raise ValueError(f"evaluate: {name} must be >= {low}, got {value}")
    S = samples if problem.stochastic else 1
    begin = time.perf_counter()
    generator = None
    if problem.stochastic:
        generator = torch.Generator(device=starts.device).manual_seed(seed)
    traj = rollout(problem, controller, starts.repeat(S, 1), generator)
    returns = traj.returns.reshape(S, starts.shape[0])
    avg = float(returns.mean())
    stderr = 0.0
    if S > 1:
        # The starts are fixed; the draws are the only randomness: var of the mean of per-start means.
        stderr = float(torch.sqrt(returns.var(dim=0, unbiased=True).mean() / (S * starts.shape[0])))
    return Evaluation(avg, stderr, returns, traj, time.perf_counter() - begin)
