"""Bad input, as a new user would give it: every mistake is one clear line naming its key, before any work.

Config mistakes exit with code 2 and leave no run directory; a failed solve exits with 3 and leaves a run
directory with config.yaml and a strict-JSON metrics.json saying what failed, and no policy file. An earlier
run's files are never touched. Most cases call ``train.main`` in-process (a subprocess costs seconds to
start); one runs the real entry point.
"""

import contextlib
import hashlib
import io
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
import yaml

import train
from torchgc import (
    MixtureBasis,
    Problem,
    ProblemShapeError,
    evaluate,
    grid,
    load_policy,
    rollout,
)
from torchgc.export import export_policy, load_exported
from torchgc.gradient_collocation import ClampedOptions
from torchgc.policy import GradientPolicy

from .helpers import ROOT

# Small configs written in code, so that the cases do not change with the experiment configs.
LQ = {
    "name": "lq",
    "problem": {
        "system": "linear",
        "A": [[0.0, 1.0], [-1.0, -0.3]],
        "B": [[0.0], [1.0]],
        "Q": [[1.0, 0.0], [0.0, 0.5]],
        "R": [[0.5]],
        "Qf": [[4.0, 1.0], [1.0, 2.0]],
        "horizon": 0.2,
        "dt": 0.02,
    },
    "solver": {
        "centres": {"low": [-2.0, -2.0], "high": [2.0, 2.0], "grid": [5, 5]},
        "precision": [[1.0, 0.0], [0.0, 1.0]],
    },
    "evaluation": {"starts": {"low": [-1.0, -1.0], "high": [1.0, 1.0], "grid": [3, 3]}},
    "methods": {"riccati": {}},
}
OBSTACLE = {
    "start": [2.0, 0.0],
    "end": [2.0, 1.0],
    "spacing": 0.5,
    "alpha": 10.0,
    "covariance": [[0.2, 0.0], [0.0, 0.2]],
}
POINT_MASS = {
    "name": "pm",
    "problem": {
        "system": "point_mass",
        "goal": [3.0, 0.0],
        "goal_weight": [[1.0, 0.0], [0.0, 1.0]],
        "control_cost": [[1.0, 0.0], [0.0, 1.0]],
        "obstacles": [OBSTACLE],
        "horizon": 0.2,
        "dt": 0.02,
    },
    "solver": LQ["solver"],
    "evaluation": LQ["evaluation"],
}
PENDULUM = {
    "name": "pendulum",
    "problem": {"system": "pendulum", "horizon": 0.2, "dt": 0.02},
    "solver": {
        "centres": {"low": [-3.0, -5.0], "high": [9.0, 5.0], "grid": [5, 5]},
        "precision": [[0.1, 0.0], [0.0, 0.1]],
    },
    "evaluation": {"starts": {"low": [-3.0, -5.0], "high": [9.0, 5.0], "grid": [3, 3]}},
}


def _with(base, path, value):
    """A deep copy of ``base`` with the entry at ``path`` (a tuple of keys and indices) set to ``value``."""
    out = json.loads(json.dumps(base))
    node = out
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    return out


FILES = {
    "lq.yaml": LQ,
    "pm.yaml": POINT_MASS,
    "pendulum.yaml": PENDULUM,
    "pm_typo.yaml": _with(POINT_MASS, ("problem", "obstacles", 0), {**OBSTACLE, "alpah": 1.0}),
    "pm_spacing.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "spacing"), 0.0),
    "pm_singular.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "covariance"), [[1.0, 1.0], [1.0, 1.0]]),
    "pm_start.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "start"), [2.0, 0.0, 0.0]),
    "pm_velocity.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "velocity"), [1.0]),
    "pm_alpha.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "alpha"), -1.0),
    "pm_multiple.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "spacing"), 0.3),
    "pm_goal.yaml": _with(POINT_MASS, ("problem", "goal"), [3.0, 0.0, 0.0]),
    "pm_bumps.yaml": _with(POINT_MASS, ("problem", "obstacles", 0, "spacing"), 1e-9),
}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory):
    """Configs, broken files, and one finished run (made after a failed validation at the same --run-dir)."""
    root = tmp_path_factory.mktemp("bad_input")
    for name, cfg in FILES.items():
        (root / name).write_text(yaml.safe_dump(cfg))
    (root / "malformed.yaml").write_text("problem: {system: linear\nsolver: [1, 2\n")
    (root / "list.yaml").write_text("- name: lq\n- problem: {}\n")
    (root / "extends.yaml").write_text("extends: [lq.yaml]\n")
    (root / "problem.yaml").write_text(yaml.safe_dump({**LQ, "problem": "linear"}))
    (root / "afile").write_text("not a directory\n")
    earlier = root / "earlier"
    rc, err = _train(["--config", str(root / "lq.yaml"), "--run-dir", str(earlier), "problem.dt=0.03"])
    assert rc == 2 and not earlier.exists(), err
    rc, err = _train(["--config", str(root / "lq.yaml"), "--run-dir", str(earlier)])  # not blocked by leftovers
    assert rc == 0, err
    for name, damage in (("truncated_pt2", "policy.pt2"), ("truncated_metrics", "metrics.json")):
        shutil.copytree(earlier, root / name)
        data = (root / name / damage).read_bytes()
        (root / name / damage).write_bytes(data[: len(data) // 2])
    shutil.copytree(earlier, root / "no_config")
    (root / "no_config" / "config.yaml").unlink()
    return root


def _train(argv):
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        rc = train.main(["--no-progress", *argv])
    return rc, err.getvalue()


def _hashes(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())}


def _one_error_line(err):
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


# (config file, overrides, the key the message must name)
CONFIG_CASES = [
    ("lq.yaml", ["solver.hessian_clamp"], "solver.hessian_clamp"),  # an override without "="
    ("lq.yaml", ["=1"], "'=1'"),
    ("lq.yaml", ["problem.horizn=1"], "problem.horizn"),
    ("lq.yaml", ["problem.dt=abc"], "problem.dt"),
    ("lq.yaml", ["problem.dt=-0.02"], "problem.dt"),
    ("lq.yaml", ["problem.dt=0"], "problem.dt"),
    ("lq.yaml", ["problem.dt=0.03"], "problem.dt"),  # does not divide the horizon
    ("lq.yaml", ["problem.horizon=0"], "problem.horizon"),
    ("lq.yaml", ["problem.horizon=-1"], "problem.horizon"),
    ("lq.yaml", ["problem.discount=-1"], "problem.discount"),
    ("lq.yaml", ["problem.discount=0"], "problem.discount"),
    ("lq.yaml", ["problem.A=[[0.0,1.0]]"], "problem.A"),
    ("lq.yaml", ["problem.A=[[.nan,1.0],[0.0,1.0]]"], "problem.A"),
    ("lq.yaml", ["problem.A=[[1.0,2.0],[3.0]]"], "problem.A"),
    ("lq.yaml", ["problem.B=[[0.0],[1.0],[2.0]]"], "problem.B"),
    ("lq.yaml", ["problem.Q=[[1,0,0],[0,1,0],[0,0,1]]"], "problem.Q"),
    ("lq.yaml", ["problem.Q=[[-5.0,0.0],[0.0,0.5]]"], "problem.Q"),  # indefinite: a reward for leaving
    ("lq.yaml", ["problem.Qf=[[4.0,3.0],[-1.0,2.0]]"], "problem.Qf"),  # not symmetric
    ("lq.yaml", ["problem.Qf=[[.inf,0.0],[0.0,1.0]]"], "problem.Qf"),
    ("lq.yaml", ["problem.R=[[-1.0]]"], "problem.R"),
    ("lq.yaml", ["problem.R=[[0.0]]"], "problem.R"),
    ("lq.yaml", ["problem.C=[[1.0],[.nan]]"], "problem.C"),
    ("lq.yaml", ["problem.system=linearr"], "problem.system"),
    ("lq.yaml", ["solver.centres.grid=[0,5]"], "solver.centres"),
    ("lq.yaml", ["solver.centres.grid=[2.7,5]"], "solver.centres.grid"),
    ("lq.yaml", ["solver.centres.low=[]", "solver.centres.high=[]", "solver.centres.grid=[]"], "solver.centres"),
    ("lq.yaml", ["solver.centres.grid=[5]"], "solver.centres"),
    ("lq.yaml", ["solver.collocation_points={low: [0], high: [1], grid: [3]}"], "solver.collocation_points"),
    ("lq.yaml", ["solver.collocation_points={low:[0],high:[1]}"], "solver.collocation_points"),  # not YAML
    ("lq.yaml", ["solver.precision=[[1.0,0.5],[0.0,1.0]]"], "solver.precision"),
    ("lq.yaml", ["solver.precision=[[1.0]]"], "solver.precision"),
    ("lq.yaml", ["solver.precision=[[-1.0,0.0],[0.0,1.0]]"], "solver.precision"),
    ("lq.yaml", ["solver.resolutions=[1]"], "solver.resolutions[0]"),
    ("lq.yaml", ["solver.resolutions=[5]", "solver.centres.grid=[1,5]"], "solver.resolutions_scale_precision"),
    ("lq.yaml", ["solver.method=gradient_colocation"], "solver.method"),
    ("lq.yaml", ["solver.max_growth=1"], "solver.max_growth"),
    ("lq.yaml", ["solver.ridge=-1"], "solver.ridge"),
    ("lq.yaml", ["solver.ridge=.nan"], "solver.ridge"),
    ("lq.yaml", ["solver.linear_solver=qr"], "solver.linear_solver"),
    ("lq.yaml", ["solver.linear_solver=sparse", "solver.method=value_collocation"], "solver.linear_solver"),
    ("lq.yaml", ["solver.hessian_clamp=1", "solver.method=rusanov"], "solver.hessian_clamp"),
    ("lq.yaml", ["solver.refinement=3"], "solver.refinement"),
    ("lq.yaml", ["solver.scheme=lax_friedrichs"], "solver.scheme"),
    ("lq.yaml", ["solver.truncation=1.5"], "solver.truncation"),
    ("lq.yaml", ["solver.reward_smoothing=[0.1,0.1,0.1]"], "solver.reward_smoothing"),
    ("lq.yaml", ["evaluation.samples=0"], "evaluation.samples"),
    ("lq.yaml", ["evaluation.starts.low=[.nan,0.0]"], "evaluation.starts"),
    ("lq.yaml", ["evaluation.starts.grid=[3]"], "evaluation.starts"),
    ("lq.yaml", ["evaluation.starts={low: [0.0], high: [1.0], grid: [3]}"], "evaluation.starts"),  # 1-D
    ("lq.yaml", ["evaluation.starts.low=[1e200,1e200]", "evaluation.starts.high=[1e200,1e200]"], "evaluation.starts"),
    ("lq.yaml", ["methods.riccatti={}"], "methods.riccatti"),
    ("lq.yaml", ["methods.riccati.foo=1"], "methods.riccati.foo"),
    ("lq.yaml", ["methods.ilqr.headline=closed_loop"], "methods.ilqr.headline"),
    ("lq.yaml", ["methods.ilqr.max_iterations=0"], "methods.ilqr.max_iterations"),
    ("lq.yaml", ["methods.ilqr.refine=true", "solver.method=value_collocation"], "methods.ilqr.refine"),
    ("lq.yaml", ["methods.grid_dp.n=[3,3]"], "methods.grid_dp.n"),
    ("lq.yaml", ["methods.grid_dp.low=[.nan,0.0]"], "methods.grid_dp.low"),
    ("lq.yaml", ["methods.grid_dp.low=[0.0,0.0]", "methods.grid_dp.high=[1.0,-1e300]"], "methods.grid_dp.high"),
    ("lq.yaml", ["methods.mppi.samples=0"], "methods.mppi.samples"),
    ("lq.yaml", ["methods.mppi.temperature=-1.0"], "methods.mppi.temperature"),
    ("lq.yaml", ["methods.potential_field={}"], "methods.potential_field"),  # b(x) is not the identity
    ("lq.yaml", ["methods.frozen_obstacles={}"], "methods.frozen_obstacles"),
    ("lq.yaml", ["methods.exact={method: riccati, foo: 1}"], "methods.exact.foo"),
    ("lq.yaml", ["methods.exact={method: {a: 1}}"], "methods.exact.method"),  # not a name: unhashable
    ("lq.yaml", ["name=/somewhere"], "'name'"),
    ("lq.yaml", ["name=../up"], "'name'"),
    ("lq.yaml", ["dtype=float16"], "'dtype'"),
    ("lq.yaml", ["threads=0"], "'threads'"),
    ("pm_typo.yaml", [], "problem.obstacles[0].alpah"),
    ("pm_spacing.yaml", [], "problem.obstacles[0].spacing"),
    ("pm_singular.yaml", [], "problem.obstacles[0].covariance"),
    ("pm_start.yaml", [], "problem.obstacles[0].start"),
    ("pm_velocity.yaml", [], "problem.obstacles[0].velocity"),
    ("pm_alpha.yaml", [], "problem.obstacles[0].alpha"),
    ("pm_multiple.yaml", [], "problem.obstacles[0]"),  # the line's length is not a multiple of its spacing
    ("pm_goal.yaml", [], "problem.goal"),
    ("pm.yaml", ["problem.obstacles[0].alpah=3"], "problem.obstacles[0].alpah"),  # lists are set whole
    ("pm.yaml", ["problem.goal_weight=[[1.0,2.0],[0.0,1.0]]"], "problem.goal_weight"),
    ("pm.yaml", ["problem.control_cost=[[1.0,0.0],[0.0,0.0]]"], "problem.control_cost"),
    ("pm.yaml", ["problem.diffusion=[[1.0,0.0]]"], "problem.diffusion"),
    ("pm.yaml", ["methods.grid_dp={}", "problem.diffusion=[[0.1],[0.1]]"], "methods.grid_dp"),
    ("pendulum.yaml", ["problem.inertia=0"], "problem.inertia"),
    ("pendulum.yaml", ["problem.friction=.nan"], "problem.friction"),
    ("pendulum.yaml", ["problem.friction=-0.1"], "problem.friction"),
    ("pendulum.yaml", ["problem.mass=0"], "problem.mass"),
    ("pendulum.yaml", ["problem.length=-1"], "problem.length"),
    ("pendulum.yaml", ["problem.control_cost=-1"], "problem.control_cost"),
    ("pendulum.yaml", ["problem.angle_weight=-1"], "problem.angle_weight"),
    # bounds before work (bounds.py): the estimate from the config's sizes, nothing allocated
    ("lq.yaml", ["problem.horizon=1e12"], "'problem.horizon', 'problem.dt': 1e+12 / 0.02 = 5e+13 steps, more than"),
    ("lq.yaml", ["problem.dt=1e-300"], "max_steps"),
    ("lq.yaml", ["solver.centres.grid=[100000,100000]"], "'solver.centres.grid': the solve's design"),
    ("lq.yaml", ["evaluation.samples=1000000000"], "'evaluation.samples'"),
    ("lq.yaml", ["max_memory_gb=1e-6"], "more than max_memory_gb = 1e-06"),
    ("lq.yaml", ["max_memory_gb=-1"], "'max_memory_gb'"),
    ("lq.yaml", ["max_steps=0"], "'max_steps'"),
    ("pm.yaml", ["methods.grid_dp.n=[100000,100000]"], "'methods.grid_dp.n'"),
    ("pm_bumps.yaml", [], "'problem.obstacles[0].spacing'"),
    # containers of the wrong kind: what the key expects, never OmegaConf's merge error
    ("lq.yaml", ["solver=abc"], "config key 'solver': expects a mapping of SolverConfig keys, got 'abc'"),
    ("lq.yaml", ["export=1"], "config key 'export': expects a mapping"),
    ("lq.yaml", ["evaluation.starts=[1]"], "config key 'evaluation.starts': expects a mapping"),
    ("lq.yaml", ["solver.precision=1.0"], "config key 'solver.precision': expects a list of lists of numbers"),
    ("lq.yaml", ["methods=[]"], "config key 'methods': expects a mapping, got a list"),
    ("lq.yaml", ["problem.system={a: 1}"], "config key 'problem.system': expects a system name"),
    ("lq.yaml", ["problem.A=[0,1]"], "config key 'problem.A[0]': expects a list of numbers"),
    ("lq.yaml", ["problem.A=[[0,1]]"], "'problem.A': must be square"),
    ("lq.yaml", ["solver.resolutions=[[3]]"], "config key 'solver.resolutions[0]': expects a whole number"),
    ("lq.yaml", ["solver.reward_smoothing=[[0.1]]"], "config key 'solver.reward_smoothing[0]': expects a number"),
    ("lq.yaml", ["solver.centres.grid={a: 1}"], "config key 'solver.centres.grid': expects a list of whole numbers"),
    # ranges written at the settings' definitions (ranged): signs, sizes, whole numbers
    ("lq.yaml", ["solver.hessian_clamp=-1"], "'solver.hessian_clamp': ClampedOptions: hessian_clamp must be"),
    ("lq.yaml", ["solver.jacobian_weight=1e300"], "'solver.jacobian_weight'"),
    ("lq.yaml", ["solver.method=rusanov", "solver.refinement=0"], "'solver.refinement'"),
    ("lq.yaml", ["seed=-1"], "config key 'seed': must be a whole number >= 0"),
    ("lq.yaml", ["threads=0"], "config key 'threads'"),
    ("lq.yaml", ["evaluation.seed=-3"], "config key 'evaluation.seed'"),
    ("lq.yaml", ["evaluation.samples=0"], "config key 'evaluation.samples'"),
    ("lq.yaml", ["solver.centres.low=[-1e300,-2.0]"], "config key 'solver.centres': linear: state_reward"),
    # degenerate geometry
    ("lq.yaml", ["solver.centres.high=[-2.0,2.0]"], "'solver.centres.high[0]': must be above"),
    ("lq.yaml", ["solver.centres.low=[-2.0,3.0]"], "'solver.centres.high[1]'"),
    ("lq.yaml", ["evaluation.starts.high=[1.0,-1.0]"], "'evaluation.starts.high[1]'"),
    ("lq.yaml", ["solver.method=rusanov", "solver.centres.grid=[1,5]"], "centres.grid': solver.method 'rusanov'"),
    # the refinement without a backward pass, and its data grid
    ("lq.yaml", ["solver.backward_pass=false"], "'solver.backward_pass': `false` needs solver.refine"),
    (
        "lq.yaml",
        ["solver.backward_pass=false", "solver.refine={}", "solver.resolutions=[3]"],
        "'solver.backward_pass'",
    ),
    ("lq.yaml", ["solver.refine={data_grid: [3, 3, 3]}"], "'solver.refine.data_grid': needs one count per state axis"),
    ("lq.yaml", ["solver.refine={data_grid: [3, 0]}"], "'solver.refine.data_grid'"),
    ("lq.yaml", ["solver.refine={ray_tasks: 0}"], "'solver.refine.ray_tasks': must be >= 1"),
]


@pytest.mark.parametrize("config, overrides, key", CONFIG_CASES, ids=[f"{c[0]}:{' '.join(c[1])}" for c in CONFIG_CASES])
def test_config_mistake_is_one_line_naming_its_key(workspace, monkeypatch, config, overrides, key):
    monkeypatch.chdir(workspace)  # a default run directory would appear under workspace/runs
    before = _hashes(workspace / "earlier")
    run_dir = workspace / "new-run"
    rc, err = _train(["--config", str(workspace / config), "--run-dir", str(run_dir), *overrides])
    assert rc == 2, err
    assert key in _one_error_line(err)
    assert not run_dir.exists() and not (workspace / "runs").exists()
    assert _hashes(workspace / "earlier") == before


# (argv with {ws} for the workspace, a phrase the message must hold)
CLI_CASES = [
    (["--config", "{ws}/malformed.yaml"], "malformed.yaml"),
    (["--config", "{ws}/list.yaml"], "list.yaml"),
    (["--config", "{ws}"], "is a directory"),
    (["--config", "{ws}/missing.yaml"], "does not exist"),
    (["--config", "{ws}/extends.yaml"], "'extends'"),
    (["--config", "{ws}/problem.yaml"], "'problem'"),
    (["--config", "{ws}/lq.yaml", "--run-dir", "{ws}/afile"], "--run-dir"),
    (["--config", "{ws}/lq.yaml", "--run-dir", "{ws}/earlier"], "not empty"),
    # overrides on both sides of an option are all read: the message quotes both (argparse's "unrecognized
    # arguments: problem.dt=0.03" would name the key too)
    (["--config", "{ws}/lq.yaml", "problem.horizon=0.2", "--run-dir", "{ws}/x", "problem.dt=0.03"], "0.2 / 0.03"),
    (["--evaluate", "{ws}/earlier", "--config", "{ws}/lq.yaml"], "--config"),
    (["--evaluate", "{ws}/earlier", "evaluation.samples=3"], "overrides"),
    (["--evaluate", "{ws}/earlier", "--run-dir", "{ws}/x"], "--run-dir"),
    (["--evaluate", "{ws}/earlier", "--sweep", "solver.ridge=1e-10,1e-9"], "--sweep"),
    (["--evaluate", "{ws}/truncated_pt2"], "policy.pt2"),
    (["--evaluate", "{ws}/truncated_metrics"], "metrics.json"),
    (["--evaluate", "{ws}/no_config"], "config.yaml"),
    (["--evaluate", "{ws}/missing"], "config.yaml"),
]


@pytest.mark.parametrize("argv, phrase", CLI_CASES, ids=[" ".join(c[0]) for c in CLI_CASES])
def test_cli_mistake_is_one_line(workspace, monkeypatch, argv, phrase):
    monkeypatch.chdir(workspace)
    before = {name: _hashes(workspace / name) for name in ("earlier", "truncated_pt2", "truncated_metrics")}
    rc, err = _train([a.format(ws=workspace) for a in argv])
    assert rc == 2, err
    assert phrase in _one_error_line(err)
    assert not (workspace / "x").exists() and not (workspace / "runs").exists()
    assert {name: _hashes(workspace / name) for name in before} == before


def _strict_json(path):
    def refuse(constant):
        raise AssertionError(f"{path} holds {constant}, which strict JSON parsers reject")

    return json.loads(path.read_text(), parse_constant=refuse)


SOLVE_FAILURES = [
    # the terminal fit cannot meet an impossible residual bound: the backward pass fails at its first step
    (["solver.max_residual=1e-300"], 10, "relative residual"),
    # an unstable, unpenalised mode started near the largest float: the rollout overflows at its first step
    (
        [
            "problem.A=[[0.5,0.0],[0.0,0.0]]",
            "problem.Q=[[0.0,0.0],[0.0,1.0]]",
            "problem.Qf=[[0.0,0.0],[0.0,1.0]]",
            "evaluation.starts.low=[1.7e308,0.0]",
            "evaluation.starts.high=[1.7e308,0.0]",
            "evaluation.starts.grid=[1,1]",  # one start: a box of zero extent with more is refused
        ],
        1,
        "non-finite",
    ),
]


@pytest.mark.parametrize("overrides, step, cause", SOLVE_FAILURES, ids=["divergence", "non-finite-rollout"])
def test_failed_solve_leaves_a_failed_run_and_no_policy(workspace, tmp_path, overrides, step, cause):
    run_dir = tmp_path / "run"
    rc, err = _train(["--config", str(workspace / "lq.yaml"), "--run-dir", str(run_dir), *overrides])
    assert rc == 3, err
    line = _one_error_line(err)
    assert "clamped failed" in line and f"step {step}" in line and cause in line
    metrics = _strict_json(run_dir / "metrics.json")
    assert metrics["status"] == "failed" and metrics["methods"] == {} and "exports" not in metrics
    assert metrics["error"]["method"] == "clamped" and metrics["error"]["step"] == step
    assert cause in metrics["error"]["cause"]
    assert (run_dir / "config.yaml").is_file()
    assert not any((run_dir / name).exists() for name in ("policy.pt", "policy.pt2", "policy.onnx"))
    rc, err = _train(["--evaluate", str(run_dir)])
    assert rc == 2 and "the run failed" in _one_error_line(err) and cause in err


@pytest.mark.parametrize(
    "overrides", [["solver.max_residual=1e-300"], ["solver.backward_pass=false"]], ids=["diverged", "skipped"]
)
def test_refine_without_a_backward_pass_starts_from_zero_controls(workspace, tmp_path, overrides):
    """With solver.refine set, a pass that fails at its first step (above) is recorded, or solver.backward_pass
    false skips it, and the refinement starts from zero controls alone: on LQ iLQR is exact, so the library
    scores Riccati's reward. solver.refine.data_grid sets the data starts' grid."""
    run_dir = tmp_path / "run"
    grid = ["solver.refine={data_grid: [4, 5]}"]
    rc, err = _train(["--config", str(workspace / "lq.yaml"), "--run-dir", str(run_dir), *overrides, *grid])
    assert rc == 0, err
    metrics = _strict_json(run_dir / "metrics.json")
    gc, riccati = metrics["methods"]["gradient_collocation"], metrics["methods"]["riccati"]
    record = gc["backward_pass"]
    if "solver.backward_pass=false" in overrides:
        assert record == {"skipped": True, "solve_seconds": 0.0}
    else:
        assert record["diverged"] and record["step"] == 10 and "relative residual" in record["cause"]
    assert metrics["solver"]["backward_pass"] == record and "condition_number" not in gc
    assert gc["n_data_starts"] == 20 and gc["rounds"][0]["round"] == "initialisation"
    assert gc["solve_seconds"] >= gc["refine_seconds"]
    assert abs(gc["avg_reward"] - riccati["avg_reward"]) < 1e-3 * abs(riccati["avg_reward"])
    rc, err = _train(["--evaluate", str(run_dir)])
    assert rc == 0, err


def test_finished_run_is_strict_json_and_reevaluates(workspace):
    metrics = _strict_json(workspace / "earlier" / "metrics.json")
    assert metrics["status"] == "ok" and set(metrics["methods"]) == {"gradient_collocation", "riccati"}
    rc, err = _train(["--evaluate", str(workspace / "earlier")])
    assert rc == 0, err


def test_real_entry_point_exits_2_with_one_line(workspace, tmp_path):
    out = subprocess.run(
        [sys.executable, str(ROOT / "train.py"), "--config", str(workspace / "lq.yaml"), "problem.Q"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2 and "problem.Q" in _one_error_line(out.stderr)
    assert list(tmp_path.iterdir()) == []


# The library: public functions and the policy check their inputs, naming the argument.
F64 = dict(dtype=torch.float64)


def _policy_arguments(dtype=torch.float64, **changes):
    """GradientPolicy's arguments for a 2-D state and control on a 2 x 2 basis, 2 steps of 0.1."""
    basis = MixtureBasis(grid([0.0, 0.0], [1.0, 1.0], [2, 2], dtype=dtype), torch.eye(2, dtype=dtype))
    eye = torch.eye(2, dtype=dtype)
    args = dict(
        basis=basis,
        weights=torch.zeros(3, basis.n_features, 2, dtype=dtype),
        control_matrix=lambda x: eye.expand(x.shape[0], 2, 2),
        control_cost=eye,
        dt=0.1,
    )
    return list({**args, **changes}.values())


def _policy(dtype=torch.float64):
    return GradientPolicy(*_policy_arguments(dtype))


def _problem(**changes):
    args = dict(
        state_dim=2,
        drift=torch.zeros_like,
        control_matrix=lambda x: torch.eye(2, **F64).expand(x.shape[0], 2, 2),
        control_cost=torch.eye(2, **F64),
        state_reward=lambda t, x: x.new_zeros(x.shape[0]),
        terminal_reward=lambda x: -(x * x).sum(-1),
        horizon=1.0,
        dt=0.1,
    )
    return Problem(**{**args, **changes})


def _starts(*rows, **kwargs):
    return torch.tensor(rows, **{**F64, **kwargs}).reshape(-1, 2)


def _evaluate(starts=None, **kwargs):
    return evaluate(
        kwargs.pop("problem", _problem()), _policy(), _starts(0.5, 0.5) if starts is None else starts, **kwargs
    )


# (call, exception, message): ValueError for a wrong value, TypeError for a wrong type, naming the argument
LIBRARY_CASES = [
    (lambda: grid([0.0], [1.0], [2.7]), ValueError, "every n must be a whole number"),
    (lambda: grid([0.0], [1.0], [0]), ValueError, "every n must be a whole number"),
    (lambda: grid([], [], []), ValueError, "non-empty"),
    (lambda: grid([0.0], [float("nan")], [3]), ValueError, "finite"),
    (lambda: grid([0.0], [1.0], [3], dtype=torch.int64), ValueError, "dtype must be a floating-point"),
    (lambda: MixtureBasis(grid([0.0], [1.0], [3], **F64), [[1.0]]), ValueError, "precision must be a floating-point"),
    (lambda: MixtureBasis(grid([0.0], [1.0], [3], **F64), torch.tensor([[float("nan")]], **F64)), ValueError, "finite"),
    (
        lambda: MixtureBasis(grid([0.0], [1.0], [3], **F64), torch.ones(1, 1)),
        TypeError,
        "precision is torch.float32 but centres are torch.float64",
    ),
    (lambda: _policy()(torch.zeros(4, **F64), torch.zeros(4, 3, **F64)), ValueError, r"x must have shape \(B, 2\)"),
    (lambda: _policy()(torch.zeros(3, **F64), torch.zeros(4, 2, **F64)), ValueError, "same batch size"),
    (lambda: _policy()(torch.zeros(4, **F64), torch.zeros(4, 2)), ValueError, "x is torch.float32"),
    (lambda: _policy()(0.5, torch.zeros(4, 2, **F64)), ValueError, "t must be a tensor"),
    (lambda: _problem(dt=-0.1), ValueError, "dt must be a positive"),
    (lambda: _problem(dt=0.3), ValueError, "horizon / dt must be an integer"),
    (lambda: _problem(control_cost=[[1.0]]), ValueError, "control_cost q must be a floating-point"),
    (lambda: _problem(discount=float("inf")), ValueError, "discount"),
    (lambda: ClampedOptions(ridge=float("nan")), ValueError, "ridge must be a finite number"),
    (lambda: ClampedOptions(hessian_clamp=float("inf")), ValueError, "hessian_clamp"),
    # rollout and evaluate: the starts (empty, non-finite, another dtype), the samples, the other arguments
    (lambda: _evaluate(torch.zeros(0, 2, **F64)), ValueError, r"starts must have shape \(B, 2\) with B >= 1"),
    (lambda: _evaluate(torch.zeros(3, **F64)), ValueError, r"starts must have shape \(B, 2\)"),
    (lambda: _evaluate(_starts(0.5, float("nan"))), ValueError, "starts must be finite; 1 of its 1 rows"),
    (lambda: _evaluate(_starts(0.5, 0.5, float("inf"), 0.0)), ValueError, "starts must be finite; 1 of its 2 rows"),
    (lambda: _evaluate(_starts(0.5, 0.5, dtype=torch.float32)), TypeError, "starts are torch.float32 .* torch.float64"),
    (lambda: _evaluate([[0.5, 0.5]]), TypeError, r"starts must be a \(B, 2\) tensor, got list"),
    (lambda: _evaluate(samples=0), ValueError, "samples must be >= 1"),
    (lambda: _evaluate(samples=2.5), TypeError, "samples must be an int"),
    (lambda: _evaluate(seed=-1), ValueError, "seed must be >= 0"),
    (lambda: _evaluate(problem="lqr"), TypeError, "problem must be a torchgc.Problem"),
    (lambda: rollout(_problem(), None, _starts(0.5, 0.5)), TypeError, "controller must be a callable"),
    (lambda: rollout(_problem(), _policy(), _starts(0.5, 0.5), generator=0), TypeError, "generator must be"),
    # a policy's arguments, checked when it is made (load_policy makes one), not at its first call
    (lambda: GradientPolicy(*_policy_arguments(control_matrix=None)), TypeError, "control_matrix must be b"),
    (lambda: GradientPolicy(*_policy_arguments(control_cost=[[1.0]])), TypeError, "control_cost must be a float"),
    (lambda: GradientPolicy(*_policy_arguments(control_cost=torch.ones(2, **F64))), ValueError, r"shape \(m, m\)"),
    (lambda: GradientPolicy(*_policy_arguments(dt=0.0)), ValueError, "dt must be a positive finite"),
    (lambda: GradientPolicy(*_policy_arguments(basis="grid")), TypeError, "basis must be a MixtureBasis"),
]


@pytest.mark.parametrize("call, exception, message", LIBRARY_CASES, ids=[c[2] for c in LIBRARY_CASES])
def test_library_checks_its_inputs(call, exception, message):
    with pytest.raises(exception, match=message):
        call()


def test_load_policy_checks_control_matrix_at_load(tmp_path):
    _policy().save(tmp_path / "policy.pt")
    for control_matrix, shown in ((None, "None"), ("b(x)", "'b\\(x\\)'")):
        with pytest.raises(TypeError, match=f"GradientPolicy: control_matrix must be b.*got {shown}"):
            load_policy(tmp_path / "policy.pt", control_matrix)


def test_problem_errors_name_the_argument():
    with pytest.raises(ProblemShapeError) as info:
        _problem(horizon=0.0)
    assert info.value.argument == "horizon"


def test_damaged_policy_files_are_value_errors(workspace, tmp_path):
    data = (workspace / "earlier" / "policy.pt").read_bytes()
    (tmp_path / "policy.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="load_policy: cannot read"):
        load_policy(tmp_path / "policy.pt", control_matrix=lambda x: x)
    with pytest.raises(ValueError, match="load_exported"):
        load_exported(workspace / "truncated_pt2" / "policy.pt2")
    exported = load_exported(workspace / "earlier" / "policy.pt2")  # the export keeps its own shape guards
    with pytest.raises(Exception):  # noqa: B017 (torch.export raises its own guard errors)
        exported(torch.zeros(4, **F64), torch.zeros(4, 3, **F64))


@pytest.mark.parametrize("dtype, other", [(torch.float64, torch.float32), (torch.float32, torch.float64)])
def test_exported_policy_checks_its_inputs(tmp_path, dtype, other):
    # the exported program itself checks t's shape and both dtypes (the live policy's Python checks do not
    # survive torch.export); the guards torch.export writes check x's width and the batch sizes
    exported = torch.export.load(str(export_policy(_policy(dtype), tmp_path / "policy.pt2", 2))).module()
    t, x = torch.zeros(4, dtype=dtype), torch.zeros(4, 2, dtype=dtype)
    assert exported(t, x).shape == (4, 2)
    cases = [
        ((t.to(other), x), f"t must be {dtype}"),
        ((t, x.to(other)), f"x must be {dtype}"),
        ((t.to(torch.int64), x), f"t must be {dtype}"),
        ((t[:, None], x), r"t must have shape \(B,\)"),
        ((t, x[..., None]), r"x must have shape \(B, d\)"),
    ]
    for args, message in cases:
        with pytest.raises(RuntimeError, match=f"exported policy: {message}"):
            exported(*args)


# A planar arm of one joint, whose URDF each case replaces (the errors come before its other keys are used).
ARM = {
    "name": "arm",
    "problem": {
        "system": "planar_arm",
        "end_link": "tip",
        "goal": [1.0, 0.0],
        "goal_weight": [[1.0, 0.0], [0.0, 1.0]],
        "control_cost": [[1.0]],
        "horizon": 0.02,
        "dt": 0.01,
    },
    "solver": {"centres": {"low": [0.0], "high": [1.0], "grid": [3]}, "precision": [[1.0]]},
    "evaluation": {"starts": {"low": [0.0], "high": [1.0], "grid": [2]}},
}


def _joint(name, kind, parent, child, origin="1 0 0"):
    return (
        f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{origin}"/><axis xyz="0 0 1"/></joint>'
    )


def _robot(links, *joints):
    return '<robot name="r">' + "".join(f'<link name="{n}"/>' for n in links) + "".join(joints) + "</robot>"


# (URDF text, the key named, what the message says is wrong)
URDF_CASES = [
    ("not xml <<", "problem.urdf", "is not XML"),
    ("", "problem.urdf", "is not XML"),
    ("<foo/>", "problem.urdf", "its root element is <foo>, not <robot>"),
    ('<robot name="r"/>', "problem.urdf", "defines no <link>"),
    (_robot(["tip"]), "problem.urdf", "no movable joint: it defines no <joint>"),
    (_robot(["base", "tip"], _joint("j", "fixed", "base", "tip")), "problem.urdf", "no movable joint between"),
    (_robot(["base", "link"], _joint("j", "revolute", "base", "link")), "problem.end_link", "has no link 'tip'"),
    (_robot(["base", "a", "tip"], _joint("j", "revolute", "base", "a")), "problem.end_link", "not connected"),
    (
        _robot(["a", "b", "c", "tip"], _joint("j", "revolute", "a", "b"), _joint("k", "revolute", "c", "tip")),
        "problem.urdf",
        "2 root links (a, c)",
    ),
    (
        _robot(["a", "tip"], _joint("j", "revolute", "a", "tip"), _joint("k", "revolute", "tip", "a")),
        "problem.urdf",
        "no root link (its joints form a cycle)",
    ),
    (
        _robot(["a", "b", "tip"], _joint("j", "revolute", "a", "tip"), _joint("k", "revolute", "b", "tip")),
        "problem.urdf",
        "link 'tip' is the child of two joints",
    ),
    (
        _robot(["base", "tip"], _joint("j", "revolute", "base", "tip"), _joint("k", "revolute", "tip", "hand")),
        "problem.urdf",
        "joint 'k' names link 'hand', which is not defined",
    ),
    (_robot(["base", "tip"], _joint("j", "spinning", "base", "tip")), "problem.urdf", "has type 'spinning'"),
    (
        _robot(["base", "tip"], '<joint name="j" type="revolute"><child link="tip"/></joint>'),
        "problem.urdf",
        "no <parent",
    ),
    (_robot(["base", "tip"], _joint("j", "revolute", "base", "tip", "1 x 0")), "problem.urdf", "is not a valid URDF"),
    (_robot(["base", "tip"], _joint("j", "prismatic", "base", "tip")), "problem.urdf", "prismatic joints"),
    (_robot(["base", "tip"], _joint("j", "revolute", "base", "tip", "0 0 0")), "problem.urdf", "zero length"),
]


@pytest.mark.parametrize("text, key, message", URDF_CASES, ids=[c[2] for c in URDF_CASES])
def test_broken_urdf_is_one_line_naming_the_file(tmp_path, text, key, message):
    (tmp_path / "arm.yaml").write_text(yaml.safe_dump(ARM))
    (tmp_path / "robot.urdf").write_text(text)
    urdf, run_dir = tmp_path / "robot.urdf", tmp_path / "run"
    rc, err = _train(["--config", str(tmp_path / "arm.yaml"), "--run-dir", str(run_dir), f"problem.urdf={urdf}"])
    line = _one_error_line(err)
    assert rc == 2 and f"config key '{key}'" in line and str(urdf) in line and message in line, line
    assert not run_dir.exists()


def test_urdf_with_an_encoding_declaration_builds(tmp_path):
    from torchgc.systems.planar_arm import load_chain

    urdf = tmp_path / "robot.urdf"
    urdf.write_text(
        '<?xml version="1.0" encoding="utf-8"?>' + _robot(["base", "tip"], _joint("j", "revolute", "base", "tip"))
    )
    assert load_chain(str(urdf), "tip").n_joints == 1


# Run directories the file system refuses: (argv or overrides with {ws}, what the message says)
LONG = "n" * 300
RUN_DIR_CASES = [
    (["--run-dir", "{ws}/afile/run"], "--run-dir {ws}/afile/run: cannot be created: Not a directory"),
    (["--run-dir", "{ws}/" + LONG], "File name too long"),
    (["--run-dir", "{ws}/new/" + LONG], "File name too long"),  # and no parent left behind
    ([f"name={LONG}"], "shorten config key 'name'"),  # runs/<name>-<time>
    # a directory the kernel refuses to create in: judged writable beforehand as root, refused by mkdir
    (["--run-dir", "/proc/self/torchgc-run"], "--run-dir /proc/self/torchgc-run: cannot be created"),
    (["--sweep", "solver.ridge=1e-10,1e-9", "--run-dir", "{ws}/afile/sweep"], "cannot be created: Not a directory"),
    (["--sweep", "solver.ridge=1e-10,1e-9", f"name={LONG}"], "shorten config key 'name'"),
]


@pytest.mark.parametrize("argv, message", RUN_DIR_CASES, ids=[" ".join(c[0])[:60] for c in RUN_DIR_CASES])
def test_run_directory_the_file_system_refuses_is_one_line(workspace, monkeypatch, argv, message):
    monkeypatch.chdir(workspace)
    before = sorted(p.name for p in workspace.iterdir())
    rc, err = _train(["--config", str(workspace / "lq.yaml"), *[a.format(ws=workspace) for a in argv]])
    assert rc == 2 and message.format(ws=workspace) in _one_error_line(err)
    assert sorted(p.name for p in workspace.iterdir()) == before  # not even runs/


# --sweep values and keys the config refuses: exit 2 before any folder is made, one line naming the key
SWEEP_CASES = [
    (["--sweep", "solver.ridge=1e-10,-1"], "--sweep solver.ridge=-1: config key 'solver.ridge'"),
    (["--sweep", "solver.ridgee=1,2"], "--sweep solver.ridgee=1: config key 'solver.ridgee'"),
    (["--sweep", "problem.dt=0.02,0.03", "--sweep", "problem.horizon=0.2"], "problem.dt=0.03 problem.horizon=0.2"),
    (["--sweep", "solver.ridge=1e-10", "--sweep", "solver.ridge=1e-9"], "swept twice"),
]


@pytest.mark.parametrize("argv, message", SWEEP_CASES, ids=[" ".join(c[0]) for c in SWEEP_CASES])
def test_bad_sweep_is_one_line_before_any_folder(workspace, monkeypatch, argv, message):
    monkeypatch.chdir(workspace)
    run_dir = workspace / "sweep"
    rc, err = _train(["--config", str(workspace / "lq.yaml"), "--run-dir", str(run_dir), *argv])
    assert rc == 2 and message in _one_error_line(err)
    assert not run_dir.exists() and not (workspace / "runs").exists()


def _closed_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]  # nothing listens once it is closed


@pytest.mark.parametrize("sweep", [[], ["--sweep", "solver.ridge=1e-10,1e-9"]], ids=["run", "sweep"])
def test_unreachable_ray_address_is_one_line_within_seconds(workspace, monkeypatch, sweep):
    ray = pytest.importorskip("ray")
    monkeypatch.chdir(workspace)
    joined = ray.is_initialized()  # an earlier test's local instance is no excuse for a bad address
    port = _closed_port()
    for address, message in (
        (f"127.0.0.1:{port}", f"nothing answers at 127.0.0.1:{port}"),
        ("nonsense", "'nonsense' is not HOST:PORT"),
    ):
        begin = time.perf_counter()
        rc, err = _train(["--config", str(workspace / "lq.yaml"), "--ray-address", address, *sweep])
        assert rc == 2 and f"--ray-address: {message}" in _one_error_line(err)
        assert time.perf_counter() - begin < 10 and ray.is_initialized() == joined
    assert not (workspace / "runs").exists()


def _interrupted_record(run_dir, signum):
    metrics = _strict_json(run_dir / "metrics.json")
    assert metrics["status"] == "interrupted", metrics
    record = metrics["interrupted"]
    assert record["signal"] == signal.Signals(signum).name and record["seconds"] > 0, record
    assert not any((run_dir / n).exists() for n in ("policy.pt", "policy.pt2", "policy.onnx"))
    return record


@pytest.mark.parametrize("signum, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)], ids=["SIGINT", "SIGTERM"])
def test_signal_mid_solve_is_one_line_and_recorded(workspace, tmp_path, monkeypatch, signum, code):
    """The signal itself, sent to this process at step 5 of the backward pass: one line, exit 130 / 143,
    metrics.json "interrupted" with the stage, method, step and seconds, and no policy file."""
    from torchgc.experiment import runner

    solve_config = runner.solve_config

    def signalled(cfg, problem, basis, points, callback):
        def at_step(n, info):
            callback(n, info)
            if n == problem.n_steps - 5:
                os.kill(os.getpid(), signum)

        return solve_config(cfg, problem, basis, points, at_step)

    monkeypatch.setattr(runner, "solve_config", signalled)
    run_dir = tmp_path / "run"
    before = signal.getsignal(signal.SIGTERM)  # SIG_DFL, or what an earlier test's library (Ray) installed
    rc, err = _train(["--config", str(workspace / "lq.yaml"), "--run-dir", str(run_dir)])
    line = _one_error_line(err)
    assert rc == code and f"interrupted ({signal.Signals(signum).name}) in stage solve (clamped, step " in line, err
    assert str(run_dir) in line
    record = _interrupted_record(run_dir, signum)
    assert record["stage"] == "solve" and record["method"] == "clamped" and record["step"] in (4, 5), record
    assert signal.getsignal(signal.SIGTERM) is before  # train.main put the previous handler back


def test_sigterm_stops_the_real_entry_point(workspace, tmp_path):
    """train.py in a subprocess, signalled while it solves: exit 143, one line, the run recorded."""
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    argv = [sys.executable, str(ROOT / "train.py"), "--no-progress", "--config", str(workspace / "lq.yaml")]
    argv += ["--run-dir", str(run_dir), "problem.horizon=20", "problem.dt=0.002"]  # 10,000 steps: 15 s of solve
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not (run_dir / "config.yaml").exists() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(1.0)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 143 and "Traceback" not in err, err
    assert "error: interrupted (SIGTERM) in stage " in _one_error_line(err)
    assert _interrupted_record(run_dir, signal.SIGTERM)["stage"] in ("setup", "solve")


def test_interrupted_sweep_records_its_rows(workspace, monkeypatch):
    """Ctrl-C in a sweep's second run: exit 130, one line naming the sweep folder, sweep.json "interrupted" with
    the first run ok, the second interrupted, the third not run."""
    from torchgc.experiment import runner, sweep

    monkeypatch.chdir(workspace)
    calls = []

    def second_interrupted(cfg, run_dir, progress=True):
        calls.append(run_dir)
        if len(calls) == 2:
            monkeypatch.setattr(runner, "solve_config", _raise_keyboard_interrupt)
        return runner.run(cfg, run_dir, progress)

    monkeypatch.setattr(runner, "solve_config", runner.solve_config)  # restored after the test
    monkeypatch.setattr(sweep, "run", second_interrupted)
    sweep_dir = workspace / "interrupted-sweep"
    argv = [
        "--config",
        str(workspace / "lq.yaml"),
        "--run-dir",
        str(sweep_dir),
        "--sweep",
        "solver.ridge=1e-10,1e-9,1e-8",
    ]
    monkeypatch.setattr(sweep, "ray_available", lambda: False)
    rc, err = _train(argv)
    assert rc == 130 and str(sweep_dir) in _one_error_line(err) and "in stage solve" in err
    summary = json.loads((sweep_dir / "sweep.json").read_text())
    assert summary["status"] == "interrupted"
    assert [r["status"] for r in summary["rows"]] == ["ok", "interrupted", "not run"]
    assert "interrupted" in (sweep_dir / "sweep.md").read_text()


def _raise_keyboard_interrupt(*args, **kwargs):
    raise KeyboardInterrupt
