"""Gradient collocation's stabilisation settings side by side on scenario A (configs/point_mass_u.yaml).

    python benchmarks/point_mass_settings.py [--variants JSON | --grid] [--ray [--ray-address ADDRESS]]

Each variant is a dict of SolverSettings fields over the defaults; the default list varies one stabiliser at
a time about the defaults (and holds the earlier default without agreement rows, and the semi-Lagrangian
targets). ``--grid`` runs the 369 combinations the defaults were chosen from (agreement, curvature and
Jacobian weights against the clamp level; results/point_mass_settings.md). Prints one markdown row per
variant: average reward over the 13x13 starts, starts ending within 0.5 of the goal, the worst start's
return, solve and evaluation seconds (wall clock; noisy on a shared machine). ``--ray`` runs each variant as a
Ray task (torchgc.experiment.sweep.map_runs) on this machine's cores or the cluster at ``--ray-address``,
and prints the rows when all have finished.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchgc.basis import MixtureBasis, grid  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.experiment.sweep import map_runs  # noqa: E402
from torchgc.rollout import evaluate  # noqa: E402
from torchgc.solver import DivergenceError, SolverSettings, solve  # noqa: E402
from torchgc.systems import build_problem, system_config  # noqa: E402
from torchgc.systems.point_mass import summarize  # noqa: E402

VARIANTS = (
    [{}, {"agreement_weight": 0.0, "curvature_weight": 0.2, "hessian_clamp": 1.0}, {"targets": "semi_lagrangian"}]
    + [{"agreement_weight": w} for w in (0.0, 0.01, 0.03, 0.05)]
    + [{"curvature_weight": w} for w in (0.1, 0.2)]
    + [{"hessian_clamp": c} for c in (1.0, 3.0, 10.0)]
    + [{"jacobian_weight": w} for w in (0.4, 0.6)]
    + [{"ridge": r} for r in (1e-10, 1e-8, 1e-6)]
)
# (agreement, curvature, clamp, Jacobian weight): a coarse pass, then a finer one about its best.
GRID = [
    dict(agreement_weight=a, curvature_weight=c, hessian_clamp=k, jacobian_weight=j)
    for axes in (
        ((0.003, 0.01, 0.02, 0.03, 0.05), (0.0, 0.05, 0.1, 0.2, 0.3), (0.3, 1.0, 3.0), (0.25, 0.5, 1.0)),
        ((0.02, 0.03, 0.05, 0.1), (0.1, 0.15, 0.2), (3.0, 5.0, 10.0, 30.0), (0.4, 0.5, 0.6)),
    )
    for a, c, k, j in itertools.product(*axes)
]


def scenario() -> tuple:
    """(system config, problem, basis, starts) of scenario A, built once per process (per Ray worker)."""
    if not _SCENARIO:
        cfg = load_config(ROOT / "configs" / "point_mass_u.yaml")
        sys_cfg = system_config("point_mass", cfg.problem)
        s, e = cfg.solver, cfg.evaluation.starts
        f64 = dict(dtype=torch.float64)
        centres = grid(s.centres.low, s.centres.high, s.centres.grid, **f64)
        basis = MixtureBasis(centres, torch.tensor(s.precision, **f64))
        _SCENARIO.extend([sys_cfg, build_problem("point_mass", sys_cfg), basis, grid(e.low, e.high, e.grid, **f64)])
    return tuple(_SCENARIO)


_SCENARIO: list = []


def run_variant(variant: dict) -> str:
    """One markdown row: solve scenario A with the variant's settings and evaluate the policy."""
    sys_cfg, problem, basis, starts = scenario()
    try:
        sol = solve(problem, basis, settings=SolverSettings(**variant))
    except DivergenceError as err:
        return f"| {json.dumps(variant)} | diverged at step {err.step} | | | | |"
    ev = evaluate(problem, sol.policy, starts)
    reached = round(summarize(sys_cfg, problem, ev)["reached_fraction"] * starts.shape[0])
    return (
        f"| {json.dumps(variant)} | {ev.avg_reward:.3f} | {reached}/{starts.shape[0]} | "
        f"{float(ev.returns.min()):.1f} | {sol.solve_seconds:.2f} | {ev.seconds:.2f} |"
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--variants", type=json.loads, default=VARIANTS, help="JSON list of SolverSettings dicts")
    parser.add_argument("--grid", action="store_true", help="the 369 combinations the defaults were chosen from")
    parser.add_argument("--ray", action="store_true", help="each variant a Ray task (pip install -e '.[ray]')")
    parser.add_argument("--ray-address", help="with --ray: join this Ray cluster instead of a local instance")
    args = parser.parse_args()
    variants = GRID if args.grid else args.variants
    torch.set_num_threads(1)
    print("| settings | avg reward | within 0.5 of goal | worst return | solve s | eval s |")
    print("|---|---|---|---|---|---|")
    if args.ray:
        for row in map_runs(run_variant, variants, use_ray=True, address=args.ray_address):
            print(row)
    else:
        for variant in variants:
            print(run_variant(variant), flush=True)


if __name__ == "__main__":
    main()
