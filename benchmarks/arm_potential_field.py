"""The arm's potential-field search per trajectory batch: reward gradients in closed form through the geometric
Jacobian (planar_arm.ArmKinematics.pullback) against reverse mode through the forward kinematics.

    python benchmarks/arm_potential_field.py [--repeats 2] [--pairs 4]

One batch is what the search simulates at once (configs/arm_2dof.yaml: max_rows 1024, i.e. 4 weight pairs of
the 15 x 15 starts), over the whole horizon, with one torch thread. The two ways alternate, so that a shared
machine's load falls on both alike; the ratio of median CPU seconds (this process's, which other processes
on a shared machine inflate less than the wall clock) is the figure to quote. Writes
benchmarks/results/arm_potential_field.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.baselines.potential_field import PotentialField, weight_grid  # noqa: E402
from torchgc.basis import grid  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.rollout import rollout  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--pairs", type=int, default=4, help="weight pairs in the batch (rows: pairs x starts)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "arm_2dof_potential_field_search.yaml")
    closed = build_problem("planar_arm", system_config("planar_arm", cfg.problem))
    reverse = dataclasses.replace(closed, state_reward_gradient=None, terminal_reward_gradient=None)
    e = cfg.evaluation.starts
    starts = grid(e.low, e.high, e.grid, dtype=torch.float64)
    pf = cfg.methods.potential_field
    w_o, w_g = torch.meshgrid(
        weight_grid(**pf.obstacle_weights), weight_grid(**pf.goal_weights), indexing="ij"
    )  # the search's pairs, pair-major; the batch takes them from the middle of the grid
    first = w_o.numel() // 2
    w_o, w_g = (w.reshape(-1)[first : first + args.pairs].repeat_interleave(len(starts)) for w in (w_o, w_g))
    block = starts.repeat(args.pairs, 1)
    seconds: dict[str, list[float]] = {"closed form": [], "reverse mode": []}
    cpu: dict[str, list[float]] = {"closed form": [], "reverse mode": []}
    returns = {}
    with torch.no_grad():
        for _ in range(args.repeats):
            for name, problem in (("reverse mode", reverse), ("closed form", closed)):
                begin, begin_cpu = time.perf_counter(), time.process_time()
                returns[name] = rollout(problem, PotentialField(problem, w_o, w_g), block).returns
                seconds[name].append(time.perf_counter() - begin)
                cpu[name].append(time.process_time() - begin_cpu)
    diff = float((returns["closed form"] - returns["reverse mode"]).abs().max())
    scale = float(returns["reverse mode"].abs().max())
    median = {k: statistics.median(v) for k, v in cpu.items()}
    lines = [
        "# The arm's potential-field search: closed-form reward gradients against reverse mode",
        "",
        f"Written by benchmarks/arm_potential_field.py on {platform.node()} ({platform.processor() or 'cpu'}), "
        f"torch {torch.__version__}, 1 thread, float64; wall clock, {args.repeats} alternating repeats.",
        "",
        f"One batch: {args.pairs} weight pairs x {len(starts)} starts = {len(block)} trajectories, "
        f"{closed.n_steps} steps, {cfg.problem.n_points} points along the arm.",
        "",
        "| gradients | CPU seconds per batch (median) | CPU seconds, all repeats | wall seconds, all repeats |",
        "|---|---|---|---|",
        *(
            f"| {k} | {median[k]:.2f} | {', '.join(f'{s:.2f}' for s in cpu[k])} | "
            f"{', '.join(f'{s:.2f}' for s in seconds[k])} |"
            for k in seconds
        ),
        "",
        f"Speed-up {median['reverse mode'] / median['closed form']:.2f}x in CPU seconds; largest difference of the "
        f"returns {diff:.2e} (largest return magnitude {scale:.3g}).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    (ROOT / "benchmarks" / "results" / "arm_potential_field.md").write_text(text)


if __name__ == "__main__":
    main()
