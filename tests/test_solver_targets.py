"""The semi-Lagrangian targets keep gradient collocation exact on linear-quadratic problems."""

import pytest

from torchgc.baselines.riccati import linear_riccati_policy
from torchgc.rollout import evaluate
from torchgc.solver import SolverSettings, solve

from . import problems
from .test_solver import max_relative_gradient_error

SEMI_LAGRANGIAN = SolverSettings(targets="semi_lagrangian")


@pytest.mark.parametrize(
    "changes",
    [
        {},
        {"discount": 1.5},
        {"C": [[0.3, 0.0], [0.0, 0.3]]},
        {"G": [[[0.4, 0.0], [0.1, 0.3]], [[0.0, 0.2], [-0.3, 0.1]]]},
    ],
    ids=["undiscounted", "discounted", "additive-noise", "state-dependent-noise"],
)
def test_semi_lagrangian_matches_riccati_at_every_step(changes):
    # Half the config's horizon: exactness does not depend on it.
    sys_cfg, problem, basis, starts = problems.lqr(horizon=1.0, **changes)
    solution = solve(problem, basis, settings=SEMI_LAGRANGIAN)
    exact = linear_riccati_policy(problem, sys_cfg)
    # 1e-5 with state-dependent noise, as for the Eulerian targets (tests/test_solver.py)
    tolerance = 1e-5 if "G" in changes else 1e-6
    assert max_relative_gradient_error(solution.policy, exact, problem, starts) < tolerance
    if not problem.stochastic:
        gc, ric = evaluate(problem, solution.policy, starts), evaluate(problem, exact, starts)
        assert abs(gc.avg_reward - ric.avg_reward) < 1e-4 * abs(ric.avg_reward)


def test_unknown_target_scheme_is_rejected():
    with pytest.raises(ValueError, match="semi_lagrangian"):
        SolverSettings(targets="lagrangian")
