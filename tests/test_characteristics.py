"""Refinement by optimal characteristics: costates against finite differences of the return, the gradient refit
against the discrete-time Riccati solution, the exchange placing a moving decision boundary (closed form), the
trajectory-library policy against its export, and data starts apart from the evaluation starts."""

import dataclasses
import math
from pathlib import Path

import pytest
import torch

from torchgc import MixtureBasis, grid, load_policy
from torchgc.baselines.ilqr import ILQRSettings, TrackingController, ilqr
from torchgc.characteristics import (
    CharacteristicsSettings,
    costates,
    data_starts,
    optimal_characteristics,
    returns_to_go,
)
from torchgc.experiment.config import ConfigError, load_config
from torchgc.experiment.runner import reevaluate
from torchgc.experiment.validate import validate
from torchgc.export import export_policy, load_exported
from torchgc.policy import TrajectoryLibraryPolicy
from torchgc.refine import RefineSettings, refine, refit_gradient_policy
from torchgc.rollout import rollout
from torchgc.systems import load_system_policy

from . import problems
from .helpers import run_capturing_figures
from .test_ilqr import discrete_lqr

F64 = dict(dtype=torch.float64)
ROOT = Path(__file__).resolve().parents[1]


def _returns(problem, controls, starts):
    return rollout(problem, TrackingController(problem, controls), starts).returns


@pytest.mark.parametrize("case", ["pendulum", "point_mass"])
def test_costates_match_finite_differences_of_the_return(case):
    c = problems.pendulum(horizon=0.5) if case == "pendulum" else problems.point_mass(horizon=0.5)
    problem = c.problem
    starts = c.starts[::7]
    controls = 0.5 * torch.randn(problem.n_steps, starts.shape[0], problem.control_dim, **F64)
    X = rollout(problem, TrackingController(problem, controls), starts).states
    lam = costates(problem, X, controls)[0]
    # the returns-to-go from step 0 are the returns, and from step n those of the trajectories' tails
    v = returns_to_go(problem, X, controls)
    torch.testing.assert_close(v[0], _returns(problem, controls, starts), rtol=1e-12, atol=1e-12)
    n = problem.n_steps // 2
    tail = dataclasses.replace(problem, horizon=problem.horizon - n * problem.dt)
    torch.testing.assert_close(v[n], _returns(tail, controls[n:], X[n]), rtol=1e-10, atol=1e-10)
    h = 1e-5
    for j in range(problem.state_dim):
        e = torch.zeros_like(starts)
        e[:, j] = h
        fd = (_returns(problem, controls, starts + e) - _returns(problem, controls, starts - e)) / (2 * h)
        torch.testing.assert_close(lam[:, j], fd, rtol=1e-6, atol=1e-6 * float(fd.abs().max()))


@pytest.mark.parametrize("discount", [None, 0.7])
def test_gradient_refit_equals_discrete_riccati_on_lq(discount):
    config = dict(
        A=[[0.0, 1.0], [-2.0, -0.3]], B=[[0.0], [1.0]], Q=[[1.0, 0.2], [0.2, 0.5]], R=[[0.5]],
        Qf=[[4.0, 0.5], [0.5, 2.0]], horizon=1.0, dt=0.01, discount=discount,
    )  # fmt: skip
    from torchgc.systems import build_problem

    problem = build_problem("linear", config)
    basis = MixtureBasis(grid([-2.0, -2.0], [2.0, 2.0], [3, 3], **F64), 0.5 * torch.eye(2, **F64))
    starts, spacing = data_starts(*basis.centres.aminmax(dim=0), [3, 3], basis.n_features, 1.5)
    r = ilqr(problem, starts, ILQRSettings(max_iterations=1))  # exact on LQ in one iteration
    chars = optimal_characteristics(problem, starts, spacing, [r.controls], CharacteristicsSettings(max_sweeps=0))
    policy = refit_gradient_policy(problem, basis, chars, ridge=0.0)
    P, K = discrete_lqr(config)
    N, dt = problem.n_steps, problem.dt
    F = torch.eye(2, **F64) + dt * torch.tensor(config["A"], **F64)
    G = dt * torch.tensor(config["B"], **F64)
    w = [1.0 if discount is None else math.exp(-n * dt / discount) for n in range(N + 1)]
    x = grid([-1.7, -1.3], [1.6, 1.9], [4, 5], **F64)
    for n in range(0, N + 1, 7):
        # p_n(x) = gamma_n grad V_{n+1}(x_{n+1}), V_n = -x'P_n x / (2 w_n) in the current-value convention
        exact = -x @ (P[N] / w[N]).mT if n == N else -x @ (P[n + 1] @ (F + G @ K[n]) / w[n]).mT
        p = policy.value_gradient(torch.full((x.shape[0],), n * dt, **F64), x)
        torch.testing.assert_close(p, exact, rtol=1e-6, atol=1e-6 * float(exact.abs().max()))


def _kink_problem(dt=0.01):
    """The 1-D closed form: dx = u, reward -u^2/2, T = 1, g_T = max(-(x-1)^2, -(x+1)^2 + 0.5). Its decision
    point, where both families return the same, moves from 0.125 at t = T to 0.375 at t = 0."""
    return problems.integrator(
        lambda x: torch.maximum(-((x[:, 0] - 1) ** 2), -((x[:, 0] + 1) ** 2) + 0.5), horizon=1.0, dt=dt
    )


@pytest.mark.parametrize("n_centres", [9, 17])
def test_exchange_places_the_moving_decision_point(n_centres):
    problem = _kink_problem()
    low, high = torch.tensor([-2.0], **F64), torch.tensor([2.0], **F64)
    h = 4.0 / (n_centres - 1)
    basis = MixtureBasis(grid([-2.0], [2.0], [n_centres], **F64), torch.eye(1, **F64) / h**2)
    evaluation = grid([-2.0], [2.0], [n_centres], **F64)
    # From zero controls every start keeps the branch it starts on: the boundary sits at 0.125, the terminal
    # one; only the exchange can move it to 0.375.
    result = refine(problem, None, basis, (low, high), [n_centres], evaluation, RefineSettings())
    x0 = torch.linspace(0.0, 0.75, 301, **F64)[:, None]
    final = rollout(problem, result.policy, x0).states[-1, :, 0]
    to_minus = final < 0
    assert to_minus[0] and not to_minus[-1]
    switch = x0[int(torch.nonzero(~to_minus)[0]), 0]
    assert abs(float(switch) - 0.375) < 2 * h, (float(switch), h)
    assert result.rounds[0]["round"] == "initialisation" and any(r["improved"] for r in result.rounds[1:])


def test_data_starts_fill_the_box_and_never_hit_evaluation_starts():
    low, high = torch.tensor([0.0, -1.0], **F64), torch.tensor([1.0, 1.0], **F64)
    evaluation = grid([0.0, -1.0], [1.0, 1.0], [5, 9], **F64)  # holds every cell centre of 2 x 4
    starts, spacing = data_starts(low, high, [2, 4], n_features=4, per_feature=2.0)
    assert starts.shape[0] >= 8 and ((starts > low) & (starts < high)).all()
    kept, _ = data_starts(low, high, [2, 4], n_features=4, per_feature=2.0, exclude=evaluation)
    assert kept.shape == starts.shape and ((kept > low) & (kept < high)).all()
    assert torch.cdist(kept, evaluation).min() > 0.1
    torch.testing.assert_close(spacing, torch.tensor([0.5, 0.5], **F64))


def test_library_policy_export_and_file_equal_the_live_one(tmp_path):
    c = problems.pendulum(horizon=0.3)
    problem = c.problem
    starts = c.starts[::5]
    r = ilqr(problem, starts, ILQRSettings(max_iterations=3))
    spacing = torch.tensor([0.5, 0.5], **F64)
    values, lam = returns_to_go(problem, r.states, r.controls), costates(problem, r.states, r.controls)
    policy = TrajectoryLibraryPolicy(
        r.states, r.controls, r.gains, values, lam, spacing, problem.control_matrix, problem.control_cost, problem.dt
    )
    x = starts[:4] + 0.3 * torch.randn(4, 2, **F64)
    middle = 0.5 * (r.states[7, :3] + r.states[7, 3:6])  # equally near two trajectories at step 7: ties
    x = torch.cat([x, x + 1.0, r.states[10, :3], middle])
    t = torch.rand(x.shape[0], **F64) * problem.horizon
    u = policy(t, x)
    # the per-step path (rollout's) agrees with the per-row one
    for n in (0, 7, problem.n_steps):
        tn = torch.full((x.shape[0],), n * problem.dt, **F64)
        torch.testing.assert_close(policy.control_at_step(n, x), policy(tn, x), rtol=0, atol=1e-12)
    exported = load_exported(export_policy(policy, tmp_path / "policy.pt2", problem.state_dim))
    torch.testing.assert_close(exported(t, x), u, rtol=0, atol=1e-12)
    policy.save(tmp_path / "policy.pt")
    loaded = load_policy(tmp_path / "policy.pt", problem.control_matrix)
    torch.testing.assert_close(loaded(t, x), u, rtol=0, atol=0)
    # on its own trajectory, at its own states, the library replays the planned controls
    torch.testing.assert_close(policy.control_at_step(5, r.states[5]), r.controls[5], rtol=0, atol=1e-12)


def test_library_policy_breaks_distance_ties_by_the_value_model():
    """Between two trajectories equally near x, the one whose v + lambda' (x - X) is higher, whichever is listed
    first; otherwise the nearest, whatever its value."""
    d, N = 2, 4
    X = torch.zeros(N + 1, 2, d, **F64)
    X[:, 0, 0], X[:, 1, 0] = -1.0, 1.0  # x = 0 is halfway
    U, K = torch.tensor([1.0, -1.0], **F64).expand(N, d, 2).mT.clone(), torch.zeros(N, 2, d, d, **F64)
    lam = torch.zeros(N + 1, 2, d, **F64)
    lam[..., 0] = torch.tensor([2.0, 0.0], **F64)  # the first's model rises towards x = 0 by 2 per unit
    q, b = torch.eye(d, **F64), lambda x: torch.eye(d, **F64).expand(x.shape[0], d, d)
    x = torch.tensor([[0.0, 0.3], [0.0, -0.2], [0.5, 0.0]], **F64)
    for v1, chosen in ((-1.5, [0, 0, 1]), (0.5, [1, 1, 1])):  # v_0 = -2 + 2 = 0 at x = 0 against v_1 = v1
        values = torch.tensor([-2.0, v1], **F64).expand(N + 1, 2).clone()
        policy = TrajectoryLibraryPolicy(X, U, K, values, lam, torch.ones(d, **F64), b, q, 0.1)
        expected = U[0, chosen]
        torch.testing.assert_close(policy.control_at_step(1, x), expected, rtol=0, atol=0)
        torch.testing.assert_close(policy(torch.full((3,), 0.1, **F64), x), expected, rtol=0, atol=0)


def test_an_older_library_file_names_its_format(tmp_path):
    torch.save({"format": "torchgc.trajectory_library/1"}, tmp_path / "old.pt")
    with pytest.raises(ValueError, match="trajectory_library/1.*run train.py"):
        load_policy(tmp_path / "old.pt", lambda x: x)


def test_train_refines_and_exports_the_refined_policy(tmp_path, monkeypatch):
    """The refine stage through the runner on a tiny budget: the run's own average reward is the refined policy's,
    the exported file reproduces it, and the backward pass and every round are reported."""
    cfg = load_config(
        ROOT / "configs" / "point_mass_u.yaml",
        [
            "problem.horizon=0.3",
            "solver.centres.grid=[5,5]",
            "evaluation.starts.grid=[4,4]",
            "methods={}",
            "threads=1",
            "solver.refine={max_sweeps: 2, also_from_zero: true}",
        ],
    )
    run_dir = tmp_path / "run"
    metrics, _ = run_capturing_figures(cfg, run_dir, monkeypatch)
    gc = metrics["methods"]["gradient_collocation"]
    assert gc["policy"] == "library" and gc["n_data_starts"] >= 1.5 * 25 * 3
    assert {"avg_reward", "solve_seconds", "eval_seconds"} <= gc["backward_pass"].keys()
    kinds = [r["round"] for r in gc["rounds"]]
    assert kinds[:2] == ["initialisation"] * 2 and 1 <= kinds.count("exchange") <= 2
    for r in gc["rounds"]:
        assert {"data_avg_reward", "eval_avg_reward", "improved", "seconds"} <= r.keys()
    # the kept trajectories only improve, and the refined policy beats the backward pass here
    data = [r["data_avg_reward"] for r in gc["rounds"]]
    assert data == sorted(data)
    assert gc["avg_reward"] > gc["backward_pass"]["avg_reward"]
    again, recorded = reevaluate(run_dir)
    assert recorded == gc["avg_reward"] and again == pytest.approx(recorded, rel=1e-12)
    assert isinstance(load_system_policy(run_dir / "policy.pt"), TrajectoryLibraryPolicy)


def test_refine_config_errors_name_the_key():
    base = ROOT / "configs" / "point_mass_u.yaml"
    with pytest.raises(ConfigError, match=r"solver\.refine\.policy"):
        validate(load_config(base, ["solver.refine={policy: nearest}"]))
    with pytest.raises(ConfigError, match=r"solver\.refine\.data_per_feature"):
        validate(load_config(base, ["solver.refine={data_per_feature: 0}"]))
    with pytest.raises(ConfigError, match=r"solver\.refine\.max_iterations"):
        validate(load_config(base, ["solver.refine={max_iterations: 0}"]))
    with pytest.raises(ConfigError, match=r"solver\.refine"):
        load_config(base, ["solver.refine={neighbors: 3}"])


def test_a_refinement_too_large_for_the_machine_is_refused_before_work():
    # the cart-pole's 9^4 basis asks for about 49,000 data starts (data_per_feature, without its data_grid), and
    # a 40^4 data grid for more: refused by the bounds, naming the keys
    cartpole = ROOT / "configs" / "cartpole.yaml"
    for counts in ("null", "[40,40,40,40]"):
        with pytest.raises(ConfigError, match=r"solver\.refine\.data_per_feature.*data_grid.*refinement's iLQR"):
            validate(load_config(cartpole, [f"solver.refine.data_grid={counts}", "max_memory_gb=20"]))
    validate(load_config(cartpole, ["max_memory_gb=20"]))  # its own 612 starts are not


def test_a_start_still_running_goes_on_in_the_next_rounds_batch():
    """round_iterations = 1 on LQ: iLQR's first step is exact but its convergence shows only at the second
    iteration, so every start but the origin (where zero control is optimal) still runs after the first round;
    the exchange offers nothing better (the tracked
    neighbours are optimal too), and the sweeps carry the starts on until they converge, at the same optimum."""
    from torchgc.systems import build_problem

    config = dict(
        A=[[0.0, 1.0], [-2.0, -0.3]], B=[[0.0], [1.0]], Q=[[1.0, 0.2], [0.2, 0.5]], R=[[0.5]],
        Qf=[[1.0, 0.0], [0.0, 1.0]], horizon=0.5,
    )  # fmt: skip
    problem = build_problem("linear", config)
    starts, spacing = data_starts(-torch.ones(2, **F64), torch.ones(2, **F64), [3, 3], 9, 1.0)
    zeros = starts.new_zeros(problem.n_steps, starts.shape[0], 1)
    stepwise = optimal_characteristics(problem, starts, spacing, [zeros], CharacteristicsSettings(round_iterations=1))
    whole = optimal_characteristics(problem, starts, spacing, [zeros], CharacteristicsSettings())
    assert stepwise.rounds[0]["running"] == starts.shape[0] - 1 and stepwise.rounds[-1]["running"] == 0
    assert whole.rounds[0]["running"] == 0
    torch.testing.assert_close(stepwise.returns, whole.returns, rtol=1e-12, atol=1e-12)


def test_batches_split_into_tasks_give_the_trajectories_of_one_batch():
    """settings.tasks parts of each iLQR batch, each one call of the ``parallel`` map (Ray's, in the runner):
    the starts are independent, so the kept trajectories are those of the serial refinement."""
    problem = _kink_problem()
    low, high = torch.tensor([-2.0], **F64), torch.tensor([2.0], **F64)
    basis = MixtureBasis(grid([-2.0], [2.0], [9], **F64), torch.eye(1, **F64) * 4.0)
    evaluation = grid([-2.0], [2.0], [9], **F64)
    calls = []

    def parallel(fn, items):
        calls.append([item[0].shape[0] for item in items])
        return [fn(item) for item in items]

    serial = refine(problem, None, basis, (low, high), [9], evaluation, RefineSettings())
    split = RefineSettings(characteristics=CharacteristicsSettings(tasks=3))
    tasks = refine(problem, None, basis, (low, high), [9], evaluation, split, parallel=parallel)
    B = serial.characteristics.starts.shape[0]
    assert calls[0] == [len(c) for c in torch.arange(B).tensor_split(3)]
    assert all(len(parts) == 3 and max(parts) - min(parts) <= 1 for parts in calls)  # and in the sweeps
    for name in ("states", "controls", "gains", "returns"):
        torch.testing.assert_close(
            getattr(tasks.characteristics, name), getattr(serial.characteristics, name), rtol=1e-12, atol=1e-12
        )
    assert [r["improved"] for r in tasks.rounds] == [r["improved"] for r in serial.rounds]
