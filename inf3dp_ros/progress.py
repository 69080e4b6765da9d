"""Progress reporting and cooperative cancellation shared by every long-running stage.

A stage takes a :class:`Progress` object. It calls :meth:`Progress.stage` when a stage begins and
:meth:`Progress.update` as it advances; :meth:`Progress.update` raises :class:`~inf3dp_ros.errors.Cancelled`
once :meth:`Progress.cancel` was called (from a signal handler, a ROS service, another thread).

The CLI uses :class:`TqdmProgress` (one progress bar per stage); ROS nodes subclass :class:`Progress`
and publish on ``~/progress``; tests use the silent base class.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from .errors import Cancelled


class Progress:
    """Silent progress sink with a cancellation flag. Subclass and override :meth:`on_event`."""

    def __init__(self) -> None:
        self._cancel = threading.Event()
        self.current: str = ""
        self.total: int = 0
        self.done: int = 0
        self.info: dict[str, Any] = {}
        self.started = time.monotonic()

    # -- cancellation -------------------------------------------------------------------------
    def cancel(self) -> None:
        self._cancel.set()

    @property
    def cancelled(self) -> bool:
        return self._cancel.is_set()

    def check(self) -> None:
        """Raise :class:`Cancelled` if cancellation was requested."""
        if self._cancel.is_set():
            raise Cancelled(f"cancelled during {self.current or 'work'}")

    # -- reporting ----------------------------------------------------------------------------
    def stage(self, name: str, total: int) -> None:
        self.close_stage()
        self.current, self.total, self.done, self.info = name, int(total), 0, {}
        self.on_event("stage", name, 0, self.total, {})
        self.check()

    def update(self, n: int = 1, **info: Any) -> None:
        self.done += n
        self.info.update(info)
        self.on_event("update", self.current, self.done, self.total, self.info)
        self.check()

    def close_stage(self) -> None:
        if self.current:
            self.on_event("end", self.current, self.done, self.total, self.info)
        self.current = ""

    def on_event(self, kind: str, stage: str, done: int, total: int, info: dict[str, Any]) -> None:
        """Hook for subclasses: ``kind`` is ``"stage"``, ``"update"`` or ``"end"``."""


class TqdmProgress(Progress):
    """One tqdm progress bar per stage (command line)."""

    def __init__(self, disable: bool = False) -> None:
        super().__init__()
        self._bar = None
        self._disable = disable

    def on_event(self, kind, stage, done, total, info):
        from tqdm import tqdm

        if kind == "stage":
            self._bar = tqdm(total=total, desc=stage, disable=self._disable, dynamic_ncols=True, leave=True)
        elif kind == "update" and self._bar is not None:
            self._bar.n = done
            if info:
                self._bar.set_postfix({k: _fmt(v) for k, v in info.items()}, refresh=False)
            self._bar.refresh()
        elif kind == "end" and self._bar is not None:
            self._bar.close()
            self._bar = None


def _fmt(v: Any) -> Any:
    if isinstance(v, float):
        return f"{v:.3g}"
    return v


def install_sigint_cancel(progress) -> None:
    """Make Ctrl-C (and SIGTERM) cancel ``progress`` cooperatively; a second Ctrl-C aborts at once."""
    import signal
    import sys

    def handler(signum, frame):
        if progress.cancelled:
            raise KeyboardInterrupt
        progress.cancel()
        print("\ninf3dp: stopping after the current step (Ctrl-C again to abort)", file=sys.stderr)

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)
