"""configs/pendulum.yaml through train.main, on a tiny budget: both methods reported with iLQR's
iterations and convergence, and the pendulum figures written."""

import json
import math

from .helpers import train_here


def test_train_reports_gc_and_ilqr_with_figures(tmp_path, capsys):
    run_dir = tmp_path / "run"
    out = train_here(
        capsys,
        "--config",
        "configs/pendulum.yaml",
        "--run-dir",
        str(run_dir),
        "problem.horizon=0.3",
        "solver.centres.grid=[7,7]",
        "evaluation.starts.grid=[3,3]",
        "methods.ilqr.refine=true",
    )
    assert out.returncode == 0, out.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    ilqr = metrics["methods"]["ilqr"]
    assert set(metrics["methods"]) == {"gradient_collocation", "ilqr"}
    assert ilqr["headline"] == "open_loop" and ilqr["avg_reward"] == ilqr["avg_reward_open_loop"]
    # Deterministic: the feedback replay retraces the plan, and both equal the planned cost.
    assert math.isclose(ilqr["avg_reward_feedback"], ilqr["avg_reward_open_loop"], rel_tol=1e-9)
    assert math.isclose(ilqr["planned_avg_reward"], ilqr["avg_reward"], rel_tol=1e-9)
    assert ilqr["converged_fraction"] == 1.0 and ilqr["iterations_mean"] >= 1
    # The best known return per start bounds every method's: no gap is negative.
    gaps = ilqr["gap_to_best_known"]
    assert min(gaps.values()) >= 0 and ilqr["best_known_avg_reward"] >= ilqr["refined_from_gc_avg_reward"]
    for key in ("solve_seconds", "eval_seconds"):
        assert ilqr[key] > 0 and metrics["methods"]["gradient_collocation"][key] > 0
    for name in ("phase_portrait.png", "swing_up.png", "fit_diagnostics.png"):
        assert (run_dir / name).is_file(), name
