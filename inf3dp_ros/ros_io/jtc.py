"""A model of ros2_control's JointTrajectoryController as the UR driver runs it (ROS 2 Jazzy), ROS-free.

What is modelled (from ros2_controllers' ``joint_trajectory_controller`` and the UR driver's
``scaled_joint_trajectory_controller``):

- **Validation** of an incoming trajectory, in the controller's order and with its messages: all controller
  joints given (``allow_partial_joints_goal`` false), non-empty joint names, non-empty points, known joint
  names, zero velocity at the last point (``allow_nonzero_velocity_at_trajectory_end`` false, the Jazzy
  default; tolerance: float epsilon), a trajectory with a non-zero start stamp must not end in the past,
  ``time_from_start`` strictly increasing, field sizes matching the joint names. A refused message is
  ignored: whatever was running goes on.
- **Replacement on arrival**: an accepted message replaces the running trajectory at the next control cycle.
  At its first sample the controller takes the current state (position and velocity) as the point before the
  trajectory and starts the trajectory time at the current time; ``header.stamp`` zero means "start now".
- **Sampling**: before ``stamp + time_from_start[0]`` it interpolates from that state to the first point;
  between two points by the fields both give (positions only: linear; with velocities: cubic Hermite; with
  velocities and accelerations: quintic); after the last point it holds the last point.
- **Speed scaling**: the trajectory time advances by ``period * scaling`` each cycle (``scaling`` in [0, 1],
  changeable at any time; 0 freezes the trajectory where it is).
- **Hold**: cancelling (or stopping) replaces the trajectory by a hold at the current position.

The model's hardware tracks perfectly: the joint positions and velocities after a cycle are the reference
sampled at the trajectory time of that cycle. Times are integers in nanoseconds on the controller's clock.

Beyond the controller, :func:`safety_check` holds the refusals of unsafe commands the mock hardware adds
(as a robot's own protective stop would): NaN/inf, positions beyond the joint limits, and jumps faster than
the joint velocity limits.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field

import numpy as np

from .stream import Limits
from .topics import JOINT_NAMES

FLOAT_EPS = float(np.finfo(np.float32).eps)
"""The controller's tolerance on the last point's velocity (``std::numeric_limits<float>::epsilon()``)."""


@dataclass
class TrajectoryCommand:
    """A ``trajectory_msgs/JointTrajectory`` as plain arrays (joint order of ``joint_names``)."""

    joint_names: list[str]
    stamp_ns: int
    """``header.stamp`` on the controller's clock (ns); 0: start when first sampled."""
    tfs_ns: np.ndarray
    """(m,) ``time_from_start`` of the points (ns)."""
    positions: list[np.ndarray]
    """Per point: the positions given (may be empty or of the wrong size: validation says so)."""
    velocities: list[np.ndarray] = field(default_factory=list)
    accelerations: list[np.ndarray] = field(default_factory=list)
    efforts: list[np.ndarray] = field(default_factory=list)

    @classmethod
    def from_arrays(cls, stamp_ns: int, tfs_s, q, qd=None, qdd=None, joint_names=JOINT_NAMES) -> TrajectoryCommand:
        """From (m,) times in seconds and (m, n) arrays."""
        tfs = np.asarray(tfs_s, float)
        q = np.asarray(q, float)
        m = len(tfs)
        vel = [np.asarray(qd[i], float) for i in range(m)] if qd is not None else [np.zeros(0)] * m
        acc = [np.asarray(qdd[i], float) for i in range(m)] if qdd is not None else [np.zeros(0)] * m
        return cls(list(joint_names), int(stamp_ns), np.round(tfs * 1e9).astype(np.int64), [q[i] for i in range(m)],
                   vel, acc, [np.zeros(0)] * m)

    @classmethod
    def from_msg(cls, msg) -> TrajectoryCommand:
        """From a ``trajectory_msgs/JointTrajectory`` (duck-typed: anything with its fields)."""
        pts = list(msg.points)
        return cls(
            list(msg.joint_names),
            int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec),
            np.array([int(p.time_from_start.sec) * 1_000_000_000 + int(p.time_from_start.nanosec) for p in pts],
                     np.int64),
            [np.asarray(p.positions, float) for p in pts],
            [np.asarray(p.velocities, float) for p in pts],
            [np.asarray(p.accelerations, float) for p in pts],
            [np.asarray(p.effort, float) for p in pts],
        )


@dataclass
class JtcConfig:
    """Parameters of the modelled controller (the UR driver's defaults where they matter)."""

    joints: tuple[str, ...] = JOINT_NAMES
    allow_partial_joints_goal: bool = False
    allow_nonzero_velocity_at_trajectory_end: bool = False
    has_effort_command_interface: bool = False


def validate(cmd: TrajectoryCommand, now_ns: int, cfg: JtcConfig | None = None) -> str:
    """Why the controller refuses ``cmd`` at controller time ``now_ns`` (its log message), or ``""``."""
    cfg = cfg or JtcConfig()
    names = cmd.joint_names
    if not cfg.allow_partial_joints_goal and len(names) != len(cfg.joints):
        return "Joints on incoming trajectory don't match the controller joints."
    if not names:
        return "Empty joint names on incoming trajectory."
    if len(cmd.positions) == 0:
        return "Empty trajectory received."
    for n in names:
        if n not in cfg.joints:
            return f"Incoming joint {n} doesn't match the controller's joints."
    if not cfg.allow_nonzero_velocity_at_trajectory_end:
        last = cmd.velocities[-1] if cmd.velocities else np.zeros(0)
        for i, v in enumerate(last):
            if abs(v) > FLOAT_EPS:
                jn = names[i] if i < len(names) else f"#{i}"
                return f"Velocity of last trajectory point of joint {jn} is not zero: {v:.15f}"
    if cmd.stamp_ns != 0:
        end = cmd.stamp_ns + int(cmd.tfs_ns[-1])
        if end < now_ns:
            return (f"Received trajectory with non-zero start time ({cmd.stamp_ns * 1e-9:f}) that ends in the past "
                    f"({end * 1e-9:f})")
    n = len(names)
    t = np.asarray(cmd.tfs_ns, np.int64)
    bad = np.flatnonzero(np.diff(t) <= 0)
    first_bad_time = int(bad[0]) + 1 if len(bad) else len(t)
    sizes = {"positions": [len(v) for v in cmd.positions], "velocities": [len(v) for v in cmd.velocities],
             "accelerations": [len(v) for v in cmd.accelerations]}
    first_bad_size = len(t)
    for label, ls in sizes.items():
        for i, k in enumerate(ls):
            if k != n and not (label != "positions" and k == 0):
                first_bad_size = min(first_bad_size, i)
                break
    efforts = [i for i, v in enumerate(cmd.efforts) if len(v)] if not cfg.has_effort_command_interface else []
    first_effort = efforts[0] if efforts else len(t)
    i = min(first_bad_time, first_bad_size, first_effort)
    if i == len(t):
        return ""
    if i == first_bad_time:
        return (f"Time between points {i - 1} and {i} is not strictly increasing, it is "
                f"{t[i - 1] * 1e-9:f} and {t[i] * 1e-9:f} respectively")
    if i == first_bad_size:
        for label, ls in sizes.items():
            k = ls[i] if i < len(ls) else 0
            if k != n and not (label != "positions" and k == 0):
                return f"Mismatch between joint_names size ({n}) and {label} ({k}) at point #{i}."
    return ("Trajectories with effort fields are only supported for controllers using the 'effort' "
            "command interface.")


@dataclass
class _Trajectory:
    """An accepted trajectory in the controller's joint order."""

    stamp_ns: int
    t_ns: np.ndarray  # (m,) time_from_start
    q: np.ndarray  # (m, n)
    qd: np.ndarray | None  # (m, n) or None where any point lacks velocities
    qdd: np.ndarray | None
    sampled: bool = False
    start_ns: int = 0  # trajectory start on the trajectory clock (stamp, or the first sample time)
    before_t: int = 0  # time of the state before the trajectory
    before_q: np.ndarray | None = None
    before_qd: np.ndarray | None = None
    tag: object = None  # whatever the caller attached (e.g. the message's header stamp)
    coef: np.ndarray | None = None  # (m-1, 4, n) polynomial coefficients per segment (linear / cubic)
    t_list: list | None = None

    def __post_init__(self) -> None:
        if len(self.t_ns) < 2 or self.qdd is not None:
            return  # one point, or quintic segments: sampled by interpolate()
        T = (np.diff(self.t_ns) * 1e-9)[:, None]
        qa, qb = self.q[:-1], self.q[1:]
        c = np.zeros((len(T), 4, self.q.shape[1]))
        c[:, 0] = qa
        if self.qd is None:
            c[:, 1] = (qb - qa) / T
        else:
            va, vb = self.qd[:-1], self.qd[1:]
            c[:, 1] = va
            c[:, 2] = (-3 * qa + 3 * qb - 2 * va * T - vb * T) / T**2
            c[:, 3] = (2 * qa - 2 * qb + va * T + vb * T) / T**3
        self.coef = c
        self.t_list = self.t_ns.tolist()


def _sorted(cmd: TrajectoryCommand, joints) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    perm = [cmd.joint_names.index(j) for j in joints]
    q = np.array([p[perm] for p in cmd.positions], float)
    qd = None
    if cmd.velocities and all(len(v) for v in cmd.velocities):
        qd = np.array([v[perm] for v in cmd.velocities], float)
    qdd = None
    if qd is not None and cmd.accelerations and all(len(a) for a in cmd.accelerations):
        qdd = np.array([a[perm] for a in cmd.accelerations], float)
    return q, qd, qdd


def interpolate(ta: float, qa, va, aa, tb: float, qb, vb, ab, t: float) -> tuple[np.ndarray, np.ndarray]:
    """The controller's spline between two states at times ``ta`` < ``tb`` (s), sampled at ``t``:
    linear (no velocities), cubic (velocities) or quintic (velocities and accelerations). Outside
    [ta, tb] it clamps the time and falls back to linear."""
    T = tb - ta
    s = t - ta
    has_v = va is not None and vb is not None
    has_a = has_v and aa is not None and ab is not None
    if s < 0.0:
        s, has_v, has_a = 0.0, False, False
    if s > T:
        s, has_v, has_a = T, False, False
    qa, qb = np.asarray(qa, float), np.asarray(qb, float)
    if not has_v:
        c1 = (qb - qa) / T if T != 0 else np.zeros_like(qa)
        return qa + c1 * s, c1.copy()
    va, vb = np.asarray(va, float), np.asarray(vb, float)
    if not has_a:
        if T == 0:
            return qa.copy(), va.copy()
        c2 = (-3 * qa + 3 * qb - 2 * va * T - vb * T) / T**2
        c3 = (2 * qa - 2 * qb + va * T + vb * T) / T**3
        return qa + va * s + c2 * s**2 + c3 * s**3, va + 2 * c2 * s + 3 * c3 * s**2
    aa, ab = np.asarray(aa, float), np.asarray(ab, float)
    if T == 0:
        return qa.copy(), va.copy()
    c3 = (-20 * qa + 20 * qb - 3 * aa * T**2 + ab * T**2 - 12 * va * T - 8 * vb * T) / (2 * T**3)
    c4 = (30 * qa - 30 * qb + 3 * aa * T**2 - 2 * ab * T**2 + 16 * va * T + 14 * vb * T) / (2 * T**4)
    c5 = (-12 * qa + 12 * qb - aa * T**2 + ab * T**2 - 6 * va * T - 6 * vb * T) / (2 * T**5)
    pos = qa + va * s + 0.5 * aa * s**2 + c3 * s**3 + c4 * s**4 + c5 * s**5
    vel = va + aa * s + 3 * c3 * s**2 + 4 * c4 * s**3 + 5 * c5 * s**4
    return pos, vel


class ScaledJointTrajectoryController:
    """The controller's state machine (see the module docstring); one :meth:`update` per control cycle."""

    def __init__(self, q0, dt_ns: int = 2_000_000, cfg: JtcConfig | None = None):
        self.cfg = cfg or JtcConfig()
        self.dt_ns = int(dt_ns)
        self.q = np.array(q0, float)
        self.qd = np.zeros(len(self.q))
        self.scaling = 1.0
        self.active: _Trajectory | None = None
        self.pending: _Trajectory | None = None
        self.traj_time_ns = 0
        self.finished = True  # past the active trajectory's last point (or none)
        self.activations = 0  # trajectories whose first sample has been taken

    # -- commands -----------------------------------------------------------------------------
    def receive(self, cmd: TrajectoryCommand, now_ns: int, tag: object = None) -> str:
        """A trajectory arrives (topic or action goal): "" if accepted (it replaces the running one at the next
        cycle), else the reason it is ignored."""
        why = validate(cmd, now_ns, self.cfg)
        if why:
            return why
        q, qd, qdd = _sorted(cmd, self.cfg.joints)
        self.pending = _Trajectory(cmd.stamp_ns, np.asarray(cmd.tfs_ns, np.int64), q, qd, qdd, tag=tag)
        return ""

    def hold(self) -> None:
        """Replace the trajectory by a hold at the current position (what cancelling a goal does)."""
        self.pending = _Trajectory(0, np.zeros(1, np.int64), self.q[None, :].copy(), None, None, tag="hold")

    def set_scaling(self, factor: float) -> None:
        """Speed scaling in [0, 1] (the UR driver's ``speed_scaling_factor``)."""
        if not math.isfinite(factor) or not 0.0 <= factor <= 1.0:
            raise ValueError(f"speed scaling {factor!r} is not in [0, 1]")
        self.scaling = float(factor)

    # -- one control cycle --------------------------------------------------------------------
    def update(self, time_ns: int) -> bool:
        """Run the cycle at controller time ``time_ns``; returns True if a reference was commanded."""
        if self.pending is not None:
            self.active, self.pending = self.pending, None
        tr = self.active
        if tr is None:
            self.qd[:] = 0.0
            return False
        if not tr.sampled:
            tr.before_t, tr.before_q, tr.before_qd = time_ns, self.q.copy(), self.qd.copy()
            self.traj_time_ns = time_ns
            tr.start_ns = tr.stamp_ns if tr.stamp_ns != 0 else time_ns
            tr.sampled = True
            self.activations += 1
        else:
            self.traj_time_ns += int(round(self.dt_ns * self.scaling))
        ok, q, qd, past_end = self.sample(tr, self.traj_time_ns)
        if not ok:
            self.qd[:] = 0.0
            return False
        # the hardware follows the reference; its velocity is the reference's at the scaled time rate
        self.q, self.qd = q, (np.zeros_like(qd) if past_end else qd * self.scaling)
        self.finished = past_end
        return True

    @staticmethod
    def sample(tr: _Trajectory, t_ns: int) -> tuple[bool, np.ndarray, np.ndarray, bool]:
        """(valid, positions, velocities, past the last point) of trajectory ``tr`` at trajectory time ``t_ns``."""
        if t_ns < tr.before_t:
            return False, tr.before_q, np.zeros_like(tr.before_q), False
        first = tr.start_ns + int(tr.t_ns[0])
        if t_ns < first:
            va = tr.before_qd if tr.qd is not None else None
            aa = np.zeros_like(tr.before_q) if tr.qdd is not None else None
            q, qd = interpolate(tr.before_t * 1e-9, tr.before_q, va, aa, first * 1e-9, tr.q[0],
                                None if tr.qd is None else tr.qd[0], None if tr.qdd is None else tr.qdd[0],
                                t_ns * 1e-9)
            return True, q, qd, False
        rel = t_ns - tr.start_ns
        m = len(tr.t_ns)
        if tr.t_list is not None:
            i = bisect.bisect_right(tr.t_list, rel) - 1
        else:
            i = int(np.searchsorted(tr.t_ns, rel, side="right")) - 1
        if i >= m - 1:
            qd = tr.qd[-1].copy() if tr.qd is not None else np.zeros(tr.q.shape[1])
            return True, tr.q[-1].copy(), qd, True
        t0, t1 = int(tr.t_ns[i]), int(tr.t_ns[i + 1])
        if tr.coef is not None:
            x = (rel - t0) * 1e-9
            c0, c1, c2, c3 = tr.coef[i]
            return True, c0 + x * (c1 + x * (c2 + x * c3)), c1 + x * (2 * c2 + 3 * x * c3), False
        q, qd = interpolate(0.0, tr.q[i], None if tr.qd is None else tr.qd[i],
                            None if tr.qdd is None else tr.qdd[i], (t1 - t0) * 1e-9, tr.q[i + 1],
                            None if tr.qd is None else tr.qd[i + 1], None if tr.qdd is None else tr.qdd[i + 1],
                            (rel - t0) * 1e-9)
        return True, q, qd, False

    @property
    def reference_time_ns(self) -> int:
        """Trajectory time since the active trajectory's start (``reference.time_from_start``)."""
        tr = self.active
        return 0 if tr is None or not tr.sampled else self.traj_time_ns - tr.start_ns


def safety_check(q_now: np.ndarray, cmd: TrajectoryCommand, now_ns: int, joints=JOINT_NAMES,
                 limits: Limits | None = None) -> str:
    """Why the mock hardware refuses ``cmd`` as unsafe (NaN/inf, beyond joint limits, a jump faster than the
    velocity limits from the current position or between points), ``""`` if none. ``cmd`` must already be
    valid for the controller (:func:`validate`)."""
    from .stream import check_points

    lim = limits or Limits()
    perm = [cmd.joint_names.index(j) for j in joints]
    q = np.array([p[perm] for p in cmd.positions], float)
    t = cmd.tfs_ns.astype(float) * 1e-9
    start = (cmd.stamp_ns if cmd.stamp_ns else now_ns) * 1e-9
    abs_t = start + t
    now = now_ns * 1e-9
    # the motion from the current position: to the first point if it lies ahead, else to the point the
    # trajectory is at now (the controller samples inside it at once)
    future = abs_t > now + 1e-9
    if not np.any(future):
        future[-1] = True
    k = int(np.argmax(future))
    if k == 0:
        dt0 = abs_t[0] - now
        ref = q[0]
    else:
        frac = (now - abs_t[k - 1]) / (abs_t[k] - abs_t[k - 1])
        ref = q[k - 1] + (q[k] - q[k - 1]) * frac
        dt0 = 0.002
    bad = ~np.isfinite(q)
    if np.any(bad):
        return f"point {int(np.argwhere(bad)[0, 0])} contains NaN/inf"
    why = check_points(q_now, ref[None, :], np.array([max(dt0, 0.002)]), lim)
    if why:
        return why
    if len(q) > 1:
        return check_points(q[0], q[1:], np.diff(t), lim)
    return ""


@dataclass
class ExtrusionPlan:
    """Extruder commands aligned with one trajectory (an ``inf3dp_msgs/ExtrusionTrajectory``): point i's
    values apply from ``tfs[i]`` until ``tfs[i+1]`` of the trajectory's time."""

    stamp_ns: int
    tfs_ns: np.ndarray
    flow: np.ndarray  # m^3/s at speed scaling 1
    feed_rate: np.ndarray  # m/s at speed scaling 1
    extruding: np.ndarray  # bool
    trajectory_id: str = ""
    index: int = 0
    count: int = 0
    progress_ns: np.ndarray | None = None
    """Plan time reached at each point (a braking tail slows down along the path); None: ``tfs_ns``."""

    @property
    def progress(self) -> np.ndarray:
        return self.tfs_ns if self.progress_ns is None else self.progress_ns

    def _floats(self) -> tuple[np.ndarray, np.ndarray]:
        f = getattr(self, "_f", None)
        if f is None:
            f = self._f = (self.tfs_ns.astype(float), self.progress.astype(float))
        return f

    def progress_at(self, rel_ns: float) -> float:
        """Plan time reached at trajectory time ``rel_ns`` (clamped to the plan's points)."""
        t, p = self._floats()
        return float(np.interp(rel_ns, t, p))

    @property
    def key(self) -> tuple[int, int]:
        """(header stamp, last ``time_from_start``): pairs it with its JointTrajectory (the stamps of a stream's
        messages repeat; the extrusion may start before the motion, both end together)."""
        return int(self.stamp_ns), int(self.tfs_ns[-1]) if len(self.tfs_ns) else 0

    def at(self, rel_ns: int) -> tuple[float, float, bool]:
        """(flow, feed rate, extruding) at trajectory time ``rel_ns`` since the trajectory's start; nothing
        before the first point or beyond the last."""
        if len(self.tfs_ns) < 2 or rel_ns >= int(self.tfs_ns[-1]) or rel_ns < int(self.tfs_ns[0]):
            return 0.0, 0.0, False
        i = int(np.searchsorted(self.tfs_ns, rel_ns, side="right")) - 1
        return float(self.flow[i]), float(self.feed_rate[i]), bool(self.extruding[i])

    def _cumulative(self) -> tuple[np.ndarray, np.ndarray]:
        c = getattr(self, "_cum", None)
        if c is None:
            dt = np.diff(self.tfs_ns.astype(float)) * 1e-9
            on = np.asarray(self.extruding[:-1], bool)
            vol = np.r_[0.0, np.cumsum(np.where(on, self.flow[:-1], 0.0) * dt)]
            fil = np.r_[0.0, np.cumsum(np.where(on, self.feed_rate[:-1], 0.0) * dt)]
            c = self._cum = (vol, fil)
        return c

    def amount_to(self, progress_ns: float) -> tuple[float, float]:
        """(volume m^3, filament m) the plan extrudes from its first point until plan time ``progress_ns``
        is reached (linear between the points)."""
        if len(self.tfs_ns) < 2:
            return 0.0, 0.0
        vol, fil = self._cumulative()
        p = self._floats()[1]
        return float(np.interp(progress_ns, p, vol)), float(np.interp(progress_ns, p, fil))


class ExtruderModel:
    """The extruder driven by the controller's progress along the trajectory, as an extrusion axis is driven with the
    motion: each cycle it extrudes what the plan extrudes over the plan time the controller advanced in that cycle
    (beyond the furthest it had reached; :attr:`ExtrusionPlan.progress`), so under any speed scaling, and when a new
    message moves the trajectory time slightly, the volume laid per length of path stays as planned (at speed
    scaling ``c`` the flow is the planned flow times ``c``). Messages of one trajectory id share its time axis (plan
    time); a new trajectory id starts afresh. When the motion is halted (pause, stop, fault) the flow is 0 in that
    same cycle and the filament is retracted by ``retract_m`` at ``retract_speed`` m/s; before the motion resumes it
    is primed back by the same length (:attr:`priming`: the controller keeps the motion held meanwhile). Planned
    travel (flow 0 in the plan) is not retracted: the plan's flow says what to extrude."""

    def __init__(self, retract_m: float = 1.0e-3, retract_speed: float = 0.04, dt: float = 0.002):
        self.plans: dict[int, ExtrusionPlan] = {}
        self.retract_m, self.retract_speed, self.dt = float(retract_m), float(retract_speed), float(dt)
        self.flow = self.feed = 0.0
        self.extruding = False
        self.retracted = 0.0  # filament currently pulled back (m)
        self.filament_fed = 0.0
        self.volume = 0.0
        self.current: ExtrusionPlan | None = None
        self._was_printing = False
        self._reached: tuple[str, float] | None = None  # (trajectory, furthest plan time reached in ns)
        self._by_stamp: dict[int, ExtrusionPlan] = {}

    def add(self, plan: ExtrusionPlan) -> None:
        self.plans[plan.key] = plan
        self._by_stamp[plan.stamp_ns] = plan
        while len(self.plans) > 2000:
            del self.plans[next(iter(self.plans))]
        while len(self._by_stamp) > 2000:
            del self._by_stamp[next(iter(self._by_stamp))]

    def plan_for(self, key) -> ExtrusionPlan | None:
        """The plan of trajectory ``key``: (stamp, last time_from_start) or a stamp alone (its latest plan)."""
        if key is None:
            return None
        return self.plans.get(key) if isinstance(key, tuple) else self._by_stamp.get(key)

    def _carried_on(self, rel_ns: int) -> ExtrusionPlan | None:
        """While a message's extrusion trajectory has not arrived yet (it comes on its own topic and may follow
        its JointTrajectory by a few cycles): the previous message's, if trajectory time ``rel_ns`` lies in its
        part that runs at plan time (not in its braking tail). A stream's messages share one time axis
        (``time_from_start`` = plan time), so the extruder goes on as planned."""
        old = self.current
        if old is None or len(old.tfs_ns) < 2 or not int(old.tfs_ns[0]) <= rel_ns <= int(old.tfs_ns[-1]):
            return None
        return old if abs(old.progress_at(float(rel_ns)) - float(rel_ns)) < 1e3 else None

    @property
    def priming(self) -> bool:
        """Filament is still retracted: the motion must wait."""
        return self.retracted > 1e-12

    def step(self, key, rel_ns: int, scaling: float, moving: bool, halted: bool = False) -> None:
        """One cycle: ``key`` the active trajectory's (see :meth:`plan_for`; None: no trajectory), ``rel_ns`` its
        trajectory time reached in this cycle, ``scaling`` the speed scaling, ``moving`` False past the
        trajectory's end, ``halted`` True while paused, stopped or faulted."""
        plan = self.plan_for(key)
        if plan is None and isinstance(key, tuple) and moving and not halted:
            plan = self._carried_on(rel_ns)
        self.current = plan
        step = self.retract_speed * self.dt
        self.flow, self.extruding, self.feed = 0.0, False, 0.0
        if halted:
            if self._was_printing and self.retracted < self.retract_m:
                d = min(self.retract_m - self.retracted, step)
                self.retracted += d
                self.feed = -d / self.dt
        elif self.priming:
            d = min(self.retracted, step)
            self.retracted -= d
            self.feed = d / self.dt
        elif plan is not None:
            tid = plan.trajectory_id or f"stamp {plan.stamp_ns}"  # an unnamed message is its own trajectory
            if self._reached is None or self._reached[0] != tid:
                self._reached = (tid, float(plan.progress[0]) if len(plan.tfs_ns) else 0.0)
            t0 = self._reached[1]  # furthest plan time reached
            t1 = plan.progress_at(float(rel_ns) if moving else float(plan.tfs_ns[-1]))
            if t1 > t0:
                v0, f0 = plan.amount_to(t0)
                v1, f1 = plan.amount_to(t1)
                self.flow, self.feed = max(0.0, v1 - v0) / self.dt, max(0.0, f1 - f0) / self.dt
                self._reached = (tid, t1)
            on = bool(plan.at(int(rel_ns))[2]) and moving and scaling > 0
            self.extruding = self.flow > 0 or on
            self._was_printing = self.extruding
        else:
            self._was_printing = False
        self.filament_fed += self.feed * self.dt
        self.volume += self.flow * self.dt
