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
prediction is exact whatever the delivery delay (the stamp is the previous one); under scaling ``c`` an error
``e`` in the predicted arrival would shift the plan time by ``(1 - c) e`` along the path, in one control cycle;
so under scaling each message's motion starts a lead beyond the predicted plan time (larger than the arrival
errors seen), and the controller blends from the robot's state to that first point, then follows the path
exactly. The extrusion follows the plan time the controller reaches, not the clock
(:class:`~inf3dp_ros.ros_io.jtc.ExtruderModel`), so such a shift changes neither the path nor the volume laid
per millimetre of it.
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

    def __post_init__(self) -> None:
        for k in ("period_s", "horizon_s", "back_s", "stop_s", "start_delay_s"):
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
    etfs: np.ndarray | None = None  # times of flow/feed_rate/extruding when they start before tfs (else tfs)
    progress: np.ndarray | None = None  # plan time reached at each extrusion point (None: extrusion_times)

    @property
    def extrusion_times(self) -> np.ndarray:
        return self.tfs if self.etfs is None else self.etfs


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

    def message(self, k: int, s_from: float | None = None, reached: float | None = None) -> HorizonMessage:
        """Message ``k``; ``s_from``: its motion starts there instead (the controller blends from where the
        robot is to that first point; the extrusion keeps the earlier points, ``etfs``); ``reached``: a plan
        time the controller has reported reaching (the robot is there or beyond): the message starts
        ``back_s`` before it if that is earlier than its own start, so that it holds where the robot is when
        it arrives even if it is sent early (a sender that overestimates the controller's progress, as when a
        simulated controller's clock stalls)."""
        if not 0 <= k < self.count:
            raise IndexError(k)
        sk = k * self.cfg.period_s
        start = sk - self.cfg.back_s
        if reached is not None and math.isfinite(reached):
            start = min(start, reached - self.cfg.back_s)
        m = self._segment(start, sk + self.cfg.horizon_s, k, self.send_point(k))
        if s_from is None or s_from <= m.tfs[0]:
            return m
        keep = m.tfs >= min(s_from, m.path_end_s - self.dt) - 1e-9
        return HorizonMessage(m.index, m.count, m.send_s, m.tfs[keep], m.q[keep], m.qd[keep], m.flow, m.feed_rate,
                              m.extruding, m.path_end_s, etfs=m.tfs, progress=m.progress)

    def stop_message(self, s_now: float, ahead_s: float = 0.05) -> HorizonMessage:
        """A message that brakes along the path to rest from about plan time ``s_now + ahead_s`` (to stop a
        stream smoothly; index = count - 1: nothing follows)."""
        return self._segment(s_now - self.cfg.back_s, s_now + ahead_s, self.count - 1, s_now)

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


def blend_lead(delays_s, rate: float = 1.0, recent: int = 20) -> float:
    """The lead (s of plan time) by which a message re-stamped under speed scaling starts its motion beyond the
    plan time predicted for its arrival, from the delivery delays seen so far (``delays_s``: controller
    seconds from sending to the first sample, oldest first; ``rate``: controller seconds per second of the
    sender's clock). The arrival is predicted with the median of the latest delays; one later than that by
    more than the lead would be sampled inside the message, ahead of the robot (a jump, which the controller
    or the robot refuses), while an earlier one only lengthens the blend. So the lead is 1.5 times the largest
    recent delay beyond their median, plus 20 ms, within [40, 300] ms (times ``rate``): longer leads blend
    over more of the path, which the blend then approximates less closely."""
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
             lead_s: float = 0.0, rate: float = 1.0) -> tuple[int, HorizonMessage]:
        """(header stamp, message) of the next message, given that the controller was at plan time ``s_at`` at
        controller time ``t_ns`` (its latest state), runs at speed scaling ``scaling`` and will first sample
        the message at about ``t_arrival_ns`` (default ``t_ns``). The first message starts ``start_delay_s``
        (times ``rate``, controller seconds per second of the sender's clock) after ``t_ns``, from where the
        robot stands at rest (the controller holds it there until then, whatever the delivery delay).
        A later one is stamped so that at ``t_arrival_ns`` its plan time is
        ``s_at + scaling * (t_arrival_ns - t_ns)``: the controller samples inside it at once (its first point
        lies ``back_s / 2`` or more in the past, and ``back_s`` or more before ``s_at``, even when the message is
        sent before its send point is reached) and continues the path. Under speed scaling below 1 with
        ``lead_s`` > 0 the motion starts ``lead_s`` of plan time beyond that predicted plan time: the controller
        blends from wherever the robot is to that first point, so an arrival up to ``lead_s`` of controller
        time later than predicted never makes the robot jump (at full speed the stamp is exact whatever the
        arrival, and the message is sampled inside)."""
        k = self.next
        s_from, reached = None, None
        if k == 0:
            self.stamp_ns = int(t_ns + round(self.stream.cfg.start_delay_s * max(float(rate), 1.0) * 1e9))
        else:
            ta = int(t_ns if t_arrival_ns is None else t_arrival_ns)
            s_pred = s_at + float(scaling) * (ta - int(t_ns)) * 1e-9
            self.stamp_ns = anchor(ta, s_pred)
            reached = s_at
            if scaling < 1.0 and lead_s > 0:
                s_from = s_pred + lead_s
        self.next += 1
        return self.stamp_ns, self.stream.message(k, s_from, reached)
