"""Exported policies against the live ones, loaded where torchgc is not imported."""

import subprocess
import sys

import pytest
import torch

from torchgc.export import export_onnx, export_policy, load_exported
from torchgc.solver import solve

from .helpers import ROOT, config_problem

# Every config's policy, except the variants that pose their base config's problem with another grid or other
# methods only (cut to a coarse grid below, they would export their base's policy again).
VARIANTS = ("_resolutions", "_fine", "_reference", "_search")
CONFIGS = sorted(p.stem for p in (ROOT / "configs").glob("*.yaml") if not any(v in p.stem for v in VARIANTS))


def tiny_solution(name):
    """The config's problem and solver, cut to a few steps and a coarse grid (5 centres per axis in 2-D, 3 in
    more) so that each export is quick."""
    cfg, _, problem, _, _ = config_problem(name)
    steps = 10 * problem.dt
    n = [5 if problem.state_dim == 2 else 3] * problem.state_dim
    cfg, _, problem, basis, _ = config_problem(name, [f"problem.horizon={steps}", f"solver.centres.grid={n}"])
    return cfg, problem, solve(problem, basis)


def random_inputs(cfg, problem, batch):
    g = torch.Generator().manual_seed(batch)
    low, high = (torch.tensor(v, dtype=torch.float64) for v in (cfg.solver.centres.low, cfg.solver.centres.high))
    x = low + (high - low) * torch.rand(batch, problem.state_dim, generator=g, dtype=torch.float64)
    t = (problem.horizon + 2 * problem.dt) * torch.rand(batch, generator=g, dtype=torch.float64) - problem.dt
    return t, x


@pytest.fixture(scope="module")
def exports(tmp_path_factory):
    """Each config's tiny solution and its exported program, made and loaded once for the module:
    exports(name) -> (cfg, problem, solution, path, the loaded program)."""
    made = {}

    def get(name):
        if name not in made:
            cfg, problem, solution = tiny_solution(name)
            path = export_policy(solution.policy, tmp_path_factory.mktemp(name) / "policy.pt2", problem.state_dim)
            made[name] = cfg, problem, solution, path, load_exported(path)
        return made[name]

    return get


@pytest.fixture(params=CONFIGS)
def exported(request, exports):
    return exports(request.param)


@pytest.mark.parametrize("batch", [1, 7, 1000])
def test_exported_equals_live(exported, batch):
    cfg, problem, solution, _, program = exported
    t, x = random_inputs(cfg, problem, batch)
    u = program(t, x)
    assert u.shape == (batch, problem.control_dim)
    assert torch.allclose(u, solution.policy(t, x), rtol=1e-12, atol=1e-12)


def test_exported_programs_run_without_torchgc(exports, tmp_path):
    # every config's program in one fresh interpreter (one start-up of torch, not one per config)
    cases = []
    for name in CONFIGS:
        cfg, problem, solution, path, _ = exports(name)
        t, x = random_inputs(cfg, problem, 7)
        torch.save({"t": t, "x": x, "u": solution.policy(t, x)}, tmp_path / f"{name}.pt")
        cases.append((name, str(path), str(tmp_path / f"{name}.pt")))
    script = (
        "import sys, torch\n"
        f"cases = {cases!r}\n"
        "for name, program, io in cases:\n"
        "    print(name, flush=True)\n"
        "    m = torch.export.load(program).module()\n"
        "    d = torch.load(io)\n"
        "    assert torch.allclose(m(d['t'], d['x']), d['u'], rtol=1e-12, atol=1e-12), name\n"
        "assert 'torchgc' not in sys.modules, 'torchgc was imported'\n"
        "print('ok', len(cases))\n"
    )
    out = subprocess.run([sys.executable, "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    # stdout names each config as it starts: the last one named is the one that failed
    assert out.returncode == 0 and out.stdout.splitlines()[-1] == f"ok {len(CONFIGS)}", out.stdout + out.stderr


def test_onnx_equals_live(tmp_path):
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    cfg, problem, solution = tiny_solution("lqr")
    path = export_onnx(solution.policy, tmp_path / "policy.onnx", problem.state_dim)
    session = ort.InferenceSession(str(path))
    for batch in (1, 7, 1000):
        t, x = random_inputs(cfg, problem, batch)
        (u,) = session.run(None, {"t": t.numpy(), "x": x.numpy()})
        assert torch.allclose(torch.from_numpy(u), solution.policy(t, x), rtol=1e-12, atol=1e-12)
