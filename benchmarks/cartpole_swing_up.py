"""The check that configs/cartpole.yaml's weights make the swing-up pump: iLQR from every start, and per start
how often the pole turns back (thetadot changes sign) while below the horizontal before it ends.

    python benchmarks/cartpole_swing_up.py

A start hanging down that swings straight up has no turn below the horizontal; one that pumps has one per
swing. Writes benchmarks/results/cartpole_swing_up.md: per start the return, the turns, the final wrapped
angle, and the largest force; and the average reward, iterations and seconds of the iLQR run.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.baselines.ilqr import ilqr  # noqa: E402
from torchgc.basis import grid  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402
from torchgc.systems.cartpole import wrap_angle  # noqa: E402

CONFIG = ROOT / "configs" / "cartpole.yaml"
RESULTS = ROOT / "benchmarks" / "results"


def turns_below_horizontal(states: torch.Tensor) -> torch.Tensor:
    """Sign changes of thetadot while |theta| (wrapped) > pi/2, per trajectory of states (N+1, B, 4): (B,)."""
    w = states[..., 3]
    below = wrap_angle(states[..., 1]).abs() > math.pi / 2
    return (((w[1:] * w[:-1]) < 0) & below[1:]).sum(0)


def main() -> None:
    torch.set_num_threads(1)
    cfg = load_config(CONFIG)
    problem = build_problem("cartpole", system_config("cartpole", cfg.problem))
    e = cfg.evaluation.starts
    starts = grid(e.low, e.high, e.grid, dtype=torch.float64)
    result = ilqr(problem, starts)
    turns = turns_below_horizontal(result.states)
    iterations = result.iterations.double()
    lines = [
        f"# Cart-pole swing-up check: iLQR from the {starts.shape[0]} starts of configs/cartpole.yaml\n",
        f"average reward {float(-result.cost.mean()):.4f}, iterations mean {float(iterations.mean()):.1f}"
        f" (max {int(result.iterations.max())}), converged {float(result.converged.double().mean()):.2f}, "
        f"{result.seconds:.0f} s (one thread, shared 2-core machine)\n",
        "| x0 | theta0 | return | turns below horizontal | final theta (wrapped) | max abs force |",
        "|---|---|---|---|---|---|",
    ]
    for i in range(starts.shape[0]):
        lines.append(
            f"| {starts[i, 0]:.3f} | {starts[i, 1]:.3f} | {float(-result.cost[i]):.3f} | {int(turns[i])} | "
            f"{float(wrap_angle(result.states[-1, i, 1])):.3f} | {float(result.controls[:, i].abs().max()):.2f} |"
        )
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "cartpole_swing_up.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
