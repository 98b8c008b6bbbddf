"""Which solver keys do the experiment configs still set, and what does each one buy? (issue 14)

    python benchmarks/config_keys.py [--configs point_mass_u,pendulum,...] [--out DIR]

For each config, the solver keys whose value differs from the library default are listed, except the
resolution (``centres``, ``collocation_points``, ``precision``) and the run-mode keys (``sweep``). Gradient
collocation then solves the config three ways: as it is, with every listed key reset to its default, and with
each key reset alone. Each row reports the average reward over the config's starts (its Monte-Carlo draws for
a noisy problem), the system's own metrics (goal reached, obstacles touched: its ``summarize`` hook) and the
solve seconds; a divergence is a row too, with its step. The difference between the first row and the others
is each key's measured reason.

Writes DIR/config_keys.{md,json} (DIR: benchmarks/results); a run of some configs replaces those in an existing
file and keeps the others. Wall-clock seconds with one torch thread.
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
from omegaconf import OmegaConf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.experiment.build import basis_and_points, config_grid, solve_config  # noqa: E402
from torchgc.experiment.config import SolverConfig, device, load_config, torch_dtype  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import DivergenceError  # noqa: E402
from torchgc.systems import build_problem, system_config, system_module  # noqa: E402

CONFIGS = [
    "point_mass_u",
    "point_mass_u_noisy",
    "pendulum",
    "arm_2dof",
    "point_mass_moving",
    "point_mass_moving_staggered",
]
# Not in the default list: cartpole, whose 9^4 solve takes minutes and diverges, and whose dense variant (its
# truncation at the default 0) cannot be stored.
RESOLUTION_KEYS = {"centres", "collocation_points", "precision", "sweep", "sweep_scale_precision"}


def set_keys(cfg) -> dict:
    """The solver keys of ``cfg`` that differ from the library defaults (resolution and run-mode keys aside)."""
    out = {}
    for f in dataclasses.fields(SolverConfig):
        if f.name in RESOLUTION_KEYS or f.default is dataclasses.MISSING:
            continue
        value = OmegaConf.to_container(cfg.solver)[f.name]
        if value != f.default:
            out[f.name] = value
    return out


def defaults_of(keys) -> dict:
    return {f.name: f.default for f in dataclasses.fields(SolverConfig) if f.name in keys}


def run(name: str, reset: dict) -> dict:
    """One GC solve of config ``name`` with the solver keys in ``reset`` set to the given values."""
    cfg = load_config(ROOT / "configs" / f"{name}.yaml")
    for key, value in reset.items():
        OmegaConf.update(cfg, f"solver.{key}", value, merge=False)
    dtype, dev = torch_dtype(cfg), device(cfg)
    sys_cfg = system_config(cfg.problem.system, cfg.problem)
    problem = build_problem(cfg.problem.system, sys_cfg, dtype=dtype, device=dev)
    basis, points = basis_and_points(cfg, dtype, dev)
    e = cfg.evaluation
    starts = config_grid(e.starts, dtype, dev, key="evaluation.starts")
    row = {"reset": sorted(reset)}
    start = time.perf_counter()
    try:
        solution = solve_config(cfg, problem, basis, points)
    except DivergenceError as err:
        return row | {"status": f"diverged (step {err.step})", "solve_seconds": time.perf_counter() - start}
    row["solve_seconds"] = solution.solve_seconds
    evaluation = evaluate(problem, solution.policy, starts, samples=e.samples, seed=e.seed)
    row |= {"status": "ok", "avg_reward": evaluation.avg_reward}
    if not torch.isfinite(evaluation.returns).all():
        row["status"] = "non-finite returns"
    summarize = getattr(system_module(cfg.problem.system), "summarize", None)
    if summarize is not None:
        row["metrics"] = {
            k: v for k, v in summarize(sys_cfg, problem, evaluation).items() if isinstance(v, float | int)
        }
    return row


def metric_text(metrics: dict | None) -> str:
    if not metrics:
        return ""
    wanted = ("reached_fraction", "touch_fraction", "touching_trajectories", "min_clearance", "upright_fraction")
    return ", ".join(f"{k} {metrics[k]:.3g}" for k in wanted if k in metrics)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", default=",".join(CONFIGS))
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    results = {}
    for name in args.configs.split(","):
        begin = time.perf_counter()
        keys = set_keys(load_config(ROOT / "configs" / f"{name}.yaml"))
        rows = []
        if keys:
            defaults = defaults_of(keys)
            variants = [{}, defaults] + ([{k: defaults[k]} for k in keys] if len(keys) > 1 else [])
            for reset in variants:
                rows.append(run(name, reset))
                print(name, json.dumps(rows[-1]), flush=True)
        seconds = time.perf_counter() - begin
        results[name] = {"keys": keys, "defaults": defaults_of(keys), "rows": rows, "seconds": seconds}
    meta = {"machine": platform.platform(), "torch": torch.__version__, "threads": 1}
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "config_keys.json"
    if path.exists():  # a run of some configs replaces those and keeps the others, in CONFIGS order
        earlier = json.loads(path.read_text())["configs"] | results
        results = {
            name: earlier[name]
            for name in sorted(earlier, key=lambda n: (n not in CONFIGS, CONFIGS.index(n) if n in CONFIGS else 0))
        }
    path.write_text(json.dumps({"meta": meta, "configs": results}, indent=1))
    lines = [
        "# Solver keys the experiment configs set beyond the resolution, and what each buys",
        "",
        f"`python benchmarks/config_keys.py` (one thread, {meta['machine']}; each config's seconds in the JSON). GC "
        "solved as configured, with every listed key at the library default, and with each key alone at its default.",
        "",
        "| config | keys it sets (value; default) | solved with | status | avg reward | metrics | solve s |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, res in results.items():
        keys = res["keys"]
        listed = "; ".join(f"`{k}` {v} ({res['defaults'][k]})" for k, v in keys.items()) or "none"
        if not res["rows"]:
            lines.append(f"| {name} | {listed} | | | | | |")
            continue
        for i, row in enumerate(res["rows"]):
            reset = row["reset"]
            how = (
                "the config"
                if not reset
                else (
                    "every key at its default"
                    if len(reset) == len(keys) and len(keys) > 1
                    else f"`{reset[0]}` at its default"
                )
            )
            reward = f"{row['avg_reward']:.4g}" if "avg_reward" in row else "-"
            lines.append(
                f"| {name if i == 0 else ''} | {listed if i == 0 else ''} | {how} | {row['status']} | {reward} | "
                f"{metric_text(row.get('metrics'))} | {row['solve_seconds']:.1f} |"
            )
    (args.out / "config_keys.md").write_text("\n".join(lines) + "\n")
    print(f"wrote {args.out / 'config_keys.md'}")


if __name__ == "__main__":
    main()
