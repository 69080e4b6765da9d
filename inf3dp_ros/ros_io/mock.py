"""The mock hardware's state machine, ROS-free: a UR5e under ``scaled_joint_trajectory_controller`` with an
extruder, one :meth:`MockController.step` per control cycle.

- Trajectories (topic messages or action goals) go to the
  :class:`~inf3dp_ros.ros_io.jtc.ScaledJointTrajectoryController`
  model: refused as the controller refuses them (ignored; what runs goes on), or, when the controller would
  accept them, checked by :func:`~inf3dp_ros.ros_io.jtc.safety_check` (NaN, limits, jumps): an unsafe one
  stops the robot (hold, extruder off and retracted) in state ``fault``; a safe one clears the fault.
- The speed scaling (the UR driver's, 0-1) is :attr:`MockController.user_scaling`; a pause sets the
  effective scaling to 0 (as the UR's paused program does), a resume primes the extruder, then restores it.
  The effective scaling changes only at *boundary* cycles (``step(boundary=True)``; the node makes every
  cycle that publishes ``~/execution`` and ``controller_state`` one, and applies the commands it receives
  right after such a cycle), so the recorded states say exactly what scaling every cycle ran at.
- The extruder follows the controller's trajectory time (:class:`~inf3dp_ros.ros_io.jtc.ExtruderModel`). A
  message's extrusion trajectory comes on its own topic; while a stream is running (its latest message announced
  more), a trajectory that arrives before its extrusion waits for it, up to ``pair_wait_ns`` of controller
  time (then it runs with the extruder going on as before): the pair is applied together, as one command.
- Counters for ``inf3dp_msgs/ExecutionState``: the trajectory id, messages of it accepted, refused messages,
  underruns (cycles spent at the end of a message while the stream announced more).
"""

from __future__ import annotations

import threading

import numpy as np

from .jtc import (
    ExtruderModel,
    ExtrusionPlan,
    JtcConfig,
    ScaledJointTrajectoryController,
    TrajectoryCommand,
    safety_check,
    validate,
)
from .stream import Limits

HOME_Q = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)


class MockController:
    """See the module docstring. Thread-safe: commands may come from other threads than :meth:`step`."""

    def __init__(self, q0=HOME_Q, dt_ns: int = 2_000_000, time_ns: int = 0, limits: Limits | None = None,
                 cfg: JtcConfig | None = None, pair_wait_ns: int = 50_000_000):
        self.dt_ns = int(dt_ns)
        self.pair_wait_ns = int(pair_wait_ns)
        self._unpaired: tuple[TrajectoryCommand, int] | None = None  # (trajectory, arrival) awaiting its extrusion
        self.time_ns = int(time_ns)
        self.jtc = ScaledJointTrajectoryController(q0, self.dt_ns, cfg)
        self.ext = ExtruderModel(dt=self.dt_ns * 1e-9)
        self.limits = limits or Limits()
        self.user_scaling = 1.0
        self.state = "idle"
        self.message = ""
        self.refused = 0
        self.ignored = 0
        self.underruns = 0
        self.traj_id = ""
        self.received = 0
        self.count = 0
        self._awaiting: tuple[int, int] | None = None  # key of an accepted message whose extrusion has not come
        self.last_stamp = 0
        self.scaling = 1.0  # effective speed scaling of the latest cycle
        self.lock = threading.RLock()

    # -- commands --------------------------------------------------------------------------------
    @property
    def q(self) -> np.ndarray:
        return self.jtc.q

    @property
    def qd(self) -> np.ndarray:
        return self.jtc.qd

    def add_extrusion(self, plan: ExtrusionPlan) -> None:
        with self.lock:
            self.ext.add(plan)
            if self._unpaired is not None and (int(self._unpaired[0].stamp_ns),
                                               int(self._unpaired[0].tfs_ns[-1])) == plan.key:
                cmd, self._unpaired = self._unpaired[0], None
                self._apply(cmd)
            if self._awaiting is not None and self._awaiting == plan.key:
                # its trajectory came first (two topics: either may arrive first): counted now
                self._awaiting = None
                self._count_chunk(plan)

    def _count_chunk(self, plan: ExtrusionPlan) -> None:
        """One more accepted message of ``plan``'s trajectory (``received`` restarts with a new trajectory)."""
        if plan.trajectory_id != self.traj_id or not plan.trajectory_id:
            self.traj_id, self.received = plan.trajectory_id, 0
        self.received += 1
        self.count = plan.count

    def check(self, cmd: TrajectoryCommand) -> tuple[str, str]:
        """(controller refusal, safety refusal) of ``cmd`` now (each "" when none)."""
        with self.lock:
            why = validate(cmd, self.time_ns, self.jtc.cfg)
            if why:
                return why, ""
            return "", safety_check(self.jtc.q, cmd, self.time_ns, self.jtc.cfg.joints, self.limits)

    def receive(self, cmd: TrajectoryCommand) -> str:
        """A trajectory arrives; returns "" if accepted (or waiting for its extrusion, see the module
        docstring), else why not (also in :attr:`message`)."""
        with self.lock:
            if self._unpaired is not None:  # replaced before its extrusion came: the older one is dropped
                self._unpaired = None
            running = self.active_plan
            if (self.state == "executing" and running is not None and running.index + 1 < running.count
                    and len(cmd.tfs_ns) and self.ext.plan_for((int(cmd.stamp_ns), int(cmd.tfs_ns[-1]))) is None
                    and not validate(cmd, self.time_ns, self.jtc.cfg)):
                self._unpaired = (cmd, self.time_ns)
                return ""
            return self._apply(cmd)

    def _apply(self, cmd: TrajectoryCommand) -> str:
        with self.lock:
            why, unsafe = self.check(cmd)
            if why:
                self.ignored += 1
                self.refused += 1
                self.message = f"trajectory ignored by the controller: {why}"
                return why
            if unsafe:
                self.refused += 1
                self._halt(f"refused trajectory: {unsafe}", "fault")
                return unsafe
            key = (int(cmd.stamp_ns), int(cmd.tfs_ns[-1]))
            self.jtc.receive(cmd, self.time_ns, tag=key)
            plan = self.ext.plan_for(key)
            # counted in its trajectory once its extrusion trajectory is known (a message without one, such as
            # the trajectory node's hold before a stream, belongs to none)
            self._awaiting = None
            if plan is not None:
                self._count_chunk(plan)
            else:
                self._awaiting = key
            self.last_stamp = cmd.stamp_ns
            if self.state in ("idle", "stopped", "fault"):
                self.state, self.message = "executing", ""
            return ""

    def _halt(self, why: str, state: str) -> None:
        self.jtc.hold()
        self.state, self.message = state, why

    def pause(self) -> str:
        with self.lock:
            if self.state != "executing":
                return f"cannot pause: controller is {self.state}"
            self.state = "paused"
            return ""

    def resume(self) -> str:
        with self.lock:
            if self.state != "paused":
                return f"cannot resume: controller is {self.state}"
            self.state = "executing"
            return ""

    def stop(self) -> str:
        with self.lock:
            self._halt("stopped by ~/stop", "stopped")
            return ""

    def cancel(self) -> None:
        """A goal was cancelled: hold position (the controller's ``set_hold_position``)."""
        with self.lock:
            self.jtc.hold()

    def set_scaling(self, factor: float) -> None:
        if not np.isfinite(factor) or not 0.0 <= factor <= 1.0:
            raise ValueError(f"speed scaling {factor!r} is not in [0, 1]")
        with self.lock:
            self.user_scaling = float(factor)

    # -- one control cycle ------------------------------------------------------------------------
    def step(self, boundary: bool = True) -> None:
        """One control cycle; the effective speed scaling may change only when ``boundary`` (the first cycle
        of a window), except that a pause freezes the motion at once; once the extruder is primed the motion
        waits for the next boundary."""
        with self.lock:
            self.time_ns += self.dt_ns
            if self._unpaired is not None and self.time_ns - self._unpaired[1] >= self.pair_wait_ns:
                cmd, self._unpaired = self._unpaired[0], None
                self._apply(cmd)  # its extrusion did not come: it runs without (the extruder goes on as before)
            halted = self.state in ("paused", "stopped", "fault")
            want = 0.0 if (self.state == "paused" or self.ext.priming) else self.user_scaling
            if boundary or want == 0.0 and self.state == "paused":
                self.scaling = want
            scaling = self.scaling
            self.jtc.set_scaling(scaling)
            self.jtc.update(self.time_ns)
            tr = self.jtc.active
            tag = tr.tag if tr is not None else None
            moving = self.state == "executing" and not self.jtc.finished
            self.ext.step(tag, self.jtc.reference_time_ns, scaling, moving, halted)
            if self.state == "executing" and self.jtc.finished:
                plan = self.ext.plan_for(tag) if isinstance(tag, tuple) else None
                if plan is not None and plan.index + 1 < plan.count:
                    self.underruns += 1  # the stream announced more, none has come: the robot waits at rest
                else:
                    self.state = "idle"

    @property
    def active_plan(self) -> ExtrusionPlan | None:
        tr = self.jtc.active
        return self.ext.plan_for(tr.tag) if tr is not None and isinstance(tr.tag, tuple) else None

    @property
    def progress(self) -> float:
        """Executed fraction of the streamed trajectory (by messages; the last one by its time)."""
        p = self.active_plan
        if p is None or p.count <= 0:
            return 1.0 if self.state == "idle" and self.jtc.finished else 0.0
        if self.jtc.finished:
            return float(min(1.0, (p.index + 1) / p.count))
        span = max(1, int(p.tfs_ns[-1] - p.tfs_ns[0]))
        frac = min(1.0, max(0.0, (self.jtc.reference_time_ns - int(p.tfs_ns[0])) / span))
        return float(min(1.0, (p.index + (frac if p.index + 1 == p.count else 0.0)) / p.count))

    @property
    def done(self) -> int:
        """Messages of the current trajectory executed or superseded."""
        p = self.active_plan
        if p is None:
            return 0
        return p.index + (1 if self.jtc.finished else 0)
