"""The sweep that chose configs/pendulum.yaml's kernel precision S and stabilisation (scenario C).

    python benchmarks/pendulum_settings.py            # S = c diag(1/h^2) for c in 1.2..2.4, the config's settings
    python benchmarks/pendulum_settings.py --settings # a few stabilisation settings at the config's S

S is c diag(1/h_theta^2, 1/h_thetadot^2) with h the centre spacings, so c measures the kernel width against the
grid. Each row: GC's average reward over the 21x21 starts, solve seconds, or the divergence step. One solve is
10-30 s on 2 shared cores; the default sweep is 7 solves.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchgc.basis import MixtureBasis, grid  # noqa: E402
from torchgc.experiment.config import load_config, solver_settings  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import DivergenceError, solve  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "pendulum.yaml"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--settings", action="store_true", help="sweep the stabilisation instead of S")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(CONFIG)
    problem = build_problem("pendulum", system_config("pendulum", cfg.problem))
    c = cfg.solver.centres
    X = grid(c.low, c.high, c.grid, dtype=torch.float64)
    spacing = torch.tensor([(hi - lo) / (n - 1) for lo, hi, n in zip(c.low, c.high, c.grid)], dtype=torch.float64)
    base = solver_settings(cfg.solver)
    config_c = float(torch.tensor(cfg.solver.precision, dtype=torch.float64)[0, 0] * spacing[0] ** 2)
    if args.settings:
        runs = [
            (config_c, {"hessian_clamp": k, "curvature_weight": w, "jacobian_weight": j})
            for k, w, j in ((1.0, 0.2, 0.5), (10.0, 0.1, 0.3), (100.0, 0.1, 0.3), (30.0, 0.05, 0.3), (30.0, 0.2, 0.3))
        ] + [(config_c, {"targets": "semi_lagrangian", "hessian_clamp": k}) for k in (30.0, 50.0)]
    else:
        runs = [(scale, {}) for scale in (1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4)]
    print("| c | settings | avg reward | solve s |\n|---|---|---|---|")
    for scale, changes in runs:
        settings = dataclasses.replace(base, **changes)
        basis = MixtureBasis(X, torch.diag(scale / spacing**2))
        try:
            sol = solve(problem, basis, settings=settings)
        except DivergenceError as e:
            print(f"| {scale} | {changes or 'config'} | diverged at step {e.step} | |", flush=True)
            continue
        ev = evaluate(problem, sol.policy, X)
        print(f"| {scale} | {changes or 'config'} | {ev.avg_reward:.3f} | {sol.solve_seconds:.1f} |", flush=True)


if __name__ == "__main__":
    main()
