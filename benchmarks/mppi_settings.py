"""The search that chose configs/cartpole.yaml's MPPI samples and temperature.

    python benchmarks/mppi_settings.py                                   # the default grid below
    python benchmarks/mppi_settings.py --samples 256 --temperatures 0.01 0.03

Each row: MPPI's average reward over the config's starts (torchgc.rollout.evaluate, the run's metric), the
share of starts that end upright, and the seconds of the simulation (MPPI plans while it is simulated).
The temperature also sets the control noise, Sigma = lambda q^{-1} / dt (torchgc/baselines/mppi.py).
Writes benchmarks/results/mppi_settings.{md,json} after every row; rows of earlier runs with other settings
are kept, so several runs build one table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.baselines.mppi import MPPIController, MPPISettings  # noqa: E402
from torchgc.basis import grid  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402
from torchgc.systems.cartpole import summarize  # noqa: E402

CONFIG = ROOT / "configs" / "cartpole.yaml"
RESULTS = ROOT / "benchmarks" / "results"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--samples", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--temperatures", type=float, nargs="+", default=[0.0001, 0.0003, 0.001, 0.003])
    parser.add_argument("--plan-horizon", type=float, default=None, help="seconds; default: to the horizon")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(CONFIG)
    sys_cfg = system_config("cartpole", cfg.problem)
    problem = build_problem("cartpole", sys_cfg)
    e = cfg.evaluation.starts
    starts = grid(e.low, e.high, e.grid, dtype=torch.float64)
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / "mppi_settings.json"
    rows = json.loads(path.read_text()) if path.is_file() else []
    for samples in args.samples:
        for temperature in args.temperatures:
            settings = MPPISettings(samples=samples, temperature=temperature, plan_horizon=args.plan_horizon)
            ev = evaluate(problem, MPPIController(problem, settings), starts)
            upright = summarize(sys_cfg, problem, ev)["upright_fraction"]
            noise = (temperature / (problem.dt * sys_cfg.control_cost)) ** 0.5
            key = dict(samples=samples, temperature=temperature, plan_horizon=args.plan_horizon)
            rows = [r for r in rows if {k: r[k] for k in key} != key]
            rows.append(
                key | dict(noise_std=noise, avg_reward=ev.avg_reward, upright_fraction=upright, seconds=ev.seconds)
            )
            rows.sort(key=lambda r: (r["plan_horizon"] or 0.0, r["samples"], r["temperature"]))
            print(
                f"samples {samples}, temperature {temperature:g}: {ev.avg_reward:.4f} ({ev.seconds:.0f} s)", flush=True
            )
            path.write_text(json.dumps(rows, indent=2) + "\n")
            _write_table(rows, starts.shape[0])


def _write_table(rows: list[dict], n_starts: int) -> None:
    lines = [
        f"# MPPI settings on configs/cartpole.yaml ({n_starts} starts; one thread, shared 2-core machine)\n",
        "| samples | temperature | noise std | plan horizon | avg reward | upright | seconds |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['samples']} | {r['temperature']:g} | {r['noise_std']:.3g} | {r['plan_horizon'] or 'to the end'} | "
            f"{r['avg_reward']:.4f} | {r['upright_fraction']:.2f} | {r['seconds']:.0f} |"
        )
    (RESULTS / "mppi_settings.md").write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
