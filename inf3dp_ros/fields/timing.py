"""Per-phase time accounting of the training loops (wall and CPU seconds), for the stage's profile.

    timer = PhaseTimer()
    with timer("loss"):
        ...
    timer.as_dict()  # {"loss": {"wall_s": ..., "cpu_s": ..., "calls": ...}}

On a CUDA device the kernels run asynchronously: a phase's wall time is then the time until its last
synchronising call (``.item()``), so the profile attributes GPU time to the phase that waits for it.
"""

from __future__ import annotations

import time
from contextlib import contextmanager


class PhaseTimer:
    """Accumulated wall-clock and process CPU seconds per named phase."""

    def __init__(self):
        self._acc: dict[str, list[float]] = {}

    @contextmanager
    def __call__(self, name: str):
        w, c = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            a = self._acc.setdefault(name, [0.0, 0.0, 0])
            a[0] += time.perf_counter() - w
            a[1] += time.process_time() - c
            a[2] += 1

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"wall_s": round(v[0], 4), "cpu_s": round(v[1], 4), "calls": int(v[2])}
                for k, v in self._acc.items()}
