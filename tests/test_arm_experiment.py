"""The arm configs through the runner on a tiny budget: both methods' arm metrics, the full weight
search, figures, sweep."""

import json

import pytest
from tensorboard.backend.event_processing.event_accumulator import STORE_EVERYTHING_SIZE_GUIDANCE, EventAccumulator

from torchgc.experiment.config import load_config
from torchgc.experiment.figures import planar_arm as arm_figures
from torchgc.experiment.runner import reevaluate

from .helpers import ROOT, run_capturing_figures


def test_arm_run_writes_contacts_figures_and_resolutions(tmp_path, monkeypatch):
    run_dir = tmp_path / "run"
    tiny = [
        "problem.horizon=0.1",
        "solver.centres.grid=[7,7]",
        "evaluation.starts.grid=[3,3]",
        "solver.resolutions=[5,7]",
        "methods.potential_field.ray=false",  # the search's Ray tasks: test_sweep.py
    ]
    monkeypatch.setattr(arm_figures, "LANDSCAPE", 31)
    cfg = load_config(ROOT / "configs" / "arm_2dof_potential_field_search.yaml", tiny)
    _, drawn = run_capturing_figures(cfg, run_dir, monkeypatch)
    metrics = json.loads((run_dir / "metrics.json").read_text())
    for method in ("gradient_collocation", "potential_field"):
        m = metrics["methods"][method]
        for key in ("contact_fraction", "penalty_fraction", "touching_trajectories", "min_clearance", "fk_seconds"):
            assert key in m, (method, key)
        assert m["fk_configurations"] == 9 * 11
    assert len(metrics["methods"]["potential_field"]["search"]["avg_rewards"]) == 14  # w_o: {0} U 13 powers
    assert [row["grid"] for row in metrics["resolutions"]] == [[5, 5], [7, 7]]
    # the rounds are scored on the arm with its points thinned, the refined policy on the arm itself: the
    # exported policy reproduces the run's reward
    gc = metrics["methods"]["gradient_collocation"]
    assert gc["rounds"] and gc["rounds"][-1]["eval_avg_reward"] != gc["avg_reward"]
    again, recorded = reevaluate(run_dir)
    assert recorded == gc["avg_reward"] and again == pytest.approx(recorded, rel=1e-12)
    default = load_config(ROOT / "configs" / "arm_2dof.yaml").methods.potential_field
    assert (default.obstacle_weights.low, default.goal_weights.low) == (-6, -2)  # the search's winner
    figures = ("arm_world_and_landscape", "arm_trajectories", "arm_resolutions")
    for name in figures:
        assert (run_dir / f"{name}.png").is_file(), name
    # the sweep figure plots the sweep's rewards against its grids; the landscape one trajectory per start
    sweep_line = drawn["arm_resolutions"].axes[0].get_lines()[0]
    assert list(sweep_line.get_xdata()) == [5, 7]
    assert list(sweep_line.get_ydata()) == [row["avg_reward"] for row in metrics["resolutions"]]
    landscape = drawn["arm_world_and_landscape"].axes[1]
    paths = [line for line in landscape.get_lines() if line.get_color() == "tab:orange"]
    assert len(paths) == 9 and landscape.get_xlabel() == "theta1 [rad]"
    firsts = sorted(tuple(round(v, 9) for v in line.get_xydata()[0]) for line in paths)
    h = 3.141592653589793 / 2
    assert firsts == sorted((round(a * h, 9), round(b * h, 9)) for a in range(3) for b in range(3))
    events = EventAccumulator(str(run_dir), size_guidance=STORE_EVERYTHING_SIZE_GUIDANCE)
    events.Reload()
    assert {f"fig/{name}" for name in figures} <= set(events.Tags()["images"])


def test_resolutions_config_is_the_arm_config_plus_the_ladder():
    base, sweep = (load_config(ROOT / "configs" / f"{n}.yaml") for n in ("arm_2dof", "arm_2dof_resolutions"))
    assert sweep.solver.resolutions[0] == 5 and sweep.solver.resolutions[-1] >= 25
    for cfg in (base, sweep):
        cfg.name = "x"
        cfg.solver.resolutions = None
    assert base == sweep
