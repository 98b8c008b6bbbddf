"""Model predictive path integral control (Williams et al. 2017) by ``pytorch-mppi``, as a receding-horizon
controller over a batch of starts.

Notation (problem.py for the problem's):

    B      rows of the batch the controller is simulated on (starts, or starts times Monte-Carlo draws)
    K      sampled control sequences per row           lambda  the temperature
    n      the current step; the plan covers steps n .. e-1 with e = min(n + H, N), H the plan length

    Sigma  = lambda q^{-1} / dt, the covariance of the per-step control noise
    plan cost of a sample  = - sum_{s=n+1}^{e-1} w_s dt g(t_s, x_s) - w_e g_T(x_e)

simulated with the same explicit Euler step as torchgc.rollout (noise-free: with a diffusion, each row's plan
ignores it and the simulator applies it). The control cost is not in the sampled cost:
with Sigma = lambda q^{-1} / dt (the path-integral condition lambda Sigma^{-1} = q dt) the library's
perturbation term, lambda U' Sigma^{-1} noise, and the sampling distribution supply it, and the update
estimates the optimal controls of the problem's own objective from step n on (Williams et al. 2017), less
the constant w_n dt g(t_n, x_n); with a discount the control cost it implies is not discounted. So the
temperature sets the noise as well, and the samples and the temperature are MPPI's only settings besides the
plan length. A plan that ends before the horizon (e < N) ends on the terminal reward as its estimate of the
value to go; with H = N (``plan_horizon: null``) every plan reaches the horizon.

Each call runs one MPPI update of every row's plan (one ``pytorch_mppi.MPPI_Batched`` over the B rows, its
samples shared between rows) and returns the plan's first control; the plan less that control, with a zero
control appended while e < N, is the next step's warm start.

The library samples with torch's global generator; every update runs under ``torch.random.fork_rng`` seeded
from (seed, n), so runs repeat and the caller's random stream is left as it was.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import torch
from torch import Tensor

from ..problem import Problem

__all__ = ["MPPISettings", "MPPIController"]


@dataclass(frozen=True)
class MPPISettings:
    """Settings of ``MPPIController``."""

    samples: int = 256
    """K, control sequences sampled per update (shared by every row); >= 1"""
    temperature: float = 0.01
    """lambda > 0, in units of the reward: a sample whose cost is lambda worse weighs e^-1 as much; it also sets
    the control noise by the path-integral condition Sigma = lambda q^-1 / dt"""
    plan_horizon: float | None = None
    """the plan length H dt in seconds (rounded to steps), > 0; None (`null`): every plan reaches the problem's
    horizon (a plan that ends earlier ends on the terminal reward)"""
    seed: int = 0
    """seeds the samples (with the step index)"""

    def __post_init__(self) -> None:
        if self.samples < 1:
            raise ValueError(f"MPPISettings: samples must be >= 1, got {self.samples}")
        if self.temperature <= 0:
            raise ValueError(f"MPPISettings: temperature must be positive, got {self.temperature}")
        if self.plan_horizon is not None and self.plan_horizon <= 0:
            raise ValueError(f"MPPISettings: plan_horizon must be positive or None, got {self.plan_horizon}")


class MPPIController:
    """u = the first control of the MPPI plan from each row's state: ``(t: (B,), x: (B, d)) -> (B, m)``.

    Stateful: call it on the time grid in order, t = 0, dt, 2 dt, ..., as torchgc.rollout does; a call at
    t = 0 starts new plans (zero controls) for the batch it is given. ``seconds`` sums the time of the updates
    since then.
    """

    def __init__(self, problem: Problem, settings: MPPISettings | None = None):
        from pytorch_mppi import MPPI_Batched  # the optional ``mppi`` extra; raises ImportError without it

        self._batched = MPPI_Batched
        self.problem = problem
        self.settings = settings or MPPISettings()
        self.seconds = 0.0
        self._mppi = None
        self._step = 0

    def _start(self, x: Tensor) -> None:
        p, s = self.problem, self.settings
        m = p.control_dim
        H = p.n_steps if s.plan_horizon is None else min(max(round(s.plan_horizon / p.dt), 1), p.n_steps)
        self.seconds = 0.0
        self._mppi = self._batched(
            self._dynamics,
            self._cost,
            p.state_dim,
            noise_sigma=s.temperature / p.dt * torch.linalg.inv(p.control_cost).to(x),
            num_envs=x.shape[0],
            num_samples=s.samples,
            horizon=H,
            device=x.device,
            lambda_=s.temperature,
            step_dependent_dynamics=True,
        )
        self._mppi.U = x.new_zeros(x.shape[0], H, m)
        self._step = 0

    def _dynamics(self, x: Tensor, u: Tensor, s: int) -> Tensor:
        p = self.problem
        return x + p.dt * (p.drift(x) + (p.control_matrix(x) @ u.unsqueeze(-1)).squeeze(-1))

    def _cost(self, x: Tensor, u: Tensor, s: int) -> Tensor:
        """The state cost of plan step s (absolute step n + s): minus the reward of the state x it reaches, the
        terminal reward at the plan's end. The control's cost comes from the sampling (module docstring)."""
        p = self.problem
        t = x.new_full((x.shape[0],), (self._step + s + 1) * p.dt)  # the time of the state x
        if s == self._mppi.T - 1:
            return -p.discount_factor(t) * p.terminal_reward(x)
        return -p.discount_factor(t) * p.dt * p.state_reward(t, x)

    def __call__(self, t: Tensor, x: Tensor) -> Tensor:
        p = self.problem
        n = int(torch.round(t[0] / p.dt))
        if n > 0 and (self._mppi is None or n != self._step + 1 or x.shape[0] != self._mppi.N):
            raise ValueError(
                f"MPPIController: called at step {n} with {x.shape[0]} rows after step {self._step}; call it on the "
                "time grid in order from t = 0 with one batch (as torchgc.rollout does)"
            )
        begin = time.perf_counter()
        devices = [x.device.index or 0] if x.device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices, device_type=x.device.type):
            torch.manual_seed(self.settings.seed * 1_000_003 + n)
            if n == 0:
                self._start(x)  # the library draws an initial plan, replaced by zeros
            else:
                # Drop the control just executed; append a zero control while the plan ends before the horizon.
                U = self._mppi.U[:, 1:]
                if n + self._mppi.T <= p.n_steps:
                    U = torch.cat([U, torch.zeros_like(U[:, :1])], dim=1)
                self._mppi.U, self._mppi.T = U, U.shape[1]
                self._step = n
            u = self._mppi.command(x, shift_nominal_trajectory=False)
        self.seconds += time.perf_counter() - begin
        return u
