"""The README's library example runs as written, and its set-up commands are the ones CI runs."""

import re

import torch

from torchgc import evaluate, grid
from torchgc.baselines.riccati import linear_riccati_policy
from torchgc.systems import system_config

from .helpers import ROOT


def test_readme_python_example_runs(capsys):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    printed = float(capsys.readouterr().out.strip().splitlines()[-1])
    # the example's LQ problem: its policy must earn what the exact Riccati policy earns from the same starts
    problem = namespace["problem"]
    exact = linear_riccati_policy(problem, system_config("linear", namespace["problem_config"]))
    reference = evaluate(problem, exact, grid([-1.5, -1.5], [1.5, 1.5], [7, 7], dtype=torch.float64)).avg_reward
    assert abs(printed - reference) < 1e-6 * abs(reference)


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    test_command = [line for line in readme.splitlines() if "pytest" in line and line.startswith("python3")]
    assert len(test_command) == 1
    assert test_command[0] in (ROOT / ".ci" / "run").read_text()
