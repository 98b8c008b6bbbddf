"""Time-indexed feedback policies u = q^{-1} b(x)' p_n(x) (eq. 7), saving and loading.

Notation: t: (B,), x: (B, d), u: (B, m); N steps of length dt, weights for n = 0..N.

Time maps to a step index as n = clamp(floor(t / dt + 1e-6), 0, N): t in [t_n, t_{n+1}) uses p_n, and the
tolerance keeps a t_n computed in floating point on its own step. Everything is tensor arithmetic, so the
same mapping survives ``torch.export``.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .basis import MixtureBasis

__all__ = ["FeedbackPolicy", "MixturePolicy", "GradientPolicy", "load_policy"]

_FORMAT = "torchgc.policy/1"


class FeedbackPolicy(nn.Module):
    """Base class: a value-gradient estimate per time step and the control law of eq. 7.

    Subclasses implement ``value_gradient(t, x) -> (B, d)``. ``control_matrix`` is the problem's b(x);
    it must be plain tensor code so that the policy exports.
    """

    def __init__(self, control_matrix: Callable[[Tensor], Tensor], control_cost: Tensor, dt: float, n_steps: int):
        super().__init__()
        self.control_matrix = control_matrix
        self.dt = float(dt)
        self.n_steps = int(n_steps)
        self.register_buffer("control_cost", control_cost)
        self.register_buffer("control_cost_inv", torch.linalg.inv(control_cost).contiguous())

    @property
    def horizon(self) -> float:
        return self.dt * self.n_steps

    def step_index(self, t: Tensor) -> Tensor:
        """(B,) long tensor of step indices for times t: (B,)."""
        return torch.clamp(torch.floor(t / self.dt + 1e-6), 0, self.n_steps).long()

    def value_gradient(self, t: Tensor, x: Tensor) -> Tensor:
        raise NotImplementedError

    def value_gradient_at_step(self, n: int, x: Tensor) -> Tensor:
        """p at step n for every row: the same as ``value_gradient`` at t = n dt; subclasses may do it faster."""
        return self.value_gradient(x.new_full((x.shape[0],), n * self.dt), x)

    def _control_law(self, x: Tensor, p: Tensor) -> Tensor:
        bp = (self.control_matrix(x).mT @ p.unsqueeze(-1)).squeeze(-1)
        return bp @ self.control_cost_inv  # q^{-1} is symmetric

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        """u = q^{-1} b(x)' p(t, x): (B, m)."""
        return self._control_law(x, self.value_gradient(t, x))

    def control_at_step(self, n: int, x: Tensor) -> Tensor:
        """``forward`` at t = n dt for every row (what a simulation on the time grid asks for)."""
        return self._control_law(x, self.value_gradient_at_step(n, x))


class MixturePolicy(FeedbackPolicy):
    """Base of the policies whose model is a MixtureBasis with one weight set per step: their storage, the
    optional domain clamp, and the file format of ``save``/``load_policy``.

    Args:
        basis: the mixture basis.
        weights: (N + 1, ...) one fit per time step t_n = n dt (the shape is the subclass's to check).
        control_matrix, control_cost, dt: as for FeedbackPolicy.
        system: optional ``{"name": ..., "config": {...}}`` naming the system in the registry, stored on
            save so that ``load_policy`` can rebuild b(x) without the caller passing it.
        domain: optional ``(low, high)``, each (d,): the model is evaluated at x clamped to this box, so that
            outside the region it was fitted on it is held at its value on the boundary. The local models
            extrapolate with weights no fit constrains there; on scenario A2 a trajectory that left the box
            grew to 1e137 within 80 steps.
    """

    def __init__(
        self,
        basis: MixtureBasis,
        weights: Tensor,
        control_matrix: Callable[[Tensor], Tensor],
        control_cost: Tensor,
        dt: float,
        system: dict[str, Any] | None = None,
        domain: tuple[Tensor, Tensor] | None = None,
    ):
        self._check(basis, weights)
        super().__init__(control_matrix, control_cost, dt, weights.shape[0] - 1)
        self.basis = basis
        self.system = system
        self.register_buffer("weights", weights)
        self.register_buffer("domain_low", None if domain is None else domain[0])
        self.register_buffer("domain_high", None if domain is None else domain[1])

    @staticmethod
    def _check(basis: MixtureBasis, weights: Tensor) -> None:
        """Raise ValueError unless ``weights`` fit ``basis`` (each subclass's model has its own shape)."""
        raise NotImplementedError

    def _in_domain(self, x: Tensor) -> Tensor:
        if self.domain_low is None:
            return x
        return torch.maximum(torch.minimum(x, self.domain_high), self.domain_low)

    def save(self, path: str | Path) -> None:
        """Write tensors and metadata; reload with ``load_policy`` (the basis degree names the class)."""
        torch.save(
            {
                "format": _FORMAT,
                "centres": self.basis.centres,
                "precision": self.basis.precision,
                "degree": self.basis.degree,
                "truncation": self.basis.truncation,
                "weights": self.weights,
                "control_cost": self.control_cost,
                "dt": self.dt,
                "system": self.system,
                "domain": None if self.domain_low is None else (self.domain_low, self.domain_high),
            },
            path,
        )


class GradientPolicy(MixturePolicy):
    """The gradient-collocation policy: p_n(x) = Phi(x) @ weights[n], weights (N + 1, K, d); the other
    arguments as for MixturePolicy."""

    @staticmethod
    def _check(basis: MixtureBasis, weights: Tensor) -> None:
        if weights.ndim != 3 or weights.shape[1:] != (basis.n_features, basis.dim):
            raise ValueError(
                f"GradientPolicy: weights must have shape (N+1, {basis.n_features}, {basis.dim}), "
                f"got {tuple(weights.shape)}"
            )

    def value_gradient(self, t: Tensor, x: Tensor) -> Tensor:
        """p(t, x): (B, d); with a truncated basis, from each point's window of neighbours only."""
        x, n = self._in_domain(x), self.step_index(t)
        if self.basis.truncated:
            idx, keep = self.basis.neighbourhood(x)
            w = self.weights.reshape(self.n_steps + 1, self.basis.n_centres, -1, self.basis.dim)[n[:, None], idx]
            return torch.einsum("bnl,bnld->bd", self.basis.local_features(x, idx, keep), w)
        return torch.einsum("bk,bkd->bd", self.basis.features(x), self.weights[n])

    def value_gradient_at_step(self, n: int, x: Tensor) -> Tensor:
        # One shared weight matrix instead of a (B, K, d) gather: the rollout's hot path.
        return self.basis(self._in_domain(x), self.weights[min(max(n, 0), self.n_steps)])


def load_policy(
    path: str | Path, control_matrix: Callable[[Tensor], Tensor] | None = None, map_location: Any = None
) -> FeedbackPolicy:
    """Rebuild a GradientPolicy saved by ``GradientPolicy.save`` (or a ValuePolicy, saved in the same format).

    ``control_matrix`` defaults to the saved system's, rebuilt from the system registry.
    """
    state = torch.load(path, map_location=map_location, weights_only=True)
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise ValueError(f"load_policy: {path} is not a torchgc policy file (expected format {_FORMAT!r})")
    if control_matrix is None:
        if state["system"] is None:
            raise ValueError(
                f"load_policy: {path} names no system, so pass control_matrix= (the problem's b(x)) explicitly"
            )
        from .systems import build_problem

        control_matrix = build_problem(
            state["system"]["name"],
            state["system"]["config"],
            dtype=state["weights"].dtype,
            device=state["weights"].device,
        ).control_matrix
    basis = MixtureBasis(state["centres"], state["precision"], state["degree"], state.get("truncation", 0.0))
    cls = GradientPolicy
    if state["degree"] == 2:  # a value model, written by value collocation (imported here: it imports this module)
        from .value_collocation import ValuePolicy as cls
    return cls(
        basis, state["weights"], control_matrix, state["control_cost"], state["dt"], state["system"], state["domain"]
    )
