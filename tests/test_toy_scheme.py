"""Adding a scheme is one class and one line of torchgc.solver.SCHEMES: a toy scheme registered from this
file solves LQ exactly (the example of docs/method.md, "Adding a scheme")."""

from dataclasses import dataclass

import pytest
import torch

from torchgc import SCHEMES, grid, solve
from torchgc.baselines.riccati import linear_riccati_policy
from torchgc.derivatives import jet
from torchgc.experiment.config import ConfigError, load_config
from torchgc.fit import Design, FitOptions
from torchgc.hjb import HJBTerms
from torchgc.policy import GradientPolicy

from . import problems
from .helpers import ROOT
from .test_solver import max_relative_gradient_error


# --- the example of docs/method.md, as it is there ---
@dataclass(frozen=True)
class ExplicitOptions(FitOptions):
    """The explicit scheme's options (and FitOptions': ridge, max_growth, max_residual)."""

    agreement_weight: float = 0.02
    """weight of the rows that pull neighbouring local models together (they fix what the points leave free)"""


class ExplicitScheme:
    """p fitted by value rows to the explicit Euler targets p_s + dt grad h (deterministic, one goal, no
    discount), with agreement rows below them: the smallest gradient scheme."""

    name = "explicit"
    method = "gradient_collocation"
    Options = ExplicitOptions
    policy_class = GradientPolicy

    def __init__(self, problem, basis, X, options):
        self.problem, self.basis, self.X, self.options = problem, basis, X, options
        self.Phi = basis.features_jet(X, 2)  # Phi (P, K), its gradient (P, d, K), its Hessian (P, d, d, K)
        self.weight_shape = (basis.n_features, X.shape[1])
        agreement = options.agreement_weight * basis.neighbour_agreement(sparse=True)  # rows with target 0
        self.design = Design([self.Phi[0], agreement], X.shape[0], options.ridge)
        self.terms = HJBTerms(problem, X)

    def terminal(self):
        return jet(self.problem.terminal_reward, self.X, 1)[1], {}  # grad g_T at X

    def evaluate(self, W):
        p = [
            self.Phi[0] @ W,
            torch.einsum("Pjk,ki->Pij", self.Phi[1], W),
            torch.einsum("Pjlk,ki->Pijl", self.Phi[2], W),
        ]
        return p[0], p  # the fitted rows, and p with its derivatives for step

    def step(self, n, p):
        grad_h = self.terms.gradient(*p, None, n).gradient
        return p[0] + self.problem.dt * grad_h, {}


# --- end of the example ---


@pytest.fixture
def explicit(monkeypatch):
    monkeypatch.setitem(SCHEMES, ExplicitScheme.name, ExplicitScheme)  # the one table line


def test_a_toy_scheme_registered_here_solves_lq_exactly(explicit):
    sys_cfg, problem, basis, starts = problems.lqr(horizon=0.5)
    # 17 x 17 value rows for the 9 x 9 mixture's 243 features: the linear field is the fit's only solution
    points = grid([-2.0, -2.0], [2.0, 2.0], [17, 17], dtype=torch.float64)
    solution = solve(problem, basis, points, method="explicit")
    assert solution.method == "explicit" and isinstance(solution.options, ExplicitOptions)
    exact = linear_riccati_policy(problem, sys_cfg)
    assert max_relative_gradient_error(solution.policy, exact, problem, starts) < 1e-6
    with pytest.raises(ValueError, match="method 'explicit' does not read 'hessian_clamp'"):
        solve(problem, basis, points, method="explicit", options={"hessian_clamp": 1.0})


def test_a_registered_scheme_is_a_config_method_with_its_own_keys(explicit, tmp_path):
    path = tmp_path / "lq.yaml"
    path.write_text((ROOT / "configs" / "lqr.yaml").read_text())
    cfg = load_config(path, ["solver.method=explicit", "solver.ridge=1e-10"])
    assert cfg.solver.ridge == 1e-10
    with pytest.raises(ConfigError, match="'solver.hessian_clamp': solver.method 'explicit' does not read it"):
        load_config(path, ["solver.method=explicit", "solver.hessian_clamp=1"])


def test_docs_method_shows_this_example():
    source = (ROOT / "tests" / "test_toy_scheme.py").read_text()
    example = source[source.index("@dataclass(frozen=True)") : source.index("# --- end of the example ---")].rstrip()
    assert example in (ROOT / "docs" / "method.md").read_text()
