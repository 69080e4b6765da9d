"""Receding-horizon streaming of a sampled trajectory to a JointTrajectoryController, ROS-free.

A JointTrajectoryController replaces its trajectory by each message on arrival and refuses one that ends
moving (``allow_nonzero_velocity_at_trajectory_end`` false). So each message k holds:

- the plan's samples from ``s_k - back_s`` to ``s_k + horizon_s`` of *plan time* ``s`` (``s_k = k * period_s``),
  positions and velocities (the controller interpolates cubically between them, through every sample);
- unless it reaches the plan's end, a braking tail of ``stop_s`` seconds that slows down *along the path*
  to rest (plan-time rate falling linearly from 1 to 0), so the last point has zero velocity and a stream
  that stops arriving ends in a smooth stop on the path;
- ``time_from_start`` = plan time, and a ``header.stamp`` S on the controller's clock such that plan time s
  is reached at S + s. Message k is sent once the controller is past ``s_k - back_s / 2``: its first point
  lies in the past on arrival, so the controller samples inside the message at once (no interpolation from
  the current state), and consecutive messages agree on every shared sample: the path is executed exactly.

Under speed scaling the controller's trajectory time runs slower than its clock and restarts at its clock on
each new message (at the message's first sample). :meth:`StreamSchedule.take` stamps each message so that its
plan time at that first sample is the plan time the controller would have reached there: predicted from the
controller's latest state (clock time and plan time reached) and its speed scaling. At full speed the
prediction is exact whatever the delivery delay (the stamp is the previous one). Under scaling ``c`` the
message's time at its first sample grows with the arrival at rate 1 while the robot's plan time grows at rate
``c``, so a message whose time were plan time would put an arrival ``e`` later than predicted ``(1 - c) e``
ahead along the path, in one control cycle. So a message sent under scaling carries a *time warp*
(:class:`Warp`): over the window of arrivals it may see (``window_s`` of controller time beyond the predicted
one, and any earlier one back to its send time) its plan time advances at ``c`` per second of its own time,
exactly as the robot's plan time advances per second of the clock while it waits for the message; whenever the
message arrives in that window its first sample is where the robot is, on the path, at the robot's speed. Then
the warp's rate rises smoothly to 1 (``warp_ramp_s``), and from there on its time is plan time again, as in
every other message.
The points of the warped stretch lie on the plan's own cubic between its samples (positions, and velocities
times the warp's rate), so the path is the plan's; the robot runs slower for the window's length (an arrival
earlier than the latest one covered loses ``(1 - c)`` times the difference of plan time). Each point's
extrusion is the plan's volume between its plan times (:attr:`HorizonMessage.progress`), so the extruder, which
follows the plan time the controller reaches (:class:`~inf3dp_ros.ros_io.jtc.ExtruderModel`), lays the planned
volume per millimetre. What the warp does not cover: a change of the speed scaling while a message is in
flight moves the robot along the path by the change times the time in flight (a skip on the path, as at full
speed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from .stream import Sampled


@dataclass
class HorizonConfig:
    """Timing of the receding-horizon stream (seconds of plan time)."""

    period_s: float = 0.5
    """Plan time between the send points of consecutive messages."""
    horizon_s: float = 2.0
    """Plan time each message holds beyond its send point (the stream may be late by up to
    ``horizon_s - period_s`` before the robot starts braking)."""
    back_s: float = 0.1
    """Plan time each message holds before its send point."""
    stop_s: float = 0.2
    """Duration of the braking tail (s)."""
    start_delay_s: float = 1.0
    """The first message (and a whole-trajectory goal, :meth:`HorizonStream.whole`) starts this long after
    it is sent (s of the sender's clock; :meth:`StreamSchedule.take` is given the controller clock's rate for
    a simulated controller that runs faster): longer than any delivery delay, including the first message to
    a controller that has just (re)started, whose subscription may take a few hundred milliseconds to be
    matched, so that where it starts is set by its stamp, not by when it arrives."""

    warp_ramp_s: float = 0.05
    """Message time over which a warped message's plan-time rate rises from the speed scaling to 1 (s; the
    robot's speed changes smoothly from ``c * c`` to ``c`` times the plan's)."""

    def __post_init__(self) -> None:
        for k in ("period_s", "horizon_s", "back_s", "stop_s", "start_delay_s", "warp_ramp_s"):
            v = getattr(self, k)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise InputError(f"{k} must be a positive number of seconds, got {v!r}")
        if self.horizon_s <= self.period_s:
            raise InputError(f"horizon_s ({self.horizon_s:g}) must exceed period_s ({self.period_s:g})")


@dataclass
class HorizonMessage:
    """Message ``index`` of ``count``: trajectory times (plan time on the path, beyond it in the tail),
    positions, velocities and extrusion per point."""

    index: int
    count: int
    send_s: float  # plan time once past which the message is due
    tfs: np.ndarray  # (n,) s
    q: np.ndarray  # (n, 6)
    qd: np.ndarray  # (n, 6)
    flow: np.ndarray  # (n,) m^3/s
    feed_rate: np.ndarray
    extruding: np.ndarray
    path_end_s: float  # plan time where the path part ends (the tail follows)
    progress: np.ndarray | None = None  # plan time reached at each point (None: tfs)
    warp: Warp | None = None  # message time -> plan time before ``warp.t2`` (None: time_from_start = plan time)


@dataclass(frozen=True)
class Warp:
    """Plan time f(tau) of a message's time tau, for a message stamped under speed scaling ``c``: rate ``c`` up
    to ``t1``, rising to 1 over [``t1``, ``t2``] (smoothstep, so f is C2), f(tau) = tau from ``t2`` on. ``u`` is
    the message time at the predicted arrival, ``window`` the lateness of arrivals covered (controller s)."""

    c: float
    u: float
    t1: float
    t2: float
    window: float

    @classmethod
    def for_arrival(cls, s_pred: float, c: float, window: float, ramp: float) -> Warp:
        """The warp whose plan time at ``u`` is ``s_pred`` and which has rate ``c`` over [u, u + window]."""
        u = s_pred - (1.0 - c) * (window + ramp / 2)
        return cls(float(c), u, u + window, u + window + ramp, float(window))

    def _x(self, tau):
        R = self.t2 - self.t1
        return np.clip((np.asarray(tau, float) - self.t1) / R, 0.0, 1.0), R

    def plan_time(self, tau) -> np.ndarray:
        tau = np.asarray(tau, float)
        x, R = self._x(tau)
        c = self.c
        f1 = self.t1 + R * (1.0 - c) / 2
        ramp = f1 + c * R * x + (1.0 - c) * R * (x**3 - x**4 / 2)
        return np.where(tau >= self.t2, tau, np.where(tau <= self.t1, f1 + c * (tau - self.t1), ramp))

    def rate(self, tau) -> np.ndarray:
        """df/dtau."""
        x, _ = self._x(tau)
        return self.c + (1.0 - self.c) * (3 * x**2 - 2 * x**3)

    def message_time(self, p: float) -> float:
        """The message time at which plan time ``p`` is reached (inverse of :meth:`plan_time`)."""
        if p >= self.t2:
            return float(p)
        f1 = float(self.plan_time(self.t1))
        if p <= f1:
            return self.t1 + (p - f1) / self.c
        lo, hi = self.t1, self.t2
        for _ in range(60):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if self.plan_time(mid) < p else (lo, mid)
        return 0.5 * (lo + hi)


class HorizonStream:
    """Cuts a :class:`~inf3dp_ros.ros_io.stream.Sampled` trajectory (which must end at rest) into messages."""

    def __init__(self, s: Sampled, cfg: HorizonConfig | None = None):
        self.s = s
        self.cfg = cfg or HorizonConfig()
        self.dt = s.dt
        self.duration = s.duration
        c = self.cfg
        n = 1
        while (n - 1) * c.period_s + c.horizon_s < self.duration - 1e-9:
            n += 1
        self.count = n
        self.qd = s.qd.copy()
        self.qd[0] = 0.0  # the plan starts and ends at rest
        self.qd[-1] = 0.0

    def send_point(self, k: int) -> float:
        """Plan time once past which message ``k`` is sent (0 for the first)."""
        return 0.0 if k == 0 else max(0.0, k * self.cfg.period_s - self.cfg.back_s / 2)

    def message(self, k: int, reached: float | None = None) -> HorizonMessage:
        """Message ``k``; ``reached``: a plan time the controller has reported reaching (the robot is there or
        beyond): the message starts ``back_s`` before it if that is earlier than its own start, so that it holds
        where the robot is when it arrives even if it is sent early (a sender that overestimates the
        controller's progress, as when a simulated controller's clock stalls)."""
        if not 0 <= k < self.count:
            raise IndexError(k)
        sk = k * self.cfg.period_s
        start = sk - self.cfg.back_s
        if reached is not None and math.isfinite(reached):
            start = min(start, reached - self.cfg.back_s)
        return self._segment(start, sk + self.cfg.horizon_s, k, self.send_point(k))

    def stop_message(self, s_now: float, ahead_s: float = 0.05) -> HorizonMessage:
        """A message that brakes along the path to rest from about plan time ``s_now + ahead_s`` (to stop a
        stream smoothly; index = count - 1: nothing follows)."""
        return self._segment(s_now - self.cfg.back_s, s_now + ahead_s, self.count - 1, s_now)

    def warped_message(self, k: int, warp: Warp, reached: float | None = None) -> HorizonMessage:
        """Message ``k`` on the time axis of ``warp`` (see the module docstring): its points every ``dt`` of
        message time from where its plan part starts (or message time 0), the warped stretch's positions on the
        plan's cubic at the warp's plan times and velocities times the warp's rate, each point's flow the plan's
        volume between its plan time and the next point's over the message time between them; from ``warp.t2``
        on the message's own samples. A warp that does not end before the path part does is not applied."""
        m = self.message(k, reached=reached)
        dt = self.dt
        if warp.t2 >= m.path_end_s - dt or warp.t2 <= m.tfs[0]:
            return m
        tau0 = max(0.0, warp.message_time(float(m.tfs[0])))
        ja = int(math.floor(tau0 / dt + 1e-9))  # at or before where the plan part starts
        jb = int(math.ceil(warp.t2 / dt - 1e-9))
        keep = m.tfs >= jb * dt - 1e-9
        tau_w = np.arange(ja, jb) * dt
        p_w = warp.plan_time(tau_w)
        qw, dqw = self._hermite(p_w)
        qdw = dqw * warp.rate(tau_w)[:, None]
        tfs = np.r_[tau_w, m.tfs[keep]]
        prog = np.r_[p_w, m.progress[keep]]
        # volumes per point: the plan's between consecutive plan times (identity points keep the plan's values)
        s = self.s
        cum_v = np.r_[0.0, np.cumsum(s.flow[:-1] * dt)]
        cum_f = np.r_[0.0, np.cumsum(s.feed_rate[:-1] * dt)]
        nxt = np.r_[p_w[1:], prog[len(p_w)]] if keep.any() else np.r_[p_w[1:], p_w[-1]]
        nxt_tau = np.r_[tau_w[1:], tfs[len(tau_w)]] if keep.any() else np.r_[tau_w[1:], tau_w[-1] + dt]
        span = np.maximum(nxt_tau - tau_w, 1e-12)
        fw = (np.interp(nxt, s.t, cum_v) - np.interp(p_w, s.t, cum_v)) / span
        feedw = (np.interp(nxt, s.t, cum_f) - np.interp(p_w, s.t, cum_f)) / span
        flow = np.r_[fw, m.flow[keep]]
        feed = np.r_[feedw, m.feed_rate[keep]]
        ext = np.r_[fw > 0, m.extruding[keep]].astype(bool)
        return HorizonMessage(m.index, m.count, m.send_s, tfs, np.vstack([qw, m.q[keep]]),
                              np.vstack([qdw, m.qd[keep]]), flow, feed, ext, m.path_end_s, progress=prog, warp=warp)

    def _hermite(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions and d/d(plan time) on the plan's cubic (through its samples, with their velocities) at plan
        times ``p``: the curve a controller interpolates between the samples."""
        s, dt = self.s, self.dt
        i = np.clip(np.floor(p / dt + 1e-12).astype(int), 0, len(s.t) - 2)
        h = np.clip((p - s.t[i]) / dt, 0.0, 1.0)[:, None]
        q0, q1, v0, v1 = s.q[i], s.q[i + 1], self.qd[i] * dt, self.qd[i + 1] * dt
        h2, h3 = h * h, h * h * h
        q = (2 * h3 - 3 * h2 + 1) * q0 + (h3 - 2 * h2 + h) * v0 + (-2 * h3 + 3 * h2) * q1 + (h3 - h2) * v1
        dq = ((6 * h2 - 6 * h) * q0 + (3 * h2 - 4 * h + 1) * v0 + (-6 * h2 + 6 * h) * q1 + (3 * h2 - 2 * h) * v1) / dt
        return q, dq

    def _segment(self, s_from: float, s_to: float, k: int, send_s: float) -> HorizonMessage:
        c, dt, s = self.cfg, self.dt, self.s
        m = len(s.t)
        j0 = min(m - 1, max(0, int(math.floor(s_from / dt + 1e-9))))
        j1 = min(m - 1, max(j0, int(math.ceil(s_to / dt - 1e-9))))
        idx = np.arange(j0, j1 + 1)
        tfs, q, qd = s.t[idx], s.q[idx], self.qd[idx]
        flow, ext = s.flow[idx], s.extruding[idx]
        feed = s.feed_rate[idx]
        path_end = float(s.t[j1])
        prog = tfs.copy()
        if j1 < m - 1:
            nt = max(1, int(round(c.stop_s / dt)))
            tau = np.arange(1, nt + 1) * dt
            T = nt * dt
            rate = 1.0 - tau / T
            sp = path_end + tau - tau**2 / (2 * T)
            # the tail lies within stop_s / 2 beyond path_end: interpolate on that stretch of the plan only
            w = slice(j1, min(m, j1 + nt + 2))
            tw = s.t[w]
            qt = np.stack([np.interp(sp, tw, s.q[w, j]) for j in range(s.q.shape[1])], axis=1)
            vt = np.stack([np.interp(sp, tw, self.qd[w, j]) for j in range(s.q.shape[1])], axis=1) * rate[:, None]
            vt[-1] = 0.0
            ii = np.clip(j1 + np.searchsorted(tw, sp, side="right") - 1, 0, m - 1)
            tfs = np.r_[tfs, path_end + tau]
            prog = np.r_[prog, sp]
            q, qd = np.vstack([q, qt]), np.vstack([qd, vt])
            flow = np.r_[flow, s.flow[ii] * rate]
            feed = np.r_[feed, s.feed_rate[ii] * rate]
            ext = np.r_[ext, s.extruding[ii] & (rate > 0)]
        return HorizonMessage(k, self.count, send_s, tfs, q, qd, flow, feed, ext.astype(bool), path_end,
                              progress=prog)

    def whole(self, spacing_s: float = 0.01, start_delay_s: float | None = None) -> HorizonMessage:
        """The whole trajectory as one message (a FollowJointTrajectory goal): every ``spacing_s`` of plan
        time (and the last sample), ``time_from_start`` = plan time + ``start_delay_s``."""
        d = self.cfg.start_delay_s if start_delay_s is None else start_delay_s
        s, m = self.s, len(self.s.t)
        step = max(1, int(round(spacing_s / s.dt)))
        idx = np.unique(np.r_[np.arange(0, m, step), m - 1])
        # the flow of each kept point: the mean over the samples it stands for (the volume is kept)
        seg = np.add.reduceat(s.flow, idx) / np.diff(np.r_[idx, m])
        fseg = np.add.reduceat(s.feed_rate, idx) / np.diff(np.r_[idx, m])
        return HorizonMessage(0, 1, 0.0, s.t[idx] + d, s.q[idx], self.qd[idx], seg, fseg, seg > 0,
                              float(s.t[-1]), progress=s.t[idx] + d)


def arrival_window(delays_s, rate: float = 1.0, recent: int = 20) -> float:
    """How much later than predicted (s of controller time) a message re-stamped under speed scaling may
    arrive, from the delivery delays seen so far (``delays_s``: controller seconds from sending to the first
    sample, oldest first; ``rate``: controller seconds per second of the sender's clock): the warp of
    :meth:`StreamSchedule.take` covers arrivals up to that late (an earlier one is always covered). The arrival
    is predicted with the median of the latest delays, so the window is 1.5 times the largest recent delay
    beyond their median, plus 20 ms, within [40, 300] ms (times ``rate``)."""
    d = np.asarray(list(delays_s)[-recent:], float)
    lo, hi = 0.04 * rate, 0.3 * rate
    if len(d) < 4:
        return 0.1 * rate
    return float(np.clip(1.5 * (d.max() - np.median(d[-8:])) + 0.02 * rate, lo, hi))


def anchor(t_arrival_ns: int, s_at_arrival: float) -> int:
    """Header stamp (ns) that makes a message with ``time_from_start`` = plan time sample plan time
    ``s_at_arrival`` when the controller first samples it at ``t_arrival_ns``."""
    return int(t_arrival_ns - round(s_at_arrival * 1e9))


class StreamSchedule:
    """Which message is due and how to stamp it, from the controller's progress (plan time it has reached at
    a controller time, and its speed scaling)."""

    def __init__(self, stream: HorizonStream):
        self.stream = stream
        self.next = 0
        self.stamp_ns: int | None = None

    @property
    def done(self) -> bool:
        return self.next >= self.stream.count

    def due(self, s_now: float) -> bool:
        return not self.done and (self.next == 0 or s_now >= self.stream.send_point(self.next))

    def take(self, t_ns: int, s_at: float, scaling: float = 1.0, t_arrival_ns: int | None = None,
             window_s: float = 0.0, rate: float = 1.0, reached: float | None = None,
             sent_ns: int | None = None) -> tuple[int, HorizonMessage]:
        """(header stamp, message) of the next message, given that the controller was at plan time ``s_at`` at
        controller time ``t_ns`` (its latest state, or a prediction), runs at speed scaling ``scaling`` and will
        first sample the message at about ``t_arrival_ns`` (default ``t_ns``); ``reached``: a plan time the
        robot is known to have reached (default ``s_at``). The first message starts ``start_delay_s``
        (times ``rate``, controller seconds per second of the sender's clock) after ``t_ns``, from where the
        robot stands at rest (the controller holds it there until then, whatever the delivery delay).
        A later one is stamped so that at ``t_arrival_ns`` its plan time is
        ``s_pred = s_at + scaling * (t_arrival_ns - t_ns)``: the controller samples inside it at once (its first
        point lies ``back_s`` or more before ``reached``, even when the message is sent before its send point
        is reached) and continues the path. Under speed scaling ``0 < c < 1`` with ``window_s`` > 0 the message
        carries a :class:`Warp` that covers arrivals up to ``window_s`` later than predicted (and any earlier):
        wherever in that window it arrives, its first sample is where the robot is (at full speed the stamp is
        exact whatever the arrival). The warp's window is kept within ``0.6 * period_s - warp_ramp_s`` of plan
        time (``c * window_s``), so the robot has left it before the next message is due. An arrival earlier than
        predicted is covered back to ``sent_ns`` (the message cannot arrive before it is sent; default
        ``t_ns``): the message starts there, and its time there must not be negative, which shortens the window
        of a message near the plan's start (none is left: no warp)."""
        k = self.next
        cfg = self.stream.cfg
        if k == 0:
            self.stamp_ns = int(t_ns + round(cfg.start_delay_s * max(float(rate), 1.0) * 1e9))
            m = self.stream.message(0)
        else:
            ta = int(t_ns if t_arrival_ns is None else t_arrival_ns)
            c = float(scaling)
            s_pred = s_at + c * (ta - int(t_ns)) * 1e-9
            reached = s_at if reached is None else reached
            m = None
            early = max(0.0, (ta - int(t_ns if sent_ns is None else sent_ns)) * 1e-9)
            if 0.0 < c < 1.0 and window_s > 0:
                R = cfg.warp_ramp_s
                w = min(float(window_s), max(0.0, 0.6 * cfg.period_s - R) / c,
                        (s_pred - early) / (1.0 - c) - R / 2)  # u - early >= 0: no negative message time
                if w > 0.0:
                    warp = Warp.for_arrival(s_pred, c, w, R)
                    # the message holds where the robot is at the earliest arrival
                    reached = min(reached, float(warp.plan_time(warp.u - early)) + cfg.back_s)
                    m = self.stream.warped_message(k, warp, reached)
                    if m.warp is not None:
                        self.stamp_ns = anchor(ta, warp.u)
                    else:
                        m = None
            if m is None:
                self.stamp_ns = anchor(ta, s_pred)
                m = self.stream.message(k, reached)
        self.next += 1
        return self.stamp_ns, m


class ControllerProgress:
    """Where the controller is on the plan, from its states, for the messages a :class:`StreamSchedule` hands
    out (the trajectory node's view of the stream, ROS-free). A state is (controller time, trajectory time of the
    message it executes: ``reference.time_from_start``); a message's :attr:`~HorizonMessage.progress` maps its
    trajectory time to plan time (a warp at its start, plan time, a braking tail), and the robot's trajectory time
    advances at the speed scaling. When a message is sent, the prediction is its own model: at its predicted
    arrival the robot is at the trajectory time it was stamped for. A state counts only once the message has
    arrived for sure (its predicted arrival plus the lateness its warp covers, plus 10 ms; before, a state may
    still be the previous message's, on another time axis), and only when it lies near the predicted plan time
    (else it belongs to another trajectory, or to none of ours yet)."""

    def __init__(self, schedule: StreamSchedule):
        self.schedule = schedule
        # (controller time, trajectory time, the message): the latest state that counts, or the latest message's
        # model of its arrival
        self.anchor: tuple[int, float, HorizonMessage | None] | None = None
        self.reached: float | None = None  # the furthest plan time the robot is known to have reached
        self.valid_after: int | None = None
        self.last: HorizonMessage | None = None

    @staticmethod
    def _plan_time(m: HorizonMessage | None, rel: float) -> float:
        if m is None or m.progress is None:
            return rel
        if rel < m.tfs[0]:  # the first message before its start: plan time before 0, the robot waits at rest
            return rel if m.index == 0 else float(m.progress[0])
        return float(np.interp(rel, m.tfs, m.progress))

    def observe(self, t_ns: int, rel_s: float, scaling: float) -> None:
        """A controller state: at controller time ``t_ns`` the trajectory time ``rel_s``."""
        if self.valid_after is None or t_ns < self.valid_after:
            return
        p = self._plan_time(self.last, rel_s)
        if self.anchor is not None:
            pred = self.plan_time(t_ns, scaling)
            if abs(p - pred) >= 0.3 or (pred < -0.02 and rel_s >= 0.0):
                return  # another trajectory's state, or none of ours yet (while ours waits, its time is negative)
        self.anchor = (t_ns, rel_s, self.last)
        self.reached = p if self.reached is None else max(self.reached, p)

    def plan_time(self, t_ns: int, scaling: float) -> float:
        """The plan time predicted at controller time ``t_ns`` (-1 before any is known)."""
        if self.anchor is None:
            return -1.0
        t0, rel, m = self.anchor
        return self._plan_time(m, rel + scaling * (t_ns - t0) * 1e-9)

    def take(self, t_arrival_ns: int, scaling: float, window_s: float = 0.0, rate: float = 1.0,
             sent_ns: int | None = None) -> tuple[int, HorizonMessage]:
        """The next message, sent at ``sent_ns`` and stamped for its predicted arrival at ``t_arrival_ns``
        (controller times; see :meth:`StreamSchedule.take`)."""
        sched = self.schedule
        first = sched.next == 0 or self.anchor is None
        if first:
            stamp, m = sched.take(t_arrival_ns, 0.0, rate=rate)
        else:
            s_arr = self.plan_time(t_arrival_ns, scaling)
            reached = self._plan_time(self.anchor[2], self.anchor[1]) if self.reached is None else self.reached
            stamp, m = sched.take(t_arrival_ns, s_arr, scaling, t_arrival_ns, window_s=window_s, reached=reached,
                                  sent_ns=sent_ns)
        self.last = m
        self.anchor = (t_arrival_ns, (t_arrival_ns - stamp) * 1e-9, m)  # its model: stamped for that arrival
        lateness = m.warp.window if m.warp is not None else 0.0
        self.valid_after = t_arrival_ns + int(round((lateness + 0.01) * 1e9))
        return stamp, m
