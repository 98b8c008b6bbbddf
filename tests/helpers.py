"""Shared builders for tests: the configs' problems, solved once per test module where it is slow."""

import contextlib
from pathlib import Path
from types import SimpleNamespace

import torch

from torchgc.basis import MixtureBasis, grid
from torchgc.experiment.config import load_config
from torchgc.systems import build_problem, system_config

ROOT = Path(__file__).resolve().parents[1]


def config_problem(name: str, overrides=()):
    """(cfg, system Config, Problem, basis, starts) of configs/<name>.yaml in float64 on the CPU."""
    cfg = load_config(ROOT / "configs" / f"{name}.yaml", list(overrides))
    sys_cfg = system_config(cfg.problem.system, cfg.problem)
    problem = build_problem(cfg.problem.system, sys_cfg)
    s, e = cfg.solver, cfg.evaluation.starts
    f64 = dict(dtype=torch.float64)
    basis = MixtureBasis(grid(s.centres.low, s.centres.high, s.centres.grid, **f64), torch.tensor(s.precision, **f64))
    starts = grid(e.low, e.high, e.grid, **f64)
    return cfg, sys_cfg, problem, basis, starts


def run_capturing_figures(cfg, run_dir, monkeypatch):
    """runner.run, also returning the figures it drew (name -> matplotlib Figure), to check their content."""
    from torchgc.experiment import runner

    drawn = {}

    def capture(ctx, results):
        drawn.update(runner_figures(ctx, results))
        return drawn

    runner_figures = runner.run_figures
    monkeypatch.setattr(runner, "run_figures", capture)
    return runner.run(cfg, run_dir, progress=False), drawn


def white_lines(ax) -> list:
    """The trajectory lines of a figure axis (drawn in white over the reward map), one per start."""
    return [line for line in ax.get_lines() if line.get_color() == "w" and line.get_linestyle() == "-"]


def train_here(capsys, *args):
    """train.py's ``main`` in this process, from the repository root, read like ``subprocess.run``'s result
    (returncode, stdout, stderr): a start-up of torch less per call (tests/test_train.py runs the script)."""
    import train

    with contextlib.chdir(ROOT):
        code = train.main(["--no-progress", *args])
    out = capsys.readouterr()
    return SimpleNamespace(returncode=code, stdout=out.out, stderr=out.err)
