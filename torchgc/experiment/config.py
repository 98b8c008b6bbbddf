"""The run configuration: a typed schema (OmegaConf structured configs) and its loading.

A config file may start from another with ``extends: other.yaml`` (a path relative to it); its own keys
then override the other's (lists are replaced, not merged).

Every key is documented in docs/CONFIG.md, whose key tables are made from the one-line docstring under each
field (torchgc.experiment.config_docs). A typo or a wrong type fails with the full key path, e.g.
``Key 'gird' not in 'GridConfig' ... full_key: solver.centres.gird``. The solver block holds SolverConfig's keys
and the options of the scheme its ``method`` names (``torchgc.solver.SCHEMES[method].Options``); a key that
scheme does not read is an error naming it.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import functools
import inspect
import re
import textwrap
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

import torch
import yaml
from omegaconf import MISSING, DictConfig, ListConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .._checks import range_error, ranged
from .._structured import SchemaError, check_shape
from ..baselines.ilqr import ILQRSettings
from ..characteristics import CharacteristicsSettings
from ..fit import FitOptions
from ..refine import RefineSettings
from ..solver import SCHEMES

__all__ = [
    "ConfigError",
    "GridConfig",
    "SolverConfig",
    "EvaluationConfig",
    "RunConfig",
    "load_config",
    "solver_options",
    "own_method",
    "copied_fields",
    "field_docs",
]


class ConfigError(ValueError):
    """The config is invalid; the message names the key."""


@dataclass
class GridConfig:
    """``meshgrid(linspace(low_i, high_i, grid_i))`` flattened row-major (docs/scenarios.md conventions)."""

    low: list[float] = MISSING
    """the lower corner, one finite entry per state dimension"""
    high: list[float] = MISSING
    """the upper corner, one finite entry per state dimension"""
    grid: list[int] = MISSING
    """points per axis, whole counts >= 1"""


@dataclass
class RefineConfig:
    """The keys of `solver.refine` (torchgc.refine): optimal trajectories from data starts, compared by return,
    and the global policy made from them. One line under each field documents it in docs/CONFIG.md."""

    policy: str = "library"
    """the exported policy: `library` (the nearest kept trajectory, tracked with its gains) or `gradient` (the
    mixture refitted per step to the trajectories' costates)"""
    data_per_feature: float = 1.5
    """data starts (a cell-centred grid over the collocation box, never an evaluation start) per basis feature"""
    data_grid: Optional[list[int]] = None  # noqa: UP045
    """the data starts' counts per axis instead (the same cell-centred grid); `null`: data_per_feature, in the
    proportions of solver.centres.grid"""
    neighbours: Optional[int] = None  # noqa: UP045
    """the exchange's neighbours of a data start, its this many nearest; `null`: 3^d - 1"""
    max_sweeps: int = 50
    """the most exchange sweeps (it stops earlier when no start improves)"""
    improvement: float = 1.0e-6
    """an exchange counts when it raises a start's return by more than this times 1 + |return|"""
    max_iterations: int = 100
    """iLQR's most iterations per optimisation"""
    round_iterations: int = 8
    """the most iLQR iterations per start in one round; a start still running goes on in the next round's batch"""
    tolerance: float = 1.0e-6
    """iLQR's convergence tolerance, relative to 1 + |cost|"""
    ridge: float = 1.0e-10
    """the gradient refit's Tikhonov weight, relative to the mean diagonal of each step's normal matrix"""
    also_from_zero: bool = False
    """iLQR from zero controls too, beside the backward pass's warm start (zero alone where there is none)"""
    max_rows: int = 8192
    """the most trajectories the exchange simulates at once"""
    ray_tasks: Optional[int] = None  # noqa: UP045
    """split each iLQR batch of data starts into this many Ray tasks of `threads` CPUs (experiment.tasks.map_runs,
    a local instance or the cluster of `train.py --ray-address`), with the same trajectories; in this process
    when Ray is not installed; `null`: one batch here"""


@dataclass
class SolverConfig:
    """The solver block's own keys: the scheme, the geometry of its basis and what is applied around the solve.
    The options of the scheme ``method`` names sit beside them (``solver_schema``). One line under each field
    documents it in docs/CONFIG.md (torchgc.experiment.config_docs)."""

    method: str = "clamped"
    """the scheme of the backward pass, a key of `torchgc.solver.SCHEMES`: `clamped`, `rusanov`, `value_collocation`,
    `value_collocation_derivatives` (README, "Use")"""
    centres: GridConfig = MISSING
    """grid of kernel centres mu"""
    collocation_points: Optional[GridConfig] = None  # noqa: UP045 (OmegaConf needs Optional)
    """grid of collocation points; `null`: the centres"""
    precision: list[list[float]] = MISSING
    """kernel precision S (the paper's sigma), d x d symmetric positive definite"""
    truncation: float = 0.0
    """compact support: a kernel is dropped where its weight exp(-(x-mu)'S(x-mu)) is below this (needs grid centres; 0:
    the dense basis)"""
    resolutions: Optional[list[int]] = None  # noqa: UP045
    """list of n >= 2: also solve with n x ... x n centres (= collocation points) and report each (`metrics.json`
    `resolutions`)"""
    resolutions_scale_precision: bool = True
    """in that ladder, scale S with the squared grid density (constant width / spacing)"""
    # Applied around the solve (build.solve_config): a problem transformation and a policy option.
    reward_smoothing: Optional[list[float]] = None  # noqa: UP045
    """standard deviations (one per state dimension, or one for all) of a Gaussian filter of the state reward for the
    solve only (`torchgc.smoothed`)"""
    reward_smoothing_nodes: int = 3
    """Gauss-Hermite nodes per dimension of that filter"""
    clamp_to_domain: bool = False
    """the policy evaluates its model at x clamped to the collocation points' box (`MixturePolicy.clamp_to`)"""
    refine: Optional[RefineConfig] = None  # noqa: UP045
    """refinement by optimal characteristics after the backward pass (`solver.refine` below); `null`: off"""
    backward_pass: bool = True
    """`false`: no backward pass, where it diverges or costs too much (needs solver.refine, which then starts from
    zero controls over the collocation box)"""


@functools.cache
def solver_schema(method: str) -> type:
    """The solver block's schema under ``solver.method: method``: SolverConfig's keys and the fields of the
    scheme's options (one source of truth for their names, types and defaults)."""
    return dataclasses.make_dataclass("SolverConfig", copied_fields(SCHEMES[method].Options), bases=(SolverConfig,))


def copied_fields(*classes: type) -> list[tuple[str, Any, dataclasses.Field]]:
    """The fields of dataclasses ``classes`` as ``dataclasses.make_dataclass`` specs, so that a schema made of
    them keeps one source for their names, types and defaults; each carries its docstring as the metadata
    ``doc`` (``field_docs`` reads it: a made class has no source)."""
    specs = []
    for cls in classes:
        hints, docs = typing.get_type_hints(cls), field_docs(cls)
        for f in dataclasses.fields(cls):
            metadata = {**f.metadata, "doc": docs.get(f.name, "")}
            specs.append(
                (f.name, hints[f.name], field(default=f.default, default_factory=f.default_factory, metadata=metadata))
            )
    return specs


@dataclass
class EvaluationConfig:
    """The keys of `evaluation`: where every method is rolled out and how often."""

    starts: GridConfig = MISSING
    """grid of start states; the average reward is the mean over it"""
    samples: int = ranged(64, 1, strict=False, integer=True)
    """Monte-Carlo draws per start for a stochastic problem (ignored otherwise); >= 1"""
    seed: int = ranged(0, 0, strict=False, integer=True)
    """seed of the Brownian increments"""


@dataclass
class ExportConfig:
    """The keys of `export`: policy files written beside the run's own."""

    onnx: bool = False
    """also write `policy.onnx` (needs the `onnx` extra)"""


@dataclass
class RunConfig:
    """The top level of a run's config."""

    name: str = "run"
    """run name, a plain name (letters, digits, `.`, `_`, `-`); the run directory is `runs/<name>-<timestamp>`
    unless `--run-dir` is given (paths go there)"""
    seed: int = ranged(0, 0, strict=False, integer=True)
    """torch seed"""
    device: str = "cpu"
    """`cpu`, `cuda`, `cuda:0`, ...; everything (problem, basis, rollout) lives there"""
    dtype: str = "float64"
    """`float64` or `float32`"""
    threads: int = ranged(1, 1, strict=False, integer=True)
    """torch CPU threads (small tensors run faster on one thread)"""
    max_memory_gb: Optional[float] = ranged(None, 0.0, optional=True)  # noqa: UP045
    """the cap on what the run is estimated to allocate (the solve's design and normal matrix, trajectories, the
    DP grid, potential-field chunks, obstacle bumps), checked from the config's sizes before any work (bounds.py);
    `null`: 0.8 x this machine's memory"""
    max_steps: int = ranged(10_000_000, 1, strict=False, integer=True)
    """the most time steps `problem.horizon / problem.dt` a run may take"""
    figures: bool = True
    """draw the run's figures (PNGs in the run directory, tensorboard images); `false` skips them, for sweeps of
    many runs"""
    problem: dict[str, Any] = MISSING
    """the system and its parameters (`problem` below)"""
    solver: SolverConfig = field(default_factory=SolverConfig)
    """the backward pass (`solver` below)"""
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    """the start grid and Monte-Carlo draws (`evaluation` below)"""
    methods: dict[str, Any] = field(default_factory=dict)
    """further methods to evaluate beside the solver, `name: {options}` (`methods` below)"""
    export: ExportConfig = field(default_factory=ExportConfig)
    """exported policy files (`export` below)"""


def _key_error(e: OmegaConfBaseException) -> ConfigError:
    key = getattr(e, "full_key", None)
    msg = str(e).split("\n")[0]
    return ConfigError(f"config key {key!r}: {msg}" if key else f"config: {msg}")


def _check_layer(layer: DictConfig | dict, schema: type = None, key: str = "") -> None:
    """A layer (a file, an override) checked against the schema's container shapes before it is merged: a
    mapping where a list or a number belongs, or the reverse, is a ConfigError naming the full key and what it
    expects, never OmegaConf's merge error."""
    value = OmegaConf.to_container(layer, resolve=False) if isinstance(layer, (DictConfig, ListConfig)) else layer
    try:
        check_shape(value, schema or RunConfig, key)
    except SchemaError as e:
        raise ConfigError(f"config key {e.key!r}: {e.message}") from None


def _read_with_parents(path: Path, seen: tuple[Path, ...] = ()) -> list[DictConfig]:
    """The YAML at ``path`` preceded by the file its ``extends:`` key names (relative to it), recursively."""
    if path.is_dir():
        raise ConfigError(f"config file {path} is a directory; pass a YAML file such as configs/lqr.yaml")
    if not path.is_file():
        raise ConfigError(f"config file {path} does not exist")
    if path.resolve() in seen:
        raise ConfigError(f"config file {path}: 'extends' forms a cycle")
    try:
        raw = OmegaConf.load(path)
    except yaml.YAMLError as e:
        where = getattr(e, "problem_mark", None)
        line = f" at line {where.line + 1}, column {where.column + 1}" if where is not None else ""
        raise ConfigError(f"config file {path}: not valid YAML{line}: {getattr(e, 'problem', None) or e}") from None
    except (OmegaConfBaseException, UnicodeDecodeError) as e:
        raise ConfigError(f"config file {path}: {str(e).splitlines()[0]}") from None
    if not isinstance(raw, DictConfig):
        raise ConfigError(f"config file {path}: the top level must be a mapping of keys (name:, problem:, ...)")
    parent = raw.pop("extends", None)
    if parent is None:
        return [raw]
    if not isinstance(parent, str):
        raise ConfigError(f"config key 'extends' in {path}: must be a file path, got {parent!r}")
    return _read_with_parents(path.parent / parent, (*seen, path.resolve())) + [raw]


def _empties_a_mapping(cfg: DictConfig, key: str, value: str) -> bool:
    """Whether the override key={} empties a free mapping of cfg (methods, methods.NAME, problem), where a merge
    would keep its entries. A key that is new, or inside a list, is left to the merge (and its errors); a
    settings block or a value is an error."""
    if value.strip() != "{}":
        return False
    parts = key.split(".")
    prefixes = [".".join(parts[: i + 1]) for i in range(len(parts))]
    nodes = [OmegaConf.select(cfg, p, throw_on_resolution_failure=False) for p in prefixes]
    if nodes[-1] is None or any(isinstance(n, ListConfig) for n in nodes[:-1]):
        return False
    if not OmegaConf.is_dict(nodes[-1]) or OmegaConf.get_type(nodes[-1]) is not dict:
        raise ConfigError(
            f"config key {key!r}: key={{}} empties a free mapping only (methods, methods.NAME, problem); set this "
            "key's own entries instead"
        )
    return True


def load_config(path: str | Path | None, overrides: list[str] = (), base: DictConfig | None = None) -> DictConfig:
    """Read a YAML config, merge dotted ``key=value`` overrides, and validate it against RunConfig.

    Also checks what the schema cannot: the problem names a system, dtype and device are valid, and grids
    match the problem's dimension where it is known.
    """
    for item in overrides:
        key = item.split("=", 1)[0].strip()
        if "=" not in item or not key:
            raise ConfigError(
                f"override {item!r} is not key=value: write e.g. solver.ridge=1e-10 (key=null to unset a key)"
            )
    try:
        schema = OmegaConf.structured(RunConfig)
        OmegaConf.set_struct(schema.solver, False)  # the scheme's options join it below (_typed_solver)
        layers = [schema]
        if base is not None:
            layers.append(base)
        if path is not None:
            layers += _read_with_parents(Path(path))
        for layer in layers[1:]:
            _check_layer(layer)
        cfg = OmegaConf.merge(*layers)
        for item in overrides:
            key = item.split("=", 1)[0].strip()
            try:
                if _empties_a_mapping(cfg, key, item.split("=", 1)[1]):
                    OmegaConf.update(cfg, key, {}, merge=False)
                    continue
                layer = OmegaConf.from_dotlist([item])
                _check_layer(layer)
                cfg = OmegaConf.merge(cfg, layer)
            except yaml.YAMLError as e:
                problem = getattr(e, "problem", None) or str(e).splitlines()[0]
                raise ConfigError(f"config key {key!r}: the override's value is not valid YAML ({problem})") from None
            except TypeError:  # e.g. "list[0].key=v": OmegaConf cannot merge a mapping into a list
                raise ConfigError(
                    f"config key {key!r}: an override cannot set an entry inside a list; set the whole list, "
                    "e.g. problem.obstacles=[{start: [1, 2], alpha: 10, covariance: [[1, 0], [0, 1]]}]"
                ) from None
        cfg.solver = _typed_solver(cfg.solver)
        OmegaConf.to_container(cfg, throw_on_missing=True)
    except OmegaConfBaseException as e:
        raise _key_error(e) from None
    if not isinstance(cfg.problem, DictConfig):
        raise ConfigError(f"config key 'problem': must be a mapping (system: ..., and its keys), got {cfg.problem!r}")
    if "system" not in cfg.problem:
        raise ConfigError("config key 'problem.system' is missing: name a system (see torchgc.systems.SYSTEMS)")
    if not isinstance(cfg.problem.system, str):
        raise ConfigError(
            f"config key 'problem.system': expects a system name (a string, see torchgc.systems.SYSTEMS), got "
            f"{OmegaConf.to_container(cfg.problem)['system']!r}"
        )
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
    _check_ranges(cfg)
    return cfg


# The blocks whose numeric fields carry their ranges (``ranged``; the solver's are its scheme's options').
_RANGED = {"": RunConfig, "evaluation.": EvaluationConfig}


def _check_ranges(cfg: DictConfig) -> None:
    """Every ``ranged`` field of the run's own blocks within its range; ConfigError naming the key."""
    for prefix, schema in _RANGED.items():
        for f in dataclasses.fields(schema):
            rule = f.metadata.get("range")
            key = f"{prefix}{f.name}"
            message = None if rule is None else range_error(OmegaConf.select(cfg, key), **rule)
            if message is not None:  # in the config's words: null, not None
                raise ConfigError(f"config key {key!r}: {message.replace(' or None,', ' or null,')}")


def _typed_solver(solver: DictConfig) -> DictConfig:
    """The solver block checked against ``solver_schema`` of its method: a key the scheme does not read, a typo
    or a wrong type is a ConfigError naming ``solver.<key>``."""
    method = solver.method
    if method not in SCHEMES:
        raise ConfigError(f"config key 'solver.method': unknown {method!r}; known: {', '.join(SCHEMES)}")
    schema = solver_schema(method)
    known = [f.name for f in dataclasses.fields(schema)]
    for key in solver:
        if key not in known:
            options = [f.name for f in dataclasses.fields(SCHEMES[method].Options)]
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" Did you mean: {close[0]!r}?" if close else ""
            raise ConfigError(
                f"config key 'solver.{key}': solver.method {method!r} does not read it (its options: "
                f"{', '.join(options)}).{hint}"
            )
    _check_layer(solver, schema, "solver")
    try:
        return OmegaConf.merge(OmegaConf.structured(schema), OmegaConf.to_container(solver))
    except OmegaConfBaseException as e:
        key = getattr(e, "full_key", None)
        raise ConfigError(f"config key 'solver.{key}': {str(e).splitlines()[0]}" if key else f"config: {e}") from None


def settings_error(e: ValueError, fields: list[str], block: str) -> ConfigError:
    """A settings dataclass' ValueError as a ConfigError naming ``block.<field>``, the first field it names."""
    message = str(e)
    named = sorted((message.find(f), f) for f in fields if re.search(rf"\b{f}\b", message))
    return ConfigError(f"config key '{block}.{named[0][1]}': {message}" if named else f"config block {block!r}: {e}")


def solver_options(solver: DictConfig) -> FitOptions:
    """The options of the scheme the solver block names; ConfigError naming the key ``solver.<field>``."""
    options = SCHEMES[solver.method].Options
    names = [f.name for f in dataclasses.fields(options)]
    values = OmegaConf.to_container(solver, resolve=True)
    try:
        return options(**{name: values[name] for name in names})
    except ValueError as e:
        raise settings_error(e, names, "solver") from None


def refine_settings(solver: DictConfig) -> RefineSettings | None:
    """The refinement stage's settings from ``solver.refine`` (None when it is off); ConfigError naming the key."""
    r = solver.refine
    if r is None:
        return None
    if r.ray_tasks is not None and r.ray_tasks < 1:
        raise ConfigError(f"config key 'solver.refine.ray_tasks': must be >= 1 or null, got {r.ray_tasks}")
    try:
        ilqr = ILQRSettings(max_iterations=r.max_iterations, tolerance=r.tolerance)
        characteristics = CharacteristicsSettings(
            data_per_feature=r.data_per_feature,
            data_grid=None if r.data_grid is None else tuple(r.data_grid),
            neighbours=r.neighbours,
            max_sweeps=r.max_sweeps,
            improvement=r.improvement,
            max_rows=r.max_rows,
            round_iterations=r.round_iterations,
            tasks=1 if r.ray_tasks is None else r.ray_tasks,
            ilqr=ilqr,
        )
        return RefineSettings(
            policy=r.policy, ridge=r.ridge, also_from_zero=r.also_from_zero, characteristics=characteristics
        )
    except ValueError as e:
        names = [f.name for f in dataclasses.fields(RefineConfig)]
        raise settings_error(e, names, "solver.refine") from None


def own_method(cfg: DictConfig) -> str:
    """The key of the run's own results (metrics.json's ``methods``): the collocation method of its scheme,
    ``gradient_collocation`` for the clamped and Rusanov schemes."""
    return SCHEMES[cfg.solver.method].method


def torch_dtype(cfg: DictConfig) -> torch.dtype:
    return {"float32": torch.float32, "float64": torch.float64}[cfg.dtype]


def device(cfg: DictConfig) -> torch.device:
    dev = torch.device(cfg.device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"config key 'device': {cfg.device!r} requested but CUDA is not available; use device=cpu")
    return dev


# ---- docs/CONFIG.md's key tables, from the dataclasses' field docstrings ------------------------------------


def field_docs(cls: type) -> dict[str, str]:
    """The one-line docstring under each field of dataclass ``cls`` and of its bases (or a copied field's
    metadata ``doc``, ``copied_fields``), by field name."""
    docs = {f.name: f.metadata["doc"] for f in dataclasses.fields(cls) if f.metadata.get("doc")}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass.__module__ == "types":
            continue
        try:
            body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        except (OSError, TypeError, IndexError):
            continue
        for node, after in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(after.value.value.split())
    return docs
