"""Compute device selection: CUDA when present, CPU otherwise. Never hard-code a device."""

from __future__ import annotations

import torch


def pick_device(requested: str | None = None) -> torch.device:
    """Return the torch device to use.

    ``requested`` may be ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``None``/``"auto"`` (CUDA when available).
    The environment variable ``INF3DP_DEVICE`` overrides ``"auto"``. A device this machine does not have
    raises :class:`~inf3dp_ros.errors.InputError` (see :func:`inf3dp_ros.validation.check_device`).
    """
    from .validation import check_device

    req = check_device(requested)
    if req == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(req)
