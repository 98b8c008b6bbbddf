"""configs/cartpole.yaml: its parameters, the real entry point on a tiny budget (GC, iLQR and MPPI reported,
the figures and the GIF written), and the figures' content."""

import json
import math
from types import SimpleNamespace

import pytest
import torch
from PIL import Image

from torchgc.basis import grid
from torchgc.experiment.context import MethodResult
from torchgc.experiment.figures import cartpole as figs
from torchgc.rollout import evaluate
from torchgc.systems import build_problem
from torchgc.systems.cartpole import Config

from .helpers import config_problem, train_here


def test_config_is_the_issue_16_cartpole():
    cfg, sys_cfg, problem, basis, starts = config_problem("cartpole")
    assert (sys_cfg.cart_mass, sys_cfg.pole_mass, sys_cfg.length, sys_cfg.gravity) == (1.0, 0.1, 0.5, 9.81)
    assert (float(problem.control_cost), sys_cfg.track, problem.horizon, problem.dt) == (0.1, 2.4, 3.0, 0.01)
    # Starts at rest over theta in [-pi, pi] and x in [-1, 1]; none at the mirror-symmetric (0, +-pi).
    assert starts.shape == (36, 4) and (starts[:, 2:] == 0).all()
    assert starts[:, 1].min() == -math.pi and starts[:, 1].max() == math.pi
    assert starts[:, 0].min() == -1.0 and starts[:, 0].max() == 1.0 and (starts[:, 0] != 0).all()
    # 9^4 centres on a box containing the starts.
    assert basis.centres.shape == (9**4, 4)
    lo, hi = basis.centres.min(0).values, basis.centres.max(0).values
    assert (starts >= lo).all() and (starts <= hi).all()
    assert set(cfg.methods) == {"ilqr", "mppi"}


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_train_reports_gc_ilqr_and_mppi_with_figures(tmp_path, capsys):
    pytest.importorskip("pytorch_mppi")
    run_dir = tmp_path / "run"
    out = train_here(
        capsys,
        "--config",
        "configs/cartpole.yaml",
        "--run-dir",
        str(run_dir),
        "problem.horizon=0.1",
        "solver.centres.grid=[3,3,3,3]",
        "evaluation.starts.grid=[2,3,1,1]",
        "methods.ilqr.max_iterations=3",
        "methods.mppi.samples=16",
        "solver.refine.max_sweeps=1",
    )
    assert out.returncode == 0, out.stderr
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert set(metrics["methods"]) == {"gradient_collocation", "ilqr", "mppi"}
    for name, m in metrics["methods"].items():
        assert math.isfinite(m["avg_reward"]) and m["eval_seconds"] > 0, name
        assert 0 <= m["upright_fraction"] <= 1 and m["max_abs_position"] >= 1.0, name  # summarize ran
    assert metrics["methods"]["mppi"]["settings"]["samples"] == 16
    # the refinement alone: the backward pass is skipped, and so is its diagnostics figure
    gc = metrics["methods"]["gradient_collocation"]
    assert gc["backward_pass"]["skipped"] and gc["n_data_starts"] == 4 * 17 * 3 * 3 and gc["rounds"]
    for name in ("swing_up.png", "phase_portrait.png"):
        assert (run_dir / name).is_file(), name
    assert not (run_dir / "fit_diagnostics.png").exists()
    with Image.open(run_dir / "swing_up.gif") as gif:
        assert gif.n_frames == 3  # states at steps 0, 5, 10


def _context(tmp_path):
    """Two methods' evaluations on 0.2 s of the cart-pole from a 2 x 3 start grid: no force and a constant push."""
    sys_cfg = Config(horizon=0.2)
    problem = build_problem("cartpole", sys_cfg)
    starts = grid([-1.0, -math.pi, 0, 0], [1.0, math.pi, 0, 0], [2, 3, 1, 1], dtype=torch.float64)
    results = {
        name: MethodResult({"avg_reward": ev.avg_reward}, ev)
        for name, ev in (
            ("gradient_collocation", evaluate(problem, lambda t, x: torch.zeros_like(x[:, :1]), starts)),
            ("push", evaluate(problem, lambda t, x: torch.ones_like(x[:, :1]), starts)),
        )
    }
    cfg = SimpleNamespace(solver=SimpleNamespace(method="clamped"))
    return SimpleNamespace(cfg=cfg, problem=problem, system_config=sys_cfg, starts=starts, run_dir=tmp_path), results


def test_figures_plot_each_methods_trajectories(tmp_path):
    ctx, results = _context(tmp_path)
    chosen = figs.showcase_starts(ctx.starts)
    assert len(chosen) == len(set(chosen)) >= 2
    fig = figs.time_series(ctx, results)
    axes = fig.axes
    assert len(axes) == 3 * 2  # theta, x, force for each method
    for col, ev in enumerate(r.evaluation for r in results.values()):
        theta_ax, x_ax, force_ax = axes[col], axes[2 + col], axes[4 + col]
        assert len(theta_ax.lines) == len(chosen) + 3  # the chosen starts and upright at -2 pi, 0, 2 pi
        for line, i in zip(theta_ax.lines, chosen):
            assert torch.equal(torch.as_tensor(line.get_ydata()), ev.trajectories.states[:, i, 1])
        for line, i in zip(x_ax.lines, chosen):
            assert torch.equal(torch.as_tensor(line.get_ydata()), ev.trajectories.states[:, i, 0])
        for line, i in zip(force_ax.lines, chosen):
            assert torch.equal(torch.as_tensor(line.get_ydata()), ev.trajectories.controls[:, i, 0])
        assert "theta" in theta_ax.get_ylabel() and force_ax.get_xlabel() == "t [s]"
    portrait = figs.phase_portrait(ctx, results)
    B = ctx.starts.shape[0]
    for ax, ev in zip(portrait.axes, (r.evaluation for r in results.values())):
        lines = ax.lines
        assert len(lines) == B + 3  # every trajectory, its starts, its ends, the upright marks
        for k in range(B):
            assert torch.equal(torch.as_tensor(lines[k].get_xdata()), ev.trajectories.states[:, k, 1])
            assert torch.equal(torch.as_tensor(lines[k].get_ydata()), ev.trajectories.states[:, k, 3])
        assert ax.get_xlabel().startswith("theta")


def test_gif_has_one_frame_per_stride(tmp_path):
    ctx, results = _context(tmp_path)
    states = results["push"].evaluation.trajectories.states[:, 0]
    frames = figs.animate_swing_up(states, 0.5, 2.4, ctx.problem.dt, tmp_path / "a.gif")
    assert frames == math.ceil(states.shape[0] / figs.GIF_STRIDE)
    with Image.open(tmp_path / "a.gif") as gif:
        assert gif.n_frames == frames
        assert gif.info["duration"] == 1000 // figs.GIF_FPS
