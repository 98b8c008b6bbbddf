"""Everything on CUDA against the CPU: each quick config's solve, with the paths no shipped config takes
(sparse Cholesky, the dense stack without separable products, value collocation), its rollout and its export;
the runner with ``device: cuda`` and the baselines. Skipped without CUDA."""

import importlib.util
import math

import pytest
import torch

from torchgc.experiment.build import solve_config
from torchgc.experiment.config import load_config
from torchgc.experiment.runner import reevaluate, run
from torchgc.experiment.validate import validate
from torchgc.export import export_policy, load_exported
from torchgc.rollout import evaluate

from .helpers import ROOT

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")

CUDA = torch.device("cuda")
STEPS = 5  # a few steps on a coarse grid: the devices' rounding is under test, not the scheme
# every config but those that pose another's problem on finer grids, sweeps, searches or references, and the 4-D
# cart-pole (slow at any size)
SLOW = ("_fine", "_resolutions", "_search", "_reference", "cartpole")
CONFIGS = sorted(p.stem for p in (ROOT / "configs").glob("*.yaml") if not any(s in p.stem for s in SLOW))
PATHS = {
    "sparse": ("point_mass_u", ["solver.truncation=1e-4", "solver.linear_solver=sparse"]),
    "dense_stack": ("pendulum", ["solver.precision=[[4.5,0.5],[0.5,7.2]]"]),  # not diagonal: no separable products
    "value_collocation_derivatives": ("lqr", ["solver.method=value_collocation_derivatives"]),
}


def tiny(name, overrides, device):
    """configs/<name>.yaml with ``overrides``, cut to STEPS steps and 7 centres per axis, validated on ``device``."""
    path = ROOT / "configs" / f"{name}.yaml"
    cfg = load_config(path, overrides)
    cut = [f"problem.horizon={STEPS * cfg.problem.dt}", f"solver.centres.grid={[7] * len(cfg.solver.centres.grid)}"]
    return validate(load_config(path, [*overrides, *cut, "methods={}", f"device={device}"]))


def relative_error(a, b) -> float:
    """max |a - b| over b's largest entry, a on any device, b on the CPU."""
    return float((a.cpu() - b).abs().max() / b.abs().max())


def solved(case, device):
    """The case's policy on ``device``, its value gradient at the starts at every step, its rollout's returns."""
    name, overrides = PATHS.get(case, (case, []))
    checked = tiny(name, overrides, device)
    ctx = checked.context
    policy = solve_config(ctx.cfg, ctx.problem, checked.basis, checked.points).policy
    assert policy.weights.device.type == torch.device(device).type
    p = torch.stack([policy.value_gradient_at_step(n, ctx.starts) for n in range(STEPS + 1)])
    return ctx, policy, p, evaluate(ctx.problem, policy, ctx.starts, ctx.samples, ctx.seed).returns


@pytest.mark.parametrize("case", [*CONFIGS, *PATHS])
def test_solve_rollout_and_export_agree_with_the_cpu(case, tmp_path):
    _, cpu, p_cpu, returns_cpu = solved(case, "cpu")
    ctx, policy, p, returns = solved(case, CUDA)
    assert relative_error(policy.weights, cpu.weights) < 1e-8 and relative_error(p, p_cpu) < 1e-8
    if ctx.problem.stochastic:  # each device draws its own noise
        assert torch.isfinite(returns).all()
    else:
        assert relative_error(returns, returns_cpu) < 1e-8
    starts = ctx.starts
    t = torch.linspace(0.0, ctx.problem.horizon, starts.shape[0], dtype=starts.dtype, device=starts.device)
    exported = load_exported(export_policy(policy, tmp_path / "policy.pt2", ctx.problem.state_dim))
    assert torch.allclose(exported(t, starts), policy(t, starts), rtol=1e-12, atol=1e-12)


def test_runner_with_device_cuda_and_the_baselines(tmp_path):
    # train.py's run of lqr with every baseline on both devices: the same metrics (MPPI draws its samples from each
    # device's generator: finite only), the figures and exports written, the exported policy re-evaluated on CUDA
    methods = "riccati: {}, ilqr: {}, grid_dp: {n: [21, 21]}"
    if importlib.util.find_spec("pytorch_mppi") is not None:  # the mppi extra
        methods += ", mppi: {samples: 32}"
    metrics = []
    for i, device in enumerate(("cpu", CUDA)):
        overrides = [f"problem.horizon={STEPS * 0.01}", f"methods={{{methods}}}", f"device={device}"]
        metrics.append(run(load_config(ROOT / "configs" / "lqr.yaml", overrides), tmp_path / str(i), progress=False))
    cpu, gpu = metrics
    assert gpu["status"] == "ok" and set(gpu["exports"]) == {"policy.pt", "policy.pt2"}
    for name, m in gpu["methods"].items():
        reference = cpu["methods"][name]["avg_reward"]
        if name == "mppi":
            assert math.isfinite(m["avg_reward"])
        else:  # the grid DP picks between candidate controls by score: rounding may pick another of two near-equal
            assert m["avg_reward"] == pytest.approx(reference, rel=1e-6 if name == "grid_dp" else 1e-8), name
    again, recorded = reevaluate(tmp_path / "1")
    assert again == pytest.approx(recorded, rel=1e-9)  # train.py --evaluate's "matches"
