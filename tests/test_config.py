import pytest
import torch

from torchgc.experiment.config import ConfigError, load_config
from torchgc.systems import system_config

from . import problems
from .helpers import ROOT, config_problem

LQR = ROOT / "configs" / "lqr.yaml"


def test_typo_names_the_key_and_suggests_the_fix():
    with pytest.raises(ConfigError, match=r"solver\.centres\.gird.*Did you mean: 'grid'"):
        load_config(LQR, ["solver.centres.gird=[3,3]"])


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match=r"solver\.ridge.*could not be converted"):
        load_config(LQR, ["solver.ridge=lots"])


def test_missing_key_is_reported():
    with pytest.raises(ConfigError, match="evaluation.starts"):
        load_config(
            None,
            [
                "problem.system=linear",
                "solver.centres.low=[0]",
                "solver.centres.high=[1]",
                "solver.centres.grid=[3]",
                "solver.precision=[[1]]",
            ],
        )


def test_problem_block_is_validated_by_its_system():
    cfg = load_config(LQR, ["problem.Qff=[[1]]"])
    with pytest.raises(ValueError, match=r"problem\.Qff"):
        system_config(cfg.problem.system, cfg.problem)
    with pytest.raises(KeyError, match="known systems: .*linear.*point_mass"):
        system_config("pendulumm", cfg.problem)


def test_scientific_notation_is_a_float():
    cfg = load_config(LQR, ["solver.ridge=1e-9"])
    assert cfg.solver.ridge == 1e-9


@pytest.mark.parametrize(
    "name, scenario",
    [
        ("lqr", problems.lqr),
        ("point_mass_u", problems.point_mass),
        ("point_mass_moving", problems.moving_wall),
        ("pendulum", problems.pendulum),
    ],
)
def test_configs_are_the_documented_scenarios(name, scenario):
    """Each experiment config poses the problem of docs/scenarios.md (built in code in tests/problems.py) and
    evaluates it on that start grid; the solver block is the config's own choice."""
    cfg, sys_cfg, problem, _, starts = config_problem(name)
    case = scenario()
    assert sys_cfg == case.config
    assert torch.equal(starts, case.starts)
    x = case.starts
    t = torch.full((x.shape[0],), 0.5 * problem.horizon, dtype=x.dtype)
    assert torch.equal(problem.state_reward(t, x), case.problem.state_reward(t, x))


@pytest.mark.parametrize("base", ["point_mass_u", "arm_2dof", "pendulum"])
def test_fine_configs_change_only_the_resolution_at_the_same_s_h2(base):
    """Issue 14's fine configs: the base config on the same box at more centres per axis, S h^2 kept (h the
    spacing per axis, S h^2 = diag(h) S diag(h)), nothing else changed but the name and the methods."""
    from omegaconf import OmegaConf

    coarse, fine = (OmegaConf.to_container(load_config(ROOT / "configs" / f"{n}.yaml")) for n in (base, f"{base}_fine"))
    solvers = [cfg["solver"] for cfg in (coarse, fine)]
    for cfg in (coarse, fine):
        for key in ("name", "methods"):
            cfg.pop(key)
        cfg["solver"] = {
            k: v for k, v in cfg["solver"].items() if k not in ("centres", "collocation_points", "precision")
        }
    assert fine == coarse
    c_coarse, c_fine = (s["centres"] for s in solvers)
    scaled = []
    assert (c_fine["low"], c_fine["high"]) == (c_coarse["low"], c_coarse["high"])
    assert all(f > c for f, c in zip(c_fine["grid"], c_coarse["grid"]))
    for s in solvers:
        assert s["collocation_points"] is None  # the points are the centres in both
        c = s["centres"]
        h = (torch.tensor(c["high"]) - torch.tensor(c["low"])) / (torch.tensor(c["grid"]) - 1)
        scaled.append(h[:, None] * torch.tensor(s["precision"]) * h[None, :])
    torch.testing.assert_close(scaled[1], scaled[0], rtol=1e-6, atol=1e-9)


def test_an_empty_mapping_override_empties_the_mapping():
    # methods={} runs gradient collocation alone; a mapping with entries is merged into the config's
    assert dict(load_config(ROOT / "configs" / "point_mass_u.yaml", ["methods={}"]).methods) == {}
    merged = load_config(ROOT / "configs" / "point_mass_u.yaml", ["methods={grid_dp: {}}"]).methods
    assert list(merged) == ["potential_field", "grid_dp"]
    for key in ("solver.centres", "solver"):  # settings blocks keep their keys: set those instead
        with pytest.raises(ConfigError, match=rf"'{key}': key={{}} empties a free mapping only"):
            load_config(LQR, [f"{key}={{}}"])
    with pytest.raises(ConfigError, match="inside a list"):
        load_config(ROOT / "configs" / "point_mass_u.yaml", ["problem.obstacles.0={}"])
    assert load_config(LQR, ["solver.ridge=${solver.truncation}"]).solver.ridge == 0.0  # interpolations still load


def test_clamp_to_domain_holds_the_policy_at_the_collocation_box():
    # solver.clamp_to_domain: outside the points' box (Solution.domain) the policy reads its model at the clamped
    # state; inside it is the unclamped policy
    from torchgc.experiment.build import solve_config
    from torchgc.experiment.validate import validate

    tiny = ["problem.horizon=0.05", "solver.centres.grid=[5,5]", "methods={}"]
    solved = []
    for clamp in ("false", "true"):
        checked = validate(load_config(LQR, [*tiny, f"solver.clamp_to_domain={clamp}"]))
        ctx = checked.context
        solved.append(solve_config(ctx.cfg, ctx.problem, checked.basis, checked.points))
    free, clamped = solved
    low, high = clamped.domain
    x = torch.tensor([[0.5, -0.3], [3.0, -0.3], [-4.0, 5.0]], dtype=torch.float64)
    t = torch.zeros(3, dtype=torch.float64)
    torch.testing.assert_close(clamped.policy(t, x), free.policy(t, torch.maximum(torch.minimum(x, high), low)))
    assert not torch.allclose(clamped.policy(t, x)[1:], free.policy(t, x)[1:])
