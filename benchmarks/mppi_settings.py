"""The search that chose configs/cartpole.yaml's MPPI samples and temperature.

    python benchmarks/mppi_settings.py                                   # the default grid below
    python benchmarks/mppi_settings.py --samples 256 --temperatures 0.01 0.03

Each row: MPPI's average reward over the config's starts (torchgc.rollout.evaluate, the run's metric), the
share of starts that end upright, and the seconds of the simulation (MPPI plans while it is simulated).
The temperature also sets the control noise, Sigma = lambda q^{-1} / dt (torchgc/baselines/mppi.py).
Writes benchmarks/results/mppi_settings.{md,json}, a row at a time.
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
    header = (
        f"# MPPI settings on configs/cartpole.yaml ({starts.shape[0]} starts, plan horizon "
        f"{args.plan_horizon or 'to the end'}, one thread, shared 2-core machine)\n\n"
        "| samples | temperature | noise std | avg reward | upright | seconds |\n|---|---|---|---|---|---|\n"
    )
    (RESULTS / "mppi_settings.md").write_text(header)
    rows = []
    for samples in args.samples:
        for temperature in args.temperatures:
            settings = MPPISettings(samples=samples, temperature=temperature, plan_horizon=args.plan_horizon)
            ev = evaluate(problem, MPPIController(problem, settings), starts)
            upright = summarize(sys_cfg, problem, ev)["upright_fraction"]
            noise = (temperature / (problem.dt * sys_cfg.control_cost)) ** 0.5
            row = dict(
                samples=samples,
                temperature=temperature,
                noise_std=noise,
                avg_reward=ev.avg_reward,
                upright_fraction=upright,
                seconds=ev.seconds,
                plan_horizon=args.plan_horizon,
            )
            rows.append(row)
            line = (
                f"| {samples} | {temperature:g} | {noise:.3g} | {ev.avg_reward:.4f} | {upright:.2f} | "
                f"{ev.seconds:.0f} |\n"
            )
            with open(RESULTS / "mppi_settings.md", "a") as f:
                f.write(line)
            print(line, end="", flush=True)
            (RESULTS / "mppi_settings.json").write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
