"""The run configuration: a typed schema (OmegaConf structured configs) and its loading.

A config file may start from another with ``extends: other.yaml`` (a path relative to it); its own keys
then override the other's (lists are replaced, not merged).

Every key is documented in docs/CONFIG.md. A typo or a wrong type fails with the full key path, e.g.
``Key 'gird' not in 'GridConfig' ... full_key: solver.centres.gird``.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import torch
from omegaconf import MISSING, DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from ..solver import SolverSettings

__all__ = ["ConfigError", "GridConfig", "SolverConfig", "EvaluationConfig", "RunConfig", "load_config"]


class ConfigError(ValueError):
    """The config is invalid; the message names the key."""


@dataclass
class GridConfig:
    """``meshgrid(linspace(low_i, high_i, grid_i))`` flattened row-major (SCENARIOS.md conventions)."""

    low: list[float] = MISSING
    high: list[float] = MISSING
    grid: list[int] = MISSING


# The solver block is the SolverSettings fields (one source of truth for names and defaults) plus the
# geometry of the basis and the optional resolution sweep.
_hints = typing.get_type_hints(SolverSettings)
SolverConfig = dataclasses.make_dataclass(
    "SolverConfig",
    [
        ("method", str, field(default="gradient_collocation")),
        ("centres", GridConfig, field(default=MISSING)),
        ("collocation_points", Optional[GridConfig], field(default=None)),  # noqa: UP045 (OmegaConf needs Optional)
        ("precision", list[list[float]], field(default=MISSING)),
        ("truncation", float, field(default=0.0)),
        ("sweep", Optional[list[int]], field(default=None)),  # noqa: UP045
        ("sweep_scale_precision", bool, field(default=True)),
    ]
    + [(f.name, _hints[f.name], field(default=f.default)) for f in dataclasses.fields(SolverSettings)],
)


@dataclass
class EvaluationConfig:
    starts: GridConfig = MISSING
    samples: int = 64
    seed: int = 0


@dataclass
class ExportConfig:
    onnx: bool = False


@dataclass
class RunConfig:
    name: str = "run"
    seed: int = 0
    device: str = "cpu"
    dtype: str = "float64"
    threads: int = 1
    problem: dict[str, Any] = MISSING
    solver: SolverConfig = field(default_factory=SolverConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    methods: dict[str, Any] = field(default_factory=dict)
    export: ExportConfig = field(default_factory=ExportConfig)


def _key_error(e: OmegaConfBaseException) -> ConfigError:
    key = getattr(e, "full_key", None)
    msg = str(e).split("\n")[0]
    return ConfigError(f"config key {key!r}: {msg}" if key else f"config: {msg}")


def _read_with_parents(path: Path, seen: tuple[Path, ...] = ()) -> list[DictConfig]:
    """The YAML at ``path`` preceded by the file its ``extends:`` key names (relative to it), recursively."""
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    if path.resolve() in seen:
        raise ConfigError(f"config file {path}: 'extends' forms a cycle")
    raw = OmegaConf.load(path)
    parent = raw.pop("extends", None)
    if parent is None:
        return [raw]
    return _read_with_parents(path.parent / parent, (*seen, path.resolve())) + [raw]


def load_config(path: str | Path | None, overrides: list[str] = (), base: DictConfig | None = None) -> DictConfig:
    """Read a YAML config, merge dotted ``key=value`` overrides, and validate it against RunConfig.

    Also checks what the schema cannot: the problem names a system, dtype and device are valid, and grids
    match the problem's dimension where it is known.
    """
    try:
        schema = OmegaConf.structured(RunConfig)
        layers = [schema]
        if base is not None:
            layers.append(base)
        if path is not None:
            layers += _read_with_parents(Path(path))
        layers.append(OmegaConf.from_dotlist(list(overrides)))
        cfg = OmegaConf.merge(*layers)
        OmegaConf.to_container(cfg, throw_on_missing=True)
    except OmegaConfBaseException as e:
        raise _key_error(e) from None
    if "system" not in cfg.problem:
        raise ConfigError("config key 'problem.system' is missing: name a system (see torchgc.systems.SYSTEMS)")
    if cfg.dtype not in ("float32", "float64"):
        raise ConfigError(f"config key 'dtype': must be float32 or float64, got {cfg.dtype!r}")
    try:
        torch.device(cfg.device)
    except RuntimeError:
        raise ConfigError(f"config key 'device': {cfg.device!r} is not a torch device (cpu, cuda, cuda:0)") from None
    for key in ("solver.centres", "solver.collocation_points", "evaluation.starts"):
        g = OmegaConf.select(cfg, key)
        if g is not None and not (len(g.low) == len(g.high) == len(g.grid)):
            raise ConfigError(f"config key {key!r}: low, high and grid must have the same length")
    if cfg.threads < 1:
        raise ConfigError(f"config key 'threads': must be >= 1, got {cfg.threads}")
    return cfg


def solver_settings(solver: DictConfig) -> SolverSettings:
    """The SolverSettings part of the solver block."""
    names = {f.name for f in dataclasses.fields(SolverSettings)}
    try:
        return SolverSettings(**{k: v for k, v in OmegaConf.to_container(solver).items() if k in names})
    except ValueError as e:
        raise ConfigError(f"config block 'solver': {e}") from None


def torch_dtype(cfg: DictConfig) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]


def device(cfg: DictConfig) -> torch.device:
    dev = torch.device(cfg.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config key 'device': {cfg.device!r} requested but CUDA is not available; use device=cpu")
    return dev
