"""Time parametrisation of a joint path q(s) given at path knots (arc length s of the nozzle, mm).

Pattern (see the robot facts): the joints follow a C2 cubic spline q(s) through the IK solutions; a 1-DOF
ruckig profile on s (from rest to rest, cruise speed = the commanded nozzle speed) gives s(t), so the nozzle
moves at constant speed outside the ramps. The profile's limits are derived from the spline's derivatives so
that every joint stays within its velocity / acceleration / jerk limit:

    qd = q' sd,   qdd = q'' sd^2 + q' sdd,   qddd = q''' sd^3 + 3 q'' sd sdd + q' sddd.

Where the joint limits bind (the commanded speed is not feasible on a segment), ``limit_mode="zones"`` slows
down only there: the local feasible speed v_max(s) (joint v/a/j limits over q', q'', q''' of the spline) marks
zones, each held at its lowest feasible speed, with jerk-limited ramps down before and up after, chained state
to state with ruckig (:class:`ChainProfile`, :func:`plan_zones`); a layout whose dense check breaks a limit is
retried with lower / wider zones, else the run falls back to ``"slow"``. Or the whole segment
runs at the highest feasible constant speed (``limit_mode="slow"``, constant flow), or TOPP-RA computes the
time-optimal speed along s under joint velocity/acceleration limits and ``sd <= v`` (``"toppra"``; it bounds
acceleration, not jerk). Ruckig is only ever called state to state: never with intermediate waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy.interpolate import PPoly, make_interp_spline
from scipy.linalg import solve_banded


@dataclass
class JointLimits:
    """Per-joint limits used for timing (rad, s)."""

    v: np.ndarray
    a: np.ndarray
    j: np.ndarray


@dataclass
class SegmentTiming:
    """Timing of one path segment: rows at the knots plus dense samples for checking."""

    t: np.ndarray  # (n,) s, relative to the segment start, at the knots
    sd: np.ndarray  # (n,) mm/s path speed at the knots
    q: np.ndarray  # (n, 6)
    qd: np.ndarray
    qdd: np.ndarray
    duration: float
    v_run: float  # cruise speed actually used (mm/s)
    mode: str  # "ruckig" | "toppra" | "still"
    peak_qd: np.ndarray  # (6,) over dense samples
    peak_qdd: np.ndarray
    peak_qddd: np.ndarray
    dense_t: np.ndarray  # dense samples (for speed checks)
    dense_s: np.ndarray
    dense_sd: np.ndarray
    binding: str = ""  # the joint limit that lowered the cruise speed ("" = none)
    zones: list = field(default_factory=list)  # [(s_start, s_end, v, ...)] speed zones (limit_mode "zones")


def _spline(s: np.ndarray, q: np.ndarray):
    """The joint spline through the knots: natural cubic from 4 knots (fewer: the interpolating polynomial)."""
    if len(s) >= 4:
        return _natural_cubic(s, q)
    k = min(len(s) - 1, 3)
    return make_interp_spline(s, q, k=k, axis=0)


def _natural_cubic(x: np.ndarray, y: np.ndarray) -> PPoly:
    """The natural cubic spline through ``(x, y)`` (x strictly increasing, y (n, d)), as scipy's
    ``CubicSpline(bc_type="natural")`` but built directly (the timing builds tens of thousands of them): the
    knots' second derivatives from the tridiagonal system, then each piece's polynomial."""
    h = np.diff(x)
    dy = np.diff(y, axis=0) / h[:, None]
    n = len(x)
    M = np.zeros((n,) + y.shape[1:])
    ab = np.zeros((3, n - 2))
    ab[0, 1:] = h[1:-1]
    ab[1] = 2.0 * (h[:-1] + h[1:])
    ab[2, :-1] = h[1:-1]
    M[1:-1] = solve_banded((1, 1), ab, 6.0 * (dy[1:] - dy[:-1]), check_finite=False)
    c = np.empty((4, n - 1) + y.shape[1:])
    c[0] = (M[1:] - M[:-1]) / (6.0 * h[:, None])
    c[1] = 0.5 * M[:-1]
    c[2] = dy - h[:, None] * (2.0 * M[:-1] + M[1:]) / 6.0
    c[3] = y[:-1]
    return PPoly.construct_fast(c, x)


def _eval_sample_points(s: np.ndarray) -> np.ndarray:
    f = np.linspace(0, 1, 5)[:-1]
    ds = np.diff(s)
    pts = (s[:-1, None] + ds[:, None] * f[None]).ravel()
    return np.append(pts, s[-1])


def time_segment(s: np.ndarray, q: np.ndarray, v_cmd: float, a_path: float, j_path: float, lim: JointLimits,
                 limit_mode: Literal["zones", "slow", "toppra"] = "toppra", dense_dt: float = 0.004,
                 safety: float = 0.95) -> SegmentTiming:
    """Time one segment from rest to rest. ``s`` strictly increasing (mm), ``q (n, 6)`` at ``s``."""
    s = np.asarray(s, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    L = float(s[-1] - s[0])
    if len(s) < 2 or L <= 1e-9:
        z = np.zeros((len(s), 6))
        return SegmentTiming(np.zeros(len(s)), np.zeros(len(s)), q, z, z, 0.0, 0.0, "still", np.zeros(6),
                             np.zeros(6), np.zeros(6), np.zeros(1), np.zeros(1), np.zeros(1))
    s0 = s - s[0]
    sp = _spline(s0, q)
    ss = _eval_sample_points(s0)
    d1 = np.abs(sp(ss, 1))
    d2 = np.abs(sp(ss, 2)) if len(s) >= 3 else np.zeros_like(d1)
    d3 = np.abs(sp(ss, 3)) if len(s) >= 4 else np.zeros_like(d1)
    tiny = 1e-12
    bounds = {
        "velocity": float(np.min(lim.v / np.maximum(d1, tiny))) * safety,
        "acceleration": float(np.min(np.sqrt(lim.a / np.maximum(d2, tiny)))) * 0.8,
        "jerk": float(np.min(np.cbrt(lim.j / np.maximum(d3, tiny)))) * 0.8,
    }
    binding = min(bounds, key=bounds.get)
    v_run = min(v_cmd, bounds[binding])
    if v_run >= v_cmd:
        binding = ""
    mode = "ruckig"
    if v_run < v_cmd * (1 - 1e-6) and limit_mode == "zones":
        vlim = np.minimum(np.minimum(lim.v[None] / np.maximum(d1, tiny) * safety,
                                     np.sqrt(lim.a[None] / np.maximum(d2, tiny)) * 0.8),
                          np.cbrt(lim.j[None] / np.maximum(d3, tiny)) * 0.8).min(1)
        zt = _zones_segment(s0, q, sp, ss, vlim, d1, d2, d3, v_cmd, a_path, j_path, lim, dense_dt, safety, binding)
        if zt is not None:
            return zt
    if v_run < v_cmd * (1 - 1e-6) and limit_mode == "toppra":
        try:
            return _toppra_segment(s0, q, sp, v_cmd, a_path, lim, dense_dt, safety)
        except Exception:  # noqa: BLE001 - TOPP-RA can fail numerically: fall back to the slow constant speed
            mode = "ruckig"
    # path acceleration / jerk allowed at this cruise speed (joint limits during the ramps): the acceleration
    # takes the joint acceleration's room left after d2 sd^2, and half the jerk's room left after d3 sd^3 goes
    # to the 3 d2 sd sdd term; the path jerk takes the rest (all positive: v_run keeps the terms of sd alone
    # within 0.8^2 and 0.8^3 of the limits)
    a_j = (lim.a - d2 * v_run**2) / np.maximum(d1, tiny)
    j_room = np.maximum(lim.j - d3 * v_run**3, 0.0)
    a_jk = 0.5 * j_room / np.maximum(3 * d2 * v_run, tiny)
    a_run = max(min(a_path, float(a_j.min()) * safety, float(a_jk.min())), tiny)
    j_j = (lim.j - d3 * v_run**3 - 3 * d2 * v_run * a_run) / np.maximum(d1, tiny)
    j_run = max(min(j_path, float(j_j.min()) * safety), tiny)
    traj = _ruckig_1dof(L, v_run, a_run, j_run)
    T = float(traj.duration)
    # knot times: first time the profile reaches each s
    ev = _Eval1D(traj)
    t_k = np.empty(len(s0))
    t_k[-1] = T
    t_k[1:-1] = ev.first_time_at(s0[1:-1])
    t_k[0] = 0.0  # a single knot is the start
    t_k = np.maximum.accumulate(t_k)
    st = ev.at(t_k)  # (n, 3): pos, vel, acc
    sd_k, sdd_k = st[:, 1], st[:, 2]
    qd = sp(s0, 1) * sd_k[:, None]
    qdd = (sp(s0, 2) if len(s) >= 3 else 0.0) * sd_k[:, None] ** 2 + sp(s0, 1) * sdd_k[:, None]
    # dense check samples
    nd = int(min(max(8, np.ceil(T / dense_dt)), 200000))
    td = np.linspace(0.0, T, nd + 1)
    S = ev.at(td)
    sdd_fd = np.gradient(S[:, 2], td) if nd > 2 else np.zeros(len(td))
    peaks = _peaks(sp, S[:, 0], S[:, 1], S[:, 2], sdd_fd, len(s))
    return SegmentTiming(t_k, sd_k, q.copy(), qd, qdd, T, v_run, mode, *peaks, td, S[:, 0], S[:, 1], binding)


def _peaks(sp, s, sd, sdd, sddd, nknots):
    s = np.clip(s, 0.0, None)
    d1 = sp(s, 1)
    d2 = sp(s, 2) if nknots >= 3 else np.zeros_like(d1)
    d3 = sp(s, 3) if nknots >= 4 else np.zeros_like(d1)
    qd = d1 * sd[:, None]
    qdd = d2 * sd[:, None] ** 2 + d1 * sdd[:, None]
    qddd = d3 * sd[:, None] ** 3 + 3 * d2 * (sd * sdd)[:, None] + d1 * sddd[:, None]
    return np.abs(qd).max(0), np.abs(qdd).max(0), np.abs(qddd).max(0)


def _ruckig_1dof(L: float, v: float, a: float, j: float):
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    otg = Ruckig(1)
    inp = InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [float(L)]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [float(v)]
    inp.max_acceleration = [float(a)]
    inp.max_jerk = [float(j)]
    traj = Trajectory(1)
    res = otg.calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise RuntimeError(f"ruckig failed on a path segment ({res}); L={L} v={v} a={a} j={j}")
    return traj


class _Eval1D:
    """Vectorised evaluation of a one-DOF ruckig trajectory: its profile's seven constant-jerk phases (the
    states at each phase's start, integrated as ruckig does). A profile with braking or acceleration
    pre-phases is evaluated by ruckig sample by sample instead."""

    def __init__(self, traj):
        pr = traj.profiles[0][0]
        self.traj, self.T = traj, float(traj.duration)
        self.vectorised = pr.brake.duration == 0.0 and pr.accel.duration == 0.0
        self.dur = np.asarray(pr.t, dtype=np.float64)
        self.tb = np.concatenate([[0.0], np.cumsum(self.dur)])
        self.j = np.asarray(pr.j, dtype=np.float64)
        self.a = np.asarray(pr.a, dtype=np.float64)[:7]
        self.v = np.asarray(pr.v, dtype=np.float64)[:7]
        self.pb = np.asarray(pr.p, dtype=np.float64)  # positions at the 8 phase boundaries
        self.p = self.pb[:7]

    def at(self, t: np.ndarray) -> np.ndarray:
        """(n, 3): position, velocity, acceleration at times ``t`` (clipped to the trajectory)."""
        t = np.minimum(np.maximum(np.asarray(t, dtype=np.float64), 0.0), self.T)
        if not self.vectorised:
            return np.array([self.traj.at_time(float(x)) for x in t]).reshape(len(t), 3)
        i = np.minimum(np.maximum(np.searchsorted(self.tb, t, side="right") - 1, 0), 6)
        dt = t - self.tb[i]
        j, a, v = self.j[i], self.a[i], self.v[i]
        out = np.empty((len(t), 3))
        out[:, 0] = self.p[i] + dt * (v + dt * (a / 2 + dt * j / 6))
        out[:, 1] = v + dt * (a + dt * j / 2)
        out[:, 2] = a + dt * j
        return out

    def first_time_at(self, x: np.ndarray) -> np.ndarray:
        """Earliest times at which the (non-decreasing) position reaches ``x``; ``T`` where it never does: the
        phase from the positions at the phase boundaries, then its cubic solved by safeguarded Newton steps."""
        x = np.asarray(x, dtype=np.float64)
        if not self.vectorised:
            out = [self.traj.get_first_time_at_position(0, float(xi)) for xi in x]
            return np.array([self.T if tt is None else tt for tt in out], dtype=np.float64)
        pb = np.maximum.accumulate(self.pb)
        i = np.minimum(np.maximum(np.searchsorted(pb, x, side="left") - 1, 0), 6)
        p0, v, a, j = self.p[i], self.v[i], self.a[i], self.j[i]
        lo, hi = np.zeros(len(x)), self.dur[i].copy()
        # start from the chord of the phase (exact in the cruise phase, close in the others)
        span = pb[i + 1] - pb[i]
        with np.errstate(divide="ignore", invalid="ignore"):
            dt = np.where(span > 0, np.clip((x - pb[i]) / span, 0.0, 1.0) * hi, 0.5 * hi)
        out = np.where(x <= pb[-1] + 1e-12 * max(1.0, abs(pb[-1])), self.tb[i] + dt, self.T)
        # only the knots in phases of nonzero jerk or acceleration need the Newton steps
        bent = np.flatnonzero((j != 0.0) | (a != 0.0))
        if len(bent) == 0:
            return out
        x, i, p0, v, a, j, lo, hi, dt = (w[bent] for w in (x, i, p0, v, a, j, lo, hi, dt))
        for _ in range(60):
            f = p0 + dt * (v + dt * (a / 2 + dt * j / 6)) - x
            fp = v + dt * (a + dt * j / 2)
            lo, hi = np.where(f <= 0, dt, lo), np.where(f >= 0, dt, hi)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = dt - f / fp
            nxt = np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
            if np.all(np.abs(nxt - dt) <= 1e-15 * np.maximum(self.T, 1.0)):
                dt = nxt
                break
            dt = nxt
        out[bent] = np.where(x <= pb[-1] + 1e-12 * max(1.0, abs(pb[-1])), self.tb[i] + dt, self.T)
        return out


def _toppra_segment(s0, q, sp, v_cmd, a_path, lim: JointLimits, dense_dt, safety) -> SegmentTiming:
    import toppra as ta
    import toppra.algorithm as algo
    import toppra.constraint as constraint

    ta.setup_logging("CRITICAL")
    way = np.column_stack([q, s0])
    path = ta.SplineInterpolator(s0, way, bc_type="natural" if len(s0) >= 4 else "not-a-knot")
    vl = np.concatenate([lim.v * safety, [v_cmd]])
    al = np.concatenate([lim.a * safety * 0.8, [a_path]])
    pc_v = constraint.JointVelocityConstraint(np.stack([-vl, vl], 1))
    pc_a = constraint.JointAccelerationConstraint(np.stack([-al, al], 1))
    n_grid = int(min(max(50, 2 * len(s0)), 4000))
    gridpoints = np.linspace(0, s0[-1], n_grid)
    inst = algo.TOPPRA([pc_v, pc_a], path, gridpoints=gridpoints, parametrizer="ParametrizeConstAccel")
    jt = inst.compute_trajectory(0.0, 0.0)
    if jt is None:
        raise RuntimeError("TOPP-RA found no feasible profile")
    T = float(jt.duration)
    nd = int(min(max(16, np.ceil(T / dense_dt)), 200000))
    td = np.linspace(0, T, nd + 1)
    S = jt(td)[:, -1]
    Sd = jt(td, 1)[:, -1]
    Sdd = jt(td, 2)[:, -1]
    S = np.maximum.accumulate(np.clip(S, 0, s0[-1]))
    # knot times by inverting s(t)
    uniq, idx = np.unique(S, return_index=True)
    t_k = np.interp(s0, uniq, td[idx])
    t_k[0], t_k[-1] = 0.0, T
    sd_k = np.interp(t_k, td, Sd)
    sdd_k = np.interp(t_k, td, Sdd)
    qd = sp(s0, 1) * sd_k[:, None]
    qdd = (sp(s0, 2) if len(s0) >= 3 else 0.0) * sd_k[:, None] ** 2 + sp(s0, 1) * sdd_k[:, None]
    sddd = np.gradient(Sdd, td)
    peaks = _peaks(sp, S, Sd, Sdd, sddd, len(s0))
    return SegmentTiming(t_k, sd_k, q.copy(), qd, qdd, T, float(Sd.max()), "toppra", *peaks, td, S, Sd, "toppra")


# ------------------------------------------------------------------------------------------------
# local speed zones: commanded speed everywhere except around the spots where the joint limits bind

def ramp_distance(v1: float, v2: float, a: float, j: float) -> float:
    """Path length of a jerk-limited speed change ``v1 -> v2`` (zero acceleration at both ends): the S-curve
    speed profile is point-symmetric about its middle, so the mean speed is ``(v1 + v2) / 2``."""
    dv = abs(v2 - v1)
    if dv <= 0:
        return 0.0
    T = dv / a + a / j if dv * j >= a * a else 2.0 * np.sqrt(dv / j)
    return 0.5 * (v1 + v2) * T


def _ruckig_to(L: float, v0: float, v1: float, vmax: float, a: float, j: float):
    """State-to-state 1-DOF ruckig profile: from (0, v0, 0) to (L, v1, 0) (no intermediate waypoints)."""
    from ruckig import InputParameter, Result, Ruckig, Trajectory

    otg = Ruckig(1)
    inp = InputParameter(1)
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [float(v0)], [0.0]
    inp.target_position, inp.target_velocity, inp.target_acceleration = [float(L)], [float(v1)], [0.0]
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [float(vmax)], [float(a)], [float(j)]
    inp.min_velocity = [0.0]
    traj = Trajectory(1)
    res = otg.calculate(inp, traj)
    if res not in (Result.Working, Result.Finished):
        raise RuntimeError(f"ruckig failed ({res}); L={L} v0={v0} v1={v1} vmax={vmax}")
    return traj


class ChainProfile:
    """s(t) made of state-to-state ruckig transitions and constant-speed holds, chained end to end."""

    def __init__(self):
        self.pieces = []  # (t0, s0, duration, length, traj | None, v)

    def add_ramp(self, L, v0, v1, vmax, a, j):
        if L <= 1e-12:
            return
        tr = _ruckig_to(L, v0, v1, vmax, a, j)
        self._add(float(tr.duration), L, tr, 0.0)

    def add_hold(self, L, v):
        if L <= 1e-12:
            return
        self._add(L / v, L, None, v)

    def _add(self, T, L, tr, v):
        t0 = self.pieces[-1][0] + self.pieces[-1][2] if self.pieces else 0.0
        s0 = self.pieces[-1][1] + self.pieces[-1][3] if self.pieces else 0.0
        self.pieces.append((t0, s0, T, L, tr, v))

    @property
    def duration(self):
        return self.pieces[-1][0] + self.pieces[-1][2] if self.pieces else 0.0

    def at(self, t: np.ndarray) -> np.ndarray:
        """(n, 3): s, sd, sdd at times ``t``."""
        t = np.asarray(t, dtype=np.float64)
        out = np.empty((len(t), 3))
        t0s = np.array([p[0] for p in self.pieces])
        k = np.clip(np.searchsorted(t0s, t, side="right") - 1, 0, len(self.pieces) - 1)
        for i, (t0, s0, T, _, tr, v) in enumerate(self.pieces):
            m = k == i
            if not m.any():
                continue
            tl = np.clip(t[m] - t0, 0.0, T)
            if tr is None:
                out[m] = np.column_stack([s0 + v * tl, np.full(len(tl), v), np.zeros(len(tl))])
            else:
                st = _Eval1D(tr).at(tl)
                out[m] = np.column_stack([s0 + st[:, 0], st[:, 1], st[:, 2]])
        return out

    def time_at(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64)
        out = np.empty(len(s))
        s0s = np.array([p[1] for p in self.pieces])
        k = np.clip(np.searchsorted(s0s, s, side="right") - 1, 0, len(self.pieces) - 1)
        for i, (t0, s0, T, L, tr, v) in enumerate(self.pieces):
            m = np.flatnonzero(k == i)
            if len(m) == 0:
                continue
            x = np.clip(s[m] - s0, 0.0, L)
            if tr is None:
                out[m] = t0 + x / v
                continue
            end = x >= L * (1 - 1e-12)
            out[m[end]] = t0 + T
            if (~end).any():
                out[m[~end]] = t0 + _Eval1D(tr).first_time_at(x[~end])
        return np.maximum.accumulate(out)


def plan_zones(ss: np.ndarray, vlim: np.ndarray, v_cmd: float, a: float, j: float, L: float,
               margin: float = 1.02, a_in: float | None = None, j_in: float | None = None, widen: int = 1):
    """Speed zones on one run: contiguous stretches of the sample points ``ss`` where the local feasible
    speed ``vlim`` is below ``v_cmd`` (widened by one sample), each held at its lowest feasible speed; zones
    too close for the ramps between them are merged, zones too close to the run's ends take the start / end
    ramp inside. Returns ``[(s_start, s_end, v, vmax_before, vmax_after)]`` or ``None`` when the run is too
    short for any zone layout (the caller then holds the whole run at one speed)."""
    a_in = a if a_in is None else a_in
    j_in = j if j_in is None else j_in
    bad = vlim < v_cmd
    if not bad.any():
        return []
    zones = []
    i, n = 0, len(ss)
    while i < n:
        if bad[i]:
            k = i
            while k + 1 < n and bad[k + 1]:
                k += 1
            lo, hi = max(i - widen, 0), min(k + widen, n - 1)
            zones.append([float(ss[lo]), float(ss[hi]), float(vlim[lo:hi + 1].min()), v_cmd, v_cmd])
            i = k + 1
        else:
            i += 1
    changed = True
    while changed:
        changed = False
        for z in range(len(zones) - 1):
            gap = zones[z + 1][0] - zones[z][1]
            if gap < margin * ramp_distance(zones[z][2], zones[z + 1][2], a, j):
                zones[z] = [zones[z][0], zones[z + 1][1], min(zones[z][2], zones[z + 1][2]), zones[z][3],
                            zones[z + 1][4]]
                del zones[z + 1]
                changed = True
                break
        z0 = zones[0]
        d0 = margin * ramp_distance(0.0, z0[2], a_in, j_in)
        if z0[0] < d0 and z0[3] != z0[2]:  # start ramp inside the first zone (never above its speed)
            z0[0], z0[3] = d0, z0[2]
            z0[1] = max(z0[1], d0)
            changed = True
        zl = zones[-1]
        d1 = margin * ramp_distance(zl[2], 0.0, a_in, j_in)
        if L - zl[1] < d1 and zl[4] != zl[2]:
            zl[1], zl[4] = L - d1, zl[2]
            zl[0] = min(zl[0], L - d1)
            changed = True
        if zones[0][0] > zones[-1][1] + 1e-9 or zones[0][0] < 0 or zones[-1][1] > L:
            return None
        for z in range(len(zones) - 1):
            if zones[z][1] > zones[z + 1][0]:
                zones[z] = [zones[z][0], zones[z + 1][1], min(zones[z][2], zones[z + 1][2]), zones[z][3],
                            zones[z + 1][4]]
                del zones[z + 1]
                changed = True
                break
    return [tuple(z) for z in zones]


def _zones_segment(s0, q, sp, ss, vlim, d1, d2, d3, v_cmd, a_path, j_path, lim: JointLimits, dense_dt, safety,
                   binding) -> SegmentTiming | None:
    """Speed zones on one run; the dense profile is checked against the joint limits, and a zone layout that
    breaks them is retried with lower zone speeds and wider zones (``None``: the caller holds the whole run at
    one speed)."""
    for factor, widen in ((0.97, 1), (0.85, 2), (0.7, 4)):
        st = _zones_attempt(s0, q, sp, ss, vlim * factor, d1, d2, d3, v_cmd, a_path, j_path, lim, dense_dt,
                            safety, binding, widen)
        if st is None:
            return None
        if (np.all(st.peak_qd <= lim.v * 1.001) and np.all(st.peak_qdd <= lim.a * 1.001)
                and np.all(st.peak_qddd <= lim.j * 1.001)):
            return st
    return None


def _zones_attempt(s0, q, sp, ss, vlim, d1, d2, d3, v_cmd, a_path, j_path, lim: JointLimits, dense_dt, safety,
                   binding, widen: int = 1) -> SegmentTiming | None:
    L = float(s0[-1])
    tiny = 1e-12
    bad = vlim < v_cmd
    wide = bad.copy()
    for w in range(1, widen + 1):
        wide[w:] |= bad[:-w]
        wide[:-w] |= bad[w:]
    vcap = np.minimum(vlim, v_cmd)[:, None]

    def ramp_limits(m):
        # path acceleration / jerk allowed in a ramp over the samples m (speed at most vcap there)
        a_j = (lim.a - d2[m] * vcap[m] ** 2) / np.maximum(d1[m], tiny)
        # leave half of the jerk budget (after the q''' sd^3 term) to the ramp's own jerk: 3 q'' sd sdd <= half
        j_room = np.maximum(lim.j - d3[m] * vcap[m] ** 3, 0.0)
        a_jk = 0.5 * j_room / np.maximum(3 * d2[m] * vcap[m], tiny)
        a_r = max(min(a_path, float(a_j.min()) * safety, float(a_jk.min())), 1e-3 * a_path)
        j_j = (lim.j - d3[m] * vcap[m] ** 3 - 3 * d2[m] * vcap[m] * a_r) / np.maximum(d1[m], tiny)
        return a_r, max(min(j_path, float(j_j.min()) * safety), 1e-3 * j_path)

    # ramps between zones run outside them (at most v_cmd); start/end ramps pushed into a zone use all samples
    a_out, j_out = ramp_limits(~wide) if (~wide).any() else ramp_limits(np.ones(len(ss), bool))
    a_in, j_in = ramp_limits(np.ones(len(ss), bool))
    zones = plan_zones(ss, vlim, v_cmd, a_out, j_out, L, a_in=a_in, j_in=j_in, widen=widen)
    if not zones:
        return None
    def local_limits(sa, sb):
        # a ramp between two zones stays in the gap between them: the limits there (never below the global
        # ones the zone layout was planned with, so the ramp still fits in the gap)
        m = (ss >= sa) & (ss <= sb) & ~wide
        if not m.any():
            return a_out, j_out
        a_l, j_l = ramp_limits(m)
        return max(a_l, a_out), max(j_l, j_out)

    ch = ChainProfile()
    try:
        pos, v = 0.0, 0.0
        vmax_next = zones[0][3]
        for (za, zb, vz, vb, va) in zones:
            ar, jr = (a_in, j_in) if vb <= vz else local_limits(pos, za)
            ch.add_ramp(za - pos, v, vz, max(vb, vz), ar, jr)
            ch.add_hold(zb - za, vz)
            pos, v = zb, vz
            vmax_next = va
        ar, jr = (a_in, j_in) if vmax_next <= v else local_limits(pos, L)
        ch.add_ramp(L - pos, v, 0.0, max(vmax_next, v), ar, jr)
    except Exception:  # noqa: BLE001 - ruckig raises its own error type on infeasible inputs: fall back
        return None
    T = ch.duration
    t_k = ch.time_at(s0)
    t_k[0], t_k[-1] = 0.0, T
    stk = ch.at(t_k)
    sd_k, sdd_k = stk[:, 1], stk[:, 2]
    qd = sp(s0, 1) * sd_k[:, None]
    qdd = (sp(s0, 2) if len(s0) >= 3 else 0.0) * sd_k[:, None] ** 2 + sp(s0, 1) * sdd_k[:, None]
    nd = int(min(max(8, np.ceil(T / dense_dt)), 200000))
    td = np.linspace(0.0, T, nd + 1)
    S = ch.at(td)
    if S[:, 1].min() < -1e-6 or np.any(np.diff(S[:, 0]) < -1e-9) or abs(S[-1, 0] - L) > 1e-6 * max(L, 1):
        return None
    sddd = np.gradient(S[:, 2], td)
    peaks = _peaks(sp, S[:, 0], S[:, 1], S[:, 2], sddd, len(s0))
    st = SegmentTiming(t_k, sd_k, q.copy(), qd, qdd, T, v_cmd, "zones", *peaks, td, S[:, 0], S[:, 1], binding)
    st.zones = list(zones)
    return st
