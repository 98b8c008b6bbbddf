"""Export a feedback policy as a self-contained program: ``torch.export`` (.pt2) and, optionally, ONNX.

The exported program holds every tensor it needs (weights, centres, precision, q^{-1}, the constants of
b(x)) and the closed-form control law; it loads with torch alone:

    policy = torch.export.load("policy.pt2").module()
    u = policy(t, x)          # t: (B,), x: (B, d), both in the dtype of the export; u: (B, m)

The batch dimension is dynamic. The time index is computed with tensor operations (floor, clamp, long),
so it is not baked into the graph (``torch.jit.trace`` would bake it: docs/stack.md).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn
from torch.export import Dim

__all__ = ["export_policy", "export_onnx", "load_exported"]


def _examples(policy: nn.Module, state_dim: int, dtype: torch.dtype, device) -> tuple[Tensor, Tensor]:
    # Export with a batch of 2 or more: a batch of 1 specialises the dimension (the result still accepts 1).
    t = torch.linspace(0.0, policy.horizon, 3, dtype=dtype, device=device)
    return t, torch.zeros(3, state_dim, dtype=dtype, device=device)


def export_policy(policy: nn.Module, path: str | Path, state_dim: int) -> Path:
    """Write ``policy`` (a FeedbackPolicy) as a torch.export program with a dynamic batch; returns the path."""
    buffer = next(iter(policy.buffers()))
    batch = Dim("batch", min=1)
    policy.eval()
    program = torch.export.export(
        policy,
        _examples(policy, state_dim, buffer.dtype, buffer.device),
        dynamic_shapes={"t": {0: batch}, "x": {0: batch}},
    )
    path = Path(path)
    torch.export.save(program, path)
    return path


def load_exported(path: str | Path) -> nn.Module:
    """The callable module of an exported program: ``module(t, x) -> u``."""
    return torch.export.load(str(path)).module()


def export_onnx(policy: nn.Module, path: str | Path, state_dim: int) -> Path:
    """Write ``policy`` as one ONNX file with a dynamic batch (needs the ``onnx`` extra)."""
    try:
        import onnx  # noqa: F401
        import onnxscript  # noqa: F401
    except ImportError as e:
        raise ImportError(
            "export.onnx needs the onnx extra: pip install -e '.[onnx]' (onnx, onnxscript, onnxruntime)"
        ) from e
    buffer = next(iter(policy.buffers()))
    batch = Dim("batch", min=1)
    path = Path(path)
    policy.eval()
    torch.onnx.export(
        policy,
        _examples(policy, state_dim, buffer.dtype, buffer.device),
        str(path),
        dynamo=True,
        external_data=False,
        input_names=["t", "x"],
        output_names=["u"],
        verbose=False,
        dynamic_shapes={"t": {0: batch}, "x": {0: batch}},
    )
    return path
