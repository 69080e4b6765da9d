"""Compute device selection: CUDA when present, CPU otherwise. Never hard-code a device."""

from __future__ import annotations

import os

import torch


def pick_device(requested: str | None = None) -> torch.device:
    """Return the torch device to use.

    ``requested`` may be ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``None``/``"auto"`` (CUDA when available).
    The environment variable ``INF3DP_DEVICE`` overrides ``"auto"``.
    """
    req = requested or os.environ.get("INF3DP_DEVICE") or "auto"
    if req == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(req)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise RuntimeError(f"device {req!r} requested but CUDA is not available")
    return dev
