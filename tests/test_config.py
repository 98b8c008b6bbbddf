import pytest

from torchgc.experiment.config import ConfigError, load_config
from torchgc.systems import system_config

from .helpers import ROOT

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
