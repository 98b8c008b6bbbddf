"""Plain mappings checked against a dataclass schema (OmegaConf structured configs), errors with the full key.

OmegaConf reports a typo inside a list of dataclasses (``obstacles[0].alpah``) with the key relative to the
list entry (``alpah``), so entries of such lists are checked one by one under their own ``key[i]`` prefix.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

__all__ = ["SchemaError", "to_dataclass"]


class SchemaError(ValueError):
    """A mapping does not fit its schema; ``key`` is the full dotted key of the offending entry."""

    def __init__(self, key: str, message: str):
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


def _list_item_type(hint: Any) -> type | None:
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
        item = _list_item_type(hints[f.name])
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
    _check_list_items(schema, fields, prefix)
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), fields))
    except OmegaConfBaseException as e:
        inner = getattr(e, "full_key", None)
        message = (getattr(e, "msg", None) or str(e)).split("\n")[0]
        raise SchemaError(f"{prefix}{inner}" if inner else key, message) from None
