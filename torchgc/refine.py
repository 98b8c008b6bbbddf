"""Refinement by optimal characteristics: the stage of a solve after the backward pass.

The backward pass gives a global but suboptimal policy. From data starts over the collocation box (never the
evaluation starts), batched iLQR warm-started by that policy and by zero controls, then the neighbour exchange
of torchgc.characteristics, gives locally optimal trajectories that agree across decision boundaries. From
them a global feedback policy:

- ``library``: the trajectory-library policy (torchgc.policy): the nearest kept trajectory, tracked
  with its TV-LQR gains;
- ``gradient``: the same mixture as the backward pass, refitted per time step by ridge least squares to the
  trajectories' costates (torchgc.characteristics.gradient_targets), a GradientPolicy like the backward pass's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import torch
from torch import Tensor

from .basis import MixtureBasis
from .characteristics import (
    Characteristics,
    CharacteristicsSettings,
    Map,
    data_starts,
    gradient_targets,
    optimal_characteristics,
)
from .policy import FeedbackPolicy, GradientPolicy, TrajectoryLibraryPolicy
from .problem import Problem
from .rollout import rollout

__all__ = ["RefineSettings", "Refinement", "refine", "refit_gradient_policy", "POLICIES"]

POLICIES = ("library", "gradient")


@dataclass(frozen=True)
class RefineSettings:
    """Settings of ``refine``.

    Args:
        policy: the global policy made from the trajectories: "library" or "gradient" (the module's docstring).
        ridge: the gradient refit's Tikhonov weight, relative to the mean diagonal of each step's normal matrix.
        also_from_zero: iLQR from zero controls too, beside the warm start by the backward pass, keeping the
            better return per start (zero controls alone where there is no backward pass).
        characteristics: data starts, exchange and iLQR settings (torchgc.characteristics).
    """

    policy: str = "library"
    ridge: float = 1e-10
    also_from_zero: bool = False
    characteristics: CharacteristicsSettings = field(default_factory=CharacteristicsSettings)

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if not self.ridge >= 0:
            raise ValueError(f"ridge must be >= 0, got {self.ridge}")


@dataclass
class Refinement:
    """The outcome of ``refine``: the policy, the trajectories it was made from and the seconds it took."""

    policy: FeedbackPolicy
    characteristics: Characteristics
    seconds: float

    @property
    def rounds(self) -> list[dict[str, float]]:
        return self.characteristics.rounds


def refit_gradient_policy(
    problem: Problem,
    basis: MixtureBasis,
    chars: Characteristics,
    ridge: float = 1e-10,
    domain: tuple[Tensor, Tensor] | None = None,
) -> GradientPolicy:
    """The GradientPolicy whose p_n fits, by ridge least squares over the B trajectories at step n, the targets
    that reproduce their optimal controls (``gradient_targets``): one (K, K) normal matrix per step, all steps'
    solves batched."""
    targets = gradient_targets(problem, chars)  # (N+1, B, d)
    N1 = targets.shape[0]
    weights = targets.new_empty(N1, basis.n_features, basis.dim)
    # Chunks of steps, so that the design (steps, B, K) stays within a few hundred MB.
    per_chunk = max(1, int(2**25 // max(1, chars.states.shape[1] * basis.n_features)))
    eye = torch.eye(basis.n_features, dtype=targets.dtype, device=targets.device)
    for steps in torch.arange(N1, device=targets.device).split(per_chunk):
        x = chars.states[steps]  # (s, B, d)
        Phi = basis.features(x.reshape(-1, basis.dim)).reshape(steps.numel(), x.shape[1], basis.n_features)
        G = Phi.mT @ Phi
        scale = torch.diagonal(G, dim1=-2, dim2=-1).mean(-1)[:, None, None]
        weights[steps] = torch.linalg.solve(G + ridge * scale * eye, Phi.mT @ targets[steps])
    return GradientPolicy(basis, weights, problem.control_matrix, problem.control_cost, problem.dt, domain=domain)


def refine(
    problem: Problem,
    policy: FeedbackPolicy | None,
    basis: MixtureBasis,
    domain: tuple[Tensor, Tensor],
    centres_per_axis: list[int],
    exclude: Tensor,
    settings: RefineSettings | None = None,
    callback: Callable[[dict[str, float]], None] | None = None,
    evaluation: Callable[[FeedbackPolicy], float] | None = None,
    parallel: Map | None = None,
) -> Refinement:
    """Refine ``policy`` (the backward pass's; None where it diverged: zero controls alone) on ``problem``.

    Args:
        basis: the backward pass's basis: its feature count sets the number of data starts (unless
            ``settings.characteristics.data_grid`` does), and the gradient refit uses it.
        domain: the collocation box (low, high), each (d,): the data starts fill it.
        centres_per_axis: the basis's centres per axis: the data grid has the same proportions.
        exclude: (E, d) the evaluation starts, never taken as data starts.
        callback: gets each round's record (torchgc.characteristics) as it is made.
        evaluation: the average reward of a policy (on the evaluation starts, say); when given, every round's
            record also holds ``eval_avg_reward``, the policy made from that round's trajectories, and the
            returned policy is the one the last round's evaluation scored (the trajectories do not change after
            it), so that a caller need not evaluate it again.
        parallel: a map for the iLQR of ``settings.characteristics.tasks`` parts of each batch
            (``torchgc.characteristics.optimal_characteristics``), e.g. Ray tasks.
    """
    settings = settings or RefineSettings()
    begin = time.perf_counter()
    cs = settings.characteristics
    low, high = domain
    if cs.data_grid is None:
        starts, spacing = data_starts(low, high, centres_per_axis, basis.n_features, cs.data_per_feature, exclude)
    elif len(cs.data_grid) != low.shape[0]:
        raise ValueError(f"data_grid must have one count per state axis ({low.shape[0]}), got {list(cs.data_grid)}")
    else:
        starts, spacing = data_starts(low, high, list(cs.data_grid), math.prod(cs.data_grid), 1.0, exclude)
    initial = []
    if policy is not None:
        noise_free = replace(problem, diffusion=None) if problem.stochastic else problem
        initial.append(rollout(noise_free, policy, starts).controls)
    if policy is None or settings.also_from_zero:
        initial.append(starts.new_zeros(problem.n_steps, starts.shape[0], problem.control_dim))

    def make(chars: Characteristics) -> FeedbackPolicy:
        if settings.policy == "library":
            return TrajectoryLibraryPolicy(
                chars.states,
                chars.controls,
                chars.gains,
                chars.values,
                chars.costates,
                spacing,
                problem.control_matrix,
                problem.control_cost,
                problem.dt,
            )
        return refit_gradient_policy(problem, basis, chars, settings.ridge, domain)

    scored: list[FeedbackPolicy] = []  # the policy of the last round, when evaluated

    def on_round(record: dict[str, float], chars: Characteristics) -> None:
        if evaluation is not None:
            scored[:] = [make(chars)]
            record["eval_avg_reward"] = evaluation(scored[0])
        if callback is not None:
            callback(record)

    chars = optimal_characteristics(problem, starts, spacing, initial, cs, on_round, parallel)
    return Refinement(scored[0] if scored else make(chars), chars, time.perf_counter() - begin)
