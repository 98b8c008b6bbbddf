"""A fuzzer of train.py's configs (issue 28): every config the checks accept runs, and every one they refuse
is one line naming a key.

Each example is a shipped config (configs/*.yaml, resolved: every schema default is a key too) shrunk to a
tiny run (two steps, a few centres and starts, light method options), then mutated once or twice at any
level: a value replaced by one of another type, shape, sign or size, by NaN or infinity, a key deleted, an
unknown key added, a list entry dropped or repeated. train.main must then

- exit 0 with a finished run (metrics.json with status ok), or
- exit 2 with exactly one ``error:`` line on stderr that names a config key, and no run directory, or
- exit 3 with one ``error:`` line and a failed run: metrics.json with status failed and no policy file,

and never raise (a traceback). The run's figures and torch.export are replaced by stand-ins: they take
seconds per run, depend on the config only through the solved policy, and have their own tests.

Profiles: the default is seeded (derandomized) and bounded to stay under 30 s here; TORCHGC_FUZZ_EXAMPLES=N
(e.g. 2000) runs N examples, and TORCHGC_FUZZ_SEED=S (default 0) another fixed sequence. A class of
failure still to fix would be listed in ``KNOWN`` and not drawn; none is.

Measured on 2 shared cores: the default profile, 20 examples, in 10-25 s; TORCHGC_FUZZ_EXAMPLES=2000, 2,000
passing examples and none failing (and 988 that hypothesis counts invalid) in 270 s, with phase 1's KNOWN
classes left out; phase 2 (none left out): 300 examples of TORCHGC_FUZZ_SEED=1 in 50 s, 250 of seed 2.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import re
import tempfile
import traceback
from pathlib import Path

import pytest
import torch
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, assume, given, note, seed, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

import train  # noqa: E402
from torchgc.experiment import runner  # noqa: E402
from torchgc.experiment.config import load_config  # noqa: E402
from torchgc.experiment.validate import validate  # noqa: E402

from .helpers import ROOT  # noqa: E402

LONG = "TORCHGC_FUZZ_EXAMPLES" in os.environ
EXAMPLES = int(os.environ.get("TORCHGC_FUZZ_EXAMPLES", "20"))
SEED = int(os.environ.get("TORCHGC_FUZZ_SEED", "0"))
TOP_KEYS = ("name", "seed", "device", "dtype", "threads", "problem", "solver", "evaluation", "methods", "export")


def _tiny(cfg: dict) -> dict:
    """``cfg`` (a resolved config) as a run of two steps on a few centres and starts, with light methods."""
    p, s, e = cfg["problem"], cfg["solver"], cfg["evaluation"]
    p["horizon"], p["dt"] = 0.02, 0.01
    if "n_points" in p:
        p["n_points"] = 20
    for obstacle in p.get("obstacles") or []:
        if obstacle.get("spacing") is not None:  # a line of fewer bumps
            start, end = obstacle["start"], obstacle["end"]
            obstacle["spacing"] = math.dist(start, end) / 2 or obstacle["spacing"]
    s["centres"]["grid"] = [3] * len(s["centres"]["grid"])
    if s.get("collocation_points"):
        s["collocation_points"]["grid"] = [2] * len(s["collocation_points"]["grid"])
    if s.get("resolutions"):
        s["resolutions"] = [3]
    e["starts"]["grid"] = [min(g, 2) for g in e["starts"]["grid"]]
    e["samples"] = 2
    cfg["threads"] = 1
    for name, options in cfg["methods"].items():
        method = options.get("method", name)
        if method == "ilqr":
            options["max_iterations"] = 2
        elif method == "mppi":
            options["samples"] = 8
        elif method == "potential_field":
            options["obstacle_weights"] = {"low": -2, "high": -2, "per_decade": 2, "zero": True}
            options["goal_weights"] = {"low": -2, "high": -2, "per_decade": 2, "zero": False}
            options["ray"] = False
        elif method == "grid_dp":
            options["n"] = [5, 5]
        elif method == "frozen_obstacles" and options.get("solver") == "grid_dp":
            options["grid_dp"] = {**options.get("grid_dp", {}), "n": [5, 5]}
    return cfg


def _bases() -> dict[str, dict]:
    out = {}
    for path in sorted((ROOT / "configs").glob("*.yaml")):
        cfg = OmegaConf.to_container(load_config(path), resolve=True)
        out[path.stem] = _tiny(cfg)
    return out


BASES = _bases()


# Replacements not drawn, each a class of failure still to fix: (a regular expression for the dotted path, a
# test of the old and the new value, why). A path is "problem.obstacles[0].spacing" style. Phase 1 listed ten
# classes (found by 2,000 examples, TORCHGC_FUZZ_SEED=1); phase 2 closed them all (bounds.py, the config's
# container-shape and range checks), so none is left out.
KNOWN: list = []


def _dotted(path: tuple) -> str:
    out = ""
    for key in path:
        out += f"[{key}]" if isinstance(key, int) else (f".{key}" if out else key)
    return out


def _known(path: tuple, old, value) -> str | None:
    dotted = _dotted(path)
    for pattern, test, why in KNOWN:
        if re.fullmatch(pattern, dotted) and test(old, value):
            return why
    return None


def _paths(node, prefix=()):
    """Every path into ``node``: dict keys and list indices at every level."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield (*prefix, key)
            yield from _paths(value, (*prefix, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield (*prefix, i)
            yield from _paths(value, (*prefix, i))


def _replacements(value) -> list:
    """Values of another type, shape, sign or size for ``value``."""
    out: list = ["abc", True, None, {}, [], {"bogus": 1}]
    if isinstance(value, bool):
        out += [not value, 0, 1]
    elif isinstance(value, int):
        out += [-1, 0, 1, 2, value + 1, -value, 2.5, "1", 1e300]
    elif isinstance(value, float):
        out += [-value, 0.0, math.nan, math.inf, -math.inf, 2 * value, value / 2, 1e300, -1e300, 1e-300, 1]
    elif isinstance(value, str):
        out += ["", value + "x", value.upper(), 1.0, [value]]
    elif isinstance(value, list):
        out += [value[:-1], value + value[-1:], [value], [1.0] * len(value), [math.nan] * len(value)]
        if value:
            out.append(value[0])
    elif isinstance(value, dict):
        out += [[value], {k: v for k, v in list(value.items())[1:]}]
    elif value is None:
        out += [0.5, -1, [1.0], [[1.0]]]
    return out


@st.composite
def mutated(draw):
    """(base name, config, the mutations as text)"""
    name = draw(st.sampled_from(sorted(BASES)))
    cfg = json.loads(json.dumps(BASES[name]))
    done = []
    for _ in range(draw(st.integers(0, 2))):
        path = draw(st.sampled_from([(), *_paths(cfg)]))
        parent = cfg
        for key in path[:-1]:
            parent = parent[key]
        node = parent[path[-1]] if path else cfg
        actions = ["add"] if isinstance(node, dict) else []
        if path:
            actions += ["replace", "delete"] + (["repeat"] if isinstance(parent, list) else [])
        action = draw(st.sampled_from(actions))
        if action == "add":  # an unknown key in this mapping
            node["bogus"] = draw(st.sampled_from([1, "x", None, [1.0]]))
            done.append(f"{_dotted(path) or '<root>'}.bogus added")
        elif action == "delete":
            del parent[path[-1]]
            done.append(f"{_dotted(path)} deleted")
        elif action == "repeat":
            parent.insert(path[-1], json.loads(json.dumps(node)))
            done.append(f"{_dotted(path)} repeated")
        else:
            value = draw(st.sampled_from(_replacements(node)))
            why = _known(path, node, value)
            assume(why is None)
            parent[path[-1]] = value
            done.append(f"{_dotted(path)} = {value!r}")
    return name, cfg, done


def _stand_in_export(policy, path, state_dim):
    path = Path(path)
    path.write_bytes(b"stand-in")
    return path


def _names_a_key(line: str, cfg: dict) -> bool:
    """Whether ``line`` names a config key: 'top' or 'top.more[0]' quoted, or top.more unquoted, where top is a
    key of the schema or of ``cfg``."""
    top = "|".join(map(re.escape, sorted({*TOP_KEYS, *map(str, cfg)})))
    tail = r"(?:\.\w+|\[\d+\])"
    return re.search(rf"'(?:{top}){tail}*'|(?<![\w.])(?:{top}){tail}+", line) is not None


def _check(cfg: dict, folder: Path) -> None:
    config, run_dir = folder / "config.yaml", folder / "run"
    config.write_text(yaml.safe_dump(cfg))
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        try:
            rc = train.main(["--no-progress", "--config", str(config), "--run-dir", str(run_dir)])
        except Exception:  # a traceback: what the fuzzer is for
            raise AssertionError(f"train.main raised:\n{traceback.format_exc()}") from None
    err = err.getvalue()
    lines = err.strip().splitlines()
    policies = [n for n in ("policy.pt", "policy.pt2", "policy.onnx") if (run_dir / n).exists()]
    if rc == 0:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["status"] == "ok" and "error" not in err and "Traceback" not in err, err
        return
    assert rc in (2, 3), f"exit {rc}: {err}"
    assert len(lines) == 1 and lines[0].startswith("error: "), f"exit {rc}, not one error line:\n{err}"
    assert not policies, f"exit {rc} left {policies}"
    if rc == 2:
        assert _names_a_key(lines[0], cfg), f"names no config key: {lines[0]}"
        assert not run_dir.exists(), f"exit 2 made {run_dir}"
    else:
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert metrics["status"] == "failed", metrics


@pytest.fixture
def fast_run(monkeypatch):
    """The figures and torch.export replaced by stand-ins; torch's threads restored after."""
    threads = torch.get_num_threads()
    monkeypatch.setattr(runner, "run_figures", lambda ctx, results: {})
    monkeypatch.setattr(runner, "export_policy", _stand_in_export)
    monkeypatch.setattr(runner, "export_onnx", _stand_in_export)
    yield
    torch.set_num_threads(threads)


@pytest.mark.parametrize("name", sorted(BASES))
def test_every_tiny_base_runs(fast_run, name):
    """The bases are valid configs (checked without a solve; run to the end in the long profile), so that the
    fuzzer's mutations start from configs that run."""
    if not LONG:
        validate(load_config(None, base=OmegaConf.create(BASES[name])))
        return
    with tempfile.TemporaryDirectory() as folder:
        _check(BASES[name], Path(folder))
        assert json.loads((Path(folder) / "run" / "metrics.json").read_text())["status"] == "ok"


@settings(
    max_examples=EXAMPLES,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture, HealthCheck.filter_too_much],
)
@seed(SEED)
@given(example=mutated())
def test_mutated_config_runs_or_is_one_line(fast_run, example):
    name, cfg, done = example
    note(f"{name}: {'; '.join(done) or 'unchanged'}")
    with tempfile.TemporaryDirectory() as folder:
        _check(cfg, Path(folder))
