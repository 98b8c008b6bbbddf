"""Optimal characteristics: open-loop optimal trajectories from data starts over the collocation box, compared
by return.

A backward scheme that transports the value gradient p alone cannot place a decision boundary (where two
families of trajectories have equal value), because it never compares values. Trajectories do: from each data
start, batched iLQR (torchgc.baselines.ilqr) finds a locally optimal trajectory from several initialisations,
and the *neighbour exchange* re-runs it from the kept trajectories of the start's grid neighbours, tracked
with their gains u = U_j + K_j (x - X_j), keeping whichever returns most, until no start improves. A start
on the wrong side of a boundary is thereby pulled to its neighbours' better family.

Notation (torchgc.baselines.ilqr's): B data starts, N steps of length dt, states X (N+1, B, d), controls
U (N, B, m), gains K (N, B, m, d), w_n the discount e^{-t_n/tau} and gamma_n = w_{n+1} / w_n.

Costates (``costates``) are the gradients of each trajectory's return with respect to its states, the
controls held fixed, in the current-value convention (the value at step n counted from t_n):

    lambda_N = grad g_T(x_N),     lambda_n = dt grad g(t_n, x_n) + gamma_n f_x(x_n, u_n)' lambda_{n+1}.

At an optimal trajectory u_n = q^-1 b(x_n)' gamma_n lambda_{n+1} (stationarity of the Euler step), so a
policy whose p_n(x_n) equals gamma_n lambda_{n+1} reproduces the discrete optimal control there
(``gradient_targets``). The returns-to-go v_n (``returns_to_go``, same convention) and lambda_n give each kept
trajectory a first-order model of the value near its state, v_n + lambda_n' (x - x_n), by which the library
policy decides between equally near trajectories.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from .baselines.ilqr import ILQRSettings, TrackingController, ilqr, step_jacobian
from .derivatives import by_rows
from .problem import Problem, time_grid
from .rollout import rollout

__all__ = [
    "CharacteristicsSettings",
    "Characteristics",
    "data_starts",
    "optimal_characteristics",
    "costates",
    "returns_to_go",
]


@dataclass(frozen=True)
class CharacteristicsSettings:
    """Settings of ``optimal_characteristics``.

    Args:
        data_per_feature: data starts per basis feature, at least (below one the per-step fits are
            underdetermined).
        data_grid: the data starts' counts per axis instead (a cell-centred grid over the box); None: from
            ``data_per_feature`` (``torchgc.refine.refine``).
        neighbours: the exchange's neighbours of a data start: its this many nearest data starts (in units of
            the data grid's spacing); None: 3^d - 1, the adjacent cells of a full grid. Counted, not by radius,
            so that a start beside a hole (a dropped evaluation start) still meets the starts across it.
        max_sweeps: the most exchange sweeps; the exchange stops earlier when no start improves.
        improvement: an exchange counts when it raises a start's return by more than this times 1 + |return|.
        max_rows: the most trajectories simulated at once by the exchange's candidate rollouts.
        round_iterations: the most iLQR iterations a start runs per round; one still running then continues in
            the next round's batch, beside that round's exchanges, so that a few slow starts do not cost a
            round of small-batch iterations each (its optimisation still ends at ``ilqr.max_iterations``).
        tasks: each iLQR batch is split into this many parts of consecutive starts for the ``parallel`` map of
            ``optimal_characteristics`` (Ray tasks, say); the starts are independent, so the trajectories are
            those of one batch.
        ilqr: the iLQR settings of every optimisation (its tolerance is relative to 1 + |J|).
    """

    data_per_feature: float = 1.5
    data_grid: tuple[int, ...] | None = None
    neighbours: int | None = None
    max_sweeps: int = 50
    improvement: float = 1e-6
    max_rows: int = 8192
    round_iterations: int = 8
    tasks: int = 1
    ilqr: ILQRSettings = field(default_factory=lambda: ILQRSettings(max_iterations=100, tolerance=1e-6))

    def __post_init__(self) -> None:
        if not self.data_per_feature > 0:
            raise ValueError(f"data_per_feature must be > 0, got {self.data_per_feature}")
        if self.data_grid is not None and not all(isinstance(n, int) and n >= 1 for n in self.data_grid):
            raise ValueError(f"data_grid must be whole counts >= 1 per axis, got {list(self.data_grid)}")
        if self.neighbours is not None and self.neighbours < 1:
            raise ValueError(f"neighbours must be >= 1 or None (3^d - 1), got {self.neighbours}")
        if self.max_sweeps < 0 or self.max_rows < 1:
            raise ValueError(f"max_sweeps must be >= 0 and max_rows >= 1, got {self.max_sweeps}, {self.max_rows}")
        if self.round_iterations < 1:
            raise ValueError(f"round_iterations must be >= 1, got {self.round_iterations}")
        if self.tasks < 1:
            raise ValueError(f"tasks must be >= 1, got {self.tasks}")
        if not self.improvement >= 0:
            raise ValueError(f"improvement must be >= 0, got {self.improvement}")


@dataclass
class Characteristics:
    """Kept trajectories from B data starts: states (N+1, B, d), controls (N, B, m), TV-LQR gains (N, B, m, d),
    returns-to-go ``values`` (N+1, B) and ``costates`` (N+1, B, d) (the module's docstring), ``returns`` (B,)
    being ``values[0]``;
    ``spacing`` (d,) is the data grid's spacing (the unit of nearness); ``rounds`` one record per initialisation
    and exchange sweep (mean return, starts improved, seconds)."""

    states: Tensor
    controls: Tensor
    gains: Tensor
    values: Tensor
    costates: Tensor
    spacing: Tensor
    rounds: list[dict[str, float]] = field(default_factory=list)

    @property
    def returns(self) -> Tensor:
        return self.values[0]

    @property
    def starts(self) -> Tensor:
        return self.states[0]


def data_starts(
    low: Tensor, high: Tensor, counts: list[int], n_features: int, per_feature: float, exclude: Tensor | None = None
) -> tuple[Tensor, Tensor]:
    """Cell-centred grid over the box [low, high] with per-axis counts proportional to ``counts`` (the basis's
    centres per axis) and at least ``per_feature * n_features`` points; points that coincide with a row of
    ``exclude`` (the evaluation starts) move a quarter cell. Returns the points (B, d) and the spacing (d,)."""
    if low.shape != high.shape or low.ndim != 1 or len(counts) != low.shape[0]:
        raise ValueError(f"data_starts: low, high must be (d,) and counts d long, got {low.shape}, {high.shape}")
    if not bool((high > low).all()):
        raise ValueError(f"data_starts: the box needs high > low on every axis, got {low.tolist()}, {high.tolist()}")
    need = per_feature * n_features
    scale = (need / math.prod(counts)) ** (1 / len(counts))
    n = [max(1, math.ceil(c * scale)) for c in counts]
    while math.prod(n) < need:  # rounding up per axis can still fall short by one cell on some axis
        n[n.index(min(n))] += 1
    spacing = (high - low) / torch.tensor(n, dtype=low.dtype, device=low.device)
    axes = [low[i] + spacing[i] * (torch.arange(k, dtype=low.dtype, device=low.device) + 0.5) for i, k in enumerate(n)]
    points = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1).reshape(-1, low.shape[0])
    if exclude is not None and exclude.numel():
        # A start on an evaluation start moves a quarter cell diagonally (it stays in its cell); one that lands
        # on another evaluation start is dropped.
        def near(p: Tensor) -> Tensor:
            return (torch.cdist(p / spacing, exclude / spacing) < 1e-6).any(1)

        hit = near(points)
        points[hit] += 0.25 * spacing
        points = points[~near(points)]
    return points, spacing


def _discount_ratios(problem: Problem) -> Tensor:
    """gamma_n = w_{n+1} / w_n for n < N, (N,)."""
    w = problem.discount_factor(time_grid(problem))
    return w[1:] / w[:-1]


def costates(problem: Problem, states: Tensor, controls: Tensor) -> Tensor:
    """lambda (N+1, B, d): the gradient of each trajectory's return-to-go at every step with respect to its state,
    controls held fixed, in the current-value convention (the module's docstring)."""
    N, B, d = states.shape[0] - 1, states.shape[1], states.shape[2]
    x = states[:-1].reshape(N * B, d)
    t = time_grid(problem)[:-1].repeat_interleave(B)
    fx, g = by_rows(
        lambda t, x, u: (step_jacobian(problem, x, u), problem.state_reward_grad(t, x)),
        t,
        x,
        controls.reshape(N * B, -1),
    )
    fx, gx = fx.reshape(N, B, d, d), (problem.dt * g).reshape(N, B, d)
    gamma = _discount_ratios(problem)
    lam = states.new_empty(N + 1, B, d)
    lam[N] = problem.terminal_reward_grad(states[N])
    for n in range(N - 1, -1, -1):
        lam[n] = gx[n] + gamma[n] * (fx[n].mT @ lam[n + 1].unsqueeze(-1)).squeeze(-1)
    return lam


def returns_to_go(problem: Problem, states: Tensor, controls: Tensor) -> Tensor:
    """v (N+1, B): each trajectory's return from step n on, in the current-value convention (counted from t_n:
    v_n = dt r_n + gamma_n v_{n+1}, v_N = g_T(x_N)); v_0 is its return."""
    N, B = controls.shape[0], controls.shape[1]
    t = time_grid(problem)[:-1].repeat_interleave(B)
    rates = by_rows(problem.reward_rate, t, states[:-1].reshape(N * B, -1), controls.reshape(N * B, -1))
    running, gamma = problem.dt * rates.reshape(N, B), _discount_ratios(problem)
    v = states.new_empty(N + 1, B)
    v[N] = problem.terminal_reward(states[N])
    for n in range(N - 1, -1, -1):
        v[n] = running[n] + gamma[n] * v[n + 1]
    return v


def gradient_targets(problem: Problem, chars: Characteristics) -> Tensor:
    """(N+1, B, d): what p_n should be at x_n so that u = q^-1 b' p reproduces the trajectory's optimal control:
    gamma_n lambda_{n+1} for n < N, lambda_N at the end (the module's docstring)."""
    lam = chars.costates
    target = torch.empty_like(lam)
    target[:-1] = _discount_ratios(problem)[:, None, None] * lam[1:]
    target[-1] = lam[-1]
    return target


# a map of a function over items, [fn(item) for item in items], in order: experiment.tasks.map_runs, say
Map = Callable[[Callable[[Any], Any], list[Any]], list[Any]]


def _ilqr_rows(problem: Problem, settings: ILQRSettings, item: tuple[Tensor, Tensor]) -> tuple[Tensor, ...]:
    """iLQR from the starts and initial controls of ``item``: what ``_optimise`` keeps of its result, with the
    trajectories' returns-to-go and costates (a module function, so that a Ray task can run it)."""
    starts, initial = item
    r = ilqr(problem, starts, settings, initial)
    values, lam = returns_to_go(problem, r.states, r.controls), costates(problem, r.states, r.controls)
    return r.states, r.controls, r.gains, values, lam, r.converged, r.regularisation


def _optimise(
    problem: Problem,
    starts: Tensor,
    initial: Tensor,
    spacing: Tensor,
    settings: ILQRSettings,
    parallel: Map | None = None,
    tasks: int = 1,
) -> tuple[Characteristics, Tensor]:
    """iLQR from ``initial``: the trajectories and a (B,) flag, still running (neither converged nor given up
    at the regularisation's cap). With ``parallel``, the starts go in ``tasks`` parts, one call each."""
    B = starts.shape[0]
    if parallel is None or min(tasks, B) < 2:
        rows = _ilqr_rows(problem, settings, (starts, initial))
    else:
        chunks = torch.arange(B, device=starts.device).tensor_split(min(tasks, B))
        items = [(starts[c], initial[:, c]) for c in chunks]
        parts = parallel(functools.partial(_ilqr_rows, problem, settings), items)
        # the per-step tensors (the first five) carry the starts on dimension 1, the rest on dimension 0
        rows = tuple(torch.cat(v, dim=int(k < 5)) for k, v in enumerate(zip(*parts)))
    states, controls, gains, values, lam, converged, mu = rows
    # The gains of the last backward pass belong to the trajectory before the last step: a final derivative
    # pass would cost as much as an iteration, and the difference is below the convergence tolerance.
    running = ~converged & (mu <= settings.mu_max)
    return Characteristics(states, controls, gains, values, lam, spacing), running


def _keep_better(chars: Characteristics, other: Characteristics, idx: Tensor, margin: Tensor) -> Tensor:
    """Replace trajectories ``idx`` by ``other``'s where it returns more by ``margin``; returns the positions
    in ``idx`` (and ``other``) that replaced theirs."""
    better = other.returns > chars.returns[idx] + margin[idx]
    hit, src = idx[better], torch.nonzero(better).squeeze(1)
    chars.states[:, hit] = other.states[:, src]
    chars.controls[:, hit] = other.controls[:, src]
    chars.gains[:, hit] = other.gains[:, src]
    chars.values[:, hit] = other.values[:, src]
    chars.costates[:, hit] = other.costates[:, src]
    return src


def _neighbours(starts: Tensor, spacing: Tensor, k: int) -> tuple[Tensor, Tensor]:
    """(i, j) pairs: j is one of the k starts nearest to start i (in spacing units), j != i."""
    scaled = starts / spacing
    k = min(k, starts.shape[0] - 1)
    pairs = []
    for chunk in torch.arange(starts.shape[0], device=starts.device).split(4096):
        dist = torch.cdist(scaled[chunk], scaled)
        dist[torch.arange(chunk.numel(), device=starts.device), chunk] = torch.inf
        j = dist.topk(k, dim=1, largest=False).indices
        pairs.append(torch.stack([chunk[:, None].expand_as(j), j]).reshape(2, -1))
    ij = torch.cat(pairs, 1)
    return ij[0], ij[1]


def optimal_characteristics(
    problem: Problem,
    starts: Tensor,
    spacing: Tensor,
    initial_controls: list[Tensor],
    settings: CharacteristicsSettings | None = None,
    callback: Callable[[dict[str, float], Characteristics], None] | None = None,
    parallel: Map | None = None,
) -> Characteristics:
    """Locally optimal trajectories from ``starts`` (B, d): iLQR from each of ``initial_controls`` (each
    (N, B, m)), the best return kept per start, then the neighbour exchange until no start improves or runs
    (or ``settings.max_sweeps``). ``callback`` gets each round's record and the trajectories as they are then.

    Each round gives a start at most ``settings.round_iterations`` iterations; one whose optimisation is still
    running continues from its trajectory in the next round's batch (a start that takes a neighbour's offer
    begins a new optimisation from it instead). ``parallel`` maps the iLQR of ``settings.tasks`` parts of each
    batch (``_optimise``)."""
    settings = settings or CharacteristicsSettings()
    if problem.stochastic:  # trajectories are planned on the noise-free dynamics
        problem = replace(problem, diffusion=None)
    if not initial_controls:
        raise ValueError("optimal_characteristics: give at least one initialisation (zeros, say)")
    B, device = starts.shape[0], starts.device
    per_round = replace(settings.ilqr, max_iterations=min(settings.round_iterations, settings.ilqr.max_iterations))
    rounds: list[dict[str, float]] = []
    running = torch.zeros(B, dtype=torch.bool, device=device)  # the start's optimisation goes on next round
    used = torch.zeros(B, dtype=torch.long, device=device)  # iterations its optimisation has run

    def record(kind: str, improved: int, begin: float, chars: Characteristics) -> None:
        rounds.append(
            {
                "round": kind,
                "data_avg_reward": float(chars.returns.mean()),
                "improved": improved,
                "running": int(running.sum()),
                "seconds": time.perf_counter() - begin,
            }
        )
        if callback is not None:
            callback(rounds[-1], chars)

    def ran(idx: Tensor, still: Tensor, begun: bool = True) -> None:
        """The optimisations at ``idx`` (``begun`` this round, or going on) ran one round; ``still``: they have
        not converged, and they go on while their iterations last."""
        used[idx] = per_round.max_iterations + (0 if begun else used[idx])
        running[idx] = still & (used[idx] < settings.ilqr.max_iterations)

    chars = None
    everyone = torch.arange(B, device=device)
    for init in initial_controls:
        begin = time.perf_counter()
        found, still = _optimise(problem, starts, init, spacing, per_round, parallel, settings.tasks)
        if chars is None:
            chars, improved = found, B
            ran(everyone, still)
        else:
            margin = settings.improvement * (1 + chars.returns.abs())
            kept = _keep_better(chars, found, everyone, margin)
            improved = kept.numel()
            ran(everyone[kept], still[kept])
        record("initialisation", improved, begin, chars)

    k = 3 ** starts.shape[1] - 1 if settings.neighbours is None else settings.neighbours
    i, j = _neighbours(starts, spacing, k)
    changed = torch.ones(B, dtype=torch.bool, device=device)
    for _ in range(settings.max_sweeps):
        if not (changed.any() or running.any()):
            break
        begin = time.perf_counter()
        # Only pairs whose source changed in the last round can offer something new.
        live = changed[j]
        ci, cj = i[live], j[live]
        best = chars.returns.clone()
        best_src = torch.full_like(changed, -1, dtype=torch.long)
        for rows in torch.arange(ci.numel(), device=device).split(settings.max_rows):
            a, b = ci[rows], cj[rows]
            tracking = TrackingController(problem, chars.controls[:, b], chars.states[:, b], chars.gains[:, b])
            ret = rollout(problem, tracking, chars.states[0, a]).returns
            # the best candidate per start: scatter_reduce keeps the max, then find which pair reached it
            top = best.scatter_reduce(0, a, ret, "amax")
            winner = (ret == top[a]) & (ret > best[a])
            best_src[a[winner]] = rows[winner]
            best = top
        margin = settings.improvement * (1 + chars.returns.abs())
        offered = best > chars.returns + margin
        candidates = torch.nonzero(offered).squeeze(1)
        going_on = torch.nonzero(running & ~offered).squeeze(1)
        changed = torch.zeros_like(changed)
        if candidates.numel() or going_on.numel():
            initial = chars.controls[:, going_on]
            if candidates.numel():
                pairs = best_src[candidates]
                a, b = ci[pairs], cj[pairs]
                tracking = TrackingController(problem, chars.controls[:, b], chars.states[:, b], chars.gains[:, b])
                initial = torch.cat([rollout(problem, tracking, chars.states[0, a]).controls, initial], 1)
            batch = torch.cat([candidates, going_on])
            found, still = _optimise(problem, starts[batch], initial, spacing, per_round, parallel, settings.tasks)
            before = chars.returns[batch].clone()
            running[batch] = False
            # an offer replaces the start's trajectory when its optimum returns more; an optimisation that goes on
            # never returns less than before (iLQR accepts decreasing costs only), so it always replaces
            kept = _keep_better(chars, found, batch, torch.where(offered, margin, -torch.inf))
            offers = kept[kept < candidates.numel()]
            ran(batch[offers], still[offers])
            goes_on = kept[kept >= candidates.numel()]
            ran(batch[goes_on], still[goes_on], begun=False)
            changed[batch[kept]] = chars.returns[batch[kept]] > before[kept] + margin[batch[kept]]
        record("exchange", int(changed.sum()), begin, chars)
    chars.rounds = rounds
    return chars
