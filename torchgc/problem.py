"""The control-affine stochastic optimal control problem (paper eqs. 1-6) and its shape contract.

Notation, used throughout torchgc (each letter means one thing):

    B      batch size (any number of states evaluated at once)
    d      state dimension            x: (B, d)
    m      control dimension          u: (B, m)
    k      noise dimension
    t      time, a (B,) tensor (one time per row), in [0, horizon]
    N, n   the number of time steps N = horizon / dt, and a step index n (t_n = n dt)
    C      kernel centres mu: (C, d);  L local features per centre;  K = C L basis functions (basis.py)
    P      collocation points X: (P, d);  W_n weights at t_n: (K, d) for p, (K,) for v
    p      the value gradient grad_x v; p0, p1, p2, p3: p and its x-derivatives at the points
    a, M, D  the drift a(x), M = b q^{-1} b' and D = c c' (a0, a1, ...: their x-derivatives)

    dx = a(x) dt + b(x) u dt + c(x) dB
    r_t(x, u) = g_t(x) - 1/2 u' q u
    maximise  E[ sum_n e^{-t_n/tau} r(x_n, u_n) dt + e^{-T/tau} g_T(x_N) ]

    drift           a(x):    (B, d)    -> (B, d)
    control_matrix  b(x):    (B, d)    -> (B, d, m)
    diffusion       c(x):    (B, d)    -> (B, d, k)   (optional)
    state_reward    g_t(x):  (B,),(B,d)-> (B,)
    terminal_reward g_T(x):  (B, d)    -> (B,), or (B, G) for G goals solved at once (n_goals = G)
    control_cost    q:       (m, m) symmetric positive definite

Every callable is batched over rows and row-independent: row b of the output depends on row b of the input
only. That is what lets torchgc take per-row derivatives of them with forward-mode ``torch.func.jvp``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import torch
from torch import Tensor

from .derivatives import hessian_of

__all__ = ["Problem", "ProblemShapeError"]


class ProblemShapeError(ValueError):
    """A problem argument, or what a problem callable returned, has the wrong shape, dtype, device or value.

    ``argument`` names the offending argument of Problem (``"dt"``, ``"control_cost"``, ...) when the error
    is in one, else None.
    """

    def __init__(self, message: str, argument: str | None = None):
        super().__init__(message)
        self.argument = argument


@dataclasses.dataclass(frozen=True)
class Problem:
    """A finite-horizon, control-affine diffusion with quadratic control cost.

    Args:
        state_dim: d.
        drift: a(x), ``(B, d) -> (B, d)``.
        control_matrix: b(x), ``(B, d) -> (B, d, m)``.
        control_cost: q, an ``(m, m)`` SPD tensor; its dtype and device are the problem's.
        state_reward: g_t(x), ``(t: (B,), x: (B, d)) -> (B,)``.
        terminal_reward: g_T(x), ``(B, d) -> (B,)``.
        horizon: T in seconds.
        dt: the time step; ``horizon / dt`` must be an integer.
        diffusion: c(x), ``(B, d) -> (B, d, k)``, or None for a deterministic system.
        discount: the discount time constant tau, or None for no discounting.
        reward_depends_on_time: True when g_t changes with t (moving obstacles). When False the solver
            evaluates g once; ``check`` verifies the claim.
        state_reward_gradient, terminal_reward_gradient: optional closed forms of grad_x g_t(x) and
            grad_x g_T(x), ``(B,),(B, d) -> (B, d)`` and ``(B, d) -> (B, d)``, for controllers that need them
            at every step (``reward_gradients``) and for the solvers' reward derivatives at the collocation
            points; reverse (or forward) mode when None. ``check`` compares them with reverse mode.
        state_reward_derivatives: optional closed form of grad_x g_t(x) and its Hessian in one call,
            ``(B,),(B, d) -> ((B, d), (B, d, d))``, for iLQR, which needs both at every step (one call shares
            their work: an arm's forward kinematics and obstacle bumps); the gradient and central differences
            of it when None. ``check`` compares the gradient with reverse mode and the Hessian with those
            differences.
        name: for messages and logs.
        n_goals: G > 1 when ``terminal_reward`` returns (B, G): G problems that differ only in their terminal
            reward (goals), solved in one backward pass that shares the design and its factorisation
            (``torchgc.solve`` then returns one policy per goal). ``for_goal(g)`` is goal g's own problem.
    """

    state_dim: int
    drift: Callable[[Tensor], Tensor]
    control_matrix: Callable[[Tensor], Tensor]
    control_cost: Tensor
    state_reward: Callable[[Tensor, Tensor], Tensor]
    terminal_reward: Callable[[Tensor], Tensor]
    horizon: float
    dt: float
    diffusion: Callable[[Tensor], Tensor] | None = None
    discount: float | None = None
    reward_depends_on_time: bool = False
    state_reward_gradient: Callable[[Tensor, Tensor], Tensor] | None = None
    terminal_reward_gradient: Callable[[Tensor], Tensor] | None = None
    state_reward_derivatives: Callable[[Tensor, Tensor], tuple[Tensor, Tensor]] | None = None
    name: str = "problem"
    n_goals: int = 1

    def __post_init__(self) -> None:
        q = self.control_cost
        if not isinstance(q, Tensor) or not q.is_floating_point():
            raise ProblemShapeError(
                f"{self.name}: control_cost q must be a floating-point (m, m) tensor, got {type(q).__name__}"
                + (f" of {q.dtype}" if isinstance(q, Tensor) else ""),
                "control_cost",
            )
        if q.ndim != 2 or q.shape[0] != q.shape[1]:
            raise ProblemShapeError(
                f"{self.name}: control_cost q must be a square (m, m) tensor, got {tuple(q.shape)}", "control_cost"
            )
        if not torch.isfinite(q).all() or not torch.allclose(q, q.mT):
            raise ProblemShapeError(f"{self.name}: control_cost q must be finite and symmetric", "control_cost")
        if torch.linalg.eigvalsh(q).min() <= 0:
            raise ProblemShapeError(f"{self.name}: control_cost q must be positive definite", "control_cost")
        if isinstance(self.state_dim, bool) or not isinstance(self.state_dim, int) or self.state_dim < 1:
            raise ProblemShapeError(
                f"{self.name}: state_dim must be a positive int, got {self.state_dim!r}", "state_dim"
            )
        for arg in ("horizon", "dt"):
            value = getattr(self, arg)
            if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
                raise ProblemShapeError(f"{self.name}: {arg} must be a positive finite number, got {value!r}", arg)
        n = self.horizon / self.dt
        if abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ProblemShapeError(
                f"{self.name}: horizon / dt must be an integer, got {self.horizon} / {self.dt} = {n}", "dt"
            )
        tau = self.discount
        if tau is not None and (not isinstance(tau, (int, float)) or not math.isfinite(tau) or tau <= 0):
            raise ProblemShapeError(
                f"{self.name}: discount tau must be positive and finite or None, got {tau!r}", "discount"
            )
        if self.n_goals < 1 or (self.n_goals > 1 and self.terminal_reward_gradient is not None):
            raise ProblemShapeError(
                f"{self.name}: n_goals must be >= 1 (got {self.n_goals}), and a problem with several goals takes "
                "no terminal_reward_gradient",
                "n_goals",
            )

    def for_goal(self, g: int) -> Problem:
        """Goal g's own problem (its terminal reward the g-th column), for evaluating its policy."""
        if not 0 <= g < self.n_goals:
            raise ValueError(f"{self.name}: goal index must be in [0, {self.n_goals}), got {g}")
        if self.n_goals == 1:
            return self
        rewards = self.terminal_reward
        return dataclasses.replace(
            self, terminal_reward=lambda x: rewards(x)[:, g], n_goals=1, name=f"{self.name} (goal {g})"
        )

    @property
    def control_dim(self) -> int:
        return self.control_cost.shape[0]

    @property
    def n_steps(self) -> int:
        return round(self.horizon / self.dt)

    @property
    def dtype(self) -> torch.dtype:
        return self.control_cost.dtype

    @property
    def device(self) -> torch.device:
        return self.control_cost.device

    @property
    def stochastic(self) -> bool:
        return self.diffusion is not None

    def discount_factor(self, t: Tensor) -> Tensor:
        """e^{-t/tau}, or ones without discounting."""
        if self.discount is None:
            return torch.ones_like(t)
        return torch.exp(-t / self.discount)

    def control(self, x: Tensor, value_gradient: Tensor) -> Tensor:
        """The optimal control of eq. 7, u = q^{-1} b(x)' p, for x, p of shape (B, d); returns (B, m)."""
        bp = (self.control_matrix(x).mT @ value_gradient.unsqueeze(-1)).squeeze(-1)
        return bp @ torch.linalg.inv(self.control_cost)  # q is symmetric, so q^{-1} bp = bp q^{-1}

    def reward_rate(self, t: Tensor, x: Tensor, u: Tensor) -> Tensor:
        """r_t(x, u) = g_t(x) - 1/2 u' q u, shape (B,)."""
        return self.state_reward(t, x) - 0.5 * ((u @ self.control_cost) * u).sum(-1)

    def reward_gradients(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor]:
        """grad_x g_t(x) and grad_x g_T(x), each (B, d)."""
        return self.state_reward_grad(t, x), self.terminal_reward_grad(x)

    def state_reward_grad(self, t: Tensor, x: Tensor) -> Tensor:
        """grad_x g_t(x), (B, d): the closed form where given, else reverse mode."""
        if self.state_reward_gradient is not None:
            return self.state_reward_gradient(t, x)
        return _row_gradient(lambda y: self.state_reward(t, y), x)

    def state_reward_grad_hess(self, t: Tensor, x: Tensor) -> tuple[Tensor, Tensor | None]:
        """grad_x g_t(x), (B, d), and its closed-form Hessian, (B, d, d), or None where the problem has none."""
        if self.state_reward_derivatives is not None:
            return self.state_reward_derivatives(t, x)
        return self.state_reward_grad(t, x), None

    def terminal_reward_grad(self, x: Tensor) -> Tensor:
        """grad_x g_T(x), (B, d): the closed form where given, else reverse mode."""
        if self.terminal_reward_gradient is not None:
            return self.terminal_reward_gradient(x)
        return _row_gradient(self.terminal_reward, x)

    def check(self, x: Tensor) -> None:
        """Evaluate every callable on the batch ``x`` and raise ProblemShapeError naming the first callable
        whose output has the wrong shape, dtype or device, or is not finite."""
        if x.ndim != 2 or x.shape[1] != self.state_dim:
            raise ProblemShapeError(f"{self.name}: states must have shape (B, {self.state_dim}), got {tuple(x.shape)}")
        if x.dtype != self.dtype or x.device != self.device:
            raise ProblemShapeError(
                f"{self.name}: states are {x.dtype} on {x.device} but control_cost q is {self.dtype} on "
                f"{self.device}; build the problem and the grid with the same dtype and device"
            )
        B, d, m = x.shape[0], self.state_dim, self.control_dim
        t0 = torch.zeros(B, dtype=x.dtype, device=x.device)
        outputs = {
            "drift": (self.drift(x), (B, d)),
            "control_matrix": (self.control_matrix(x), (B, d, m)),
            "state_reward": (self.state_reward(t0, x), (B,)),
            "terminal_reward": (self.terminal_reward(x), (B,) if self.n_goals == 1 else (B, self.n_goals)),
        }
        if self.diffusion is not None:
            c = self.diffusion(x)
            k = c.shape[-1] if c.ndim == 3 else -1
            outputs["diffusion"] = (c, (B, d, k))
        for fn, (out, shape) in outputs.items():
            if not isinstance(out, Tensor):
                raise ProblemShapeError(f"{self.name}: {fn} must return a tensor, got {type(out).__name__}")
            if tuple(out.shape) != shape:
                raise ProblemShapeError(
                    f"{self.name}: {fn} returned shape {tuple(out.shape)} for states of shape {tuple(x.shape)}; "
                    f"expected {shape} (d={d}, m={m})"
                )
            if out.dtype != x.dtype or out.device != x.device:
                raise ProblemShapeError(
                    f"{self.name}: {fn} returned {out.dtype} on {out.device} for {x.dtype} states on {x.device}; "
                    "dtype and device must follow the input"
                )
            if not torch.isfinite(out).all():
                raise ProblemShapeError(f"{self.name}: {fn} returned non-finite values on the given states")
        self._check_gradients(torch.full_like(t0, 0.5 * self.horizon), x)  # mid-horizon: moving terms count
        if not self.reward_depends_on_time:
            tT = torch.full_like(t0, self.horizon)
            reference = outputs["state_reward"][0]
            # relative to the reward's scale: with several threads the same call may round differently from one
            # call to the next, which atol 0 would take for a time dependence where the reward is near 0
            scale = 1e-12 * float(reference.abs().max())
            for t in (tT, 0.5 * tT):
                if not torch.allclose(self.state_reward(t, x), reference, rtol=1e-12, atol=scale):
                    raise ProblemShapeError(
                        f"{self.name}: state_reward changes with t but reward_depends_on_time is False; "
                        "set reward_depends_on_time=True"
                    )

    def _check_gradients(self, t: Tensor, x: Tensor) -> None:
        """The closed-form reward gradients, if any, against reverse mode on the batch x, and the closed-form
        Hessian against central differences of the gradient."""
        d = self.state_dim
        given = (self.state_reward_gradient, self.terminal_reward_gradient, self.state_reward_derivatives)
        if all(fn is None for fn in given):
            return
        reference = dataclasses.replace(self, state_reward_gradient=None, terminal_reward_gradient=None)
        state, terminal = reference.reward_gradients(t, x)
        checks = []  # (the closed form's name, its gradient, the reverse-mode one)
        if self.state_reward_gradient is not None:
            checks.append(("state_reward_gradient", self.state_reward_gradient(t, x), state))
        if self.terminal_reward_gradient is not None:
            checks.append(("terminal_reward_gradient", self.terminal_reward_gradient(x), terminal))
        H = None
        if self.state_reward_derivatives is not None:
            g, H = self.state_reward_derivatives(t, x)
            checks.append(("state_reward_derivatives", g, state))
            if tuple(H.shape) != (x.shape[0], d, d):
                raise ProblemShapeError(
                    f"{self.name}: state_reward_derivatives returned a Hessian of shape {tuple(H.shape)}, "
                    f"expected {(x.shape[0], d, d)}"
                )
        for fn, out, ref in checks:
            if tuple(out.shape) != tuple(x.shape):
                raise ProblemShapeError(
                    f"{self.name}: {fn} returned a gradient of shape {tuple(out.shape)}, expected {tuple(x.shape)}"
                )
            # both are rounded differently: allow a hundred ulps of the largest entry in float32
            scale = (float(ref.abs().max()) + 1e-30) * max(1e-9, 100 * torch.finfo(x.dtype).eps)
            if not torch.allclose(out, ref, rtol=1e-6, atol=scale):
                raise ProblemShapeError(
                    f"{self.name}: {fn} differs from the reverse-mode gradient of its reward by up to "
                    f"{float((out - ref).abs().max()):.3g} (largest entry {float(ref.abs().max()):.3g}); "
                    "fix it or leave it None"
                )
        if H is None:
            return
        ref = hessian_of(lambda y: self.state_reward_grad(t.repeat(2 * d), y), x)
        # The differences' truncation error grows with their step eps^(1/3) (1 + |x|): in float32 it reaches a few %
        # on a sharp reward (the arm's joint limits, 0.15 rad wide); a wrong formula is off by far more.
        rtol, atol = (1e-4, 1e-6) if torch.finfo(x.dtype).eps < 1e-10 else (0.05, 0.05)
        scale = (float(ref.abs().max()) + 1e-30) * atol
        if not torch.allclose(H, ref, rtol=rtol, atol=scale):
            raise ProblemShapeError(
                f"{self.name}: state_reward_derivatives' Hessian differs from central differences of the reward's "
                f"gradient by up to {float((H - ref).abs().max()):.3g}; fix it or leave it None"
            )


def time_grid(problem: Problem) -> Tensor:
    """t_n = n dt for n = 0..N, shape (N+1,)."""
    return torch.arange(problem.n_steps + 1, dtype=problem.dtype, device=problem.device) * problem.dt


def _row_gradient(reward: Callable[[Tensor], Tensor], x: Tensor) -> Tensor:
    """Per-row gradient of a row-independent reward (B,) by reverse mode: the gradient of the rows' sum. A reward
    that does not depend on x (a point mass's zero state reward without obstacles) has gradient 0."""
    with torch.enable_grad():
        y = x.detach().requires_grad_(True)
        total = reward(y).sum()
        if not total.requires_grad:  # a constant: autograd.grad would refuse it
            return torch.zeros_like(x)
        return torch.autograd.grad(total, y, allow_unused=True, materialize_grads=True)[0]
