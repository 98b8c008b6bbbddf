"""Several goals in one backward pass: the design and its factor shared, each goal's policy equal to its
own single-goal solve."""

import dataclasses
import math

import pytest
import torch

from torchgc import MixtureBasis, grid, solve
from torchgc.rewards import with_goals
from torchgc.systems import build_problem, planar_arm, system_config

from . import problems
from .test_planar_arm import SCENARIO_B

F64 = dict(dtype=torch.float64)
GOALS = [[8.0, 3.0], [-2.0, 7.0], [4.0, -2.0]]


def assert_same_policy(many, single, problem):
    scale = float(single.weights.abs().max())
    assert float((many.weights - single.weights).abs().max()) < 1e-8 * scale
    x = grid([-3.0, -3.0], [9.0, 9.0], [5, 5], **F64)
    t = torch.full((x.shape[0],), 0.5 * problem.horizon, **F64)
    torch.testing.assert_close(many(t, x), single(t, x), rtol=1e-8, atol=1e-8 * scale)


def test_point_mass_goals_equal_their_single_goal_solves():
    _, problem, basis, _ = problems.point_mass(grid_n=7, horizon=0.3)
    several = with_goals(problem, GOALS, 10 * torch.eye(2, **F64))
    solution = solve(several, basis)
    assert len(solution.policies) == 3 and solution.policy is solution.policies[0]
    for g, target in enumerate(GOALS):
        _, alone, _, _ = problems.point_mass(grid_n=7, horizon=0.3, goal=target)
        assert_same_policy(solution.policies[g], solve(alone, basis).policy, alone)
        # for_goal is goal g's own problem: the same terminal reward as the single-goal build
        x = basis.centres
        torch.testing.assert_close(several.for_goal(g).terminal_reward(x), alone.terminal_reward(x))


def test_stiff_goals_equal_their_single_goal_solves():
    # Cheap control makes the closed loop stiff: the clamped step sub-steps, each goal at its own count.
    cheap = {"control_cost": [[0.2, 0.0], [0.0, 0.2]]}
    _, problem, basis, _ = problems.point_mass(grid_n=7, horizon=0.3, **cheap)
    solution = solve(with_goals(problem, GOALS, 10 * torch.eye(2, **F64)), basis)
    counts = []
    for g, target in enumerate(GOALS):
        _, alone, _, _ = problems.point_mass(grid_n=7, horizon=0.3, goal=target, **cheap)
        single = solve(alone, basis)
        counts.append(single.diagnostics["substeps"])
        assert_same_policy(solution.policies[g], single.policy, alone)
    assert float(torch.stack(counts).max()) > 1 and not all(torch.equal(counts[0], c) for c in counts[1:])
    torch.testing.assert_close(solution.diagnostics["substeps"], torch.stack(counts).amax(0))


def test_rusanov_goals_equal_their_single_goal_solves():
    # Each goal is sub-stepped at its own CFL number: here the goals need different numbers of sub-steps.
    _, problem, basis, _ = problems.point_mass(grid_n=7, horizon=0.3)
    solution = solve(with_goals(problem, GOALS, 10 * torch.eye(2, **F64)), basis, method="rusanov")
    substeps = set()
    for g, target in enumerate(GOALS):
        _, alone, _, _ = problems.point_mass(grid_n=7, horizon=0.3, goal=target)
        single = solve(alone, basis, method="rusanov")
        substeps.add(float(single.diagnostics["substeps"].max()))
        assert_same_policy(solution.policies[g], single.policy, alone)
    assert len(substeps) > 1
    assert float(solution.diagnostics["substeps"].max()) == max(substeps)


def test_arm_goals_equal_their_single_goal_solves():
    config = system_config("planar_arm", dict(SCENARIO_B, horizon=0.2))
    problem = build_problem("planar_arm", config)
    h = math.pi / 6
    basis = MixtureBasis(grid([0.0, 0.0], [math.pi, math.pi], [7, 7], **F64), torch.eye(2, **F64) * 8 / h**2)
    goals = [[-1.6, 0.8], [1.2, 1.0], [0.0, 1.8]]
    solution = solve(planar_arm.with_goals(problem, config, goals), basis)
    for g, target in enumerate(goals):
        alone = build_problem("planar_arm", dataclasses.replace(config, goal=target))
        assert_same_policy(solution.policies[g], solve(alone, basis).policy, alone)


def test_goals_are_checked():
    _, problem, basis, _ = problems.point_mass(grid_n=5, horizon=0.05)
    several = with_goals(problem, GOALS, 10 * torch.eye(2, **F64))
    with pytest.raises(ValueError, match="expected \\(25, 2\\)"):
        solve(dataclasses.replace(several, n_goals=2), basis)
    with pytest.raises(ValueError, match="one goal at a time"):
        solve(several, basis, method="value_collocation")
    with pytest.raises(ValueError, match="for_goal"):
        from torchgc import evaluate

        evaluate(several, solve(several, basis).policy, basis.centres)


def test_noisy_discounted_rusanov_goals_equal_their_single_goal_solves():
    # The stencils carry J_p with noise: its rows are laid out per goal too.
    from .test_numerical_hamiltonian import inward_lq

    _, problem, basis = inward_lq(C=[[0.3, 0.0], [0.1, 0.2]], discount=1.5)
    several = with_goals(problem, [[0.5, 0.0], [-0.5, 0.3], [0.0, -0.6]], torch.eye(2, **F64))
    solution = solve(several, basis, method="rusanov")
    for g in range(several.n_goals):
        alone = several.for_goal(g)
        assert_same_policy(solution.policies[g], solve(alone, basis, method="rusanov").policy, alone)
