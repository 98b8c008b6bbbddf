"""Plain mappings checked against a dataclass schema (OmegaConf structured configs), errors with the full key.

OmegaConf reports a typo inside a list of dataclasses (``obstacles[0].alpah``) with the key relative to the
list entry (``alpah``), so entries of such lists are checked one by one under their own ``key[i]`` prefix.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = ["SchemaError", "to_dataclass", "check_shape", "expects"]


class SchemaError(ValueError):
    """A mapping does not fit its schema; ``key`` is the full dotted key of the offending entry."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


_SCALARS = {float: "a number", int: "a whole number", str: "a string", bool: "true or false"}


def optional_inner(hint: Any) -> tuple[Any, bool]:
    """(the hint without None, whether None is allowed)."""
    args = typing.get_args(hint)
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and type(None) in args:
        rest = [a for a in args if a is not type(None)]
        return (rest[0] if len(rest) == 1 else Any), True
    return hint, False


def expects(hint: Any) -> str:
    """What a value of type ``hint`` is, in words: "a list of 2-D rows" style, for messages."""
    hint, optional = optional_inner(hint)
    tail = " (or null)" if optional else ""
    origin = typing.get_origin(hint)
    if dataclasses.is_dataclass(hint):
        return f"a mapping of {hint.__name__} keys{tail}"
    if origin is list:
        (item,) = typing.get_args(hint) or (Any,)
        inner = expects(item).removeprefix("a ").removesuffix(" (or null)")
        head, sep, rest = inner.partition(" of ")
        plural = head if head.endswith("s") or " " in head and not sep else f"{head}s"
        if not sep and " " in head:  # "whole number" -> "whole numbers", "true or false" stays
            plural = head if head.endswith(("s", "false")) else f"{head}s"
        return f"a list of {plural}{sep}{rest}{tail}"
    if origin is dict or hint is dict:
        return f"a mapping{tail}"
    return _SCALARS.get(hint, "a value") + tail


def check_shape(value: Any, hint: Any, key: str) -> None:
    """SchemaError naming ``key`` (and the entry within) where ``value``'s containers do not fit ``hint``: a
    mapping where a list or a number belongs, a list where a mapping or a number belongs. Values inside are
    left to the schema's own checks; "${...}" interpolations and unknown keys too."""
    hint, optional = optional_inner(hint)
    if value is None or value == "???" or (isinstance(value, str) and value.startswith("${")):
        return
    origin = typing.get_origin(hint)
    wanted = expects(hint) + (" or null" if optional else "")

    def refuse() -> None:
        shown = "a mapping" if isinstance(value, dict) else "a list" if isinstance(value, list) else repr(value)
        raise SchemaError(key, f"expects {wanted}, got {shown}")

    if dataclasses.is_dataclass(hint):
        if not isinstance(value, dict):
            refuse()
        hints = typing.get_type_hints(hint)
        for name, item in value.items():
            if name in hints:
                check_shape(item, hints[name], f"{key}.{name}" if key else str(name))
    elif origin is list:
        if not isinstance(value, list):
            refuse()
        (item,) = typing.get_args(hint) or (Any,)
        for i, entry in enumerate(value):
            check_shape(entry, item, f"{key}[{i}]")
    elif origin is dict or hint is dict:
        if not isinstance(value, dict):
            refuse()
    elif hint in _SCALARS and isinstance(value, (dict, list)):
        refuse()


def list_item_type(hint: Any) -> type | None:
    """The dataclass T of a ``list[T]`` or ``list[T] | None`` hint, else None."""
    for h in (hint, *typing.get_args(hint)):
        if typing.get_origin(h) is list:
            (item,) = typing.get_args(h) or (None,)
            if dataclasses.is_dataclass(item):
                return item
    return None


def _check_list_items(schema: type, fields: dict[str, Any], prefix: str) -> None:
    hints = typing.get_type_hints(schema)
    for f in dataclasses.fields(schema):
        item = list_item_type(hints[f.name])
        value = fields.get(f.name)
        if item is None or not isinstance(value, (list, tuple)):
            continue
        for i, entry in enumerate(value):
            key = f"{prefix}{f.name}[{i}]"
            if not isinstance(entry, dict):
                raise SchemaError(key, f"must be a mapping of {item.__name__} fields, got {entry!r}")
            to_dataclass(item, entry, key)


def to_dataclass(schema: type, fields: dict[str, Any], key: str) -> Any:
    """``schema`` (a dataclass) filled from the mapping ``fields``; raises SchemaError naming the full key
    ``key.<field>...`` on a typo, a wrong type or a missing value (one line, with OmegaConf's suggestion)."""
    prefix = f"{key}." if key else ""
    if not isinstance(fields, dict):
        raise SchemaError(key, f"must be a mapping of {schema.__name__} fields, got {fields!r}")
    hints = typing.get_type_hints(schema)
    for name, value in fields.items():
        if name in hints:
            check_shape(value, hints[name], f"{prefix}{name}")
    _check_list_items(schema, fields, prefix)
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), fields))
    except OmegaConfBaseException as e:
        inner = getattr(e, "full_key", None)
        message = (getattr(e, "msg", None) or str(e)).split("\n")[0]
        raise SchemaError(f"{prefix}{inner}" if inner else key, message) from None
