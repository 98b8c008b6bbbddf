"""The real entry point, run as a user would (subprocess), on a tiny budget; what follows a run is checked in
this process (train.main), which spares a start-up of torch per call."""

import json
import subprocess
import sys

from tensorboard.backend.event_processing.event_accumulator import STORE_EVERYTHING_SIZE_GUIDANCE, EventAccumulator

import train as train_module

from .helpers import ROOT, train_here


def train(*args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--no-progress", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=300,
    )


def train_lqr(run_dir, *overrides):
    return train("--config", "configs/lqr.yaml", "--run-dir", str(run_dir), *overrides)


def test_train_writes_a_complete_run(tmp_path, capsys):
    run_dir = tmp_path / "run"
    # the starts' first column lies beyond the centres' box (x1 = -2): GC's policy is extrapolated there (exactly on
    # LQ, whose field is linear), and the run reports the share of such states
    out = train_lqr(run_dir, "problem.horizon=0.5", "solver.resolutions=[5,9]", "evaluation.starts.low=[-2.5,-1.5]")
    assert out.returncode == 0, out.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    gc, ric = metrics["methods"]["gradient_collocation"], metrics["methods"]["riccati"]
    assert metrics["status"] == "ok"
    assert abs(gc["avg_reward"] - ric["avg_reward"]) < 1e-4 * abs(ric["avg_reward"])
    assert gc["solve_seconds"] > 0 and gc["eval_seconds"] > 0
    assert 0 < gc["outside_fraction"] < 1 / 7 and "of its trajectory states lie outside" in out.stdout
    assert [row["grid"] for row in metrics["resolutions"]] == [[5, 5], [9, 9]]
    assert all(0 < row["outside_fraction"] < 1 / 7 for row in metrics["resolutions"])  # the sweep's boxes are the same
    for name in ("config.yaml", "policy.pt", "fit_diagnostics.png", "trajectories.png"):
        assert (run_dir / name).is_file(), name
    events = EventAccumulator(str(run_dir), size_guidance=STORE_EVERYTHING_SIZE_GUIDANCE)
    events.Reload()
    tags = events.Tags()
    assert len(events.Scalars("fit/residual")) == 51
    assert "eval/riccati/avg_reward" in tags["scalars"] and "fig/fit_diagnostics" in tags["images"]
    assert "gradient_collocation" in out.stdout and "riccati" in out.stdout
    assert set(metrics["exports"]) == {"policy.pt", "policy.pt2"} and all(metrics["exports"].values())
    # the exported program reproduces the run's average reward
    assert train_module.main(["--no-progress", "--evaluate", str(run_dir)]) == 0
    assert "matches" in capsys.readouterr().out
    # never overwrite a run
    assert (
        train_module.main(["--no-progress", "--config", str(ROOT / "configs" / "lqr.yaml"), "--run-dir", str(run_dir)])
        == 2
    )
    assert "not empty" in capsys.readouterr().err


def test_train_reports_divergence_and_writes_no_result(tmp_path, capsys):
    run_dir = tmp_path / "run"
    # no fit meets solver.max_residual=1e-300: the pass fails at its first step
    out = train_here(
        capsys,
        "--config",
        "configs/lqr.yaml",
        "--run-dir",
        str(run_dir),
        "problem.horizon=0.5",
        "solver.max_residual=1e-300",
    )
    assert out.returncode == 3 and "failed at step" in out.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert metrics["status"] == "failed" and "avg_reward" not in json.dumps(metrics)
    assert not (run_dir / "policy.pt").exists()


def test_train_rejects_a_config_typo(tmp_path, capsys):
    out = train_here(capsys, "--config", "configs/lqr.yaml", "--run-dir", str(tmp_path / "r"), "evaluation.sampels=3")
    assert out.returncode == 2 and "evaluation.sampels" in out.stderr
