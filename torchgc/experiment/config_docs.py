"""docs/CONFIG.md's key tables, made from the one-line docstring under each field of the config dataclasses
(``python benchmarks/report.py`` writes them between their markers; tests/test_generated_docs.py checks them).
"""

from __future__ import annotations

import dataclasses
import importlib
import typing
from typing import Any

from omegaconf import MISSING

from .._structured import list_item_type, optional_inner
from ..fit import FitOptions
from ..solver import SCHEMES
from ..systems import SYSTEMS, system_module
from .config import GridConfig, RunConfig, SolverConfig, field_docs
from .methods import METHODS

__all__ = ["keys_markdown", "block_markdown", "solver_keys_markdown", "config_markdown"]


def _yaml(value: Any) -> str:
    """A default as a config writes it (flow YAML)."""
    if dataclasses.is_dataclass(value):
        value = dataclasses.asdict(value)
    if value is None or isinstance(value, bool):
        return "null" if value is None else str(value).lower()
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_yaml(v)}" for k, v in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_yaml(v) for v in value) + "]"
    return repr(value) if isinstance(value, (int, float)) else str(value)


def _default(f: dataclasses.Field) -> str:
    if f.default is MISSING or (f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING):
        return "required"
    if dataclasses.is_dataclass(f.default_factory):  # a block at its own defaults: its table says them
        return ""
    return f"`{_yaml(f.default if f.default is not dataclasses.MISSING else f.default_factory())}`"


def keys_markdown(cls: type, key: str, title: str | None = None, names: list[str] | None = None) -> str:
    """docs/CONFIG.md's table of the keys ``key.<field>`` of dataclass ``cls`` (those in ``names``; default all):
    key, default and the field's one-line docstring, headed by ``title`` (default: the key) and the class.
    ValueError naming the field where a docstring is missing, so that the doc cannot lose a key's meaning."""
    docs = field_docs(cls)
    head = f"{title or f'`{key}`'} (`{cls.__module__}.{cls.__qualname__}`):"
    rows = []
    for f in dataclasses.fields(cls):
        if names is None or f.name in names:
            if not docs.get(f.name):
                raise ValueError(f"{cls.__module__}.{cls.__qualname__}.{f.name} has no one-line docstring")
            meaning = docs[f.name].replace("|", r"\|")  # a bar inside a cell would end it
            rows.append(f"| `{f.name}` | {_default(f)} | {meaning} |")
    if not rows:
        return f"{head} no keys.\n"
    return "\n".join([head, "", "| key | default | meaning |", "|---|---|---|", *rows]) + "\n"


def _nested(cls: type) -> dict[type, list[str]]:
    """The dataclasses the fields of ``cls`` hold, each with the key suffixes of its fields: ``.name``, or
    ``.name[i]`` for a list."""
    out: dict[type, list[str]] = {}
    for name, hint in typing.get_type_hints(cls).items():
        item, inner = list_item_type(hint), optional_inner(hint)[0]
        if item is not None:
            out.setdefault(item, []).append(f".{name}[i]")
        elif dataclasses.is_dataclass(inner):
            out.setdefault(inner, []).append(f".{name}")
    return out


def block_markdown(cls: type, key: str, title: str | None = None, seen: set[type] | None = None) -> str:
    """``keys_markdown`` of ``cls`` followed by the tables of the blocks its fields hold (recursively), each
    dataclass once in ``seen`` (a block documented earlier is named in its field's docstring instead)."""
    seen = set() if seen is None else seen
    seen.add(cls)
    parts = [keys_markdown(cls, key, title)]
    for inner, suffixes in _nested(cls).items():
        if inner not in seen:
            keys = ", ".join(f"`{key}{suffix}`" for suffix in suffixes)
            parts.append(block_markdown(inner, key + suffixes[0], keys, seen))
    return "\n".join(parts)


def solver_keys_markdown(seen: set[type] | None = None) -> str:
    """docs/CONFIG.md's generated solver section: SolverConfig's keys (and its blocks'), the keys every scheme
    reads (FitOptions) and each scheme's own, one line each from the fields' docstrings."""
    parts = [block_markdown(SolverConfig, "solver", "The block's own keys", seen)]
    parts.append(keys_markdown(FitOptions, "solver", "Every scheme's options"))
    common = {f.name for f in dataclasses.fields(FitOptions)}
    for name, scheme in SCHEMES.items():
        own = [f.name for f in dataclasses.fields(scheme.Options) if f.name not in common]
        parts.append(keys_markdown(scheme.Options, "solver", f"`solver.method: {name}` also reads", own))
    return "\n".join(parts)


def config_markdown() -> dict[str, str]:
    """Every generated section of docs/CONFIG.md by name, in the doc's order: the grid block, the top level,
    then RunConfig's blocks (``problem`` and ``methods`` one section per system and method), each dataclass's
    table once."""
    seen: set[type] = set()
    sections = {"grid keys": block_markdown(GridConfig, "grid", "A grid", seen)}
    sections["top-level keys"] = keys_markdown(RunConfig, "", "The top-level keys")
    for block, hint in typing.get_type_hints(RunConfig).items():
        if block == "problem":
            for name in SYSTEMS:
                title = f"`problem.system: {name}` reads"
                sections[f"problem keys of {name}"] = block_markdown(system_module(name).Config, "problem", title, seen)
        elif block == "methods":
            for name, module in METHODS.items():
                config = importlib.import_module(module).Config
                sections[f"methods.{name} keys"] = block_markdown(config, f"methods.{name}", seen=seen)
        elif block == "solver":
            sections["solver keys"] = solver_keys_markdown(seen)
        elif dataclasses.is_dataclass(hint):
            sections[f"{block} keys"] = block_markdown(hint, block, seen=seen)
    return sections
