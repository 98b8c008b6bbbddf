"""The README's library example runs as written, and its set-up commands are the ones CI runs."""

import re

from .helpers import ROOT


def test_readme_python_example_runs(capsys):
    text = (ROOT / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, re.S)
    assert blocks, "README has no python example"
    exec(compile(blocks[0], "README.md", "exec"), {})
    printed = capsys.readouterr().out.strip().splitlines()[-1]
    assert -1.1 < float(printed) < -0.9  # the LQ average reward, -1.0163 (Riccati)


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    test_command = [line for line in readme.splitlines() if "pytest" in line and line.startswith("python3")]
    assert len(test_command) == 1
    assert test_command[0] in (ROOT / ".ci" / "run").read_text()
