"""Many goals in one solve: scenario B's arm (configs/arm_2dof.yaml) with 16 end-effector goals spread over
the reachable workspace, solved in one backward pass against the single-goal solve, in one process.

    python benchmarks/multi_goal.py [--goals 4]        # a goals x goals grid of joint angles -> 16 goals

The goals are the end-effector positions of a grid of joint angles inside the joint limits, so each is
reachable. Writes benchmarks/results/multi_goal.{md,json}: both solve times (setup + pass), their ratio, and
each goal's average reward over the config's start grid (its own problem, problem.for_goal(g)).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc import evaluate, grid  # noqa: E402
from torchgc.experiment.build import basis_and_points, config_grid, solve_config  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.systems import build_problem, planar_arm, system_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--goals", type=int, default=4, help="joint-angle grid per axis (goals = its square)")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    args = parser.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(ROOT / "configs" / "arm_2dof.yaml")
    f64, cpu = torch.float64, torch.device("cpu")
    config = system_config("planar_arm", cfg.problem)
    problem = build_problem("planar_arm", config, dtype=f64)
    basis, points = basis_and_points(cfg, f64, cpu)
    starts = config_grid(cfg.evaluation.starts, f64, cpu)
    arm = planar_arm.kinematics(config, f64, cpu)
    margin = 0.4
    angles = grid([margin, margin], [math.pi - margin] * 2, [args.goals, args.goals], dtype=f64)
    goals = arm.end_effector(angles).tolist()

    solve_config(cfg, problem, basis, points)  # warms torch.func up, so that neither timed solve pays its import
    single = solve_config(cfg, problem, basis, points)
    several_problem = planar_arm.with_goals(problem, config, goals)
    several = solve_config(cfg, several_problem, basis, points)
    rewards = [evaluate(several_problem.for_goal(g), p, starts).avg_reward for g, p in enumerate(several.policies)]
    row = {
        "config": "arm_2dof",
        "goals": goals,
        "n_goals": len(goals),
        "single_goal_solve_seconds": single.solve_seconds,
        "single_goal_setup_seconds": single.setup_seconds,
        "multi_goal_solve_seconds": several.solve_seconds,
        "multi_goal_setup_seconds": several.setup_seconds,
        "ratio": several.solve_seconds / single.solve_seconds,
        "avg_rewards": rewards,
        "threads": 1,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "multi_goal.json").write_text(json.dumps(row, indent=2) + "\n")
    lines = [
        "# Many goals in one solve (benchmarks/multi_goal.py)",
        "",
        f"Scenario B's arm, {len(goals)} end-effector goals (the end effector at a {args.goals} x {args.goals} grid "
        f"of joint angles in [{margin}, pi - {margin}]^2), one torch thread, measured in one process.",
        "",
        "| solve | seconds (setup + pass) | setup |",
        "|---|---|---|",
        f"| single goal | {single.solve_seconds:.2f} | {single.setup_seconds:.2f} |",
        f"| {len(goals)} goals at once | {several.solve_seconds:.2f} | {several.setup_seconds:.2f} |",
        "",
        f"Ratio: {row['ratio']:.2f}x the single-goal solve for {len(goals)}x the policies.",
        "",
        "| goal (end effector) | average reward |",
        "|---|---|",
    ] + [f"| ({x:.3f}, {y:.3f}) | {r:.4f} |" for (x, y), r in zip(goals, rewards)]
    (args.out / "multi_goal.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
