"""Export a feedback policy as a self-contained program: ``torch.export`` (.pt2) and, optionally, ONNX.

The exported program holds every tensor it needs (weights, centres, precision, q^{-1}, the constants of
b(x)) and the closed-form control law; it loads with torch alone:

    policy = torch.export.load("policy.pt2").module()
    u = policy(t, x)          # t: (B,), x: (B, d), both in the dtype of the export; u: (B, m)

The batch dimension is dynamic. The time index is computed with tensor operations (floor, clamp, long),
so it is not baked into the graph (``torch.jit.trace`` would bake it: docs/stack.md).

The program checks its inputs: t of shape (B,) and x of shape (B, d), both in the export's dtype, else a
RuntimeError saying which and what is expected (``CheckedInputs``).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import torch
from torch import Tensor, nn
from torch.export import Dim

__all__ = ["CheckedInputs", "export_policy", "export_onnx", "load_exported"]


def _ones_bytes(v: Tensor) -> Tensor:
    """The bytes of the number 1 in v's dtype, zero-padded to 16: (16,) uint8, the same for two tensors exactly
    when their dtypes are the same (integer and bool tensors sum to int64, so they differ from every float)."""
    one = (v.reshape(-1)[:0].sum() + 1).reshape(1).view(torch.uint8)
    return torch.cat([one, one.new_zeros(16)])[:16]


def _has_ndim(v: Tensor, ndim: int) -> Tensor:
    """True (a bool tensor) when v has ``ndim`` dimensions: the empty v[:0] summed over its last dimension
    ``ndim`` times is a scalar, one element, only then (a (B, 1) t leaves an empty (0,) tensor)."""
    rest = v[:0]
    for _ in range(ndim):
        rest = rest.sum(-1)
    return torch.ones_like(rest, dtype=torch.int64).sum() == 1


class CheckedInputs(nn.Module):
    """A policy behind checks of its inputs that survive ``torch.export``: t (B,) and x (B, d) in its dtype.

    torch.export runs Python on tensor metadata (``t.ndim``, ``x.dtype``) once, while tracing, so the policy's
    own checks are not in the program, and its guards check only the sizes of dimensions (x's width, equal
    batches). What a program keeps is operations on tensor data: each check computes its fact about the
    metadata as a tensor and asserts it with ``torch._assert_async``, whose message is the RuntimeError's. The
    facts are moved to the CPU first, where the assertion is synchronous (on CUDA it would be a device assert).
    """

    def __init__(self, policy: nn.Module):
        super().__init__()
        self.policy = policy
        self.dtype = policy.control_cost.dtype
        # a copy: the slice alone would share a larger storage, which torch.export.save warns about
        self.register_buffer("dtype_bytes", _ones_bytes(policy.control_cost).cpu().clone())

    def forward(self, t: Tensor, x: Tensor) -> Tensor:
        for name, v, ndim, shape in (("t", t, 1, "(B,)"), ("x", x, 2, "(B, d)")):
            torch._assert_async(
                _has_ndim(v, ndim).cpu(), f"exported policy: {name} must have shape {shape} (B states, one time each)"
            )
            torch._assert_async(
                (_ones_bytes(v).cpu() == self.dtype_bytes).all(),
                f"exported policy: {name} must be {self.dtype}, the policy's dtype; pass {name}.to({self.dtype})",
            )
        return self.policy(t, x)


def _examples(policy: nn.Module, state_dim: int, dtype: torch.dtype, device) -> tuple[Tensor, Tensor]:
    # Export with a batch of 2 or more: a batch of 1 specialises the dimension (the result still accepts 1).
    t = torch.linspace(0.0, policy.horizon, 3, dtype=dtype, device=device)
    return t, torch.zeros(3, state_dim, dtype=dtype, device=device)


def export_policy(policy: nn.Module, path: str | Path, state_dim: int) -> Path:
    """Write ``policy`` (a FeedbackPolicy) as a torch.export program with a dynamic batch that checks its inputs
    (``CheckedInputs``); returns the path."""
    q = policy.control_cost
    batch = Dim("batch", min=1)
    policy.eval()
    program = torch.export.export(
        CheckedInputs(policy),
        _examples(policy, state_dim, q.dtype, q.device),
        dynamic_shapes={"t": {0: batch}, "x": {0: batch}},
    )
    path = Path(path)
    torch.export.save(program, path)
    return path


def load_exported(path: str | Path) -> nn.Module:
    """The callable module of an exported program: ``module(t, x) -> u``.

    A missing, truncated or foreign file raises ValueError naming it (checked as a zip archive first:
    torch.export.load logs a traceback before it fails).
    """
    path = Path(path)
    if not path.is_file() or not zipfile.is_zipfile(path):
        raise ValueError(f"load_exported: {path} is missing, truncated or not a torch.export program (.pt2)")
    try:
        return torch.export.load(str(path)).module()
    except Exception as e:  # torch raises RuntimeError, KeyError or zip errors for a damaged archive
        raise ValueError(
            f"load_exported: cannot read {path} ({type(e).__name__}: {e}); export the policy again"
        ) from None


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
