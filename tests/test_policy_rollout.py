import math

import pytest
import torch

from torchgc.policy import load_policy
from torchgc.rollout import evaluate, rollout
from torchgc.solver import solve
from torchgc.systems import load_system_policy

from . import problems


@pytest.fixture(scope="module")
def lq_solution():
    sys_cfg, problem, basis, starts = problems.lqr(horizon=0.5)
    return sys_cfg, problem, solve(problem, basis), starts


def test_step_index_maps_grid_times_to_their_step(lq_solution):
    _, problem, solution, _ = lq_solution
    n = torch.arange(problem.n_steps + 1)
    t = n.to(torch.float64) * problem.dt  # t_n in floating point, e.g. 29 * 0.01 = 0.29000000000000004
    assert torch.equal(solution.policy.step_index(t), n)
    assert solution.policy.step_index(torch.tensor([-1.0, 0.5 * problem.dt, 1e9])).tolist() == [0, 0, problem.n_steps]


def test_save_and_load_reproduce_the_policy(lq_solution, tmp_path):
    sys_cfg, problem, solution, starts = lq_solution
    from torchgc.systems import config_dict

    solution.policy.system = {"name": "linear", "config": config_dict(sys_cfg)}
    solution.policy.save(tmp_path / "policy.pt")
    loaded = load_system_policy(tmp_path / "policy.pt")
    t = torch.rand(starts.shape[0], dtype=torch.float64, generator=torch.Generator().manual_seed(0)) * problem.horizon
    assert torch.equal(loaded(t, starts), solution.policy(t, starts))
    assert torch.equal(load_policy(tmp_path / "policy.pt", problem.control_matrix)(t, starts), loaded(t, starts))
    with pytest.raises(ValueError, match="not a torchgc policy"):
        torch.save({"weights": 1}, tmp_path / "other.pt")
        load_policy(tmp_path / "other.pt", problem.control_matrix)


def test_rollout_fast_path_equals_the_generic_call(lq_solution):
    _, problem, solution, starts = lq_solution
    fast = rollout(problem, solution.policy, starts)
    generic = rollout(problem, lambda t, x: solution.policy(t, x), starts)
    assert torch.allclose(fast.states, generic.states, rtol=1e-13, atol=1e-13)
    assert torch.allclose(fast.returns, generic.returns, rtol=1e-13)


def test_rollout_is_explicit_euler_with_left_point_rewards(lq_solution):
    _, problem, _, starts = lq_solution
    K = torch.tensor([[0.3, -0.2]], dtype=torch.float64)
    controller = lambda t, x: -(x @ K.mT) * (1 + t[:, None])
    traj = rollout(problem, controller, starts[:3])
    x, total = starts[:3].clone(), torch.zeros(3, dtype=torch.float64)
    for n in range(problem.n_steps):
        t = torch.full((3,), n * problem.dt, dtype=torch.float64)
        u = controller(t, x)
        total += problem.dt * problem.reward_rate(t, x, u)
        x = x + problem.dt * (problem.drift(x) + (problem.control_matrix(x) @ u[..., None])[..., 0])
    total += problem.terminal_reward(x)
    assert torch.allclose(traj.states[-1], x) and torch.allclose(traj.returns, total)


def test_outside_fraction_counts_the_states_with_a_coordinate_outside_the_box():
    from torchgc.rollout import Evaluation, Trajectories

    f64 = dict(dtype=torch.float64)
    states = torch.zeros(3, 2, 2, **f64)  # (N + 1, B, d)
    states[1, 0] = torch.tensor([1.5, 0.0])  # above the box in x1
    states[2, 1] = torch.tensor([0.0, -1.0])  # on its lower face in x2: inside
    states[2, 0] = torch.tensor([-2.0, 3.0])  # outside in both: counted once
    ev = Evaluation(
        0.0, 0.0, torch.zeros(1, 2, **f64), Trajectories(states, states[1:, :, :1], torch.zeros(2, **f64)), 0.0
    )
    assert ev.outside_fraction(torch.tensor([-1.0, -1.0], **f64), torch.tensor([1.0, 1.0], **f64)) == 2 / 6


def test_noisy_evaluation_is_seeded_and_reports_its_standard_error():
    _, problem, _, starts = problems.lqr(horizon=0.2, C=[[0.5], [0.5]])
    zero = lambda t, x: x.new_zeros(x.shape[0], 1)
    a, b = evaluate(problem, zero, starts, samples=8, seed=1), evaluate(problem, zero, starts, samples=8, seed=1)
    assert a.avg_reward == b.avg_reward and a.returns.shape == (8, starts.shape[0])
    expected = float(torch.sqrt(a.returns.var(0).mean() / (8 * starts.shape[0])))
    assert math.isclose(a.stderr, expected) and a.stderr > 0
    with pytest.raises(ValueError, match="seeded torch.Generator"):
        rollout(problem, zero, starts)
