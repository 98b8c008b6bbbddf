"""Config values to tensors, checked where the maths needs it: shape, finiteness, symmetry, definiteness.

Each error is a ValueError whose message starts with the config key (``problem.Q``), says what was wrong
and what is expected.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

__all__ = ["matrix", "vector", "scalar"]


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
