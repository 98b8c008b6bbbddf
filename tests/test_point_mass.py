"""Experiment A's behaviour (paper VII-A): gradient collocation leaves the U, the potential field is trapped;
and the full pipeline, train.py with both methods and the point-mass figures, on a tiny budget."""

import json

import numpy as np
import pytest
import torch
from matplotlib.collections import PathCollection

from torchgc.baselines.potential_field import search, weight_grid
from torchgc.basis import grid
from torchgc.experiment.config import load_config
from torchgc.rollout import evaluate
from torchgc.solver import solve
from torchgc.systems.point_mass import summarize

from . import problems
from .helpers import ROOT, run_capturing_figures, white_lines

INSIDE_U = [2.0, 4.0]  # between the arms (x2 = -0.5, 6.5), in front of the base (x1 = 5.5), off the U's axis


@pytest.fixture(scope="module")
def scenario_a():
    sys_cfg, problem, basis, _ = problems.point_mass()
    return sys_cfg, problem, solve(problem, basis)


def test_gc_leaves_the_u_and_the_potential_field_stays_trapped(scenario_a):
    sys_cfg, problem, solution = scenario_a
    goal = torch.tensor(sys_cfg.goal, dtype=torch.float64)
    start = torch.tensor([INSIDE_U], dtype=torch.float64)

    gc = evaluate(problem, solution.policy, start)
    path = gc.trajectories.states
    assert path[:, 0, 0].min() < 0.5, "GC must leave through the U's opening (x1 < 0.5)"
    clearance = summarize(sys_cfg, problem, gc)
    assert clearance["starts_inside_obstacles"] == 0 and clearance["touch_fraction"] == 0, "GC must go round the U"
    assert float((path[-1, 0] - goal).norm()) < 0.5

    # The potential field's best weights on a coarse search (one value per decade, a 7 x 7 start grid):
    # even the best weighting leaves this start trapped in front of the base.
    starts = grid([-3.0, -3.0], [9.0, 9.0], [7, 7], dtype=torch.float64)
    best = search(problem, starts, weight_grid(-3, 2, 1, zero=True), weight_grid(-3, 0, 1))
    assert best.obstacle_weight > 0
    pf = evaluate(problem, best.controller, start)
    end = pf.final_states[0]
    assert float((end - goal).norm()) > 2.0
    assert 0.5 < end[0] < 5.5 and -0.5 < end[1] < 6.5, f"the potential field escaped the U: it ends at {end.tolist()}"
    assert gc.avg_reward > pf.avg_reward


def test_run_reports_both_methods_with_the_point_mass_figures(tmp_path, monkeypatch):
    # In process (the runner behind train.py; tests/test_train.py runs the script itself), on a tiny budget.
    cfg = load_config(
        ROOT / "configs" / "point_mass_u.yaml",
        [
            "problem.horizon=0.3",
            "solver.centres.grid=[7,7]",
            "evaluation.starts.grid=[4,4]",
            "solver.refine=null",  # the backward pass's figures; the refine stage has its own runner test
            "methods.potential_field.obstacle_weights={low: -1, high: 1, per_decade: 1, zero: true}",
            "methods.potential_field.goal_weights={low: -1, high: 0, per_decade: 1}",
        ],
    )
    run_dir = tmp_path / "run"
    metrics, figures = run_capturing_figures(cfg, run_dir, monkeypatch)
    assert json.loads((run_dir / "metrics.json").read_text())["methods"].keys() == metrics["methods"].keys()
    gc, pf = metrics["methods"]["gradient_collocation"], metrics["methods"]["potential_field"]
    for m in (gc, pf):
        assert {"avg_reward", "solve_seconds", "eval_seconds", "reached_fraction", "touch_fraction"} <= m.keys()
    table = torch.tensor(pf["search"]["avg_rewards"], dtype=torch.float64)
    assert table.shape == (4, 2)
    assert pf["avg_reward"] == pytest.approx(float(table.max()), rel=1e-9)
    assert pf["weights"]["obstacle"] in pf["search"]["obstacle_weights"]
    names = {"reward_map", "trajectories", "value_gradient", "potential_field_search", "fit_diagnostics"}
    assert names | {"hessian_clamp_map"} == set(figures)
    for name in figures:
        assert (run_dir / f"{name}.png").is_file(), name
    clamp = metrics["solver"]["clamp_removed"]
    assert clamp["max"] <= clamp["total"] and len(clamp["at"]) == 2
    # the clamp map shows every collocation point once, coloured by what the clamp removed there
    ax = figures["hessian_clamp_map"].axes[0]
    scatters = [c for c in ax.collections if isinstance(c, PathCollection)]
    offsets = torch.cat([torch.tensor(np.asarray(c.get_offsets())) for c in scatters])
    assert offsets.shape == (49, 2) and offsets.abs().max() <= 9
    colours = [c.get_array() for c in scatters if c.get_array() is not None]
    if colours:
        assert float(max(colours[0])) == pytest.approx(clamp["max"], rel=1e-9)
    assert ax.get_xlabel() == "x1" and ax.get_ylabel() == "x2"
    # one trajectory line per start for each method, starting at the starts
    panels = figures["trajectories"].axes[:2]
    for ax, name in zip(panels, ("gradient_collocation", "potential_field")):
        lines = white_lines(ax)
        assert len(lines) == 16 and name in ax.get_title()
        first = torch.tensor([line.get_xydata()[0] for line in lines], dtype=torch.float64)
        starts = torch.tensor([[a, b] for a in (-3.0, 1.0, 5.0, 9.0) for b in (-3.0, 1.0, 5.0, 9.0)])
        assert torch.allclose(first, starts.to(first))
    # the search figure is the table of every pair's average reward
    image = figures["potential_field_search"].axes[0].images[0].get_array()
    assert image.shape == (4, 2) and float(-image.max()) == pytest.approx(float(table.min()), rel=1e-9)


@pytest.mark.parametrize("d", [1, 3])
def test_point_mass_in_another_dimension_runs_with_the_common_figures(tmp_path, monkeypatch, d):
    # The point mass is defined in any dimension; its figures are maps of the plane and were drawn regardless,
    # so a 3-D run failed after its solve and evaluation (exit 1, no policy file).
    eye = [[float(i == j) for j in range(d)] for i in range(d)]
    cfg = load_config(
        ROOT / "configs" / "point_mass_u.yaml",
        [
            f"problem.goal={[1.0] * d}",
            f"problem.goal_weight={eye}",
            f"problem.control_cost={eye}",
            f"problem.obstacles=[{{start: {[0.0] * d}, alpha: 10.0, covariance: {eye}}}]",
            "problem.horizon=0.1",
            f"solver.centres={{low: {[-1.0] * d}, high: {[2.0] * d}, grid: {[3] * d}}}",
            f"solver.precision={eye}",
            f"evaluation.starts={{low: {[-1.0] * d}, high: {[2.0] * d}, grid: {[2] * d}}}",
            "methods={}",
        ],
    )
    metrics, figures = run_capturing_figures(cfg, tmp_path / "run", monkeypatch)
    assert metrics["status"] == "ok" and (tmp_path / "run" / "policy.pt2").is_file()
    assert "reached_fraction" in metrics["methods"]["gradient_collocation"]
    assert set(figures) == {"fit_diagnostics"}
