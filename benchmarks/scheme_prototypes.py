"""Backward steps tried for issue 14 and not kept: prototypes, measured against the grid DP (issue 14).

    python benchmarks/scheme_prototypes.py [--configs lqr,point_mass_u,pendulum,arm_2dof] [--dp-nodes 81] [--out DIR]

Each prototype is a small ``_collocation.Scheme`` run by the library's own ``backward_pass`` and rolled out
as a GradientPolicy with the config's starts, so its average reward compares directly with the library's
schemes (also run here: as configured, with ``solver.targets: semi_lagrangian`` at several clamp levels, and
with ``solver.scheme: lax_friedrichs``).
The reference is the in-project grid DP as the runner's grid_dp method runs it (``convergence.grid_dp_runs``,
with the options of the config or of its reference config, e.g. the pendulum's widened grid) at ``--dp-nodes``
per axis; each row reports the average reward, the median of the per-start gaps
DP - method and the share of the total gap carried by the worst tenth of the starts (where the losses
concentrate: the decision boundaries and the box edges). Prototypes:

- ``sl_values``: semi-Lagrangian costate targets p_t(x) = (I + dt d_x f(x, u))' p_s(x + dt f(x, u)) + dt grad g,
  u = q^-1 b' p_s(x) held fixed (the envelope theorem: no Jacobian of p is needed), fitted by value rows only on
  the collocation grid refined twice per axis, with the agreement rows; the foot clamped to the box
  (``foot: clamp``) or the model's extrapolation (``foot: model``). No clamp, no Jacobian or curvature rows.
- ``differences``: the library's rows at the collocation points (value, Jacobian, curvature, agreement), the
  Jacobian rows taking central differences of the targets at x +- delta h_j e_j instead of their pointwise
  derivative, so that a jump of p costs a finite Jacobian (at most its size / (2 delta h)); targets
  semi-Lagrangian (as above) or Eulerian (the library's pointwise F at the stencil points). No clamp.
- ``value_differences``: the value v carried at the refined points along each point's characteristic,
  v_t(x) = dt r(x, u) + decay [v_s(x) + (y - x) . p_s((x + y) / 2)], and p fitted to the semi-Lagrangian
  value rows and to difference rows p_j(midpoint) = (v(x + h_j e_j) - v(x)) / h_j across every grid edge
  (one design per component, each factored once).

Writes DIR/scheme_prototypes.{md,json} (DIR: benchmarks/results); a run of some configs replaces those in an
existing file and keeps the others. One torch thread, float64.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import torch
from torch.func import vjp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from convergence import grid_dp_runs  # noqa: E402
from speed import config_setup  # noqa: E402

from torchgc._collocation import Design, RewardJets, backward_pass  # noqa: E402
from torchgc.derivatives import jet  # noqa: E402
from torchgc.experiment.build import solve_config, solver_problem  # noqa: E402
from torchgc.experiment.config import load_config, solver_settings  # noqa: E402
from torchgc.gradient_collocation import GradientCollocation  # noqa: E402
from torchgc.numerical_hamiltonian import refined_grid  # noqa: E402
from torchgc.policy import GradientPolicy  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import DivergenceError  # noqa: E402
from torchgc.systems import system_config, system_module  # noqa: E402


class _Characteristics:
    """The semi-Lagrangian costate target at points S: the control from p_s at S, the foot y = S + dt f and
    F = decay (I + dt d_x f)' p_s(y) + dt grad g, the control held fixed in d_x f."""

    def __init__(self, problem, basis, S, foot: str):
        self.problem, self.basis, self.S, self.foot = problem, basis, S, foot
        self.Phi = basis.features(S)
        self.rewards = RewardJets(problem, S, order=1)
        self.q, self.q_inv = problem.control_cost, torch.linalg.inv(problem.control_cost)
        self.B, self.a = problem.control_matrix(S), problem.drift(S)
        self.decay = 1.0 if problem.discount is None else 1.0 - problem.dt / problem.discount
        self.low, self.high = S.amin(0), S.amax(0)

    def at(self, x):
        return x.clamp(self.low, self.high) if self.foot == "clamp" else x

    def __call__(self, n, W):
        dt, S, problem = self.problem.dt, self.S, self.problem
        u = (self.q_inv @ (self.B.mT @ (self.Phi @ W)[:, :, None])).squeeze(-1)
        y = S + dt * (self.a + (self.B @ u[:, :, None]).squeeze(-1))
        py = self.basis.features(self.at(y)) @ W

        def step_map(x):
            return x + dt * (problem.drift(x) + (problem.control_matrix(x) @ u[:, :, None]).squeeze(-1))

        g = self.rewards(n)
        F = self.decay * vjp(step_map, S)[1](py)[0] + dt * g[1]
        return F, u, y, g


class SLValues:
    method = "prototype sl_values"

    def __init__(self, problem, basis, X, settings, foot="clamp"):
        self.X, _ = refined_grid(X, 2)
        self.weight_shape = (basis.n_features, X.shape[1])
        blocks = [basis.features(self.X)]
        if settings.agreement_weight > 0:
            blocks.append(settings.agreement_weight * basis.neighbour_agreement())
        self.design = Design(blocks, self.X.shape[0], settings)
        self.problem, self.targets = problem, _Characteristics(problem, basis, self.X, foot)

    def terminal(self):
        return self.design.targets(jet(self.problem.terminal_reward, self.X, 1)[1]), {}

    def evaluate(self, W):
        return self.design.fitted(W), W

    def step(self, n, W):
        return self.design.targets(self.targets(n, W)[0]), {}


class Differences:
    method = "prototype differences"

    def __init__(self, problem, basis, X, settings, delta=0.5, targets="semi_lagrangian"):
        self.gc = GradientCollocation(problem, basis, X, settings)
        self.design, self.X, self.weight_shape, self.problem = self.gc.design, X, self.gc.weight_shape, problem
        P, d = X.shape
        self.offsets = delta * refined_grid(X, 1)[1]
        E = torch.diag(self.offsets)
        S = torch.cat([X[None], X[None] + E[:, None, :], X[None] - E[:, None, :]]).reshape(-1, d)
        self.shape = (2 * d + 1, P, d)
        if targets == "semi_lagrangian":
            characteristics = _Characteristics(problem, basis, S, "model")
            self.F = lambda n, W: characteristics(n, W)[0]
        else:
            from torchgc._collocation import HJBTerms

            stack = basis.features_jet(S, 2)
            m = S.shape[0]
            self.nd = 1 + d + d * d
            stack = torch.cat([stack[0][:, None], stack[1], stack[2].reshape(m, d * d, -1)], 1).reshape(m * self.nd, -1)
            terms = HJBTerms(problem, S)
            decay = 1.0 if problem.discount is None else 1.0 - problem.dt / problem.discount

            def eulerian(n, W):
                p = (stack @ W).reshape(m, self.nd, d).permute(0, 2, 1)
                grad_h = terms.gradient(
                    p[:, :, 0], p[:, :, 1 : 1 + d], p[:, :, 1 + d :].reshape(m, d, d, d), None, n
                ).gradient
                return decay * p[:, :, 0] + problem.dt * grad_h

            self.F = eulerian

    def terminal(self):
        return self.gc.terminal()[0], {}

    def evaluate(self, W):
        return self.design.fitted(W), W

    def step(self, n, W):
        d = self.X.shape[1]
        F = self.F(n, W).reshape(self.shape)
        J = ((F[1 : 1 + d] - F[1 + d :]) / (2 * self.offsets)[:, None, None]).permute(1, 2, 0)
        return self.gc.field_targets(F[0], 0.5 * (J + J.mT)), {}


class _PerComponent:
    """One design per component of p; the targets of component i are column i, its first rows."""

    def __init__(self, designs):
        self.designs, self.condition_number, self.effective_rank = designs, float("nan"), None
        self.rows = max(D.n_target_rows for D in designs)

    def solve(self, Y):
        return torch.cat([D.solve(Y[: D.n_target_rows, i : i + 1]) for i, D in enumerate(self.designs)], 1)

    def fitted(self, W):
        """Component i's target rows of A W in column i, padded with zeros to the longest design's rows."""
        out = W.new_zeros(self.rows, len(self.designs))
        for i, D in enumerate(self.designs):
            out[: D.n_target_rows, i] = D.fitted(W[:, i : i + 1])[:, 0]
        return out


class ValueDifferences:
    method = "prototype value_differences"

    def __init__(self, problem, basis, X, settings, weight=1.0):
        self.X, self.h = refined_grid(X, 2)
        P, d = self.X.shape
        counts = [len(torch.unique(self.X[:, j])) for j in range(d)]
        index = torch.arange(P).reshape(counts)
        agree = [settings.agreement_weight * basis.neighbour_agreement()] if settings.agreement_weight > 0 else []
        self.edges, designs = [], []
        Phi = basis.features(self.X)
        for j in range(d):
            lo, hi = index.narrow(j, 0, counts[j] - 1).reshape(-1), index.narrow(j, 1, counts[j] - 1).reshape(-1)
            self.edges.append((lo, hi))
            mid = basis.features(0.5 * (self.X[lo] + self.X[hi]))
            designs.append(Design([Phi, weight * mid] + agree, P + lo.numel(), settings))
        self.design, self.weight, self.problem, self.basis = _PerComponent(designs), weight, problem, basis
        self.weight_shape = (basis.n_features, d)
        self.targets = _Characteristics(problem, basis, self.X, "clamp")

    def _pack(self, F, V):
        Y = F.new_zeros(self.design.rows, F.shape[1])
        P = F.shape[0]
        for j, (lo, hi) in enumerate(self.edges):
            Y[:P, j] = F[:, j]
            Y[P : P + lo.numel(), j] = self.weight * (V[hi] - V[lo]) / self.h[j]
        return Y

    def terminal(self):
        self.V, F = jet(self.problem.terminal_reward, self.X, 1)[:2]
        return self._pack(F, self.V), {}

    def evaluate(self, W):
        return self.design.fitted(W), W

    def step(self, n, W):
        c = self.targets
        F, u, y, g = c(n, W)
        pm = self.basis.features(c.at(0.5 * (self.X + y))) @ W
        cost = 0.5 * ((u @ c.q) * u).sum(-1)
        self.V = self.problem.dt * (g[0] - cost) + c.decay * (self.V + ((y - self.X) * pm).sum(-1))
        return self._pack(F, self.V), {}


PROTOTYPES = {
    "sl_values foot clamp": (SLValues, {"foot": "clamp"}),
    "sl_values foot model": (SLValues, {"foot": "model"}),
    "differences semi_lagrangian delta 0.25": (Differences, {"delta": 0.25}),
    "differences semi_lagrangian delta 0.5": (Differences, {"delta": 0.5}),
    "differences semi_lagrangian delta 1": (Differences, {"delta": 1.0}),
    "differences eulerian delta 0.25": (Differences, {"delta": 0.25, "targets": "eulerian"}),
    "differences eulerian delta 0.5": (Differences, {"delta": 0.5, "targets": "eulerian"}),
    "value_differences weight 1": (ValueDifferences, {"weight": 1.0}),
    "value_differences weight 0.3": (ValueDifferences, {"weight": 0.3}),
}
LIBRARY = {
    "library, as configured": [],
    "library, targets semi_lagrangian": ["solver.targets=semi_lagrangian"],
    "library, targets semi_lagrangian, clamp x2": ["solver.targets=semi_lagrangian", "clamp*2"],
    "library, targets semi_lagrangian, clamp x4": ["solver.targets=semi_lagrangian", "clamp*4"],
    "library, targets semi_lagrangian, no clamp": ["solver.targets=semi_lagrangian", "solver.hessian_clamp=null"],
    "library, scheme lax_friedrichs": ["solver.scheme=lax_friedrichs"],
}


# Configs whose grid-DP box lives in a reference config (the pendulum's states leave its start box).
REFERENCE_CONFIGS = {"pendulum": "pendulum_reference", "point_mass_moving": "point_mass_moving_reference"}
METRICS = ("reached_fraction", "touch_fraction", "touching_trajectories", "min_clearance")


class Measure:
    """One config's rows: its problem, starts and the system's metrics, and the grid DP's per-start returns
    (the runner's grid_dp method with the reference config's options, convergence.grid_dp_runs)."""

    def __init__(self, name: str, nodes: int):
        self.name = name
        self.cfg, self.problem, self.basis, self.points, self.starts = config_setup(name, "cpu")
        self.sys_cfg = system_config(self.cfg.problem.system, self.cfg.problem)
        self.summarize = getattr(system_module(self.cfg.problem.system), "summarize", None)
        reference = load_config(ROOT / "configs" / f"{REFERENCE_CONFIGS.get(name, name)}.yaml")
        (dp,) = grid_dp_runs(reference, self.problem, self.sys_cfg, self.starts, [nodes])
        self.reference = dp.evaluation.returns[0]
        self.dp_row = {"status": "ok", "avg_reward": dp.metrics["avg_reward"]}
        self.dp_row |= {"solve_seconds": dp.metrics["solve_seconds"]} | self.metrics(dp.evaluation)

    def metrics(self, evaluation) -> dict:
        """The system's obstacle and goal figures (its ``summarize`` hook) that say whether a policy touches."""
        if self.summarize is None:
            return {}
        return {k: v for k, v in self.summarize(self.sys_cfg, self.problem, evaluation).items() if k in METRICS}

    def row(self, evaluation, seconds, status="ok") -> dict:
        if evaluation is None:
            return {"status": status, "solve_seconds": seconds}
        returns = evaluation.returns[0]
        gap = self.reference - returns
        worst = gap.sort().values[-max(1, gap.numel() // 10) :]
        return {
            "status": status if bool(torch.isfinite(returns).all()) else "non-finite returns",
            "avg_reward": float(returns.mean()),
            "median_gap": float(gap.median()),
            "worst_tenth_share": float(worst.sum() / gap.sum()) if float(gap.sum()) > 0 else float("nan"),
            "solve_seconds": seconds,
        } | self.metrics(evaluation)

    def library(self, overrides) -> dict | None:
        """The library's solve with the config's settings and ``overrides`` ("clamp*c": the config's clamp times
        c; None when the config has no clamp)."""
        clamp = self.cfg.solver.hessian_clamp
        if clamp is None and any(o.startswith("clamp*") for o in overrides):
            return None
        resolved = [f"solver.hessian_clamp={clamp * float(o[6:])}" if o.startswith("clamp*") else o for o in overrides]
        cfg, problem, basis, points, starts = config_setup(self.name, "cpu", resolved)
        start = time.perf_counter()
        try:
            solution = solve_config(cfg, problem, basis, points)
        except DivergenceError as e:
            return self.row(None, time.perf_counter() - start, f"diverged (step {e.step})")
        return self.row(evaluate(problem, solution.policy, starts), solution.solve_seconds) | {"overrides": resolved}

    def prototype(self, cls, options) -> dict:
        """A prototype scheme with the config's settings but no clamp, through the library's backward_pass."""
        cfg, problem, basis, points = self.cfg, self.problem, self.basis, self.points
        solver = solver_problem(cfg, problem)
        settings = dataclasses.replace(solver_settings(cfg.solver), hessian_clamp=None)
        start = time.perf_counter()
        try:
            weights, _, _ = backward_pass(solver, cls(solver, basis, points, settings, **options), settings)
        except DivergenceError as e:
            return self.row(None, time.perf_counter() - start, f"diverged (step {e.step})")
        seconds = time.perf_counter() - start
        policy = GradientPolicy(basis, weights, problem.control_matrix, problem.control_cost, problem.dt)
        if cfg.solver.clamp_to_domain:
            policy.clamp_to(points.amin(0), points.amax(0))
        return self.row(evaluate(problem, policy, self.starts), seconds)


def number(r, key, fmt):
    return format(r[key], fmt) if key in r and r[key] == r[key] else "-"


def metric_text(r):
    return ", ".join(f"{k} {r[k]:.3g}" for k in METRICS if k in r)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default="lqr,point_mass_u,pendulum,arm_2dof")
    parser.add_argument("--dp-nodes", type=int, default=81)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results, meta = {}, {}
    for name in args.configs.split(","):
        begin = time.perf_counter()
        measure = Measure(name, args.dp_nodes)
        rows = {"grid DP": measure.dp_row}
        for label, overrides in LIBRARY.items():
            result = measure.library(overrides)
            if result is not None:
                rows[label] = result
                print(name, label, json.dumps(result), flush=True)
        for label, (cls, options) in PROTOTYPES.items():
            rows[label] = measure.prototype(cls, options)
            print(name, label, json.dumps(rows[label]), flush=True)
        results[name] = rows
        meta[name] = {"seconds": time.perf_counter() - begin, "machine": platform.platform(), "dp_nodes": args.dp_nodes}
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "scheme_prototypes.json"
    if path.exists():  # a run of some configs replaces those and keeps the others
        earlier = json.loads(path.read_text())
        meta, results = earlier["meta"] | meta, earlier["results"] | results
    path.write_text(json.dumps({"meta": meta, "results": results}, indent=1))
    lines = [
        "# Backward steps tried for issue 14 (prototypes, not kept)",
        "",
        "`python benchmarks/scheme_prototypes.py` (one thread; per config: "
        + ", ".join(f"{n} {m['seconds']:.0f} s, DP {m['dp_nodes']}^2 nodes" for n, m in meta.items() if n in results)
        + "). Gap = DP - method per start; the worst tenth's share of the total gap shows where the loss "
        "concentrates. Metrics: the system's own (goal reached, share or count of clear starts touching an obstacle, "
        "smallest clearance). The module docstring defines each prototype.",
        "",
        "| config | scheme | status | avg reward | median gap per start | worst tenth's share | metrics | solve s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, rows in results.items():
        for i, (label, r) in enumerate(rows.items()):
            lines.append(
                f"| {name if i == 0 else ''} | {label} | {r['status']} | {number(r, 'avg_reward', '.6g')} | "
                f"{number(r, 'median_gap', '.3g')} | {number(r, 'worst_tenth_share', '.2f')} | {metric_text(r)} | "
                f"{r['solve_seconds']:.1f} |"
            )
    (args.out / "scheme_prototypes.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'scheme_prototypes.md'}")


if __name__ == "__main__":
    main()
