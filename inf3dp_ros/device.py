"""Compute device selection: CUDA when present, CPU otherwise. Never hard-code a device."""

from __future__ import annotations

import ctypes
import os
import sys

import torch

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_allocator_tuned: bool | None = None


def tune_host_allocator(mmap_threshold: int = 64 << 20, trim_threshold: int = 256 << 20) -> bool:
    """Keep glibc's heap from handing the training steps' activations back to the OS after every step.

    With glibc's defaults a freed block of a few MB at the top of the heap is returned to the kernel (trimmed),
    and the next step's allocation of the same size faults its pages in again, zeroed, at every step of a
    training loop (``tests/test_fields_siren.py`` counts the faults). Allocations below ``mmap_threshold`` come
    from the heap and up to ``trim_threshold`` of free memory stays mapped. Applied once per process, on Linux
    with glibc only, and not when the user set ``MALLOC_MMAP_THRESHOLD_`` or ``MALLOC_TRIM_THRESHOLD_``.
    Returns whether the setting is in effect."""
    global _allocator_tuned
    if _allocator_tuned is None:
        _allocator_tuned = False
        user_set = any(k in os.environ for k in ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"))
        if sys.platform.startswith("linux") and not user_set:
            try:
                libc = ctypes.CDLL("libc.so.6")
                _allocator_tuned = bool(libc.mallopt(_M_MMAP_THRESHOLD, int(mmap_threshold))) and bool(
                    libc.mallopt(_M_TRIM_THRESHOLD, int(trim_threshold)))
            except (OSError, AttributeError):  # not glibc (musl, ...): its defaults stay
                _allocator_tuned = False
    return _allocator_tuned


def pick_device(requested: str | None = None) -> torch.device:
    """Return the torch device to use.

    ``requested`` may be ``"cpu"``, ``"cuda"``, ``"cuda:N"`` or ``None``/``"auto"`` (CUDA when available).
    The environment variable ``INF3DP_DEVICE`` overrides ``"auto"``. A device this machine does not have
    raises :class:`~inf3dp_ros.errors.InputError` (see :func:`inf3dp_ros.validation.check_device`).
    Also applies :func:`tune_host_allocator` (once per process).
    """
    from .validation import check_device

    req = check_device(requested)
    tune_host_allocator()  # every stage starts here; CPU tensors (and CUDA's host side) gain either way
    if req == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(req)
