"""Gradient collocation on scenario A2 (configs/point_mass_moving.yaml) at other grids, collocation points at
the cell midpoints of the n x n centres (as configs/point_mass_moving_staggered.yaml does for n = 13).

    python benchmarks/moving_resolution.py N [PRECISION]

PRECISION is the kernel precision S = PRECISION * I (default: the paper's width in units of the grid spacing,
S = 0.4 / h^2 with h = 12 / (N - 1)). Prints the average reward over the 13x13 starts, the solve seconds and
the point-mass summary (goal reached, clearance of the moving bump). Measured (issue 7, 2-core machine):
N = 13: -81.98 (all reach; the staggered config); N = 25, S = 1.6 I: -226.7 (none reach);
N = 25, S = 0.4 I: -248.0 (all reach, every trajectory touches the moving bump).
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.basis import MixtureBasis, grid  # noqa: E402
from torchgc.experiment.build import solve_config  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402
from torchgc.systems.point_mass import summarize  # noqa: E402


def main(n: int, precision: float | None) -> None:
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "point_mass_moving.yaml")
    sys_cfg = system_config(cfg.problem.system, cfg.problem)
    problem = build_problem(cfg.problem.system, sys_cfg)
    f64 = dict(dtype=torch.float64)
    e = cfg.evaluation.starts
    starts = grid(e.low, e.high, e.grid, **f64)
    h = 12.0 / (n - 1)
    centres = grid([-3.0, -3.0], [9.0, 9.0], [n, n], **f64)
    points = grid([-3.0 + h / 2] * 2, [9.0 - h / 2] * 2, [n - 1, n - 1], **f64)
    basis = MixtureBasis(centres, torch.eye(2, **f64) * (0.4 / h**2 if precision is None else precision))
    solution = solve_config(cfg, problem, basis, points)
    ev = evaluate(problem, solution.policy, starts)
    summary = {k: round(v, 4) for k, v in summarize(sys_cfg, problem, ev).items()}
    print(f"n = {n}: average reward {ev.avg_reward:.4f}, solve {solution.solve_seconds:.1f} s, {summary}")


if __name__ == "__main__":
    main(int(sys.argv[1]), float(sys.argv[2]) if len(sys.argv) > 2 else None)
