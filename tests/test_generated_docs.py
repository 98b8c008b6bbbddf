"""The generated docs match their sources: the README's results table and docs/results.md the results files
(benchmarks/results/*.json), docs/CONFIG.md's solver keys the config dataclasses; `python benchmarks/report.py`
rewrites all three."""

import dataclasses
import importlib.util

import pytest

from torchgc.experiment.config import SolverConfig, field_docs
from torchgc.fit import FitOptions
from torchgc.solver import SCHEMES

from .helpers import ROOT


@pytest.fixture(scope="module")
def report():
    spec = importlib.util.spec_from_file_location("report", ROOT / "benchmarks" / "report.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_table_matches_the_results_files(report):
    readme = (ROOT / "README.md").read_text()
    assert report.readme_with_table(readme) == readme, "run python benchmarks/report.py"
    table = readme[readme.index(report.BEGIN) : readme.index(report.END)]
    if (report.RESULTS / "scenarios.json").is_file():  # each scenario's run: its own result and the optimum
        for row in report.load("scenarios")["scenarios"]:
            methods = row["methods"]
            assert report.num(methods["gradient_collocation"]["avg_reward"]) in table
            if "grid_dp" in methods:
                assert report.num(methods["grid_dp"]["avg_reward"]) in table
    else:
        for s in report.load("convergence")["scenarios"]:  # each scenario's optimum is in the table as measured
            assert report.num(s["reference"]) in table


def test_results_md_is_generated_from_the_results_files(report):
    assert (ROOT / "docs" / "results.md").read_text() == report.results_md(), "run python benchmarks/report.py"


def test_config_md_lists_every_solver_key_from_its_dataclass(report):
    text = (ROOT / "docs" / "CONFIG.md").read_text()
    assert report.config_with_keys(text) == text, "run python benchmarks/report.py"
    for cls in [SolverConfig, FitOptions, *(s.Options for s in SCHEMES.values())]:
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            assert docs.get(f.name), f"{cls.__name__}.{f.name} has no one-line docstring"
            assert f"| `{f.name}` |" in text
