"""Argument checks shared by the kernel wrappers: a wrong shape, dtype or device is a ValueError
naming the kernel and the argument, raised before any address reaches C++."""

from __future__ import annotations

import torch


def tensor(
    kernel: str,
    name: str,
    t,
    shape: tuple,
    dtype: torch.dtype,
    device: str,
    contiguous: bool = True,
) -> torch.Tensor:
    """``t`` made contiguous, after checking it is a tensor of ``dtype`` on ``device`` whose shape
    matches ``shape`` (``None`` entries match any size). Returns the contiguous tensor, which
    the caller must keep alive for as long as C++ reads its address; ``contiguous=False``
    returns ``t`` itself, for a kernel that reads it through its strides."""
    # every kernel call checks each argument: the cheapest test of each property first
    # (is_cpu, not a device object; is_contiguous, not a dispatched contiguous())
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{kernel}: {name} must be a tensor, got {type(t).__name__}")
    if not (t.is_cpu if device == "cpu" else t.device.type == device):
        raise ValueError(f"{kernel}: {name} must be on the {device}, got {t.device}")
    if t.dtype != dtype:
        raise ValueError(f"{kernel}: {name} must be {dtype}, got {t.dtype}")
    if len(shape) != t.dim() or any(s is not None and s != d for s, d in zip(shape, t.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{kernel}: {name} must have shape {want}, got {tuple(t.shape)}")
    return t.contiguous() if contiguous and not t.is_contiguous() else t


def kernel_input(t: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``t`` as a kernel reads it: contiguous ``dtype``, ``t`` itself when it is one already.
    For an autograd Function's forward and backward, which run without recording a graph: a
    ``detach`` there would only add an alias (an op a tensor, and a Function holds many)."""
    if t.dtype is dtype and t.is_contiguous():
        return t
    return t.detach().to(dtype).contiguous()
