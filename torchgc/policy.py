"""Time-indexed feedback policies u = q^{-1} b(x)' p_n(x) (eq. 7), saving and loading.

Notation: t: (B,), x: (B, d), u: (B, m); N steps of length dt, weights for n = 0..N.

Time maps to a step index as n = clamp(floor(t / dt + 1e-6), 0, N): t in [t_n, t_{n+1}) uses p_n, and the
tolerance keeps a t_n computed in floating point on its own step. Everything is tensor arithmetic, so the
same mapping survives ``torch.export``.
"""

from __future__ import annotations

import math
import pickle
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from .basis import MixtureBasis

__all__ = ["FeedbackPolicy", "MixturePolicy", "GradientPolicy", "ValuePolicy", "TrajectoryLibraryPolicy", "load_policy"]

_FORMAT = "torchgc.policy/1"
_LIBRARY_FORMAT = "torchgc.trajectory_library/2"


class FeedbackPolicy(nn.Module):
    """Base class: a value-gradient estimate per time step and the control law of eq. 7.

    Subclasses implement ``value_gradient(t, x) -> (B, d)``. ``control_matrix`` is the problem's b(x);
    it must be plain tensor code so that the policy exports.
    """

    def __init__(self, control_matrix: Callable[[Tensor], Tensor], control_cost: Tensor, dt: float, n_steps: int):
        name = type(self).__name__
        if not callable(control_matrix):
            raise TypeError(
                f"{name}: control_matrix must be b(x), a callable (B, d) -> (B, d, m), got {control_matrix!r}"
            )
        if not isinstance(control_cost, Tensor) or not control_cost.is_floating_point():
            raise TypeError(
                f"{name}: control_cost must be a floating-point (m, m) tensor, got {type(control_cost).__name__}"
            )
        if control_cost.ndim != 2 or control_cost.shape[0] != control_cost.shape[1]:
            raise ValueError(f"{name}: control_cost must have shape (m, m), got {tuple(control_cost.shape)}")
        if not math.isfinite(dt) or dt <= 0:
            raise ValueError(f"{name}: dt must be a positive finite number, got {dt}")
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
        self._check_inputs(t, x)
        return self._control_law(x, self.value_gradient(t, x))

    def _check_inputs(self, t: Tensor, x: Tensor) -> None:
        """t: (B,) and x: (B, d) tensors in the policy's dtype and on its device (shape checks only, so the
        check survives torch.export); ValueError naming the argument and the fix otherwise."""
        q = self.control_cost
        for arg, v, ndim in (("t", t, 1), ("x", x, 2)):
            if not isinstance(v, Tensor):
                raise ValueError(f"{type(self).__name__}: {arg} must be a tensor, got {type(v).__name__}")
            if v.ndim != ndim:
                want = "(B,)" if arg == "t" else "(B, d)"
                raise ValueError(f"{type(self).__name__}: {arg} must have shape {want}, got {tuple(v.shape)}")
            if v.dtype != q.dtype or v.device != q.device:
                raise ValueError(
                    f"{type(self).__name__}: {arg} is {v.dtype} on {v.device} but the policy is {q.dtype} on "
                    f"{q.device}; pass {arg}.to(dtype={q.dtype}, device='{q.device}')"
                )
        if t.shape[0] != x.shape[0]:
            raise ValueError(
                f"{type(self).__name__}: t and x need the same batch size B (one time per state), got "
                f"{tuple(t.shape)} and {tuple(x.shape)}"
            )
        dim = self.state_dim
        if dim is not None and x.shape[1] != dim:
            raise ValueError(f"{type(self).__name__}: x must have shape (B, {dim}), got {tuple(x.shape)}")

    @property
    def state_dim(self) -> int | None:
        """d where the policy knows it (its model's), else None."""
        return None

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
            save so that ``torchgc.systems.load_system_policy`` can rebuild b(x).
        domain: optional ``(low, high)``, each (d,): the model is evaluated at x clamped to this box, so that
            outside the region it was fitted on it is held at its value on the boundary (``clamp_to``). The
            local models extrapolate with weights that no fit constrains there.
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
        if not isinstance(basis, MixtureBasis) or not isinstance(weights, Tensor):
            raise TypeError(
                f"{type(self).__name__}: basis must be a MixtureBasis and weights a tensor, got "
                f"{type(basis).__name__} and {type(weights).__name__}"
            )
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

    @property
    def state_dim(self) -> int:
        return self.basis.dim

    def clamp_to(self, low: Tensor | None, high: Tensor | None) -> None:
        """From now on evaluate the model at x clamped to the box [low, high] (each (d,)); None removes it."""
        if (low is None) != (high is None):
            raise ValueError("clamp_to: give both low and high, or neither")
        self.domain_low, self.domain_high = low, high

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


class ValuePolicy(MixturePolicy):
    """The value-collocation policy: v_n(x) = Phi(x) @ weights[n], p = grad v in closed form.

    Args:
        basis: the mixture basis, degree 2.
        weights: (N + 1, K), one fit per time step t_n = n dt.
        control_matrix, control_cost, dt, system, domain: as for MixturePolicy (``domain`` clamps x before the
            model is evaluated, holding v and p at their values on the box's boundary).

    With alpha_k = softmax_k(-(x - mu_k)' S (x - mu_k)) and the local quadratic l_k(x) = c_k + b_k' e + e' Q_k e,
    e = x - mu_k, the gradient is sum_k alpha_k [(s_k - sum_j alpha_j s_j) l_k + b_k + 2 Q_k e] with
    s_k = -2 S e: plain tensor arithmetic, so the policy exports like the gradient policy.
    """

    @staticmethod
    def _check(basis: MixtureBasis, weights: Tensor) -> None:
        if basis.degree != 2 or weights.ndim != 2 or weights.shape[1] != basis.n_features:
            raise ValueError(
                f"ValuePolicy: needs a degree-2 basis and weights of shape (N+1, {basis.n_features}), got degree "
                f"{basis.degree} and weights {tuple(weights.shape)}"
            )

    def __init__(self, basis: MixtureBasis, weights: Tensor, *args: Any, **kwargs: Any):
        super().__init__(basis, weights, *args, **kwargs)
        d = basis.dim
        # pair p = (i, j), i <= j, of the local features -> its symmetric matrix, so that the product
        # coefficient c_p e_i e_j equals e' (c_p pair_matrix[p]) e.
        rows, cols = torch.triu_indices(d, d)
        pair = weights.new_zeros(len(rows), d, d)
        for p, (i, j) in enumerate(zip(rows.tolist(), cols.tolist())):
            pair[p, i, j] += 0.5
            pair[p, j, i] += 0.5
        self.register_buffer("pair_matrix", pair, persistent=False)

    def value(self, t: Tensor, x: Tensor) -> Tensor:
        """v(t, x): (B,)."""
        x = self._in_domain(x)
        return (self.basis.features(x) * self.weights[self.step_index(t)]).sum(-1)

    def value_gradient(self, t: Tensor, x: Tensor) -> Tensor:
        """p(t, x) = grad_x v: (B, d)."""
        x = self._in_domain(x)
        d, k = self.basis.dim, self.basis.n_centres
        w = self.weights[self.step_index(t)].reshape(x.shape[0], k, -1)  # (B, k, L)
        c, b = w[..., 0], w[..., 1 : 1 + d]
        Q = torch.einsum("bkp,pij->bkij", w[..., 1 + d :], self.pair_matrix)
        e = x[:, None, :] - self.basis.centres  # (B, k, d)
        alpha = self.basis.responsibilities(x)  # (B, k)
        s = -2.0 * e @ self.basis.precision  # S is symmetric
        s_bar = torch.einsum("bk,bkd->bd", alpha, s)
        Qe = torch.einsum("bkij,bkj->bki", Q, e)
        local = c + (b * e).sum(-1) + (e * Qe).sum(-1)  # (B, k)
        grad_local = b + 2.0 * Qe
        return torch.einsum("bk,bkd->bd", alpha, (s - s_bar[:, None, :]) * local[..., None] + grad_local)


class TrajectoryLibraryPolicy(FeedbackPolicy):
    """A trajectory library with local feedback (in the spirit of LQR-trees), made by torchgc.refine: at step n
    and state x, the kept trajectory j whose state X_j(n) is nearest to x (in units of the data grid's
    spacing), tracked with its TV-LQR gains, u = U_j(n) + K_j(n) (x - X_j(n)). Near a decision boundary the
    nearest trajectory is the one of x's own side (the exchange of torchgc.characteristics made neighbouring
    trajectories agree wherever they should), so the law switches families where the optimal control does.

    Where several trajectories are equally near (to rounding: an evaluation grid whose points fall on the data
    grid's cell boundaries puts starts exactly between two), distance cannot decide and value does: of those,
    the one whose first-order value model v_j(n) + lambda_j(n)' (x - X_j(n)) (return-to-go and costate,
    torchgc.characteristics) is highest. The lookup is tensor arithmetic, so it exports with torch.export.

    Args:
    states (N+1, J, d), controls (N, J, m), gains (N, J, m, d): the kept trajectories;
    values (N+1, J), costates (N+1, J, d): their returns-to-go and costates;
    spacing (d,): the unit of distance per axis;
    control_matrix, control_cost, dt: as for FeedbackPolicy (b(x) is not used by the law, but kept so
    that the policy is rebuilt like the others); system: as for MixturePolicy.
    """

    def __init__(
        self,
        states: Tensor,
        controls: Tensor,
        gains: Tensor,
        values: Tensor,
        costates: Tensor,
        spacing: Tensor,
        control_matrix: Callable[[Tensor], Tensor],
        control_cost: Tensor,
        dt: float,
        system: dict[str, Any] | None = None,
    ):
        N, J, d = controls.shape[0], states.shape[1], states.shape[2]
        m = controls.shape[-1]
        if (
            states.shape != (N + 1, J, d)
            or controls.shape != (N, J, m)
            or gains.shape != (N, J, m, d)
            or values.shape != (N + 1, J)
            or costates.shape != (N + 1, J, d)
        ):
            raise ValueError(
                "TrajectoryLibraryPolicy: need states (N+1, J, d), controls (N, J, m), gains (N, J, m, d), values "
                f"(N+1, J) and costates (N+1, J, d), got {tuple(states.shape)}, {tuple(controls.shape)}, "
                f"{tuple(gains.shape)}, {tuple(values.shape)}, {tuple(costates.shape)}"
            )
        if spacing.shape != (d,) or not bool((spacing > 0).all()):
            raise ValueError(f"TrajectoryLibraryPolicy: spacing must be ({d},) and positive, got {spacing.tolist()}")
        arrays = dict(states=states, controls=controls, gains=gains, values=values, costates=costates)
        for name, v in arrays.items():
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"TrajectoryLibraryPolicy: {name} has non-finite entries")
        super().__init__(control_matrix, control_cost, dt, N)
        self.system = system
        self.register_buffer("states", states)
        self.register_buffer("controls", controls)
        self.register_buffer("gains", gains)
        self.register_buffer("values", values)
        self.register_buffer("costates", costates)
        self.register_buffer("scale", 1.0 / spacing)
        # The lookup's squared distance |y|^2 - 2 x.y (+ |x|^2, the same for every j) is one matrix product per
        # step, several times faster than differences; in spacing units rounding moves it by ~1e-16 |y|^2.
        scaled = states * self.scale
        self.register_buffer("_scaled", scaled, persistent=False)
        self.register_buffer("_norms", (scaled * scaled).sum(-1), persistent=False)
        # the value model's constant, v_j - lambda_j' X_j: the model at x is this plus lambda_j' x
        self.register_buffer("_offsets", values - (costates * states).sum(-1), persistent=False)

    @property
    def state_dim(self) -> int:
        return self.states.shape[2]

    @property
    def n_trajectories(self) -> int:
        return self.states.shape[1]

    @staticmethod
    def _ties(d2: Tensor, xs: Tensor) -> Tensor:
        """(B, J): the trajectories as near as the nearest to rounding, from d2 = |y|^2 - 2 x.y in spacing units
        and the scaled states xs (B, d) (the rounding of d2 grows with |x|^2)."""
        band = torch.finfo(d2.dtype).eps ** 0.5 * (1.0 + (xs * xs).sum(-1, keepdim=True))
        return d2 <= d2.amin(1, keepdim=True) + band

    def _control(self, n: Tensor | int, j: Tensor, x: Tensor) -> Tensor:
        dx = x - self.states[n, j]
        return self.controls[n, j] + (self.gains[n, j] @ dx.unsqueeze(-1)).squeeze(-1)

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        """u (B, m) for t (B,) and x (B, d)."""
        self._check_inputs(t, x)
        n = self.step_index(t).clamp_max(self.n_steps - 1)  # t = T has no control step; hold the last one
        xs = x * self.scale
        d2 = self._norms[n] - 2.0 * (self._scaled[n] @ xs.unsqueeze(-1)).squeeze(-1)  # (B, J)
        model = self._offsets[n] + (self.costates[n] @ x.unsqueeze(-1)).squeeze(-1)
        j = torch.where(self._ties(d2, xs), model, -torch.inf).argmax(1)
        return self._control(n, j, x)

    def control_at_step(self, n: int, x: Tensor) -> Tensor:
        """``forward`` at t = n dt: one step's library for the whole batch (rollout's hot path); the value models
        are computed for the rows with a tie only."""
        n = min(max(n, 0), self.n_steps - 1)
        xs = x * self.scale
        d2 = torch.addmm(self._norms[n], xs, self._scaled[n].T, alpha=-2.0)
        j = d2.argmin(1)
        ties = self._ties(d2, xs)
        rows = torch.nonzero(ties.sum(1) > 1).squeeze(1)
        if rows.numel():
            model = torch.addmm(self._offsets[n], x[rows], self.costates[n].T)
            j[rows] = torch.where(ties[rows], model, -torch.inf).argmax(1)
        return self._control(n, j, x)

    def save(self, path: str | Path) -> None:
        """Write the library; reload with ``torchgc.load_policy``."""
        torch.save(
            {
                "format": _LIBRARY_FORMAT,
                "states": self.states,
                "controls": self.controls,
                "gains": self.gains,
                "values": self.values,
                "costates": self.costates,
                "spacing": 1.0 / self.scale,
                "control_cost": self.control_cost,
                "dt": self.dt,
                "system": self.system,
            },
            path,
        )

    @classmethod
    def from_state(cls, state: dict[str, Any], control_matrix: Callable[[Tensor], Tensor]) -> TrajectoryLibraryPolicy:
        """The policy ``save`` wrote, from its loaded dictionary (``torchgc.load_policy`` reads the file)."""
        keys = ("states", "controls", "gains", "values", "costates", "spacing", "control_cost", "dt", "system")
        return cls(*(state[k] for k in keys[:6]), control_matrix, *(state[k] for k in keys[6:]))


def load_policy(
    path: str | Path, control_matrix: Callable[[Tensor], Tensor], map_location: Any = None
) -> FeedbackPolicy:
    """Rebuild a policy saved by ``MixturePolicy.save`` or ``TrajectoryLibraryPolicy.save``: a GradientPolicy,
    a ValuePolicy for a degree-2 basis, or a TrajectoryLibraryPolicy. ``control_matrix`` is the problem's b(x)
    (``torchgc.systems.load_system_policy`` rebuilds it from the system the file names)."""
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except (OSError, RuntimeError, EOFError, pickle.UnpicklingError) as e:
        raise ValueError(f"load_policy: cannot read {path} (missing, truncated or not a torch file: {e})") from None
    if isinstance(state, dict) and state.get("format") == _LIBRARY_FORMAT:
        return TrajectoryLibraryPolicy.from_state(state, control_matrix)
    if isinstance(state, dict) and str(state.get("format", "")).startswith(_LIBRARY_FORMAT.rsplit("/", 1)[0]):
        raise ValueError(
            f"load_policy: {path} is a trajectory library of format {state['format']!r}, written before the "
            f"libraries held their trajectories' values ({_LIBRARY_FORMAT!r}); run train.py on its config again"
        )
    if not isinstance(state, dict) or state.get("format") != _FORMAT:
        raise ValueError(f"load_policy: {path} is not a torchgc policy file (expected format {_FORMAT!r})")
    basis = MixtureBasis(state["centres"], state["precision"], state["degree"], state.get("truncation", 0.0))
    cls = ValuePolicy if state["degree"] == 2 else GradientPolicy
    return cls(
        basis, state["weights"], control_matrix, state["control_cost"], state["dt"], state["system"], state["domain"]
    )
