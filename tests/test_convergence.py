"""The convergence benchmark's quick path and the representation ceiling (the DP projected onto the mixture)."""

import importlib.util
import json
import math

import pytest
import torch

from torchgc.baselines.grid_dp import CubicSpline2D, GridDP, project_onto_basis
from torchgc.baselines.riccati import RiccatiPolicy, riccati_matrices
from torchgc.basis import MixtureBasis, grid
from torchgc.rollout import evaluate
from torchgc.systems import build_problem
from torchgc.systems.linear import Config, matrices

from .helpers import ROOT

F64 = torch.float64
LQ = dict(
    A=[[0.0, 1.0], [-1.0, -0.5]], B=[[0.0], [1.0]], Q=[[1.0, 0.0], [0.0, 0.5]], R=[[0.5]], Qf=[[2.0, 0.5], [0.5, 1.0]]
)


def test_spline_hessian_matches_a_cubic():
    spline = CubicSpline2D([-1.0, -2.0], [2.0, 1.0], [9, 11], F64, "cpu")
    f = lambda x: x[:, 0] ** 3 - 2 * x[:, 0] * x[:, 1] ** 2 + 0.5 * x[:, 0] ** 2 * x[:, 1]
    patches = spline.patches(spline.coefficients(f(spline.nodes).reshape(9, 11)))
    x = torch.rand(100, 2, dtype=F64, generator=torch.Generator().manual_seed(3)) * 3 - torch.tensor([1.0, 2.0])
    x1, x2 = x[:, 0], x[:, 1]
    exact = torch.stack([6 * x1 + x2, -4 * x2 + x1, -4 * x2 + x1, -4 * x1], -1).reshape(-1, 2, 2)
    torch.testing.assert_close(spline.jet(patches, x, 2)[2], exact, rtol=0, atol=1e-9)


@pytest.mark.parametrize("scheme", ["clamped", "rusanov"])
def test_ceiling_reproduces_a_linear_gradient_field_exactly(scheme):
    """The value -1/2 x'P_n x of Riccati on a DP grid: its gradient -P_n x is linear, so the projection onto the
    mixture (every local model the same affine map) with either scheme's rows is exact at every step and
    everywhere, and its policy's controls and average reward are Riccati's."""
    problem = build_problem("linear", dict(LQ, horizon=0.3, dt=0.01))
    mats = matrices(Config(**LQ))
    P = riccati_matrices(mats["A"], mats["B"], mats["Q"], mats["R"], mats["Qf"], problem.dt, problem.n_steps)
    spline = CubicSpline2D([-3.0, -3.0], [3.0, 3.0], [13, 13], F64, "cpu")
    X = spline.nodes
    values = torch.stack([-0.5 * ((X @ Pn) * X).sum(-1).reshape(13, 13) for Pn in P])
    dp = GridDP(problem, spline, torch.stack([spline.coefficients(v) for v in values]), None, 0.0)
    basis = MixtureBasis(grid([-2.0, -2.0], [2.0, 2.0], [7, 7], dtype=F64), torch.eye(2, dtype=F64) * 0.4 / 0.667**2)
    projection = project_onto_basis(dp, basis, None, scheme)
    assert projection.residual.max() < 1e-9
    x = torch.rand(300, 2, dtype=F64, generator=torch.Generator().manual_seed(4)) * 6 - 3
    riccati = RiccatiPolicy(problem, P)
    for n in (0, 10, problem.n_steps):
        exact = -(x @ P[n])
        torch.testing.assert_close(projection.policy.value_gradient_at_step(n, x), exact, rtol=1e-8, atol=1e-9)
    starts = grid([-1.5, -1.5], [1.5, 1.5], [5, 5], dtype=F64)
    ours, theirs = evaluate(problem, projection.policy, starts), evaluate(problem, riccati, starts)
    assert abs(ours.avg_reward - theirs.avg_reward) < 1e-10 * abs(theirs.avg_reward)


@pytest.fixture(scope="module")
def quick_report(tmp_path_factory):
    path = ROOT / "benchmarks" / "convergence.py"
    spec = importlib.util.spec_from_file_location("benchmark_convergence", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    out = tmp_path_factory.mktemp("convergence")
    args = ["--quick", "--scenarios", "A", "--dp-nodes", "11", "13", "--override", "problem.horizon=0.05"]
    module.main(args + ["--out", str(out)])
    return out, json.loads((out / "convergence.json").read_text())


def test_quick_benchmark_writes_its_tables(quick_report):
    out, report = quick_report
    (sc,) = report["scenarios"]
    assert sc["scenario"] == "A" and sc["config"] == "point_mass_u"
    assert [r["n"] for r in sc["rows"]] == [13, 17]
    for r in sc["rows"]:
        assert r["status"] == "ok" and r["ceiling"]["status"] == "ok"
        for value in (r["avg_reward"], r["gap_percent"], r["solve_seconds"], r["ceiling"]["avg_reward"]):
            assert math.isfinite(value)
        assert r["gap"] == pytest.approx(sc["reference"] - r["avg_reward"])
        assert r["overrides"][0] == f"solver.centres.grid=[{r['n']},{r['n']}]"
        refined = r["refined"]  # point_mass_u refines: 1.5 data starts per feature (3 per centre)
        assert refined["status"] == "ok" and math.isfinite(refined["avg_reward"]) and refined["seconds"] > 0
        assert refined["n_data_starts"] >= 1.5 * 3 * r["n"] ** 2
        assert refined["gap"] == pytest.approx(sc["reference"] - refined["avg_reward"])
    # constant S h^2: the precision grows as (n - 1)^2, from the config's 0.4 at 13 x 13
    precision = [json.loads(r["overrides"][1].split("=", 1)[1]) for r in sc["rows"]]
    assert precision[0][0][0] == pytest.approx(0.4) and precision[1][0][0] == pytest.approx(0.4 * (16 / 12) ** 2)
    assert [d["grid"]["n"] for d in sc["dp"]] == [[11, 11], [13, 13]]
    for d in sc["dp"]:
        assert 0.0 <= d["outside_fraction"] <= 1.0 and math.isfinite(d["avg_reward"])  # the grid-exit share
    assert sc["dp_difference"] == pytest.approx(sc["dp"][1]["avg_reward"] - sc["dp"][0]["avg_reward"])
    text = (out / "convergence.md").read_text()
    assert "| 13^2 |" in text and "| 17^2 |" in text and "states outside the grid" in text and "refined gap %" in text
    assert (out / "convergence.png").stat().st_size > 0
