"""How fast is the backward pass? Dense against sparse from K = 500 to 30,000, the truncation tolerance,
scenario A's solve, and gradient collocation against the grid DP on A, B and C (issue 16).

    python benchmarks/speed.py [--sections scaling,truncation,scenario_a,grid_dp] [--device cpu] [--quick]

1. scaling: a kinematic point mass (a = 0, b = I, q = I, g = 0, g_T = -(x - x*)'(x - x*)), n^d centres =
   collocation points on [-3, 9]^d with S h^2 fixed, 20 steps of dt = 0.01, for d = 2 at n = 13 .. 100
   (K = 507 .. 30,000) and d = 4 at n = 9 (K = 32,805). Each point runs in its own process, so that its peak
   memory (resident set on the CPU, allocated memory on CUDA) is its own: setup (basis derivatives, design,
   factor) and per-step seconds, for the dense solve and the sparse Cholesky (truncated basis). The dense solve
   is skipped where its K x K matrices would not fit in --dense-max-gb.
2. truncation: scenario A (configs/point_mass_u.yaml) with the truncation tolerance from 0 to 1e-2: the
   policy's largest relative error against the dense basis's at the starts, the average reward, the solve
   seconds with the dense and the sparse solve.
3. scenario_a: scenario A's solve (setup + pass) with the config as it is, best of 3.
4. grid_dp: on A, B and C (configs point_mass_u, arm_2dof, pendulum_reference) the solve seconds and average
   reward of gradient collocation at the config's resolution against the in-project grid DP at each of
   --dp-nodes per axis (convergence.grid_dp_runs: the runner's grid_dp method, its config options, the same
   evaluation), and the coarsest DP at least as good as GC: the time it takes the DP to match GC.

Writes benchmarks/results/speed.md and .json (or --out DIR; speed_cuda.* for a CUDA device); a run of some
sections replaces those sections of an existing file and keeps the others. Wall-clock seconds with one torch
thread; on a shared machine they are noisy: compare the ratios of one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from convergence import grid_dp_runs  # noqa: E402
from report import speed_tables  # noqa: E402

from torchgc.basis import MixtureBasis, grid  # noqa: E402
from torchgc.experiment.build import basis_and_points, solve_config  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.problem import Problem  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import solve  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402

# C's reference config is pendulum.yaml with the DP's grid widened (methods.grid_dp), the same GC solve.
GRID_DP_SCENARIOS = {"A": "point_mass_u", "B": "arm_2dof", "C": "pendulum_reference"}
DP_NODES = (11, 16, 18, 21, 26, 31, 41, 46, 51, 56, 61, 81, 121)  # finer where GC's rewards fall between rungs


def point_mass(d: int, horizon: float, dtype, device) -> Problem:
    """The kinematic point mass of the scaling section: dx = u dt, reward -1/2 |u|^2, goal at (8, 3, 0, ..)."""
    goal = torch.zeros(d, dtype=dtype, device=device)
    goal[:2] = torch.tensor([8.0, 3.0], dtype=dtype, device=device)
    return Problem(
        state_dim=d,
        drift=lambda x: torch.zeros_like(x),
        control_matrix=lambda x: torch.eye(d, dtype=x.dtype, device=x.device).expand(x.shape[0], d, d),
        control_cost=torch.eye(d, dtype=dtype, device=device),
        state_reward=lambda t, x: torch.zeros_like(x[:, 0]),
        terminal_reward=lambda x: -((x - goal) ** 2).sum(-1),
        horizon=horizon,
        dt=0.01,
        name="point_mass_nd",
    )


def one_point(spec: dict) -> dict:
    """Solve one scaling point in this process and report its times and peak memory."""
    torch.set_num_threads(1)
    dev = torch.device(spec["device"])
    d, n = spec["d"], spec["n"]
    h = 12.0 / (n - 1)
    basis = MixtureBasis(
        grid([-3.0] * d, [9.0] * d, [n] * d, dtype=torch.float64, device=dev),
        spec["sh2"] / h**2 * torch.eye(d, dtype=torch.float64, device=dev),
        truncation=spec["tol"],
    )
    problem = point_mass(d, 0.2, torch.float64, dev)
    solve(point_mass(d, 0.02, torch.float64, dev), MixtureBasis(basis.centres[:2], basis.precision))  # warm-up
    base_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    sol = solve(problem, basis, options={"linear_solver": spec["solver"]})
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)
        peak_gb = torch.cuda.max_memory_allocated(dev) / 2**30
    else:
        peak_gb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base_rss) / 2**20  # kB -> GB
    return {
        **spec,
        "K": basis.n_features,
        "window": basis.n_window,
        "setup_seconds": sol.setup_seconds,
        "step_ms": 1e3 * (sol.solve_seconds - sol.setup_seconds) / problem.n_steps,
        "solve_seconds": sol.solve_seconds,
        "peak_gb": peak_gb,
        "max_residual": float(sol.diagnostics["residual"].max()),
    }


def scaling(args) -> list[dict]:
    points = [(2, n) for n in ((13, 25, 41) if args.quick else (13, 25, 41, 71, 100))] + [(4, 9)]
    rows = []
    for d, n in points:
        K = 3 * n**2 if d == 2 else 5 * n**4
        sh2, tol = (0.4, 1e-6) if d == 2 else (args.sh2_4d, args.tol_4d)
        solvers = ["sparse"]
        # the dense path holds the normal matrix, its eigenvectors and the (K, R) solve matrix
        if 8 * 3 * K * K * (1 + d) / 2**30 <= args.dense_max_gb:
            solvers.insert(0, "dense")
        for solver in solvers:
            spec = {"d": d, "n": n, "sh2": sh2, "tol": tol if solver != "dense" else 0.0, "solver": solver}
            spec["device"] = args.device
            cmd = [sys.executable, __file__, "--one", json.dumps(spec)]
            run = subprocess.run(cmd, capture_output=True, text=True, timeout=args.point_timeout)
            if run.returncode != 0:
                row = {**spec, "K": K, "error": run.stderr.strip().splitlines()[-1] if run.stderr else "failed"}
            else:
                row = json.loads(run.stdout.strip().splitlines()[-1])
            rows.append(row)
            print(json.dumps(row), flush=True)
        if "dense" not in solvers:
            skipped = f"over --dense-max-gb {args.dense_max_gb}"
            rows.append({"d": d, "n": n, "K": K, "solver": "dense", "skipped": skipped})
    return rows


def config_setup(name: str, device: str, overrides=()):
    cfg = load_config(ROOT / "configs" / f"{name}.yaml", list(overrides))
    dev = torch.device(device)
    problem = build_problem(cfg.problem.system, system_config(cfg.problem.system, cfg.problem), device=dev)
    basis, points = basis_and_points(cfg, torch.float64, dev)
    e = cfg.evaluation.starts
    starts = grid(list(e.low), list(e.high), list(e.grid), dtype=torch.float64, device=dev)
    return cfg, problem, basis, points, starts


def truncation(args) -> list[dict]:
    cfg, problem, basis, points, starts = config_setup("point_mass_u", args.device)
    solve_config(cfg, problem, basis, points)  # warms torch.func up, so that the first row's time is a solve's
    reference = None
    rows = []
    for tol in (0.0, 1e-9, 1e-6, 1e-4, 1e-3, 1e-2):
        cut = MixtureBasis(basis.centres, basis.precision, truncation=tol)
        for solver in ("dense", "sparse"):
            cfg.solver.linear_solver = solver
            sol = solve_config(cfg, problem, cut, points)
            steps = (0, problem.n_steps // 2, problem.n_steps)
            p = torch.stack([sol.policy.value_gradient_at_step(n, starts) for n in steps])
            reference = p if reference is None else reference
            ev = evaluate(problem, sol.policy, starts)
            row = {
                "tol": tol,
                "solver": solver,
                "window": cut.n_window,
                "policy_error": float((p - reference).norm(dim=-1).max() / reference.norm(dim=-1).max()),
                "avg_reward": ev.avg_reward,
                "solve_seconds": sol.solve_seconds,
                "setup_seconds": sol.setup_seconds,
            }
            rows.append(row)
            print(json.dumps(row), flush=True)
    return rows


def scenario_a(args) -> dict:
    cfg, problem, basis, points, starts = config_setup("point_mass_u", args.device)
    sols = [solve_config(cfg, problem, basis, points) for _ in range(4)]  # the first warms torch.func up
    best = min(sols[1:], key=lambda s: s.solve_seconds)
    row = {"solve_seconds": best.solve_seconds, "setup_seconds": best.setup_seconds}
    row["first_solve"] = sols[0].solve_seconds
    print(json.dumps(row), flush=True)
    return row


def versus_grid_dp(args) -> list[dict]:
    """GC at the config's resolution against the grid DP at each of --dp-nodes per axis: the coarsest DP whose
    average reward is at least GC's (what it costs the DP to match GC) and the finest (the converged one)."""
    rows = []
    for label, name in GRID_DP_SCENARIOS.items():
        cfg, problem, basis, points, starts = config_setup(name, args.device)
        e = cfg.evaluation
        solve_config(cfg, problem, basis, points)  # warm-up
        sol = solve_config(cfg, problem, basis, points)
        gc = evaluate(problem, sol.policy, starts, e.samples, e.seed)
        sys_cfg = system_config(cfg.problem.system, cfg.problem)
        dp = []
        for n, result in zip(args.dp_nodes, grid_dp_runs(cfg, problem, sys_cfg, starts, args.dp_nodes)):
            m = result.metrics
            dp.append({"nodes": n, **{k: m[k] for k in ("solve_seconds", "avg_reward", "outside_fraction")}})
            print(json.dumps({"scenario": label, **dp[-1]}), flush=True)
        as_good = [r for r in dp if r["avg_reward"] >= gc.avg_reward]
        match = min(as_good, key=lambda r: r["nodes"]) if as_good else None
        finest = max(dp, key=lambda r: r["nodes"])
        row = {
            "scenario": label,
            "config": name,
            "gc_grid": list(cfg.solver.centres.grid),
            "gc_solve_seconds": sol.solve_seconds,
            "gc_avg_reward": gc.avg_reward,
            "dp": dp,
            # every DP row at least as good as GC: the coarsest of the ladder is the match, and may be better
            "every_dp_as_good": len(as_good) == len(dp),
            "match_nodes": match and match["nodes"],
            "match_ratio": match and match["solve_seconds"] / sol.solve_seconds,
            "finest_nodes": finest["nodes"],
            "finest_ratio": finest["solve_seconds"] / sol.solve_seconds,
        }
        rows.append(row)
        print(json.dumps({k: v for k, v in row.items() if k != "dp"}), flush=True)
    return rows


def markdown(results: dict) -> str:
    """speed.md: the tables of benchmarks/report.py's speed section, for the sections measured."""
    title = [
        "# Backward-pass speed (benchmarks/speed.py)",
        "",
        f"Device {results['device']}; one torch thread. Wall-clock seconds: compare the ratios within one table.",
        "",
    ]
    return "\n".join(title + speed_tables(results)).rstrip()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sections", default="scaling,truncation,scenario_a,grid_dp")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true", help="scaling up to K = 5043 only")
    parser.add_argument("--dense-max-gb", type=float, default=4.0)
    parser.add_argument("--sh2-4d", type=float, default=3.0, help="S h^2 of the 4-D point")
    parser.add_argument("--tol-4d", type=float, default=1e-2, help="truncation of the 4-D point")
    parser.add_argument("--dp-nodes", type=int, nargs="+", default=list(DP_NODES), help="the grid DP's ladder")
    parser.add_argument("--point-timeout", type=float, default=1800.0)
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    parser.add_argument("--one", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_point(json.loads(args.one))))
        return
    torch.set_num_threads(1)
    results = {
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}",
        "device": args.device if args.device == "cpu" else torch.cuda.get_device_name(torch.device(args.device)),
    }
    sections = {"scaling": scaling, "truncation": truncation, "scenario_a": scenario_a, "grid_dp": versus_grid_dp}
    args.out.mkdir(parents=True, exist_ok=True)
    stem = "speed" if args.device == "cpu" else "speed_cuda"
    path = args.out / f"{stem}.json"
    # sections run separately are merged into the existing file, so that each table keeps its own run
    results = {**(json.loads(path.read_text()) if path.exists() else {}), **results}
    measured = results.setdefault("measured", {})
    for name in args.sections.split(","):
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        measured[name] = {"commit": commit.stdout.strip(), "load_average": os.getloadavg()[0]}
        results[name] = sections[name](args)
        path.write_text(json.dumps(results, indent=2) + "\n")
        (args.out / f"{stem}.md").write_text(markdown(results) + "\n")


if __name__ == "__main__":
    main()
