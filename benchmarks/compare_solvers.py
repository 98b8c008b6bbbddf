"""Gradient collocation against value collocation, every method against a grid-DP optimum, and how the solve
time grows with the number of centres k and the state dimension d (issue 6; the paper's Sec. V claim).

    python benchmarks/compare_solvers.py [--configs lqr point_mass_u ...] [--dp-nodes 61 121] [--quick] [--ray]

1. For each experiment config (default: those of EXPERIMENTS that exist in configs/), the config's own
   gradient-collocation scheme and both value-collocation schemes of ``torchgc.solver.SCHEMES`` (each with the
   config's values of the options it reads) at the config's centre grid n and at n - 4 (and n + 4 when n <= 9) per
   axis, the kernel width scaled to the spacing as the runner's sweep does, and eq. 13 with m >= K collocation
   points at the config's grid (where K <= DENSE_MAX_FEATURES): average reward over the config's starts,
   solve and evaluation seconds, divergence (step and cause) or trajectories that blow up.
2. The optimality gap of every method (the solvers at the config's grid and the config's baselines) against
   the grid-DP reference at two resolutions (deterministic 2-D problems only).
3. Solve time against k (configs/lqr.yaml's problem, n x n centres = collocation points, 50 steps) and against
   d (random stable linear-quadratic problems, d = 2..5, k = 64 random centres = collocation points, 50
   steps), with the exponents fitted on log-log axes, for the setup (basis derivatives and the factorised
   design: the regression the paper's O(m k^2 d^4) vs O(m k^2 d^6) counts) and for the whole solve.

Writes benchmarks/results/compare_solvers.md, .json and .png. Timings are wall-clock on whatever machine
runs it, with one torch thread; on a shared machine they are noisy (the scaling runs take the best of two).
``--ray`` runs part 1 and 2, one experiment config per Ray task (torchgc.experiment.tasks.map_runs), at the
same time on this machine's cores or on the cluster at ``--ray-address``; the scaling runs of part 3 stay in
this process, one at a time, so that their timings do not share cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import functools
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torch.utils.tensorboard import SummaryWriter  # noqa: E402

from torchgc.basis import MixtureBasis, grid  # noqa: E402
from torchgc.experiment.build import basis_and_points, solver_problem  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.experiment.context import MethodResult, RunContext  # noqa: E402
from torchgc.experiment.methods import grid_dp as grid_dp_method  # noqa: E402
from torchgc.experiment.methods import run_method  # noqa: E402
from torchgc.experiment.tasks import map_runs  # noqa: E402
from torchgc.fit import Design, FitOptions  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import SCHEMES, DivergenceError, solve  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402

F64 = torch.float64
# The experiments' own configs (variants of them, sweeps and noisy versions are left out for run time);
# those present in configs/ are run.
EXPERIMENTS = ("lqr", "point_mass_u", "pendulum", "arm_2dof")
DENSE_MAX_FEATURES = 1100  # eq. 13 with m >= K points only where K = k L is at most this (its cost grows as K^3)
RESULTS = ROOT / "benchmarks" / "results"
SHORT = {
    "gradient_collocation": "GC",
    "value_collocation": "VC (eq. 13)",
    "value_collocation_dense": "VC (eq. 13, m >= K)",
    "value_collocation_derivatives": "VC (Sec. V)",
}
# The methods compared, by label: the scheme (torchgc.solver.SCHEMES) each runs in the scaling runs; the
# per-experiment runs take the config's own gradient scheme for gradient_collocation.
METHODS = {
    "gradient_collocation": "clamped",
    "value_collocation": "value_collocation",
    "value_collocation_derivatives": "value_collocation_derivatives",
}
# (label, method label, collocation points dense enough for eq. 13) of the per-experiment runs
VARIANTS = [
    ("gradient_collocation", "gradient_collocation", False),
    ("value_collocation", "value_collocation", False),
    ("value_collocation_dense", "value_collocation", True),
    ("value_collocation_derivatives", "value_collocation_derivatives", False),
]


def config_options(cfg, scheme: str) -> dict:
    """The values the config's solver block sets for the options of ``scheme``: every method is compared with
    the config's stabilisation where it reads the same keys."""
    return {f.name: cfg.solver[f.name] for f in dataclasses.fields(SCHEMES[scheme].Options) if f.name in cfg.solver}


def run_solver(name, problem, basis, points, options, starts, samples, seed, solved=None) -> dict:
    """One solve (of ``solved``, the problem as the solver block transforms it; default ``problem``) and its
    evaluation on ``problem``; divergence and blown-up trajectories are results, not errors."""
    row: dict = {
        "solver": name,
        "n_centres": basis.n_centres,
        "n_points": basis.n_centres if points is None else len(points),
    }
    try:
        sol = solve(solved or problem, basis, points, name, options)
    except DivergenceError as e:
        return row | {"status": f"diverged at step {e.step}", "cause": e.cause}
    ev = evaluate(problem, sol.policy, starts, samples, seed)
    finite = torch.isfinite(ev.returns).all(0)
    row |= {
        "solve_seconds": sol.solve_seconds,
        "setup_seconds": sol.setup_seconds,
        "eval_seconds": ev.seconds,
        "condition_number": sol.condition_number,
        "n_parameters": sol.n_parameters,
        "finite_starts": int(finite.sum()),
        "n_starts": int(finite.numel()),
    }
    if finite.all():
        return row | {"status": "ok", "avg_reward": ev.avg_reward, "_solution": sol, "_evaluation": ev}
    return row | {"status": f"{int((~finite).sum())}/{finite.numel()} trajectories blow up"}


def experiment(name: str, dp_nodes: list[int], writer) -> dict:
    cfg = load_config(ROOT / "configs" / f"{name}.yaml")
    sys_cfg = system_config(cfg.problem.system, cfg.problem)
    problem = build_problem(cfg.problem.system, sys_cfg, dtype=F64)
    e = cfg.evaluation
    starts = grid(list(e.starts.low), list(e.starts.high), list(e.starts.grid), dtype=F64)
    solved = solver_problem(cfg, problem)
    schemes = METHODS | {"gradient_collocation": cfg.solver.method}
    n0 = int(cfg.solver.centres.grid[0])
    out: dict = {"config": name, "system": cfg.problem.system, "grids": [], "methods": {}, "dp": []}
    print(f"== {name}: {problem.n_steps} steps, d = {problem.state_dim}", flush=True)
    results: dict[str, MethodResult] = {}
    solutions = {}
    c = cfg.solver.centres
    # three grids where they are cheap, the config's and a coarser one for the 21 x 21 configs (run time)
    for n in (max(3, n0 - 4), None, n0 + 4) if n0 <= 9 else (n0 - 4, None):
        basis, points = basis_and_points(cfg, F64, torch.device("cpu"), n)
        # eq. 13 has one row per point for L = 1 + d + d(d+1)/2 unknowns per centre: also run it with m >= K
        # points, a grid L^(1/d) times denser per axis over the centres' box
        L = 1 + basis.dim + basis.dim * (basis.dim + 1) // 2
        per_axis = [n or int(g) for g in c.grid]
        dense = grid(list(c.low), list(c.high), [math.ceil(a * L ** (1 / basis.dim)) for a in per_axis], dtype=F64)
        for label, method, dense_points in VARIANTS:
            if dense_points and (n is not None or basis.n_centres * L > DENSE_MAX_FEATURES):
                continue  # m >= K points cost the most: at the config's own grid only, and not for large K
            pts = dense if dense_points else points
            scheme = schemes[method]
            options = config_options(cfg, scheme)
            row = run_solver(scheme, problem, basis, pts, options, starts, e.samples, e.seed, solved)
            row["solver"] = label
            row["grid"] = n0 if n is None else n
            sol, ev = row.pop("_solution", None), row.pop("_evaluation", None)
            out["grids"].append(row)
            print(f"  {label:30s} grid {row['grid']:3d}: {row['status']} {row.get('avg_reward', '')}", flush=True)
            if n is None and ev is not None:
                results[label] = MethodResult({"avg_reward": ev.avg_reward}, ev, sol.policy)
                solutions[label] = sol
    # the baselines see GC's solution as the run's, as in train.py
    solution = solutions.get("gradient_collocation")
    ctx = RunContext(
        cfg, problem, sys_cfg, starts, e.samples, e.seed, solution, Path(tempfile.mkdtemp()), writer, results
    )
    for method, options in cfg.methods.items():
        if method == "grid_dp":
            continue
        begin = time.perf_counter()
        results[method] = run_method(method, options, ctx)
        print(f"  {method:30s}: {results[method].metrics['avg_reward']:.6g} ({time.perf_counter() - begin:.1f} s)")
    out["methods"] = {k: {"avg_reward": r.metrics["avg_reward"]} for k, r in results.items()}
    if problem.state_dim == 2 and not problem.stochastic:
        for n in dp_nodes:
            dp = grid_dp_method.run(ctx, grid_dp_method.Config(n=[n, n])).metrics
            out["dp"].append(dp)
            print(f"  grid DP {n}x{n}: {dp['avg_reward']:.6g} ({dp['solve_seconds']:.1f} s solve)", flush=True)
    return out


def experiment_with_writer(name: str, dp_nodes: list[int]) -> dict:
    """``experiment`` with a throw-away tensorboard writer for the methods: one task of ``--ray``."""
    with tempfile.TemporaryDirectory() as tmp:
        writer = SummaryWriter(tmp)
        try:
            return experiment(name, dp_nodes, writer)
        finally:
            writer.close()


def fitted_exponent(xs: list[float], ys: list[float]) -> float:
    """Least-squares slope of log y against log x."""
    lx, ly = torch.log(torch.tensor(xs, dtype=F64)), torch.log(torch.tensor(ys, dtype=F64))
    lx = lx - lx.mean()
    return float((lx * (ly - ly.mean())).sum() / (lx * lx).sum())


def best_of(repeats: int, scheme: str, problem, basis) -> dict:
    """The solve with the smallest time among ``repeats`` (timings on a shared machine only get slower)."""
    rows = [timed_solve(scheme, problem, basis) for _ in range(repeats)]
    return min(rows, key=lambda r: r.get("solve_seconds", math.inf))


def timed_solve(scheme, problem, basis) -> dict:
    try:
        sol = solve(problem, basis, method=scheme)
    except DivergenceError as e:
        return {"status": f"diverged at step {e.step}"}
    return {"status": "ok", "solve_seconds": sol.solve_seconds, "setup_seconds": sol.setup_seconds}


def scaling_k(grids: list[int], repeats: int) -> list[dict]:
    cfg = load_config(ROOT / "configs" / "lqr.yaml", ["problem.horizon=0.5"])
    problem = build_problem("linear", system_config("linear", cfg.problem), dtype=F64)
    rows = []
    for n in grids:
        basis, _ = basis_and_points(cfg, F64, torch.device("cpu"), n)
        for name, scheme in METHODS.items():
            row = best_of(repeats, scheme, problem, basis) | {"solver": name, "k": n * n}
            rows.append(row)
            print(f"  k = {n * n:4d} {name:30s} {row}", flush=True)
    return rows


def random_lq(d: int, generator: torch.Generator):
    """A stable, coupled d-dimensional linear-quadratic problem with full actuation."""
    G = torch.randn(d, d, dtype=F64, generator=generator)
    eye = torch.eye(d, dtype=F64)
    config = dict(
        A=(-0.5 * eye + 0.3 * (G - G.mT)).tolist(),
        B=eye.tolist(),
        Q=eye.tolist(),
        R=eye.tolist(),
        Qf=(2 * eye).tolist(),
        horizon=0.5,
        dt=0.01,
    )
    return build_problem("linear", config, dtype=F64)


def design_shape(method: str, m: int, k: int, d: int) -> tuple[int, int]:
    """(rows, columns) of the design each backward pass factors, with the default rows (curvature on)."""
    pairs, triples = d * (d + 1) // 2, d * (d + 1) * (d + 2) // 6
    if method == "gradient_collocation":  # p, J_p and the curvature rows; K = k (d + 1), shared by d outputs
        return m * (1 + d + pairs), k * (d + 1)
    L = 1 + d + pairs
    if method == "value_collocation":  # v and the third-derivative rows
        return m * (1 + triples), k * L
    return m * (L + triples), k * L  # v, grad v, Hess v and the third-derivative rows


def scaling_regression(dims: list[int], k: int, repeats: int) -> list[dict]:
    """The regression alone (the count of Sec. V): factoring a design of each method's shape (random entries),
    m = k points, as the solver's cached factorisation does once per solve."""
    rows = []
    for d in dims:
        for name in METHODS:
            R, K = design_shape(name, k, k, d)
            A = torch.randn(R, K, dtype=F64, generator=torch.Generator().manual_seed(d))
            times = []
            for _ in range(repeats):
                begin = time.perf_counter()
                Design([A], R, FitOptions().ridge)
                times.append(time.perf_counter() - begin)
            rows.append(
                {"solver": name, "d": d, "k": k, "rows": R, "columns": K, "seconds": min(times), "status": "ok"}
            )
            print(f"  regression d = {d} {name:30s} {R} x {K}: {min(times):.3g} s", flush=True)
    return rows


def scaling_d(dims: list[int], k: int, repeats: int) -> list[dict]:
    rows = []
    for d in dims:
        generator = torch.Generator().manual_seed(d)
        problem = random_lq(d, generator)
        centres = torch.rand(k, d, dtype=F64, generator=generator) * 4 - 2
        spacing = 4.0 / k ** (1.0 / d)  # the spacing of a grid with k points on [-2, 2]^d
        basis = MixtureBasis(centres, torch.eye(d, dtype=F64) / spacing**2)
        for name, scheme in METHODS.items():
            row = best_of(repeats, scheme, problem, basis) | {"solver": name, "d": d, "k": k}
            rows.append(row)
            print(f"  d = {d} {name:30s} {row}", flush=True)
    return rows


def exponents(rows: list[dict], axis: str) -> dict:
    out = {}
    for name in METHODS:
        ok = [r for r in rows if r["solver"] == name and r["status"] == "ok"]
        if len(ok) >= 2:
            xs = [r[axis] for r in ok]
            out[name] = {
                "setup": fitted_exponent(xs, [r["setup_seconds"] for r in ok]),
                "solve": fitted_exponent(xs, [r["solve_seconds"] for r in ok]),
            }
    return out


def fmt(x, digits=4) -> str:
    return "-" if x is None else f"{x:.{digits}g}"


def markdown(report: dict) -> str:
    lines = ["# Gradient vs value collocation, measured", ""]
    lines += [
        f"Machine: {report['machine']}; torch {torch.__version__}, 1 thread; run took {report['seconds']:.0f} s.",
        "",
    ]
    lines += ["## Per experiment and centre grid", ""]
    lines += [
        "| experiment | grid | solver | points m | avg reward | solve s | setup s | eval s | status |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for ex in report["experiments"]:
        for r in ex["grids"]:
            lines.append(
                f"| {ex['config']} | {r['grid']}^d | {SHORT[r['solver']]} | {r['n_points']} | "
                f"{fmt(r.get('avg_reward'), 6)} | {fmt(r.get('solve_seconds'), 3)} | "
                f"{fmt(r.get('setup_seconds'), 3)} | {fmt(r.get('eval_seconds'), 3)} | {r['status']} |"
            )
    lines += ["", "## Optimality gap against the grid-DP reference (config's own grid for the solvers)", ""]
    for ex in report["experiments"]:
        if not ex["dp"]:
            continue
        dps = ex["dp"]
        head = " | ".join(f"gap to DP {d['grid']['n'][0]}^2" for d in dps)
        lines += [f"**{ex['config']}**", "", f"| method | avg reward | {head} |", "|---|---|" + "---|" * len(dps)]
        for name, m in ex["methods"].items():
            gaps = " | ".join(fmt(d["gap"].get(name), 4) for d in dps)
            lines.append(f"| {SHORT.get(name, name)} | {fmt(m['avg_reward'], 6)} | {gaps} |")
        for d in dps:
            lines.append(
                f"| grid DP {d['grid']['n'][0]}^2 on [{', '.join(fmt(v, 3) for v in d['grid']['low'])}] to "
                f"[{', '.join(fmt(v, 3) for v in d['grid']['high'])}] | {fmt(d['avg_reward'], 6)} | solve "
                f"{d['solve_seconds']:.1f} s, eval {d['eval_seconds']:.1f} s, states outside the grid "
                f"{100 * d['outside_fraction']:.2f} % |" + " |" * (len(dps) - 1)
            )
        lines.append("")
    for axis, title, rows, fits in (
        (
            "k",
            "Solve time against the number of centres k (LQ of configs/lqr.yaml, d = 2, 50 steps)",
            report["scaling_k"],
            report["fit_k"],
        ),
        ("d", "Solve time against the state dimension d (LQ, k = 64, 50 steps)", report["scaling_d"], report["fit_d"]),
    ):
        lines += [f"## {title}", "", f"| {axis} | solver | setup s | solve s | status |", "|---|---|---|---|---|"]
        for r in rows:
            lines.append(
                f"| {r[axis]} | {SHORT[r['solver']]} | {fmt(r.get('setup_seconds'), 3)} | "
                f"{fmt(r.get('solve_seconds'), 3)} | {r['status']} |"
            )
        lines += ["", f"Fitted exponents (time ~ {axis}^e): "]
        lines += [f"- {SHORT[n]}: setup e = {f['setup']:.2f}, solve e = {f['solve']:.2f}" for n, f in fits.items()]
        lines.append("")
    lines += [
        "## The regression alone against d (k = m = 64, a random design of each method's shape, factored once)",
        "",
        "| d | solver | rows x columns | seconds |",
        "|---|---|---|---|",
    ]
    for r in report["scaling_regression"]:
        lines.append(f"| {r['d']} | {SHORT[r['solver']]} | {r['rows']} x {r['columns']} | {fmt(r['seconds'], 3)} |")
    lines += ["", "Fitted exponents (time ~ d^e): "]
    lines += [f"- {SHORT[n]}: e = {e:.2f}" for n, e in report["fit_regression"].items()]
    lines.append("")
    return "\n".join(lines)


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    exps = report["experiments"]
    fig, axes = plt.subplots(2, max(2, len(exps)), figsize=(5 * max(2, len(exps)), 8), squeeze=False)
    for ax, axis, rows in ((axes[0, 0], "k", report["scaling_k"]), (axes[0, 1], "d", report["scaling_d"])):
        for name in METHODS:
            ok = [r for r in rows if r["solver"] == name and r["status"] == "ok"]
            ax.loglog([r[axis] for r in ok], [r["setup_seconds"] for r in ok], "o--", label=f"{SHORT[name]} setup")
            ax.loglog([r[axis] for r in ok], [r["solve_seconds"] for r in ok], "s-", label=f"{SHORT[name]} solve")
        if axis == "d":
            for name in METHODS:
                rr = [r for r in report["scaling_regression"] if r["solver"] == name]
                ax.loglog([r["d"] for r in rr], [r["seconds"] for r in rr], "^:", label=f"{SHORT[name]} regression")
        ax.set_xlabel(axis)
        ax.set_ylabel("seconds")
        ax.set_title(f"time against {axis}")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
    for ax in axes[0, 2:]:
        ax.axis("off")
    for ax, ex in zip(axes[1], exps):
        # with a DP reference: the optimality gap to its finer grid on a log axis (failed fits stay visible as
        # large gaps); without one: the average reward
        best = max((d["avg_reward"] for d in ex["dp"]), default=None)
        for name, _, _ in VARIANTS:
            ok = [r for r in ex["grids"] if r["solver"] == name and r["status"] == "ok"]
            ys = [r["avg_reward"] if best is None else max(best - r["avg_reward"], 1e-7) for r in ok]
            ax.plot([r["grid"] for r in ok], ys, "o-", label=SHORT[name])
        if best is not None:
            ax.set_yscale("log")
        ax.set_title(f"{ex['config']}" + ("" if best is None else f" (gap to DP {ex['dp'][-1]['grid']['n'][0]}^2)"))
        ax.set_xlabel("centres per axis")
        ax.set_ylabel("average reward" if best is None else "optimality gap (clipped at 1e-7)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
    for ax in axes[1, len(exps) :]:
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="*", default=None)
    parser.add_argument("--dp-nodes", nargs=2, type=int, default=[61, 101], help="nodes per axis of the two DPs")
    parser.add_argument("--quick", action="store_true", help="tiny scaling runs and coarse DP, to check the script")
    parser.add_argument("--ray", action="store_true", help="the experiments as Ray tasks (pip install -e '.[ray]')")
    parser.add_argument("--ray-address", help="with --ray: join this Ray cluster instead of a local instance")
    args = parser.parse_args()
    torch.set_num_threads(1)
    begin = time.perf_counter()
    names = args.configs or [n for n in EXPERIMENTS if (ROOT / "configs" / f"{n}.yaml").is_file()]
    dp_nodes = [21, 31] if args.quick else args.dp_nodes
    # torch.func's first transform in a process imports and compiles for seconds: keep it out of the timings.
    timed_solve(
        "value_collocation_derivatives",
        random_lq(2, torch.Generator().manual_seed(0)),
        MixtureBasis(grid([-1, -1], [1, 1], [3, 3], dtype=F64), torch.eye(2, dtype=F64)),
    )
    task = functools.partial(experiment_with_writer, dp_nodes=dp_nodes)
    experiments = map_runs(task, names, use_ray=args.ray, address=args.ray_address)
    print("== scaling", flush=True)
    repeats = 1 if args.quick else 2
    rows_k = scaling_k([5, 7] if args.quick else [5, 7, 9, 11, 13, 15], repeats)
    rows_d = scaling_d([2, 3] if args.quick else [2, 3, 4, 5], 64, repeats)
    rows_r = scaling_regression([2, 3] if args.quick else [2, 3, 4, 5, 6], 64, repeats)
    report = {
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s) of "
        f"{os.cpu_count()} cores",
        "experiments": experiments,
        "scaling_k": rows_k,
        "scaling_d": rows_d,
        "fit_k": exponents(rows_k, "k"),
        "fit_d": exponents(rows_d, "d"),
        "scaling_regression": rows_r,
        "fit_regression": {
            name: fitted_exponent(
                [r["d"] for r in rows_r if r["solver"] == name], [r["seconds"] for r in rows_r if r["solver"] == name]
            )
            for name in METHODS
        },
    }
    report["seconds"] = time.perf_counter() - begin
    out = RESULTS if not args.quick else Path(tempfile.mkdtemp())
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare_solvers.json").write_text(json.dumps(report, indent=1, default=float) + "\n")
    (out / "compare_solvers.md").write_text(markdown(report) + "\n")
    plot(report, out / "compare_solvers.png")
    print(f"wrote {out}/compare_solvers.{{md,json,png}} in {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
