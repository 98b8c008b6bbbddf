"""Check a whole run config before any work: every mistake is one ConfigError naming its full key.

``validate(cfg)`` builds what the run needs (the system config, the problem, the basis and collocation
points, the starts) and checks everything a later stage would trip over: the run name,
each method entry, every sweep resolution and the export options. The run directory is created only after
it passed, so a config that fails validation leaves nothing behind.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import re
from dataclasses import dataclass

import torch
from omegaconf import DictConfig

from .._structured import SchemaError
from ..basis import MixtureBasis
from ..problem import ProblemShapeError
from ..systems import build_problem, system_config, system_module
from .bounds import check_bounds
from .build import basis_and_points, config_grid, solver_problem
from .config import ConfigError, device, refine_settings, solver_options, torch_dtype
from .context import RunContext
from .methods import check_method

__all__ = ["Validated", "validate"]

# A run name becomes a folder name under runs/: paths go through --run-dir.
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")
# "problem.obstacles[0].covariance must ...", "problem.Q: ...": the key a system's error starts with.
_KEYED = re.compile(r"(problem(?:\.\w+|\[\d+\])+):? (.*)", re.DOTALL)


@dataclass
class Validated:
    """What validation built, for the run to reuse: the context (no solution yet), basis and points."""

    context: RunContext
    basis: MixtureBasis
    points: torch.Tensor


def _problem_error(e: Exception, fields: set[str]) -> ConfigError:
    message = str(e).split("\n")[0]
    keyed = _KEYED.match(message)
    if keyed:
        return ConfigError(f"config key {keyed.group(1)!r}: {keyed.group(2)}")
    argument = getattr(e, "argument", None)
    if argument in fields:
        return ConfigError(f"config key 'problem.{argument}': {message}")
    return ConfigError(f"config block 'problem': {message}")


def _build(cfg: DictConfig, dtype, dev):
    system = cfg.problem.system
    try:
        sys_cfg = system_config(system, cfg.problem)
    except KeyError as e:
        raise ConfigError(f"config key 'problem.system': {e.args[0]}") from None
    except SchemaError as e:
        raise ConfigError(f"config key {e.key!r}: {e.message}") from None
    fields = {f.name for f in dataclasses.fields(sys_cfg)}
    well_posed = getattr(system_module(system), "well_posed", None)  # a system's extra demands on a run
    try:
        problem = build_problem(system, sys_cfg, dtype=dtype, device=dev)
        if well_posed is not None:
            well_posed(sys_cfg)
    except (ValueError, FileNotFoundError) as e:
        raise _problem_error(e, fields) from None
    return sys_cfg, problem


def _check_resolutions(cfg: DictConfig, dtype, dev) -> None:
    """Every solver.resolutions entry is a resolution n >= 2 whose basis can be built (its precision scaled by
    ((n - 1)/(g - 1))^2 stays positive definite only when the configured grid has 2 or more centres per axis)."""
    s = cfg.solver
    for i, n in enumerate(s.resolutions or []):
        if n < 2:
            raise ConfigError(
                f"config key 'solver.resolutions[{i}]': a resolution needs n >= 2 centres per axis, got {n}"
            )
    if s.resolutions and s.resolutions_scale_precision and min(s.centres.grid) < 2:
        raise ConfigError(
            "config key 'solver.resolutions_scale_precision': scaling the precision to each resolution's spacing needs "
            f"solver.centres.grid >= 2 per axis, got {list(s.centres.grid)}; set it to false"
        )
    for n in s.resolutions or []:
        basis_and_points(cfg, dtype, dev, n)


def validate(cfg: DictConfig) -> Validated:
    """Check ``cfg`` (from ``load_config``) as a whole before any work; raises ConfigError naming the key."""
    if not isinstance(cfg.name, str) or not _NAME.fullmatch(cfg.name):
        raise ConfigError(
            f"config key 'name': {cfg.name!r} is not a plain name (letters, digits, '.', '_', '-'; no '/'): "
            "it names the folder runs/<name>-<time>; pass a path with --run-dir instead"
        )
    check_bounds(cfg)  # sizes, step count and geometry, before anything is built
    dtype, dev = torch_dtype(cfg), device(cfg)
    sys_cfg, problem = _build(cfg, dtype, dev)
    d = problem.state_dim
    basis, points = basis_and_points(cfg, dtype, dev)
    starts = config_grid(cfg.evaluation.starts, dtype, dev, key="evaluation.starts")
    for key, dim in (("solver.centres", basis.dim), ("solver.collocation_points", points.shape[1])):
        if dim != d:
            raise ConfigError(f"config key {key!r}: must be {d}-D for system {cfg.problem.system!r}, got {dim}-D")
    if starts.shape[1] != d:
        raise ConfigError(
            f"config key 'evaluation.starts': must be {d}-D for system {cfg.problem.system!r}, got {starts.shape[1]}-D"
        )
    try:
        problem.check(starts)
    except ProblemShapeError as e:
        raise ConfigError(f"config block 'problem': {e} (evaluated at evaluation.starts)") from None
    try:  # the solve evaluates the problem at its collocation points: e.g. a box out to 1e300 overflows there
        problem.check(points)
    except ProblemShapeError as e:
        key = "solver.collocation_points" if cfg.solver.collocation_points is not None else "solver.centres"
        raise ConfigError(f"config key {key!r}: {e} (at its points: a box within the problem's range?)") from None
    solver_options(cfg.solver)  # the values of the scheme's options (load_config checked their names and types)
    refine = refine_settings(cfg.solver)
    if not cfg.solver.backward_pass and (refine is None or cfg.solver.resolutions):
        raise ConfigError(
            "config key 'solver.backward_pass': `false` needs solver.refine (set solver.refine={}) and no "
            "solver.resolutions ladder (a ladder of backward passes)"
        )
    data_grid = None if refine is None else refine.characteristics.data_grid
    if data_grid is not None and len(data_grid) != d:
        raise ConfigError(
            f"config key 'solver.refine.data_grid': needs one count per state axis ({d}), got {list(data_grid)}"
        )
    if refine is not None and refine.policy == "gradient" and basis.degree != 1:
        raise ConfigError(
            "config key 'solver.refine.policy': `gradient` refits a gradient basis, but "
            f"solver.method {cfg.solver.method!r} fits values; use `library`"
        )
    solver_problem(cfg, problem)  # the reward filter's standard deviations fit the state dimension
    _check_resolutions(cfg, dtype, dev)
    if cfg.export.onnx and importlib.util.find_spec("onnxscript") is None:
        raise ConfigError("config key 'export.onnx': needs the onnx extra: pip install -e '.[onnx]'")
    ctx = RunContext(cfg, problem, sys_cfg, starts, cfg.evaluation.samples, cfg.evaluation.seed)
    for name, options in cfg.methods.items():
        check_method(name, options, ctx)
    return Validated(ctx, basis, points)
