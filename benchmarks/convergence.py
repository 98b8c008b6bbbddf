"""Does gradient collocation converge? GC, the representation's ceiling and the grid-DP optimum against the
resolution, at constant S h^2, on scenarios A, B, C and A2 (issue 14).

    python benchmarks/convergence.py [--scenarios A,B,C,A2] [--quick] [--out DIR] [--dp-nodes 81 121]
                                     [--max-solve-seconds 60] [--max-refine-seconds 200] [--override KEY=VALUE ...]

Per scenario (its experiment config, loaded with ``load_config`` and the overrides, so that every row is what
``python train.py --config configs/NAME.yaml <row's overrides>`` solves):

1. The grid DP reference (the config's ``methods.grid_dp`` options, or the method's defaults) at two node
   counts per axis: both average rewards and their difference (the reference's own resolution error), its
   solve seconds and the share of its trajectory states outside its grid. The finer one is the reference.
2. At each resolution n (n x n centres = collocation points, the kernel precision scaled so that S h^2 stays
   the config's, as the runner's ``solver.resolutions`` does): GC's average reward, its gap to the reference
   (DP - GC, and in % of |DP|), the solve seconds (setup and pass) and the evaluation seconds; divergence is
   a result. Finer resolutions are skipped once a solve took longer than ``--max-solve-seconds``.
3. The ceiling at the same resolution: the reference's gradient field fitted at every step with the solver's
   model and rows (``torchgc.baselines.grid_dp.project_onto_basis``) and rolled out with the same evaluation.
4. Where the config refines (solver.refine), the refined policy at the same resolution, as the run makes it
   (torchgc.refine on the system's planning problem, from the backward pass): its average reward and gap, the
   data starts (they grow with the basis) and the refinement's seconds. Finer resolutions are not refined once
   a refinement took longer than ``--max-refine-seconds``.

Writes DIR/convergence.{md,json,png} (DIR: benchmarks/results, or a temporary directory with --quick unless
--out is given); a run of some scenarios replaces those in an existing report there and keeps the others, each
with the commit it was measured at. --quick runs the two coarsest resolutions per scenario and DPs of 21 and 25
nodes per axis.
Timings are wall-clock with one torch thread; on a shared machine they are noisy.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import NamedTuple

import torch
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.baselines.grid_dp import project_onto_basis  # noqa: E402
from torchgc.basis import grid  # noqa: E402
from torchgc.experiment.build import basis_and_points, planning_problem, solve_config  # noqa: E402
from torchgc.experiment.config import (  # noqa: E402
    ConfigError,
    device,
    load_config,
    refine_settings,
    solver_options,
    torch_dtype,
)
from torchgc.experiment.context import MethodResult, RunContext  # noqa: E402
from torchgc.experiment.methods import run_method  # noqa: E402
from torchgc.refine import refine  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import SCHEMES, DivergenceError  # noqa: E402
from torchgc.systems import build_problem, system_config, system_module  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


class Scenario(NamedTuple):
    config: str  # configs/<config>.yaml
    resolutions: tuple[int, ...]  # centres per axis


# The reference configs carry the DP options (A2's and the pendulum's widened grid) and the same solver block.
# Each ladder includes the config's own grid; --max-solve-seconds cuts it where the factorisation gets too slow.
SCENARIOS = {
    "A": Scenario("point_mass_u", (13, 17, 21, 25, 29, 33, 37)),
    "B": Scenario("arm_2dof", (13, 17, 21, 25, 29, 33)),
    "C": Scenario("pendulum_reference", (17, 21, 25, 29, 33, 37, 41)),
    "A2": Scenario("point_mass_moving_reference", (13, 17, 21, 25, 29)),
}


def evaluated(problem, policy, starts, e) -> tuple[dict, object]:
    """Average reward and seconds of ``policy`` on the config's starts; blown-up trajectories are a status."""
    ev = evaluate(problem, policy, starts, e.samples, e.seed)
    finite = torch.isfinite(ev.returns).all(0)
    row = {"eval_seconds": ev.seconds}
    if not finite.all():
        return row | {"status": f"{int((~finite).sum())}/{finite.numel()} trajectories blow up"}, None
    return row | {"status": "ok", "avg_reward": ev.avg_reward}, ev


def gap(reference: float, reward: float | None) -> dict:
    if reward is None:
        return {}
    return {"gap": reference - reward, "gap_percent": 100.0 * (reference - reward) / abs(reference)}


def grid_dp_runs(cfg, problem, sys_cfg, starts, nodes) -> list[MethodResult]:
    """The grid DP at each of ``nodes`` per axis as the runner's grid_dp method runs it (the config's
    methods.grid_dp options, rolled out from ``starts`` with the config's samples and seed): for each, the
    method's result, with its metrics (avg_reward, solve_seconds, eval_seconds, grid, outside_fraction), its
    evaluation and the solved GridDP (``controller.dp``)."""
    e = cfg.evaluation
    ctx = RunContext(cfg, problem, sys_cfg, starts, e.samples, e.seed, None, Path(tempfile.mkdtemp()), None)
    options = OmegaConf.to_container(cfg.methods.get("grid_dp") or OmegaConf.create({}))
    return [run_method("grid_dp", options | {"n": [n, n]}, ctx) for n in nodes]


def refined(cfg, sys_cfg, problem, sol, basis, n: int, starts, reference: float) -> dict:
    """The refinement of ``sol`` (the backward pass at n centres per axis) as the run makes it, evaluated."""
    settings = refine_settings(cfg.solver)
    try:
        result = refine(
            planning_problem(cfg, sys_cfg, problem), sol.policy, basis, sol.domain, [n] * basis.dim, starts, settings
        )
    except DivergenceError as err:
        return {"status": f"diverged at step {err.step}", "cause": err.cause}
    metrics, _ = evaluated(problem, result.policy, starts, cfg.evaluation)
    return (
        metrics
        | gap(reference, metrics.get("avg_reward"))
        | {
            "seconds": result.seconds,
            "n_data_starts": result.characteristics.states.shape[1],
            "policy": settings.policy,
        }
    )


def scenario(
    label: str, spec: Scenario, overrides: list[str], dp_nodes: list[int], resolutions, max_solve, max_refine
) -> dict:
    path = ROOT / "configs" / f"{spec.config}.yaml"
    cfg = load_config(path, overrides)
    if not hasattr(SCHEMES[cfg.solver.method], "field_targets") or cfg.solver.collocation_points is not None:
        raise ConfigError(
            f"{path}: the convergence benchmark solves gradient collocation with the points at the centres "
            "(solver.method: clamped or rusanov, no solver.collocation_points)"
        )
    dtype, dev = torch_dtype(cfg), device(cfg)
    sys_cfg = system_config(cfg.problem.system, cfg.problem)
    problem = build_problem(cfg.problem.system, sys_cfg, dtype=dtype, device=dev)
    e = cfg.evaluation
    starts = grid(list(e.starts.low), list(e.starts.high), list(e.starts.grid), dtype=dtype, device=dev)
    summarize = getattr(system_module(cfg.problem.system), "summarize", None)
    out: dict = {"scenario": label, "config": spec.config, "overrides": list(overrides), "dp": [], "rows": []}
    print(f"== {label} ({spec.config}): {problem.n_steps} steps", flush=True)

    dps = []
    for n, result in zip(dp_nodes, grid_dp_runs(cfg, problem, sys_cfg, starts, dp_nodes)):
        m = result.metrics
        out["dp"].append({k: m[k] for k in ("avg_reward", "solve_seconds", "eval_seconds", "grid", "outside_fraction")})
        dps.append(result.controller.dp)
        print(
            f"  grid DP {n}^2: {m['avg_reward']:.6g} ({m['solve_seconds']:.1f} s solve), "
            f"{100 * m['outside_fraction']:.2f} % of states outside",
            flush=True,
        )
    reference, dp = out["dp"][-1]["avg_reward"], dps[-1]
    out["reference"] = reference
    out["dp_difference"] = out["dp"][-1]["avg_reward"] - out["dp"][0]["avg_reward"]

    slow = slow_refine = None
    refines = refine_settings(cfg.solver) is not None
    for n in resolutions:
        basis, points = basis_and_points(cfg, dtype, dev, n)
        row: dict = {
            "n": n,
            "overrides": [f"solver.centres.grid=[{n},{n}]", f"solver.precision={basis.precision.tolist()}"],
        }
        if slow is not None:
            out["rows"].append(row | {"status": f"skipped: the {slow[0]}^2 solve took {slow[1]:.0f} s > {max_solve} s"})
            continue
        options = solver_options(cfg.solver)
        try:
            sol = solve_config(cfg, problem, basis, points)
        except DivergenceError as err:
            row |= {"status": f"diverged at step {err.step}", "cause": err.cause}
        else:
            row |= {"solve_seconds": sol.solve_seconds, "setup_seconds": sol.setup_seconds}
            metrics, ev = evaluated(problem, sol.policy, starts, e)
            row |= metrics | gap(reference, metrics.get("avg_reward"))
            if ev is not None and summarize is not None:
                row["summary"] = summarize(sys_cfg, problem, ev)
            if sol.solve_seconds > max_solve:
                slow = (n, sol.solve_seconds)
            if refines and slow_refine is not None:
                row["refined"] = {"status": f"skipped: the {slow_refine[0]}^2 refinement took {slow_refine[1]:.0f} s"}
            elif refines:
                row["refined"] = refined(cfg, sys_cfg, problem, sol, basis, n, starts, reference)
                if row["refined"].get("seconds", 0.0) > max_refine:
                    slow_refine = (n, row["refined"]["seconds"])
        try:
            projection = project_onto_basis(dp, basis, points, cfg.solver.method, options)
        except DivergenceError as err:
            row["ceiling"] = {"status": f"projection failed at step {err.step}", "cause": err.cause}
        else:
            if cfg.solver.clamp_to_domain:  # the policy option the run applies to its own solution
                projection.policy.clamp_to(points.amin(0), points.amax(0))
            metrics, _ = evaluated(problem, projection.policy, starts, e)
            row["ceiling"] = (
                metrics
                | gap(reference, metrics.get("avg_reward"))
                | {
                    "seconds": projection.seconds,
                    "max_residual": float(projection.residual.max()),
                }
            )
        out["rows"].append(row)
        r = row.get("refined", {})
        print(
            f"  {n}^2: GC {row['status']} {row.get('avg_reward', '')} ({row.get('solve_seconds', 0):.1f} s), "
            f"ceiling {row['ceiling']['status']} {row['ceiling'].get('avg_reward', '')}"
            + (f", refined {r['status']} {r.get('avg_reward', '')} ({r.get('seconds', 0):.1f} s)" if r else ""),
            flush=True,
        )
    return out


def cell(row: dict, key: str, digits: int = 6) -> str:
    """row[key] with ``digits`` significant digits, "-" where the row has none (a failed or skipped run)."""
    return "-" if row.get(key) is None else f"{row[key]:.{digits}g}"


def markdown(report: dict) -> str:
    done = len(report["scenarios"])
    lines = [
        "# Convergence of gradient collocation against the resolution (constant S h^2)",
        "",
        f"Machine: {report['machine']}; torch {report['torch']}, 1 thread; "
        + "; ".join(
            f"{sc['scenario']}: commit {sc.get('commit', report['commit'])}, {sc['seconds']:.0f} s"
            if sc.get("seconds") is not None
            else f"{sc['scenario']}: commit {sc.get('commit', report['commit'])}"
            for sc in report["scenarios"]
        )
        + ("" if done == len(report["requested"]) else f" for {done} of the {len(report['requested'])} scenarios")
        + ". Written by `python benchmarks/convergence.py"
        + "".join(f" {a}" for a in report["argv"])
        + "`.",
        "",
        "Gap = DP - method (the finer DP is the reference), in % of |DP|. Ceiling: the DP's gradient field "
        "projected at every step onto the same mixture with the solver's rows, rolled out the same way. "
        "Solve s: GC's setup and backward pass. Refined: that backward pass followed by the config's refinement "
        "(solver.refine), from the data starts listed; refine s is its time alone.",
        "",
    ]
    for sc in report["scenarios"]:
        d0, d1 = sc["dp"]
        n0, n1 = d0["grid"]["n"][0], d1["grid"]["n"][0]
        lines += [
            f"## {sc['scenario']}: {sc['config']}",
            "",
            f"| centres | GC | ceiling | refined | DP {n0}^2 | DP {n1}^2 | GC gap % | ceiling gap % | refined gap % "
            "| data starts | solve s | refine s | status |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in sc["rows"]:
            c, f = r.get("ceiling", {}), r.get("refined", {})
            status = r["status"] + "".join(
                f"; {name}: {part['status']}"
                for name, part in (("ceiling", c), ("refined", f))
                if part.get("status", "ok") != "ok"
            )
            lines.append(
                f"| {r['n']}^2 | {cell(r, 'avg_reward')} | {cell(c, 'avg_reward')} | {cell(f, 'avg_reward')} | "
                f"{cell(d0, 'avg_reward')} | {cell(d1, 'avg_reward')} | {cell(r, 'gap_percent', 3)} | "
                f"{cell(c, 'gap_percent', 3)} | {cell(f, 'gap_percent', 3)} | {f.get('n_data_starts', '-')} | "
                f"{cell(r, 'solve_seconds', 3)} | {cell(f, 'seconds', 3)} | {status} |"
            )
        lines += [
            "",
            "| grid DP | on | avg reward | solve s | eval s | states outside the grid |",
            "|---|---|---|---|---|---|",
        ]
        for d in sc["dp"]:
            lo, hi = (", ".join(f"{v:.3g}" for v in d["grid"][k]) for k in ("low", "high"))
            lines.append(
                f"| {d['grid']['n'][0]}^2 | [{lo}] to [{hi}] | {cell(d, 'avg_reward')} | {d['solve_seconds']:.1f} | "
                f"{d['eval_seconds']:.1f} | {100 * d['outside_fraction']:.2f} % |"
            )
        lines += ["", f"DP {n1}^2 - DP {n0}^2: {sc['dp_difference']:.3g}.", ""]
    return "\n".join(lines)


def plot(report: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scs = report["scenarios"]
    fig, axes = plt.subplots(1, len(scs), figsize=(4.5 * len(scs), 4), squeeze=False)
    for ax, sc in zip(axes[0], scs):
        # gaps below 1e-4 (a method at or above the reference) are drawn at 1e-4 so that they stay visible;
        # a diverged or skipped resolution is a break in the line
        parts = (
            ("GC backward pass", lambda r: r),
            ("ceiling", lambda r: r.get("ceiling", {})),
            ("GC refined", lambda r: r.get("refined", {})),
        )
        for label, get in parts:
            if not any(get(r) for r in sc["rows"]):
                continue
            gaps = [max(get(r).get("gap_percent", math.nan), 1e-4) for r in sc["rows"]]
            ax.plot([r["n"] for r in sc["rows"]], gaps, "o-", label=label)
        ax.axhline(
            max(100 * abs(sc["dp_difference"]) / abs(sc["reference"]), 1e-4), color="grey", ls=":", label="DP x2 diff"
        )
        ax.set_yscale("log")
        ax.set_title(f"{sc['scenario']} ({sc['config']})")
        ax.set_xlabel("centres per axis")
        ax.set_ylabel("gap to the grid DP, % (floor 1e-4)")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "torchgc"], cwd=ROOT, capture_output=True, text=True)
    except OSError:
        return "unknown"
    return head.stdout.strip() + (" (torchgc modified)" if dirty.stdout.strip() else "") or "unknown"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS), help="comma-separated, of " + ", ".join(SCENARIOS))
    parser.add_argument("--quick", action="store_true", help="two coarse resolutions and small DPs, to check it")
    parser.add_argument("--out", type=Path, default=None, help="output directory")
    parser.add_argument("--dp-nodes", nargs=2, type=int, default=None, help="nodes per axis of the two DPs")
    parser.add_argument("--max-solve-seconds", type=float, default=60.0, help="skip finer grids after a slower solve")
    parser.add_argument(
        "--max-refine-seconds", type=float, default=200.0, help="refine no finer grid after a slower refinement"
    )
    parser.add_argument("--override", action="append", default=[], help="a config override KEY=VALUE (repeatable)")
    args = parser.parse_args(argv)
    names = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    unknown = [s for s in names if s not in SCENARIOS]
    if unknown or not names:
        parser.error(f"--scenarios: unknown {unknown}; known: {', '.join(SCENARIOS)}")
    dp_nodes = args.dp_nodes or ([21, 25] if args.quick else [81, 121])
    if dp_nodes[0] >= dp_nodes[1]:
        parser.error("--dp-nodes: the second DP must be the finer one")
    torch.set_num_threads(1)
    begin, measured = time.perf_counter(), commit()  # the code measured, before anything can change it
    out = args.out or (Path(tempfile.mkdtemp()) if args.quick else RESULTS)
    out.mkdir(parents=True, exist_ok=True)
    report = {
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} thread(s) of "
        f"{os.cpu_count()} cores",
        "torch": torch.__version__,
        "commit": measured,
        "argv": sys.argv[1:] if argv is None else list(argv),
        "requested": names,
        "scenarios": [],
    }
    writers = {
        "json": lambda path: path.write_text(json.dumps(report, indent=1, default=float) + "\n"),
        "md": lambda path: path.write_text(markdown(report) + "\n"),
        "png": lambda path: plot(report, path),
    }
    kept = []  # a run of some scenarios replaces those in an existing report and keeps the others
    if (out / "convergence.json").exists() and not args.quick:
        earlier = json.loads((out / "convergence.json").read_text())
        for sc in earlier["scenarios"]:
            if sc["scenario"] not in names:
                kept.append({"commit": earlier["commit"], "seconds": None} | sc)
    order = {n: i for i, n in enumerate(SCENARIOS)}
    fresh = []
    for name in names:  # the files are rewritten after each scenario, so that a cut-short run keeps its results
        spec = SCENARIOS[name]
        resolutions = spec.resolutions[:2] if args.quick else spec.resolutions
        started = time.perf_counter()
        result = scenario(
            name, spec, args.override, dp_nodes, resolutions, args.max_solve_seconds, args.max_refine_seconds
        )
        fresh.append(result | {"commit": measured, "seconds": time.perf_counter() - started})
        report["scenarios"] = sorted(kept + fresh, key=lambda sc: order[sc["scenario"]])
        report["requested"] = sorted({*names, *(sc["scenario"] for sc in kept)}, key=order.get)
        report["seconds"] = time.perf_counter() - begin
        for suffix, write in writers.items():
            write(out / f"convergence.{suffix}")
    print(f"wrote {out}/convergence.{{{','.join(writers)}}} in {report['seconds']:.0f} s")


if __name__ == "__main__":
    main()
