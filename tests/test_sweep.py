"""Sweeps (train.py --sweep): the Cartesian product of overrides on a local Ray instance with 2 CPUs and
serially without Ray; each run equals the same run made alone, and a run that fails is a row, not a crash
(bad values and keys are refused before anything is written: test_bad_input.py)."""

import functools
import json
import math
import re

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from tensorboard.plugins.hparams import metadata

import train
from torchgc import MixtureBasis, grid
from torchgc.baselines.potential_field import search
from torchgc.characteristics import CharacteristicsSettings
from torchgc.experiment import sweep as sweep_module
from torchgc.experiment import tasks as tasks_module
from torchgc.experiment.sweep import SweepError, combinations, split_values, write_summary
from torchgc.experiment.tasks import init_ray, map_runs
from torchgc.refine import RefineSettings, refine
from torchgc.systems import build_problem

from .helpers import ROOT, config_problem

OPTIONS = ["--config", str(ROOT / "configs" / "lqr.yaml"), "--no-progress"]
SHORT = "problem.horizon=0.3"  # 30 steps
NO_FIGURES = "figures=false"  # a run's figures have their own tests
GOOD = "[[4.0,0.0],[0.0,4.0]]"
# 2 x 1 runs: the product's order, and a list-valued key in the HParams table
SWEEP = ["--sweep", "solver.hessian_clamp=1,10", "--sweep", f"solver.precision={GOOD}"]
ROWS = {0: ["solver.hessian_clamp=1"], 1: ["solver.hessian_clamp=10"]}


def test_values_split_at_commas_outside_brackets():
    assert split_values("1,5,10") == ["1", "5", "10"]
    assert split_values("[13,13],[21,21]") == ["[13,13]", "[21,21]"]
    assert split_values("[[1,0],[0,1]],null") == ["[[1,0],[0,1]]", "null"]
    combos = combinations(["a.b=1,2", "c=[1,2],[3,4]"])
    assert combos == [["a.b=1", "c=[1,2]"], ["a.b=1", "c=[3,4]"], ["a.b=2", "c=[1,2]"], ["a.b=2", "c=[3,4]"]]
    for bad, message in [("solver.ridge", "KEY=V1,V2"), ("x=1,,2", "non-empty"), ("x=[1,2", "unbalanced")]:
        with pytest.raises(SweepError, match=message):
            combinations([bad])
    with pytest.raises(SweepError, match="swept twice"):
        combinations(["x=1", "x=2"])


def numbers(tree, prefix=""):
    """Every number of a metrics.json except timings, by dotted key."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() for k, v in numbers(sub, f"{prefix}{key}.").items()}
    if isinstance(tree, list):
        return {k: v for i, sub in enumerate(tree) for k, v in numbers(sub, f"{prefix}{i}.").items()}
    keep = isinstance(tree, (int, float)) and not isinstance(tree, bool) and not prefix.endswith("seconds.")
    return {prefix[:-1]: tree} if keep else {}


@pytest.fixture(scope="module")
def alone(tmp_path_factory):
    """metrics.json of each good combination made alone by train.py."""
    out = {}
    for index, overrides in ROWS.items():
        run_dir = tmp_path_factory.mktemp("alone") / "run"
        assert (
            train.main([*OPTIONS, "--run-dir", str(run_dir), SHORT, NO_FIGURES, *overrides, f"solver.precision={GOOD}"])
            == 0
        )
        out[index] = json.loads((run_dir / "metrics.json").read_text())
        assert not list(run_dir.glob("*.png"))  # figures: false
    return out


@pytest.fixture(scope="module")
def ray_instance():
    ray = pytest.importorskip("ray")
    init_ray(num_cpus=2)
    yield ray
    ray.shutdown()


def check_sweep(sweep_dir, alone, engine):
    summary = json.loads((sweep_dir / "sweep.json").read_text())
    rows = summary["rows"]
    assert summary["engine"] == engine and [r["index"] for r in rows] == [0, 1]
    assert [r["status"] for r in rows] == ["ok", "ok"]
    for index, reference in alone.items():
        row = rows[index]
        assert row["overrides"][0] == ROWS[index][0] and row["error"] is None
        metrics = json.loads((sweep_dir / row["run_dir"].split("/")[-1] / "metrics.json").read_text())
        ours, theirs = numbers(metrics), numbers(reference)
        assert ours.keys() == theirs.keys() and len(ours) > 10
        for key, value in theirs.items():
            assert math.isclose(ours[key], value, rel_tol=1e-12, abs_tol=1e-12), key
        assert row["avg_reward"] == {m: v["avg_reward"] for m, v in reference["methods"].items()}
    assert (sweep_dir / "sweep.md").read_text().count("| ok |") == 2
    # the swept list-valued key is one column of the HParams table
    events = EventAccumulator(str(sweep_dir / rows[0]["run_dir"].split("/")[-1]))
    events.Reload()
    start = metadata.parse_session_start_info_plugin_data(
        events.SummaryMetadata(metadata.SESSION_START_INFO_TAG).plugin_data.content
    )
    assert start.hparams["solver.precision"].string_value == "[[4.0, 0.0], [0.0, 4.0]]"
    assert start.hparams["solver.hessian_clamp"].number_value == 1.0


def test_sweep_on_ray_equals_the_runs_made_alone(ray_instance, alone, tmp_path, capsys):
    sweep_dir = tmp_path / "sweep"
    assert train.main([*OPTIONS, "--run-dir", str(sweep_dir), *SWEEP, SHORT, NO_FIGURES]) == 0
    check_sweep(sweep_dir, alone, "ray")
    assert capsys.readouterr().out.count("| ok |") == 2  # the table is printed


def test_sweep_without_ray_runs_serially_with_the_same_outputs(alone, tmp_path, capsys, monkeypatch):
    for module in (sweep_module, tasks_module):  # Ray as if not installed, for the sweep and for train.py
        monkeypatch.setattr(module, "ray_available", lambda: False)
    sweep_dir = tmp_path / "sweep"
    assert train.main([*OPTIONS, "--run-dir", str(sweep_dir), *SWEEP, SHORT, NO_FIGURES]) == 0
    check_sweep(sweep_dir, alone, "serial")
    assert "Ray is not installed" in capsys.readouterr().out


def test_a_diverging_run_is_a_failed_row(tmp_path):
    summary = sweep_module.sweep(
        ROOT / "configs" / "lqr.yaml",
        [SHORT, "solver.hessian_clamp=null"],
        ["solver.max_residual=1e-300"],
        tmp_path / "sweep",
        use_ray=False,
    )
    (row,) = summary["rows"]
    assert row["status"] == "failed" and row["error"].startswith("DivergenceError") and "step" in row["error"]
    assert len(table_rows(tmp_path / "sweep" / "sweep.md")) == 3  # no finished run: no method columns


def table_rows(path):
    """The cells of each row of the Markdown table in ``path`` (split at unescaped |), checked to be a table:
    the header, a separator and the rows, all of the same width."""
    rows = [re.split(r"(?<!\\)\|", line)[1:-1] for line in path.read_text().splitlines() if line.startswith("|")]
    assert len({len(r) for r in rows}) == 1 and {c.strip() for c in rows[1]} == {"---"}, rows
    return rows


def test_sweep_md_is_a_table_whatever_the_cells_hold(tmp_path):
    failed = {"overrides": ["problem.A=[[0|1]]"], "run_dir": "s/0-A", "status": "failed", "error": "a | b\nc"}
    ok = {"overrides": ["x=1"], "run_dir": "s/1-x", "status": "ok", "error": None}
    ok |= {"avg_reward": {"gc": -1.0, "riccati": -2.0}, "solve_seconds": {"gc": 1.0, "riccati": None}}
    for rows in ([failed], [failed, ok]):  # without a finished run (no method columns), and with one
        summary = {"config": "c.yaml", "overrides": [], "sweep": ["x=1"], "engine": "serial", "rows": rows}
        write_summary(tmp_path, summary)
        table = table_rows(tmp_path / "sweep.md")
        assert len(table) == len(rows) + 2 and len(table[0]) == 4 + 2 * len(rows[-1].get("avg_reward", {}))
        assert table[2][1].strip() == "`problem.A=[[0\\|1]]`" and table[2][-1].strip() == "a \\| b c"


def test_potential_field_chunks_on_ray_give_the_serial_numbers(ray_instance):
    _, _, problem, _, _ = config_problem("point_mass_u", ["problem.horizon=0.2", "problem.diffusion=[[0.5,0],[0,0.5]]"])
    starts = torch.tensor([[0.0, 1.0], [4.0, 5.0]], dtype=torch.float64)
    weights = torch.tensor([0.0, 0.1, 1.0], dtype=torch.float64), torch.tensor([0.03, 0.3], dtype=torch.float64)
    serial = search(problem, starts, *weights, samples=2, seed=1, max_rows=8)  # 2 pairs a chunk: 3 chunks
    tasks = search(problem, starts, *weights, 2, 1, 8, map_chunks=functools.partial(map_runs, use_ray=True))
    torch.testing.assert_close(tasks.avg_rewards, serial.avg_rewards, rtol=0, atol=0)
    assert (tasks.obstacle_weight, tasks.goal_weight) == (serial.obstacle_weight, serial.goal_weight)


def test_refinement_batches_on_ray_give_the_serial_trajectories(ray_instance):
    """solver.refine.ray_tasks: each iLQR batch of data starts in Ray tasks, the same trajectories."""
    problem = build_problem("pendulum", {"horizon": 0.3})
    low, high = torch.tensor([-1.0, -2.0], dtype=torch.float64), torch.tensor([4.0, 2.0], dtype=torch.float64)
    basis = MixtureBasis(grid([-1.0, -2.0], [4.0, 2.0], [3, 3], dtype=torch.float64), torch.eye(2, dtype=torch.float64))
    evaluation = grid([0.0, 0.0], [3.0, 0.0], [4, 1], dtype=torch.float64)
    serial = refine(problem, None, basis, (low, high), [3, 3], evaluation, RefineSettings())
    split = RefineSettings(characteristics=CharacteristicsSettings(tasks=2))
    tasks = refine(
        problem, None, basis, (low, high), [3, 3], evaluation, split, parallel=functools.partial(map_runs, use_ray=True)
    )
    torch.testing.assert_close(tasks.characteristics.states, serial.characteristics.states, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(tasks.characteristics.returns, serial.characteristics.returns, rtol=1e-12, atol=1e-12)


def test_a_run_with_refine_ray_tasks_reports_the_serial_reward(ray_instance, tmp_path):
    rewards = []
    for extra in ([], ["solver.refine.ray_tasks=2"]):
        run_dir = tmp_path / f"run{len(extra)}"
        argv = [*OPTIONS, "--run-dir", str(run_dir), SHORT, NO_FIGURES, "methods={}", "solver.refine={}", *extra]
        assert train.main(argv) == 0
        metrics = json.loads((run_dir / "metrics.json").read_text())["methods"]["gradient_collocation"]
        rewards.append([metrics["avg_reward"], *(r["data_avg_reward"] for r in metrics["rounds"])])
    assert rewards[1] == pytest.approx(rewards[0], rel=1e-12)


def test_config_map_without_ray_warns_with_the_key_and_runs_here(monkeypatch):
    monkeypatch.setattr(tasks_module, "ray_available", lambda: False)
    with pytest.warns(UserWarning, match=r"solver\.refine\.ray_tasks: Ray is not installed"):
        parallel = tasks_module.config_map("solver.refine.ray_tasks", 1)
    assert parallel(abs, [-1, 2, -3]) == [1, 2, 3]
