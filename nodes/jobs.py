"""Long-running requests in the planner and trajectory nodes: one job at a time, progress on ``~/progress``,
status for ``~/get_status``, cancellation, path checks against the node's roots."""

from __future__ import annotations

import json
import math
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

from inf3dp_ros.errors import Cancelled, Inf3dpError
from inf3dp_ros.progress import Progress
from inf3dp_ros.ros_io.requests import resolve_under

__all__ = ["JobRunner", "RosProgress", "completed_stages", "metrics_json", "progress_msg", "resolve_under"]


class RosProgress(Progress):
    """Progress that publishes ``inf3dp_msgs/Progress`` (updates throttled to 10 Hz)."""

    def __init__(self, publish: Callable[[dict], None], plan_dir: str, request: str):
        super().__init__()
        self._publish = publish
        self.plan_dir, self.request = plan_dir, request
        self._last = 0.0

    def on_event(self, kind, stage, done, total, info):
        now = time.monotonic()
        if kind == "update" and now - self._last < 0.1:
            return
        self._last = now
        self._publish(dict(plan_dir=self.plan_dir, request=self.request, stage=stage, state="running",
                           done=done, total=total, info=info, message=""))


class JobRunner:
    """At most one job per node; status is readable from any thread while it runs."""

    def __init__(self, publish_progress: Callable[[dict], None]):
        self._lock = threading.Lock()
        self._publish = publish_progress
        self.busy = False
        self.request = ""
        self.plan_dir = ""
        self.state = "idle"
        self.message = ""
        self.started = 0.0
        self.progress: RosProgress | None = None

    def status(self) -> dict[str, Any]:
        p = self.progress
        frac = 0.0
        stage = ""
        if p is not None:
            stage = p.current
            frac = (p.done / p.total) if p.total else 0.0
        return dict(busy=self.busy, request=self.request, plan_dir=self.plan_dir, stage=stage, state=self.state,
                    fraction=float(min(max(frac, 0.0), 1.0)),
                    elapsed=(time.monotonic() - self.started) if self.started else 0.0, message=self.message)

    def try_start(self, request: str, plan_dir: str) -> str:
        """Claim the runner; returns "" or why the request is refused."""
        with self._lock:
            if self.busy:
                same = "the same plan" if plan_dir == self.plan_dir else f"plan {self.plan_dir}"
                return (f"refused: busy with {self.request} on {same} for {time.monotonic() - self.started:.0f} s; "
                        f"wait for it to finish (~/get_status) or call ~/cancel")
            self.busy, self.request, self.plan_dir = True, request, plan_dir
            self.state, self.message, self.started = "running", "", time.monotonic()
            self.progress = RosProgress(self._publish, plan_dir, request)
            return ""

    def run(self, fn: Callable[[Progress], dict]) -> tuple[bool, str, dict]:
        """Run ``fn(progress)`` (already claimed); returns (success, message, result)."""
        p = self.progress
        assert p is not None
        try:
            res = fn(p) or {}
            failed = bool(res.pop("_failed", False))  # the work ran, but its result is not usable as it is
            ok, msg = not failed, res.pop("_message", f"{self.request} done")
            state = "failed" if failed else "succeeded"
        except Cancelled as e:
            ok, msg, res, state = False, f"cancelled: {e}; files written earlier are kept", {}, "cancelled"
        except Inf3dpError as e:
            ok, msg, res, state = False, str(e), {}, "failed"
        except Exception as e:  # a library bug: report, never crash the node
            ok, msg, res, state = False, f"internal error: {type(e).__name__}: {e}", {}, "failed"
            traceback.print_exc()
        p.close_stage()
        self.state, self.message = state, msg
        self._publish(dict(plan_dir=self.plan_dir, request=self.request, stage=p.current or "", state=state,
                           done=p.done, total=p.total, info={}, message=msg))
        with self._lock:
            self.busy = False
        return ok, msg, res

    def cancel(self) -> str:
        if not self.busy or self.progress is None:
            return "nothing to cancel"
        self.progress.cancel()
        return f"cancelling {self.request} on {self.plan_dir}"


def progress_msg(d: dict, clock_msg, started: float):
    from inf3dp_msgs.msg import Progress as ProgressMsg

    m = ProgressMsg()
    m.header.stamp = clock_msg
    m.plan_dir, m.request, m.stage, m.state = d["plan_dir"], d["request"], d["stage"] or "", d["state"]
    m.done, m.total = int(max(0, d["done"])), int(max(0, d["total"]))
    m.fraction = float(min(1.0, m.done / m.total)) if m.total else 0.0
    m.elapsed = float(time.monotonic() - started) if started else 0.0
    m.info_json = json.dumps(_jsonable(d.get("info") or {}))
    m.message = d.get("message", "")
    return m


def _jsonable(o):
    if isinstance(o, dict):
        return {str(k): _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if hasattr(o, "item") and callable(o.item):
        try:
            o = o.item()
        except Exception:
            return str(o)
    if isinstance(o, float) and not math.isfinite(o):
        return None
    if isinstance(o, (int, float, str, bool)) or o is None:
        return o
    return str(o)


def metrics_json(d: dict) -> str:
    return json.dumps(_jsonable(d))


def completed_stages(plan_dir: str) -> list[str]:
    try:
        meta = json.loads((Path(plan_dir) / "plan.json").read_text())
        return list(meta.get("stages", {}))
    except Exception:
        return []
