"""Config values to tensors, checked where the maths needs it: shape, finiteness, symmetry, definiteness.

Each error is a ValueError whose message starts with the config key (``problem.Q``), says what was wrong
and what is expected.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

__all__ = ["matrix", "vector", "scalar", "ranged", "range_error", "check_ranges"]

# The cap on a weight's size: its square (the normal matrix) must stay a float, with room (1e300 overflows).
MAX_WEIGHT = 1e12


def ranged(
    default: Any,
    low: float | None = None,
    strict: bool = True,
    high: float | None = None,
    optional: bool = False,
    integer: bool = False,
) -> Any:
    """A dataclass field with its range as metadata, written once at the setting's definition: a finite number
    above ``low`` (at least, unless ``strict``; None: any), at most ``high``, a whole number where ``integer``,
    or None where ``optional``. ``check_ranges`` (an options class's ``__post_init__``, the config's loader)
    reads it."""
    import dataclasses

    rule = {"low": low, "strict": strict, "high": high, "optional": optional, "integer": integer}
    return dataclasses.field(default=default, metadata={"range": rule})


def range_error(value: Any, low=None, strict=True, high=None, optional=False, integer=False) -> str | None:
    """What is wrong with ``value`` under a ``ranged`` rule ("must be a finite number > 0, got -1"), or None."""
    if optional and value is None:
        return None
    kind = "a whole number" if integer else "a finite number"
    bad = isinstance(value, bool) or not isinstance(value, int if integer else (int, float))
    bad = bad or not math.isfinite(value)
    if not bad and low is not None:
        bad = value <= low if strict else value < low
    if bad or (high is not None and value > high):
        bounds = [] if low is None else [f"{'>' if strict else '>='} {low:g}"]
        bounds += [] if high is None else [f"<= {high:g}"]
        want = " ".join([kind, " and ".join(bounds), "or None" if optional else ""]).split()
        return f"must be {' '.join(want)}, got {value!r}"
    return None


def check_ranges(obj: Any) -> None:
    """ValueError "<Class>: <field> must be ..." for the first field of dataclass instance ``obj`` outside its
    ``ranged`` rule."""
    import dataclasses

    for f in dataclasses.fields(obj):
        rule = f.metadata.get("range")
        message = None if rule is None else range_error(getattr(obj, f.name), **rule)
        if message is not None:
            raise ValueError(f"{type(obj).__name__}: {f.name} {message}")


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "x".join("?" if s is None else str(s) for s in shape)


def _tensor(key: str, value: Any, what: str, dtype, device) -> Tensor:
    try:
        return torch.as_tensor(value, dtype=dtype, device=device)
    except (TypeError, ValueError, RuntimeError):
        raise ValueError(f"{key} must be {what} of numbers with rows of equal length, got {value!r}") from None


def matrix(
    key: str,
    value: Any,
    shape: tuple[int | None, int | None] = (None, None),
    dtype: torch.dtype = torch.float64,
    device: Any = "cpu",
    definite: str | None = None,
) -> Tensor:
    """``value`` as a 2-D tensor of ``shape`` (None: any size) with finite entries.

    ``definite="symmetric"`` requires a symmetric matrix, ``"positive"`` or ``"semidefinite"`` one with
    eigenvalues > 0 (>= 0) too: a cost weight, covariance or precision means a symmetric form, and the solver
    and the baselines would read a non-symmetric one differently.
    """
    t = _tensor(key, value, "a matrix", dtype, device)
    if t.ndim != 2 or any(s is not None and s != n for s, n in zip(shape, t.shape)):
        raise ValueError(f"{key} must be a {_shape_text(shape)} matrix, got shape {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{key} must have finite entries, got {t.tolist()}")
    if definite is None:
        return t
    if t.shape[0] != t.shape[1]:
        raise ValueError(f"{key} must be square, got shape {tuple(t.shape)}")
    if not torch.allclose(t, t.mT, rtol=1e-9, atol=0.0):
        raise ValueError(f"{key} must be symmetric (it weights a quadratic form x'Mx), got {t.tolist()}")
    if definite == "symmetric":
        return t
    eig = torch.linalg.eigvalsh(t.double())
    tol = 1e-12 * float(eig.abs().max()) if eig.numel() else 0.0
    if definite == "positive" and not bool((eig > tol).all()):
        raise ValueError(f"{key} must be positive definite, got eigenvalues {eig.tolist()}")
    if definite == "semidefinite" and not bool((eig >= -tol).all()):
        raise ValueError(
            f"{key} must be positive semidefinite (a penalty; negative eigenvalues reward moving away), "
            f"got eigenvalues {eig.tolist()}"
        )
    return t


def vector(key: str, value: Any, length: int | None = None, dtype=torch.float64, device: Any = "cpu") -> Tensor:
    """``value`` as a 1-D tensor of ``length`` entries (None: any, at least one), all finite."""
    t = _tensor(key, value, "a list", dtype, device)
    if t.ndim != 1 or (length is not None and t.shape[0] != length) or t.numel() == 0:
        want = f"{length} entries" if length is not None else "at least one entry"
        raise ValueError(f"{key} must be a list of {want}, got {value!r}")
    if not torch.isfinite(t).all():
        raise ValueError(f"{key} must have finite entries, got {value!r}")
    return t


def scalar(key: str, value: float, low: float | None = None, strict: bool = True) -> float:
    """A finite number, above ``low`` (``strict``) or at least ``low``."""
    if not math.isfinite(value):
        raise ValueError(f"{key} must be a finite number, got {value}")
    if low is not None and (value <= low if strict else value < low):
        raise ValueError(f"{key} must be {'>' if strict else '>='} {low:g}, got {value}")
    return value
