"""A trajectory-library policy (in the spirit of LQR-trees): optimal trajectories with their TV-LQR gains.

At step n and state x the policy takes the kept trajectory j whose state X_j(n) is nearest to x, distances
measured in units of the data grid's spacing, and tracks it:

    u = U_j(n) + K_j(n) (x - X_j(n)).

Near a decision boundary the nearest trajectory is the one on x's own side of it (the exchange of
torchgc.characteristics made neighbouring trajectories agree wherever they should), so the law switches
families where the optimal control does. Everything is tensor arithmetic, so it exports with torch.export.
"""

from __future__ import annotations

import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from .policy import FeedbackPolicy

__all__ = ["TrajectoryLibraryPolicy", "load_library_policy"]

FORMAT = "torchgc.trajectory_library/1"


class TrajectoryLibraryPolicy(FeedbackPolicy):
    """Args:
    states (N+1, J, d), controls (N, J, m), gains (N, J, m, d): the kept trajectories;
    spacing (d,): the unit of distance per axis;
    control_matrix, control_cost, dt: as for FeedbackPolicy (b(x) is not used by the law, but kept so
    that the policy is rebuilt like the others); system: as for MixturePolicy.
    """

    def __init__(
        self,
        states: Tensor,
        controls: Tensor,
        gains: Tensor,
        spacing: Tensor,
        control_matrix: Callable[[Tensor], Tensor],
        control_cost: Tensor,
        dt: float,
        system: dict[str, Any] | None = None,
    ):
        N, J, d = controls.shape[0], states.shape[1], states.shape[2]
        m = controls.shape[-1]
        if states.shape != (N + 1, J, d) or controls.shape != (N, J, m) or gains.shape != (N, J, m, d):
            raise ValueError(
                "TrajectoryLibraryPolicy: need states (N+1, J, d), controls (N, J, m) and gains (N, J, m, d), got "
                f"{tuple(states.shape)}, {tuple(controls.shape)}, {tuple(gains.shape)}"
            )
        if spacing.shape != (d,) or not bool((spacing > 0).all()):
            raise ValueError(f"TrajectoryLibraryPolicy: spacing must be ({d},) and positive, got {spacing.tolist()}")
        for name, v in (("states", states), ("controls", controls), ("gains", gains)):
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"TrajectoryLibraryPolicy: {name} has non-finite entries")
        super().__init__(control_matrix, control_cost, dt, N)
        self.system = system
        self.register_buffer("scaled_states", states / spacing)  # (N+1, J, d) in spacing units
        self.register_buffer("states", states)
        self.register_buffer("controls", controls)
        self.register_buffer("gains", gains)
        self.register_buffer("scale", 1.0 / spacing)

    @property
    def state_dim(self) -> int:
        return self.states.shape[2]

    @property
    def n_trajectories(self) -> int:
        return self.states.shape[1]

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        """u (B, m) for t (B,) and x (B, d)."""
        self._check_inputs(t, x)
        n = self.step_index(t).clamp_max(self.n_steps - 1)  # t = T has no control step; hold the last one
        dist = ((self.scaled_states[n] - (x * self.scale)[:, None, :]) ** 2).sum(-1)  # (B, J)
        j = dist.argmin(1)
        dx = x - self.states[n, j]
        return self.controls[n, j] + (self.gains[n, j] @ dx.unsqueeze(-1)).squeeze(-1)

    def control_at_step(self, n: int, x: Tensor) -> Tensor:
        """``forward`` at t = n dt: one step's library for the whole batch (rollout's hot path)."""
        n = min(max(n, 0), self.n_steps - 1)
        j = torch.cdist(x * self.scale, self.scaled_states[n]).argmin(1)
        dx = x - self.states[n, j]
        return self.controls[n, j] + (self.gains[n, j] @ dx.unsqueeze(-1)).squeeze(-1)

    def save(self, path: str | Path) -> None:
        """Write the library; reload with ``torchgc.load_policy`` (or ``load_library_policy``)."""
        torch.save(
            {
                "format": FORMAT,
                "states": self.states,
                "controls": self.controls,
                "gains": self.gains,
                "spacing": 1.0 / self.scale,
                "control_cost": self.control_cost,
                "dt": self.dt,
                "system": self.system,
            },
            path,
        )


def load_library_policy(
    path: str | Path, control_matrix: Callable[[Tensor], Tensor], map_location: Any = None
) -> TrajectoryLibraryPolicy:
    """Rebuild a policy saved by ``TrajectoryLibraryPolicy.save``."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise ValueError(
            f"load_library_policy: cannot read {path} (missing, truncated or not a torch file: {e})"
        ) from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise ValueError(f"load_library_policy: {path} is not a trajectory-library file (format {FORMAT!r})")
    return TrajectoryLibraryPolicy(
        state["states"],
        state["controls"],
        state["gains"],
        state["spacing"],
        control_matrix,
        state["control_cost"],
        state["dt"],
        state["system"],
    )
