"""The generated docs match their sources: the README's results table and docs/results.md the results files
(benchmarks/results/*.json), docs/CONFIG.md's key tables the config dataclasses; `python benchmarks/report.py`
rewrites all three."""

import dataclasses
import importlib
import importlib.util
import typing

import pytest

from torchgc.experiment.config import RunConfig
from torchgc.experiment.config_docs import keys_markdown
from torchgc.experiment.methods import METHODS
from torchgc.solver import SCHEMES
from torchgc.systems import SYSTEMS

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


def _held(hint) -> list[type]:
    """The dataclasses a type hint names, inside Optional and list too."""
    own = [hint] if dataclasses.is_dataclass(hint) else []
    return own + [c for arg in typing.get_args(hint) for c in _held(arg)]


def test_config_md_key_tables_are_generated_from_the_dataclasses(report):
    text = (ROOT / "docs" / "CONFIG.md").read_text()
    assert report.config_with_keys(text) == text, "run python benchmarks/report.py"
    # every block has its table: the top level, each system, the solver and its schemes, each method, and every
    # dataclass they hold
    todo = [RunConfig, *(s.Options for s in SCHEMES.values())]
    todo += [importlib.import_module(m).Config for m in (*SYSTEMS.values(), *METHODS.values())]
    done = set()
    while todo:
        cls = todo.pop()
        if cls not in done:
            done.add(cls)
            assert f"(`{cls.__module__}.{cls.__qualname__}`)" in text, f"docs/CONFIG.md has no table of {cls}"
            todo += [c for hint in typing.get_type_hints(cls).values() for c in _held(hint)]


def test_a_key_without_a_docstring_stops_the_generator():
    @dataclasses.dataclass
    class Block:
        documented: int = 1
        """a key"""
        undocumented: int = 2

    with pytest.raises(ValueError, match="Block.undocumented has no one-line docstring"):
        keys_markdown(Block, "block")
