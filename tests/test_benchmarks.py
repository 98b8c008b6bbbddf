"""The benchmark scripts import against the current library (they are run by hand, so nothing else would
notice a renamed function)."""

import importlib.util

import pytest

from .helpers import ROOT

SCRIPTS = sorted((ROOT / "benchmarks").glob("*.py"))


@pytest.mark.parametrize("path", SCRIPTS, ids=[p.stem for p in SCRIPTS])
def test_benchmark_imports(path):
    spec = importlib.util.spec_from_file_location(f"benchmark_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)  # top level only: every script runs its work under __main__
    assert callable(module.main)


def test_scheme_prototypes_run_through_the_backward_pass():
    # The prototypes are Schemes of their own (benchmarks/scheme_prototypes.py): each one still runs through
    # the library's backward_pass and, on a short linear-quadratic problem, stays near the library's policy,
    # which is exact there (inside the box: where the flow leaves it, the semi-Lagrangian foot does too).
    import torch

    from torchgc import SolverSettings, solve
    from torchgc._collocation import backward_pass
    from torchgc.policy import GradientPolicy

    from . import problems

    path = ROOT / "benchmarks" / "scheme_prototypes.py"
    spec = importlib.util.spec_from_file_location("benchmark_scheme_prototypes", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    _, problem, basis, _ = problems.lqr(horizon=0.2)
    x = basis.centres[(basis.centres.abs() <= 1).all(-1)]
    t = torch.zeros(x.shape[0], dtype=x.dtype)
    reference = solve(problem, basis).policy(t, x)
    settings = SolverSettings(hessian_clamp=None)
    for label, (cls, options) in module.PROTOTYPES.items():
        weights, _, _ = backward_pass(problem, cls(problem, basis, basis.centres, settings, **options), settings)
        u = GradientPolicy(basis, weights, problem.control_matrix, problem.control_cost, problem.dt)(t, x)
        assert float((u - reference).abs().max()) < 3e-2 * float(reference.abs().max()), label
