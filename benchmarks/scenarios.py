"""The README's results table: each experiment config's full run (train.py's runner), its own method against
its baseline and against the grid-DP optimum, measured in one process at one commit.

    python benchmarks/scenarios.py [--configs lqr point_mass_u ...] [--figure docs/scenario_a.png]

Each config runs as ``python train.py --config configs/NAME.yaml`` does, with ``methods.grid_dp`` added last
(121^2 nodes, its gap to every earlier method) for the deterministic 2-D configs whose ``methods`` lack it; C runs on
``pendulum_reference.yaml`` (the DP grid widened to |thetadot| <= 9) and A2 on ``point_mass_moving_reference``.
Writes ``benchmarks/results/scenarios.json``: the machine, torch, the commit, and per config every method's
metrics.json entry; ``benchmarks/report.py`` turns it into the README's table and docs/results.md. With
``--figure`` scenario A's trajectory figure (GC beside the potential field) is copied there.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.experiment.runner import run  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
# label: (config, the scenario of docs/scenarios.md, the baselines' method keys, " "-separated)
SCENARIOS = {
    "lqr": ("lqr", "linear-quadratic", "riccati"),
    "point_mass_u": ("point_mass_u", "A", "potential_field"),
    "point_mass_u_noisy": ("point_mass_u_noisy", "A-noisy", "potential_field"),
    "pendulum": ("pendulum_reference", "C", "ilqr"),
    "arm_2dof": ("arm_2dof", "B", "potential_field"),
    "point_mass_moving": ("point_mass_moving_reference", "A2", "potential_field"),
    "cartpole": ("cartpole", "cart-pole", "ilqr mppi"),
}


def commit() -> str:
    out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    dirty = subprocess.run(["git", "status", "--porcelain", "torchgc", "configs"], cwd=ROOT, capture_output=True)
    return out.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def scenario(label: str, work: Path, figure: Path | None) -> dict:
    config, name, baseline = SCENARIOS[label]
    cfg = load_config(ROOT / "configs" / f"{config}.yaml")
    overrides = []
    if "grid_dp" not in cfg.methods and len(cfg.solver.centres.grid) == 2 and cfg.problem.get("diffusion") is None:
        overrides.append("methods.grid_dp={}")
    cfg = load_config(ROOT / "configs" / f"{config}.yaml", overrides)
    run_dir = work / label
    begin = time.perf_counter()
    metrics = run(cfg, run_dir, progress=False)
    if figure is not None and label == "point_mass_u":
        figure.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(run_dir / "trajectories.png", figure)
    return {
        "label": label,
        "scenario": name,
        "config": config,
        "overrides": overrides,
        "baseline": baseline,
        "solver_method": cfg.solver.method,
        "methods": metrics["methods"],
        "seconds": time.perf_counter() - begin,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--configs", nargs="+", default=list(SCENARIOS), choices=list(SCENARIOS))
    parser.add_argument("--figure", type=Path, default=None, help="copy scenario A's trajectories.png here")
    parser.add_argument("--out", type=Path, default=RESULTS / "scenarios.json")
    args = parser.parse_args()
    report = {
        "machine": f"{platform.machine()}, {torch.get_num_threads()} thread(s) of {torch.multiprocessing.cpu_count()} "
        "cores",
        "torch": torch.__version__,
        "commit": commit(),
        "command": "python benchmarks/scenarios.py " + " ".join(sys.argv[1:]),
        "scenarios": [],
    }
    with tempfile.TemporaryDirectory() as work:
        for label in args.configs:
            print(f"== {label}", flush=True)
            row = scenario(label, Path(work), args.figure)
            print(json.dumps({k: v.get("avg_reward") for k, v in row["methods"].items()}), flush=True)
            report["scenarios"].append(row)
            args.out.write_text(json.dumps(report, indent=1, allow_nan=False) + "\n")  # after each, kept if cut off
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
