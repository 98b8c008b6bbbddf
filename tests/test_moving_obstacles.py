"""Moving obstacles matter end to end: in the backward pass (the solved policy differs from the one solved
for the obstacle frozen at its start, where the obstacle is at that time), in the clearance metric (measured
against the obstacle's position at each time, on hand-built trajectories), and in the figures."""

import math

import matplotlib.pyplot as plt
import pytest
import torch
from PIL import Image

from torchgc.baselines.potential_field import PotentialField
from torchgc.basis import MixtureBasis, grid
from torchgc.experiment.config import ConfigError, load_config, solver_options
from torchgc.experiment.context import MethodResult, RunContext
from torchgc.experiment.figures import point_mass as figures
from torchgc.experiment.runner import run
from torchgc.rollout import Evaluation, Trajectories, evaluate
from torchgc.solver import solve
from torchgc.systems.point_mass import Config, ObstacleLine, build, summarize

from .helpers import ROOT, config_problem

f64 = torch.float64
START, VELOCITY = [0.0, -2.0], [0.0, 2.0]  # one bump, centred at (0, -2 + 2 t)


def one_bump(velocity, horizon=2.0, dt=0.02) -> Config:
    bump = ObstacleLine(start=START, alpha=20.0, covariance=[[0.5, 0.0], [0.0, 0.5]], velocity=velocity)
    eye = [[1.0, 0.0], [0.0, 1.0]]
    return Config(goal=[2.0, 0.0], goal_weight=eye, control_cost=eye, obstacles=[bump], horizon=horizon, dt=dt)


def centre(t: float) -> torch.Tensor:
    return torch.tensor(START, dtype=f64) + t * torch.tensor(VELOCITY, dtype=f64)


def test_the_moving_bump_repels_where_it_is_and_the_frozen_one_where_it_started():
    # 9x9 centres on [-3, 3]^2 (spacing 0.75) with the paper's kernel width in units of the spacing.
    basis = MixtureBasis(grid([-3.0, -3.0], [3.0, 3.0], [9, 9], dtype=f64), torch.eye(2, dtype=f64) * 0.4 / 0.75**2)
    policy = {name: solve(build(one_bump(v)), basis).policy for name, v in (("moving", VELOCITY), ("frozen", None))}
    angle = torch.linspace(0.0, 2 * math.pi, 9, dtype=f64)[:-1]
    out = torch.stack([angle.cos(), angle.sin()], -1)  # unit vectors from the bump's centre
    t = 1.0  # the moving bump is at (0, 0); the frozen one stays at (0, -2), 2 apart (Sigma = 0.5 I)
    tt = torch.full((8,), t, dtype=f64)

    def outward(name: str, c: torch.Tensor) -> torch.Tensor:
        """The controls' (u = p for q = I, b = I) components away from c on a ring of radius 0.7 round it."""
        return (policy[name].value_gradient(tt, c + 0.7 * out) * out).sum(-1)

    # Where the moving bump is at t, its policy pushes away from it harder than the frozen one; where the bump
    # started (and the frozen one still is), the reverse, at every point of the ring. Ahead of the moving bump
    # (its velocity is +x2) the escape may run sideways rather than outward, so there one ring point may differ.
    here = outward("moving", centre(t)) - outward("frozen", centre(t))
    there = outward("frozen", centre(0.0)) - outward("moving", centre(0.0))
    assert (here > 0).sum() >= 7 and (there > 0).all(), (here, there)
    assert (here[out[:, 1] <= 0] > 0).all(), here  # beside and behind the moving bump: every point
    assert here.mean() > 0.5 and there.mean() > 0.5, (here.mean(), there.mean())
    # At t = 0 both see the bump at its start: the policies differ only through what the bump does later.
    t0 = torch.zeros(8, dtype=f64)
    near = centre(0.0) + 0.7 * out
    gap = (policy["moving"].value_gradient(t0, near) - policy["frozen"].value_gradient(t0, near)).norm(dim=-1)
    assert gap.max() < here.abs().max()


def test_moving_clearance_is_measured_against_the_bump_at_each_time():
    cfg = one_bump(VELOCITY, horizon=2.0, dt=0.01)
    problem = build(cfg)
    t = torch.arange(problem.n_steps + 1, dtype=f64)[:, None] * problem.dt  # (N+1, 1)
    radius = math.sqrt(0.5)  # one standard deviation: a touch
    still = lambda x1, x2: torch.tensor([x1, x2], dtype=f64).expand(t.shape[0], 2)  # noqa: E731
    paths = [
        still(1.0, 0.0),  # the bump passes at distance 1 at t = 1 (sqrt(5) from its start): clear
        still(0.5, 1.0),  # it passes at distance 0.5 at t = 1.5: a touch; 3.04 from its start
        torch.cat([torch.full_like(t, 0.8), -2.0 + 2.0 * t], 1),  # rides beside it at 0.8: clear, never nearer
        still(0.0, -3.0),  # 1 from the bump at t = 0 only, then it leaves: clear
        centre(0.0) + torch.tensor([0.1, 0.0], dtype=f64) + 0 * t,  # starts inside: left out of the clearance
    ]
    states = torch.stack(paths, 1)  # (N+1, 5, 2)
    ev = Evaluation(0.0, 0.0, torch.zeros(1, 5, dtype=f64), Trajectories(states, None, torch.zeros(5, dtype=f64)), 0.0)
    m = summarize(cfg, problem, ev)
    assert m["starts_inside_obstacles"] == pytest.approx(1 / 5)
    assert m["min_moving_obstacle_distance"] == pytest.approx(0.5, abs=1e-12)
    assert m["min_obstacle_distance"] == pytest.approx(0.5, abs=1e-12)
    assert m["moving_touch_fraction"] == pytest.approx(1 / 4) and 0.5 < radius < 0.8
    # Against the bump frozen at its start, the same paths would be at least 1 away and none would touch.
    frozen = summarize(one_bump(None, horizon=2.0, dt=0.01), problem, ev)
    assert frozen["min_obstacle_distance"] == pytest.approx(0.8, abs=1e-12) and frozen["touch_fraction"] == 0
    assert "min_moving_obstacle_distance" not in frozen


@pytest.mark.parametrize("name", ["point_mass_moving", "point_mass_u_noisy"])
def test_figures_draw_moving_frames_and_noisy_draws(tmp_path, monkeypatch, name):
    # The point-mass figure module on a tiny budget, straight from a context (train.py's whole run, export and
    # search included, is tested in test_point_mass.py and test_train.py).
    monkeypatch.setattr(figures, "RESOLUTION", 41)
    monkeypatch.setattr(figures, "GIF_FRAMES", 3)
    monkeypatch.setattr(figures, "GIF_RESOLUTION", 21)
    cfg, sys_cfg, problem, _, starts = config_problem(
        name,
        ["problem.horizon=0.2", "solver.centres.grid=[5,5]", "evaluation.starts.grid=[3,3]", "evaluation.samples=4"],
    )
    basis = MixtureBasis(
        grid([-3.0, -3.0], [9.0, 9.0], [5, 5], dtype=f64), torch.tensor(cfg.solver.precision, dtype=f64)
    )
    solution = solve(problem, basis, options=solver_options(cfg.solver))
    ctx = RunContext(cfg, problem, sys_cfg, starts, 4, 0, solution, tmp_path, None)
    field = PotentialField(problem, 1.0, 0.1)
    results = {}
    for method, controller in (("gradient_collocation", solution.policy), ("potential_field", field)):
        ev = evaluate(problem, controller, starts, 4, 0)
        metrics = {"avg_reward": ev.avg_reward, "stderr": ev.stderr}
        metrics.update(summarize(sys_cfg, problem, ev))
        results[method] = MethodResult(metrics, ev, controller)
    pictures = figures.figures(ctx, results)
    if name == "point_mass_moving":
        assert {"frames_gradient_collocation", "frames_potential_field"} <= pictures.keys()
        assert "noisy_trajectories" not in pictures
        with Image.open(tmp_path / "moving_obstacles.gif") as image:
            assert image.n_frames == 3
    else:
        assert "noisy_trajectories" in pictures and not any(k.startswith("frames_") for k in pictures)
        assert not (tmp_path / "moving_obstacles.gif").exists()
        assert all(r.metrics["stderr"] > 0 for r in results.values())
    for fig in pictures.values():
        plt.close(fig)


def test_reference_config_reports_the_frozen_and_the_moving_optimum(tmp_path, monkeypatch):
    """configs/point_mass_moving_reference.yaml on a tiny budget: the frozen-bump DP runs under its own name
    (methods.<name>.method), is scored on the moving problem with the clearance figures, and the DP of the
    moving problem, which knows where the bump is, does at least as well."""
    monkeypatch.setattr(figures, "RESOLUTION", 21)
    monkeypatch.setattr(figures, "GIF_FRAMES", 2)
    monkeypatch.setattr(figures, "GIF_RESOLUTION", 11)
    few = "{low: -1, high: 0, per_decade: 1, zero: true}"
    overrides = [
        "problem.horizon=0.5",
        "solver.refine=null",  # the frozen and moving optima; the refine stage has its own runner test
        "evaluation.starts.grid=[4,4]",
        f"methods.potential_field.obstacle_weights={few}",
        f"methods.potential_field.goal_weights={few}",
        "methods.grid_dp.n=[31,31]",
        "methods.frozen_grid_dp.grid_dp.n=[31,31]",
    ]
    cfg = load_config(ROOT / "configs" / "point_mass_moving_reference.yaml", overrides)
    metrics = run(cfg, tmp_path / "run", progress=False)["methods"]
    assert list(metrics) == ["gradient_collocation", "potential_field", "frozen_obstacles", "frozen_grid_dp", "grid_dp"]
    frozen, moving = metrics["frozen_grid_dp"], metrics["grid_dp"]
    assert {"min_moving_obstacle_distance", "moving_touch_fraction"} <= frozen.keys()
    assert moving["gap"]["frozen_grid_dp"] == pytest.approx(moving["avg_reward"] - frozen["avg_reward"])
    assert moving["avg_reward"] >= frozen["avg_reward"] - 1e-3 * abs(moving["avg_reward"])


def test_method_aliases_and_the_frozen_solver_are_checked(tmp_path):
    cfg = load_config(
        ROOT / "configs" / "point_mass_moving.yaml",
        ["problem.horizon=0.1", "solver.centres.grid=[5,5]", "evaluation.starts.grid=[2,2]", "methods={}"],
    )
    for methods, message in (
        ("{extra: {method: nonsense}}", "methods.extra.method': unknown method 'nonsense'"),
        ("{frozen_obstacles: {solver: ilqr}}", "methods.frozen_obstacles.solver': 'main' or 'grid_dp'"),
        ("{frozen_dp: {method: frozen_obstacles, solver: ilqr}}", "methods.frozen_dp.solver': 'main' or 'grid_dp'"),
    ):
        bad = load_config(None, [f"methods={methods}"], base=cfg)
        with pytest.raises(ConfigError, match=message):
            run(bad, tmp_path / methods.split(":")[0].strip("{"), progress=False)
