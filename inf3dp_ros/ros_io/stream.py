"""Trajectories for the controller: sampling at 500 Hz, chunking for streaming, command checks, flange poses.

The robot stage writes ``trajectory.npz`` (``t`` s, ``q`` (M, 6) rad, ``flow`` mm^3/s, ...). For streaming,
:func:`sample` resamples it on the controller's 2 ms grid and :func:`make_chunks` cuts it into chunks whose
``time_from_start`` is relative to the chunk start: chunk k holds samples ``k*n .. k*n+n-1`` at
``dt, 2 dt, ..., n dt``, so consecutive chunks join seamlessly when appended. Extrusion (flow, feed rate, on/off)
is carried per sample, in SI units (m^3/s, m/s). Joint limits and forward kinematics are the selected robot's
(:mod:`inf3dp_ros.printer.arm`, :mod:`inf3dp_ros.robot.kinematics`); the filament is the printer profile's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, PlanError
from ..printer.arm import get_robot
from ..printer.profile import DEFAULT_PROFILE, PROFILES
from ..rotations import rot_to_quat_xyzw as rot_to_quat  # noqa: F401 - the nodes' pose messages
from .topics import CONTROL_RATE_HZ, JOINT_NAMES

FILAMENT_DIAMETER_M = PROFILES[DEFAULT_PROFILE].filament_diameter_mm * 1e-3
"""Filament diameter (m) of the default printer profile (feed rate = flow / filament cross-section)."""


def _position_limits(robot: str) -> np.ndarray:
    spec = get_robot(robot)
    return np.minimum(np.abs(spec.q_lower), np.abs(spec.q_upper))


@dataclass
class Limits:
    """What the (mock) controller accepts (default: the UR5e's limits; :meth:`for_robot` for another)."""

    position: np.ndarray = field(default_factory=lambda: _position_limits("ur5e"))
    """|q_i| limit per joint (rad)."""
    velocity: np.ndarray = field(default_factory=lambda: np.asarray(get_robot("ur5e").v_max, dtype=float))
    """|qd_i| limit per joint (rad/s); a step between two points faster than this is a discontinuity."""
    velocity_tolerance: float = 0.05
    """Relative slack on the velocity limit (rounding of sampled trajectories)."""

    @classmethod
    def for_robot(cls, robot: str) -> Limits:
        """The joint position and velocity limits of ``robot`` (``ur5e``, ``ur5``, ``ur10``)."""
        return cls(position=_position_limits(robot), velocity=np.asarray(get_robot(robot).v_max, dtype=float))


@dataclass
class Sampled:
    """A trajectory on the controller grid (SI units)."""

    t: np.ndarray  # (M,) s, t[i] = i * dt
    q: np.ndarray  # (M, 6) rad
    qd: np.ndarray  # (M, 6) rad/s
    flow: np.ndarray  # (M,) m^3/s
    extruding: np.ndarray  # (M,) bool
    dt: float
    filament_diameter_m: float = FILAMENT_DIAMETER_M

    @property
    def duration(self) -> float:
        return float(self.t[-1]) if len(self.t) else 0.0

    @property
    def feed_rate(self) -> np.ndarray:
        """Filament feed rate (m/s) for the filament of ``filament_diameter_m``."""
        return self.flow / (np.pi * (self.filament_diameter_m / 2) ** 2)


def load_trajectory(path: str | Path) -> dict[str, np.ndarray]:
    """Read a plan's ``trajectory.npz`` (or the file itself) and check it."""
    p = Path(path)
    if p.is_dir():
        p = p / "trajectory.npz"
    if not p.is_file():
        raise PlanError(f"{p} missing: run `inf3dp trajectory` (or ~/compute_trajectory) first")
    from ..planfiles import check_array, damaged, read_npz

    d = read_npz(p)
    t = check_array(p, d, "t", (None,)).astype(float)
    q = check_array(p, d, "q", (len(t), 6)).astype(float)
    if len(t) < 2:
        raise damaged(p, f"expected at least 2 trajectory points, got {len(t)}")
    if np.any(np.diff(t) < 0):
        raise damaged(p, "t is not non-decreasing")
    check_array(p, d, "flow", (len(t),), required=False)
    d["t"], d["q"] = t, q
    if "flow" not in d:
        d["flow"] = np.zeros(len(t))
    return d


def sample(t: np.ndarray, q: np.ndarray, flow_mm3_s: np.ndarray | None = None,
           rate_hz: float = CONTROL_RATE_HZ, filament_diameter_m: float = FILAMENT_DIAMETER_M) -> Sampled:
    """Resample (t, q, flow) on the grid ``0, dt, 2 dt, ...`` (linear interpolation; t starts at 0)."""
    t = np.asarray(t, float) - float(t[0])
    q = np.asarray(q, float)
    dt = 1.0 / rate_hz
    n = int(np.floor(t[-1] / dt + 1e-9)) + 1
    ts = np.arange(n) * dt
    # make t strictly increasing for interpolation (duplicate stamps: keep the last)
    keep = np.r_[np.diff(t) > 0, True]
    tk, qk = t[keep], q[keep]
    if len(tk) == 1:
        qs = np.repeat(qk, n, axis=0)
    else:
        qs = np.stack([np.interp(ts, tk, qk[:, j]) for j in range(6)], axis=1)
    qd = np.zeros_like(qs)
    if n > 1:
        qd[1:] = np.diff(qs, axis=0) / dt
        qd[0] = qd[1] if n > 1 else 0.0
    if flow_mm3_s is None:
        fs = np.zeros(n)
    else:
        f = np.asarray(flow_mm3_s, float)[keep]
        # flow is piecewise constant per segment: take the value at the segment start (no interpolation
        # across the on/off edges of travel moves)
        idx = np.clip(np.searchsorted(tk, ts, side="right") - 1, 0, len(tk) - 1)
        fs = np.maximum(f[idx], 0.0)
    flow_si = fs * 1e-9
    return Sampled(ts, qs, qd, flow_si, flow_si > 0, dt, filament_diameter_m)


def approach(q_from: np.ndarray, q_to: np.ndarray, rate_hz: float = CONTROL_RATE_HZ,
             max_vel: float = 0.5) -> Sampled:
    """Smooth (quintic) joint move from ``q_from`` to ``q_to`` with peak joint speed ``max_vel`` rad/s,
    extruder off. Used to bring the robot to a trajectory's first point."""
    q_from, q_to = np.asarray(q_from, float), np.asarray(q_to, float)
    dq = q_to - q_from
    dist = float(np.max(np.abs(dq)))
    dur = max(1.875 * dist / max_vel, 0.1)  # peak of the quintic blend is 1.875 * mean speed
    dt = 1.0 / rate_hz
    n = int(np.ceil(dur / dt)) + 1
    s = np.linspace(0.0, 1.0, n)
    b = 10 * s**3 - 15 * s**4 + 6 * s**5
    q = q_from + b[:, None] * dq
    return sample(np.arange(n) * dt, q, None, rate_hz)


def concat(a: Sampled, b: Sampled) -> Sampled:
    """``a`` then ``b`` (b's first sample follows a's last one by one dt)."""
    n = len(a.t) + len(b.t)
    return Sampled(np.arange(n) * a.dt, np.vstack([a.q, b.q]), np.vstack([a.qd, b.qd]),
                   np.r_[a.flow, b.flow], np.r_[a.extruding, b.extruding], a.dt, b.filament_diameter_m)


@dataclass
class Chunk:
    index: int
    count: int
    tfs: np.ndarray  # (n,) s, time from the chunk start
    q: np.ndarray  # (n, 6)
    qd: np.ndarray  # (n, 6)
    flow: np.ndarray  # (n,) m^3/s
    feed_rate: np.ndarray  # (n,) m/s
    extruding: np.ndarray  # (n,) bool

    @property
    def duration(self) -> float:
        return float(self.tfs[-1])


def make_chunks(s: Sampled, chunk_s: float = 0.5) -> list[Chunk]:
    """Cut ``s`` into chunks of ``chunk_s`` seconds (the last may be shorter)."""
    if not chunk_s > 0:
        raise InputError("chunk duration must be positive")
    n = max(1, int(round(chunk_s / s.dt)))
    m = len(s.t)
    count = (m + n - 1) // n
    feed = s.feed_rate
    out = []
    for k in range(count):
        sl = slice(k * n, min(m, (k + 1) * n))
        npts = sl.stop - sl.start
        out.append(Chunk(k, count, (np.arange(npts) + 1) * s.dt, s.q[sl], s.qd[sl], s.flow[sl], feed[sl],
                         s.extruding[sl]))
    return out


def check_points(q_prev: np.ndarray, q: np.ndarray, dt: np.ndarray, limits: Limits | None = None) -> str:
    """Why the commanded points ``q`` (n, 6), reached at time steps ``dt`` (n,) after the previous point
    ``q_prev``, must be refused; ``""`` if they are acceptable."""
    lim = limits or Limits()
    q = np.asarray(q, float)
    if q.ndim != 2 or q.shape[1] != 6 or len(q) == 0:
        return f"expected (n, 6) joint positions, got shape {q.shape}"
    if not np.all(np.isfinite(q)):
        i = int(np.argwhere(~np.isfinite(q))[0, 0])
        return f"point {i} contains NaN/inf"
    dt = np.asarray(dt, float)
    if not np.all(np.isfinite(dt)) or np.any(dt <= 0):
        return "time_from_start must be strictly increasing"
    over = np.abs(q) > lim.position + 1e-9
    if np.any(over):
        i, j = (int(v) for v in np.argwhere(over)[0])
        return (f"point {i}: {JOINT_NAMES[j]} = {q[i, j]:.4f} rad is beyond its limit "
                f"±{lim.position[j]:.4f} rad")
    prev = np.vstack([np.asarray(q_prev, float)[None, :], q[:-1]])
    vel = np.abs(q - prev) / dt[:, None]
    bad = vel > lim.velocity * (1 + lim.velocity_tolerance) + 1e-6
    if np.any(bad):
        i, j = (int(v) for v in np.argwhere(bad)[0])
        what = "the current position" if i == 0 else f"point {i - 1}"
        return (f"discontinuous command: point {i} moves {JOINT_NAMES[j]} by {abs(q[i, j] - prev[i, j]):.4f} rad "
                f"in {dt[i] * 1e3:.1f} ms from {what} ({vel[i, j]:.2f} rad/s > limit {lim.velocity[j]:.2f} rad/s)")
    return ""


def tool0_pose(q: np.ndarray, robot: str = "ur5e") -> np.ndarray:
    """Base -> tool0 (flange) transform (4, 4), metres, of ``robot`` at ``q`` (6,); ``(N, 4, 4)`` for ``(N, 6)``."""
    from ..robot.kinematics import fk

    q = np.asarray(q, float)
    T = fk(get_robot(robot), np.atleast_2d(q))
    return T[0] if q.ndim == 1 else T
