"""Time parametrisation of a joint path q(s) given at path knots (arc length s of the nozzle, mm).

Pattern (see the robot facts): the joints follow a C2 cubic spline q(s) through the IK solutions; a 1-DOF
ruckig profile on s (from rest to rest, cruise speed = the commanded nozzle speed) gives s(t), so the nozzle
moves at constant speed outside the ramps. The profile's limits are derived from the spline's derivatives so
that every joint stays within its velocity / acceleration / jerk limit:

    qd = q' sd,   qdd = q'' sd^2 + q' sdd,   qddd = q''' sd^3 + 3 q'' sd sdd + q' sddd.

Where the joint limits bind (the commanded speed is not feasible on a segment) either the whole segment
runs at the highest feasible constant speed (``limit_mode="slow"``, constant flow), or TOPP-RA computes the
time-optimal speed along s under joint velocity/acceleration limits and ``sd <= v`` (``"toppra"``; it bounds
acceleration, not jerk). Ruckig is only ever called state to state: never with intermediate waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy.interpolate import CubicSpline, make_interp_spline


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


def _spline(s: np.ndarray, q: np.ndarray):
    if len(s) >= 4:
        return CubicSpline(s, q, axis=0, bc_type="natural")
    k = min(len(s) - 1, 3)
    return make_interp_spline(s, q, k=k, axis=0)


def _eval_sample_points(s: np.ndarray) -> np.ndarray:
    f = np.linspace(0, 1, 5)[:-1]
    ds = np.diff(s)
    pts = (s[:-1, None] + ds[:, None] * f[None]).ravel()
    return np.append(pts, s[-1])


def time_segment(s: np.ndarray, q: np.ndarray, v_cmd: float, a_path: float, j_path: float, lim: JointLimits,
                 limit_mode: Literal["slow", "toppra"] = "toppra", dense_dt: float = 0.004,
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
    if v_run < v_cmd * (1 - 1e-6) and limit_mode == "toppra":
        try:
            return _toppra_segment(s0, q, sp, v_cmd, a_path, lim, dense_dt, safety)
        except Exception:  # noqa: BLE001 - TOPP-RA can fail numerically: fall back to the slow constant speed
            mode = "ruckig"
    # path acceleration / jerk allowed at this cruise speed (joint limits during the ramps)
    a_j = (lim.a - d2 * v_run**2) / np.maximum(d1, tiny)
    a_run = max(min(a_path, float(a_j.min()) * safety), 1e-3 * a_path)
    j_j = (lim.j - d3 * v_run**3 - 3 * d2 * v_run * a_run) / np.maximum(d1, tiny)
    j_run = max(min(j_path, float(j_j.min()) * safety), 1e-3 * j_path)
    traj = _ruckig_1dof(L, v_run, a_run, j_run)
    T = float(traj.duration)
    # knot times: first time the profile reaches each s
    t_k = np.empty(len(s0))
    for i, si in enumerate(s0):
        if i == 0:
            t_k[i] = 0.0
        elif i == len(s0) - 1:
            t_k[i] = T
        else:
            tt = traj.get_first_time_at_position(0, float(si))
            t_k[i] = T if tt is None else tt
    t_k = np.maximum.accumulate(t_k)
    st = np.array([traj.at_time(float(t)) for t in t_k])  # (n, 3, 1): pos, vel, acc
    sd_k, sdd_k = st[:, 1, 0], st[:, 2, 0]
    qd = sp(s0, 1) * sd_k[:, None]
    qdd = (sp(s0, 2) if len(s) >= 3 else 0.0) * sd_k[:, None] ** 2 + sp(s0, 1) * sdd_k[:, None]
    # dense check samples
    nd = int(min(max(8, np.ceil(T / dense_dt)), 200000))
    td = np.linspace(0.0, T, nd + 1)
    S = np.array([traj.at_time(float(t)) for t in td])[:, :, 0]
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
