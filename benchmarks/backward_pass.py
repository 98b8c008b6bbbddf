"""Time the gradient-collocation backward pass: 13x13 centres = collocation points, 500 steps, d = 2
(scenario A, configs/point_mass_u.yaml), with 1 and 2 torch threads.

    python benchmarks/backward_pass.py [--repeats 5]

The first solve in a process includes torch.func's one-time warm-up; the median of the rest is the figure
to quote. Timings on a shared machine are noisy: compare ratios measured in one run.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from torchgc.basis import MixtureBasis, grid  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.solver import solve  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    cfg = load_config(Path(__file__).resolve().parents[1] / "configs" / "point_mass_u.yaml")
    problem = build_problem("point_mass", system_config("point_mass", cfg.problem))
    s = cfg.solver
    basis = MixtureBasis(
        grid(s.centres.low, s.centres.high, s.centres.grid, dtype=torch.float64),
        torch.tensor(s.precision, dtype=torch.float64),
    )
    print(f"scenario A: {basis.n_centres} centres, {problem.n_steps} steps, d = {problem.state_dim}")
    for threads in (1, 2):
        torch.set_num_threads(threads)
        times, setups = [], []
        for _ in range(args.repeats + 1):
            begin = time.perf_counter()
            sol = solve(problem, basis)
            times.append(time.perf_counter() - begin)
            setups.append(sol.setup_seconds)
        warm = times[1:]
        print(
            f"threads={threads}: first solve {times[0]:.3f} s; warm median {statistics.median(warm):.3f} s "
            f"(min {min(warm):.3f}, setup {statistics.median(setups[1:]):.3f} s, "
            f"{1e3 * (statistics.median(warm) - statistics.median(setups[1:])) / problem.n_steps:.2f} ms/step)"
        )


if __name__ == "__main__":
    main()
