"""Inverse kinematics along the print: waypoint -> flange pose, one configuration family for the whole path,
joint limits, bounded joint steps (no branch flip), singularity margins, unreachable waypoints, placement search.

Frames: a waypoint is a tool pose in the *part frame* (mm): position = nozzle tip, rotation = the quaternion
(w, x, y, z) taking tool axes to part axes (tool +z = local printing direction, tip -> head). The part sits in
the robot base frame at ``T_base_part`` (metres). The flange pose the IK solves for is::

    T_base_tool0 = T_base_part * T_part_tool(mm -> m) * MOUNT        (MOUNT = tool0 in the tool frame)

Method: the closed-form UR solution gives all 8 branches for every waypoint at once (vectorised); the branch
(shoulder/wrist/elbow family) is chosen once for the path (fewest bad waypoints, then the highest elbow,
then the largest singularity margin); angles are unwrapped along the path and shifted by 2 pi into the joint limits;
a batched damped-least-squares step polishes any residual, and Pinocchio verifies the result (FK on its model).
Waypoints the chosen family cannot reach, that break a limit or a singularity margin, are reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..rotations import quat_to_rot, rot_to_quat  # noqa: F401 - also used from here
from .description import MOUNT_MM, RobotSpec
from .kinematics import dls_polish, ik_closed_form

WRAP_JOINTS = (0, 1, 3, 5)  # joints whose closed-form angle can jump by 2 pi along a path


@dataclass
class IKConfig:
    """Path IK settings."""

    max_joint_step_rad: float = 0.25
    """Largest allowed joint change between consecutive waypoints of one extrusion run (branch-flip guard).
    A larger change is a branch flip unless the branch also gets there continuously through the
    intermediate poses (1 degree / 0.5 mm apart, as the trajectory stage's knots) with every step within
    this bound: then it is a fast reorientation, reported as such (``PathIK.margins["reoriented"]``)."""
    min_wrist_margin: float = 0.08
    """Smallest |sin(wrist_2)| accepted (wrist singularity at 0)."""
    min_elbow_margin: float = 0.05
    """Smallest |sin(elbow)| accepted (stretched or folded arm)."""
    min_shoulder_margin: float = 0.03
    """Smallest distance of the wrist centre from the base axis (beyond d4), as a fraction of the reach."""
    tol_pos_m: float = 1e-7
    """Position residual accepted after the polish (m)."""
    tol_rot_rad: float = 1e-6
    """Orientation residual accepted after the polish (rad)."""
    branch: int | None = None
    """Force one closed-form branch (0..7); None chooses the best."""


@dataclass
class PathIK:
    """Result of :func:`solve_path`."""

    q: np.ndarray  # (N, 6) rad; NaN where the chosen family has no solution
    branch: int
    ok: np.ndarray  # (N,) reachable, within limits and margins
    reason: np.ndarray  # (N,) uint8 bit mask: 1 unreachable, 2 joint limit, 4 singular, 8 joint step
    step: np.ndarray  # (N,) max |dq| to the previous waypoint (0 for the first and after travel)
    # margins["reoriented"] (N,) bool: the step exceeds ``max_joint_step_rad`` but the branch moves there
    # continuously (a fast turn of the plan's tool frame, executed through inserted knots): not a flip
    margins: dict[str, np.ndarray] = field(default_factory=dict)
    pos_err_m: np.ndarray | None = None
    rot_err_rad: np.ndarray | None = None
    branch_scores: list = field(default_factory=list)

    @property
    def reachable_fraction(self) -> float:
        return float(self.ok.mean()) if len(self.ok) else 1.0


REASONS = {1: "unreachable", 2: "joint limit", 4: "near singularity", 8: "joint step (branch flip)"}


def tool_poses_part(position_mm: np.ndarray, quat_wxyz: np.ndarray) -> np.ndarray:
    """Tool (nozzle-tip) poses in the part frame, metres: ``(N, 4, 4)``."""
    n = len(position_mm)
    T = np.zeros((n, 4, 4))
    T[:, :3, :3] = quat_to_rot(quat_wxyz)
    T[:, :3, 3] = np.asarray(position_mm, dtype=np.float64) * 1e-3
    T[:, 3, 3] = 1.0
    return T


def mount_m() -> np.ndarray:
    M = MOUNT_MM.copy()
    M[:3, 3] *= 1e-3
    return M


def flange_targets(position_mm: np.ndarray, quat_wxyz: np.ndarray, T_base_part: np.ndarray) -> np.ndarray:
    """Flange (tool0) poses in the robot base frame (m) for tool poses given in the part frame."""
    return np.asarray(T_base_part, dtype=np.float64) @ tool_poses_part(position_mm, quat_wxyz) @ mount_m()


def _run_starts(n: int, breaks: np.ndarray | None) -> np.ndarray:
    """First row of every extrusion run (a run starts at row 0 and after every travel break)."""
    if breaks is None or n == 0:
        return np.zeros(1 if n else 0, dtype=np.int64)
    b = np.asarray(breaks, dtype=bool).copy()
    b[0] = True
    return np.flatnonzero(b)


def _run_id(n: int, breaks: np.ndarray | None) -> np.ndarray:
    """Extrusion run of every row (0 for the first run)."""
    run = np.zeros(n, dtype=np.int64)
    starts = _run_starts(n, breaks)
    if len(starts) > 1:
        run[starts[1:]] = 1
        np.cumsum(run, out=run)
    return run


def _wrap_columns(ncol: int) -> np.ndarray:
    """Columns of a ``(N, B * 6)`` joint array that hold a wrap joint."""
    return np.isin(np.arange(ncol) % 6, WRAP_JOINTS)


def _unwrap_runs(q: np.ndarray, breaks: np.ndarray | None = None, inplace: bool = False) -> np.ndarray:
    """np.unwrap along each extrusion run for the wrap joints, skipping NaN rows. Runs are unwrapped
    separately: a travel move between them may turn a wrap joint by whole turns (see :func:`_fit_limits`).
    ``q`` is ``(N, 6)`` or ``(N, B, 6)`` (B branches at once); ``inplace`` reuses a C-contiguous float64 ``q``."""
    out = q if inplace and q.dtype == np.float64 and q.flags.c_contiguous else np.array(q, np.float64, order="C")
    n = len(q)
    if n < 2:
        return out
    x = out.reshape(n, -1)  # (N, C) columns (branch, joint): a view
    wrap = _wrap_columns(x.shape[1])
    # jumps of at least pi are rare: find them chunk by chunk between consecutive rows, correct them one
    # by one (a NaN on either side is no jump: the rows around NaN rows are bridged below)
    ps, cs = [], []
    chunk = 16384
    for r0 in range(0, n - 1, chunk):
        r1 = min(n - 1, r0 + chunk)
        d = x[r0 + 1:r1 + 1] - x[r0:r1]
        np.abs(d, out=d)
        with np.errstate(invalid="ignore"):
            r, c = np.nonzero(d >= np.pi)
        k = wrap[c]
        ps.append(r[k] + r0)
        cs.append(c[k])
    nxt = [p + 1 for p in ps]
    # NaN rows (a branch without a solution there): the step from the last good row before them to the
    # first good row after them
    bc, br = np.nonzero(~np.isfinite(x.T))  # sorted by column, then row
    sel = wrap[bc]
    bc, br = bc[sel], br[sel]
    if len(br):
        new_seg = np.r_[True, (np.diff(br) != 1) | (np.diff(bc) != 0)]
        seg_first = np.maximum.accumulate(np.where(new_seg, np.arange(len(br)), 0))
        last = np.r_[new_seg[1:], True]  # last NaN row of each stretch
        p0 = br[seg_first][last] - 1  # the good row before the stretch (-1: none)
        i0 = br[last] + 1  # the good row after it
        c0 = bc[last]
        ok = (p0 >= 0) & (i0 < n)
        p0, i0, c0 = p0[ok], i0[ok], c0[ok]
        jump = np.abs(x[i0, c0] - x[p0, c0]) >= np.pi
        ps.append(p0[jump])
        nxt.append(i0[jump])
        cs.append(c0[jump])
    prev, i, c = np.concatenate(ps), np.concatenate(nxt), np.concatenate(cs)
    if len(i) == 0:
        return out
    d = x[i, c] - x[prev, c]
    run = _run_id(n, breaks)
    keep = run[i] == run[prev]
    i, c, d = i[keep], c[keep], d[keep]
    if len(i) == 0:
        return out
    dm = np.mod(d + np.pi, 2 * np.pi) - np.pi
    dm[(dm == -np.pi) & (d > 0)] = np.pi  # np.unwrap's convention
    cols = np.unique(c)
    corr = np.zeros((n, len(cols)))
    np.add.at(corr, (i, np.searchsorted(cols, c)), dm - d)
    cum = np.cumsum(corr, axis=0)
    # each run starts from its own first value (the correction is zero up to a run's first good row)
    cum -= cum[_run_starts(n, breaks)[run]]
    x[:, cols] += cum
    return out


def _fit_limits(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, home: np.ndarray | None,
                breaks: np.ndarray | None = None, inplace: bool = False) -> np.ndarray:
    """Shift each run's wrap joints by multiples of 2 pi so that every run fits the limits: among the
    shifts that fit (or, if none does, that exceed them least), the one that continues the previous run
    most closely (the first run: closest to ``home``). Wrist 3 turning with the tool along a print
    otherwise winds up past its ±2 pi range; the travel moves unwind it (a whole turn of a wrap joint
    between runs is a spin of the tool about its axis at the top of the travel move).
    ``q`` is ``(N, 6)`` or ``(N, B, 6)`` (B branches at once); ``inplace`` reuses a C-contiguous float64 ``q``."""
    out = q if inplace and q.dtype == np.float64 and q.flags.c_contiguous else np.array(q, np.float64, order="C")
    n = len(q)
    starts = _run_starts(n, breaks)
    if len(starts) == 0:
        return out
    two_pi = 2 * np.pi
    col = out.reshape(n, -1)  # (N, C): a view
    C = col.shape[1]
    wrap = _wrap_columns(C)
    jl = np.arange(C) % 6  # joint of every column
    lo_c, hi_c = np.asarray(lo, dtype=np.float64)[jl], np.asarray(hi, dtype=np.float64)[jl]
    fin = np.isfinite(col)
    ends = np.r_[starts[1:], n]
    # per run and column: min, max, first and last finite value (runs without one are skipped)
    if fin.all():
        cmin = np.minimum.reduceat(col, starts, axis=0)
        cmax = np.maximum.reduceat(col, starts, axis=0)
        first_i = np.repeat(starts[:, None], C, axis=1)
        last_i = np.repeat((ends - 1)[:, None], C, axis=1)
    else:
        cmin = np.minimum.reduceat(np.where(fin, col, np.inf), starts, axis=0)
        cmax = np.maximum.reduceat(np.where(fin, col, -np.inf), starts, axis=0)
        idx = np.arange(n)[:, None]
        first_i = np.minimum.reduceat(np.where(fin, idx, n), starts, axis=0)
        last_i = np.maximum.reduceat(np.where(fin, idx, -1), starts, axis=0)
    ok_r = (last_i >= 0) & wrap
    cmin0, cmax0 = np.where(ok_r, cmin, 0.0), np.where(ok_r, cmax, 0.0)
    # shifts k (whole turns, |k| <= 4) that keep the run inside the limits: an interval [kmin, kmax];
    # where there is none, the one that exceeds them least
    kmin = np.maximum(np.ceil((lo_c - cmin0) / two_pi - 1e-12), -4)
    kmax = np.minimum(np.floor((hi_c - cmax0) / two_pi + 1e-12), 4)
    ks = np.arange(-4, 5) * two_pi
    over = (np.maximum(0.0, lo_c[:, None] - (cmin0[..., None] + ks))
            + np.maximum(0.0, (cmax0[..., None] + ks) - hi_c[:, None]))
    k_least = np.argmin(over, axis=-1) - 4
    feasible = kmin <= kmax
    c_first = np.take_along_axis(col, np.minimum(first_i, n - 1), axis=0)
    c_last = np.take_along_axis(col, np.maximum(last_i, 0), axis=0)
    mid = 0.5 * (cmin0 + cmax0)
    prev = np.zeros(C) if home is None else np.asarray(home, dtype=np.float64)[jl]
    first = np.ones(C, dtype=bool)
    for r in range(len(starts)):
        okc = ok_r[r]
        if not okc.any():
            continue
        anchor = np.where(first, mid[r], c_first[r])
        k = np.where(feasible[r], np.minimum(np.maximum(np.rint((prev - anchor) / two_pi), kmin[r]), kmax[r]),
                     k_least[r])
        shift = np.where(okc, two_pi * k, 0.0)
        prev = np.where(okc, c_last[r] + shift, prev)
        first &= ~okc
        if shift.any():
            col[starts[r]:ends[r]] += shift
    return out


def _steps(q: np.ndarray, breaks: np.ndarray | None) -> np.ndarray:
    """Max |dq| to the previous row (0 for the first row, after a break and next to NaN rows);
    ``q`` ``(N, 6)`` or ``(N, B, 6)``."""
    st = np.zeros(q.shape[:-1])
    if len(q) > 1:
        d = np.abs(q[1:] - q[:-1]).max(axis=-1)
        st[1:] = np.where(np.isfinite(d), d, 0.0)
    if breaks is not None:
        st[np.asarray(breaks, dtype=bool)] = 0.0
    return st


def shoulder_margin(spec: RobotSpec, T_flange: np.ndarray) -> np.ndarray:
    """Branch-independent shoulder singularity margin of flange poses (see ``singularity_margins``)."""
    p05 = T_flange[:, :3, 3] - spec.d[5] * T_flange[:, :3, 2]
    r2 = p05[:, 0] ** 2 + p05[:, 1] ** 2
    return np.sqrt(np.maximum(r2 - spec.d[3] ** 2, 0.0)) / spec.reach_m


def _near_singular(wrist: np.ndarray, elbow: np.ndarray, shoulder: np.ndarray, cfg: IKConfig) -> np.ndarray:
    """Waypoints within a singularity margin (per waypoint: the sampled bounds of :func:`solve_path` rely on
    it); ``shoulder`` broadcasts against ``wrist``/``elbow``."""
    with np.errstate(invalid="ignore"):
        return (wrist < cfg.min_wrist_margin) | (elbow < cfg.min_elbow_margin) | (shoulder < cfg.min_shoulder_margin)


def evaluate_branches(spec: RobotSpec, Q: np.ndarray, V: np.ndarray, cfg: IKConfig, breaks=None, home=None,
                      shoulder: np.ndarray | None = None):
    """:func:`evaluate_branch` for several branches at once: ``Q (N, B, 6)``, ``V (N, B)``; returns
    ``(q (N, B, 6), reason (N, B), step (N, B), margins)`` (margins ``wrist``/``elbow`` ``(N, B)``,
    ``shoulder`` ``(N,)``)."""
    lo, hi = np.asarray(spec.q_lower), np.asarray(spec.q_upper)
    q = np.where(V[..., None], Q, np.nan)
    q = _fit_limits(_unwrap_runs(q, breaks, inplace=True), lo, hi, home, breaks, inplace=True)
    reason = np.where(V, np.uint8(0), np.uint8(1))
    fin = np.isfinite(q).all(-1)
    with np.errstate(invalid="ignore"):
        lim = fin & ((q < lo - 1e-9) | (q > hi + 1e-9)).any(-1)
    reason[lim] |= 2
    sh = np.full(len(q), np.inf) if shoulder is None else np.asarray(shoulder)
    m = {"wrist": np.abs(np.sin(q[..., 4])), "elbow": np.abs(np.sin(q[..., 2])), "shoulder": sh}
    sing = fin & _near_singular(m["wrist"], m["elbow"], sh[:, None], cfg)
    reason[sing] |= 4
    step = _steps(q, breaks)
    reason[step > cfg.max_joint_step_rad] |= 8
    return q, reason, step, m


def evaluate_branch(spec: RobotSpec, Qb: np.ndarray, Vb: np.ndarray, cfg: IKConfig, breaks=None, home=None,
                    shoulder: np.ndarray | None = None):
    """Unwrap/fit one branch's solutions and classify every waypoint; returns ``(q, reason, step, margins)``."""
    q, reason, step, m = evaluate_branches(spec, Qb[:, None], Vb[:, None], cfg, breaks, home, shoulder)
    return q[:, 0], reason[:, 0], step[:, 0], {"wrist": m["wrist"][:, 0], "elbow": m["elbow"][:, 0],
                                                "shoulder": m["shoulder"]}


def flange_pose(spec: RobotSpec, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Flange rotation ``(N, 3, 3)`` and position ``(N, 3)`` of joint vectors ``q (N, 6)``: the DH chain
    composed column by column (the same pose as ``dh_frames(spec, q)[:, 6]``, without batched 4x4 products)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    ct, st = np.cos(q), np.sin(q)
    n = len(q)
    x = np.zeros((n, 3))
    y = np.zeros((n, 3))
    z = np.zeros((n, 3))
    p = np.zeros((n, 3))
    x[:, 0] = y[:, 1] = z[:, 2] = 1.0
    for i in range(6):
        ca, sa = float(np.cos(spec.alpha_arr[i])), float(np.sin(spec.alpha_arr[i]))
        a, d = float(spec.a_arr[i]), float(spec.d_arr[i])
        c, s = ct[:, i:i + 1], st[:, i:i + 1]
        xn = x * c + y * s  # F @ (ct, st, 0)
        yr = y * c - x * s  # F @ (-st, ct, 0)
        p = p + z * d + (a * xn if a != 0.0 else 0.0)
        yn = yr * ca + z * sa if sa != 0.0 else yr * ca
        zn = z * ca - yr * sa if sa != 0.0 else z * ca
        x, y, z = xn, yn, zn
    return np.stack([x, y, z], axis=2), p


def _pose_errors(T_target: np.ndarray, R: np.ndarray, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position error (m) and rotation angle (rad) between flange targets and poses ``(R, p)``."""
    ep = np.linalg.norm(T_target[:, :3, 3] - p, axis=1)
    E = np.einsum("nij,nkj->nik", T_target[:, :3, :3], R)
    v = np.stack([E[:, 2, 1] - E[:, 1, 2], E[:, 0, 2] - E[:, 2, 0], E[:, 1, 0] - E[:, 0, 1]], 1)
    tr = E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2]
    return ep, np.arctan2(np.linalg.norm(v, axis=1), tr - 1.0)


class _SubPoses:
    """Intermediate flange poses between waypoints ``rows - 1`` and ``rows`` (position linear, orientation
    slerp, at most ``max_sub_deg`` / ``max_sub_mm`` apart, as the trajectory stage's joint-spline knots)
    and their closed-form IK (every branch), shared by the branches' continuity tests."""

    def __init__(self, spec: RobotSpec, T_flange: np.ndarray, rows: np.ndarray, max_sub_deg: float = 1.0,
                 max_sub_mm: float = 0.5, branches=None):
        self.rows = np.asarray(rows, dtype=np.int64)
        R = len(self.rows)
        q0 = rot_to_quat(T_flange[self.rows - 1, :3, :3])
        q1 = rot_to_quat(T_flange[self.rows, :3, :3])
        sgn = np.where(np.sum(q0 * q1, axis=1) >= 0, 1.0, -1.0)
        q1 = q1 * sgn[:, None]
        th = np.arccos(np.clip(np.sum(q0 * q1, axis=1), -1, 1))
        p0, p1 = T_flange[self.rows - 1, :3, 3], T_flange[self.rows, :3, 3]
        dist_mm = 1e3 * np.linalg.norm(p1 - p0, axis=1)
        nsub = np.clip(np.ceil(np.maximum(np.degrees(2 * th) / max_sub_deg, dist_mm / max_sub_mm)), 2, 720).astype(int)
        self.seg = np.repeat(np.arange(R), nsub)
        u = (np.arange(len(self.seg)) - np.repeat(np.cumsum(nsub) - nsub, nsub) + 1) / np.repeat(nsub, nsub)
        a, b, t = q0[self.seg], q1[self.seg], th[self.seg]
        st = np.sin(t)
        small = st < 1e-9
        wa = np.where(small, 1 - u, np.sin((1 - u) * t) / np.where(small, 1, st))
        wb = np.where(small, u, np.sin(u * t) / np.where(small, 1, st))
        qs = wa[:, None] * a + wb[:, None] * b
        qs /= np.linalg.norm(qs, axis=1, keepdims=True)
        T = np.repeat(np.eye(4)[None], len(u), 0)
        T[:, :3, :3] = quat_to_rot(qs)
        T[:, :3, 3] = p0[self.seg] + u[:, None] * (p1 - p0)[self.seg]
        self.branches = list(range(8)) if branches is None else [int(b) for b in branches]
        self.Q, self.V = ik_closed_form(spec, T, self.branches)  # (M, B, 6), (M, B)
        self.nsub = nsub

    def continuous(self, q: np.ndarray, branch: int, max_step: float, rows: np.ndarray) -> np.ndarray:
        """Of ``rows`` (a subset of the rows given at construction): does ``branch`` move from ``q[row - 1]``
        to ``q[row]`` through the intermediate poses with every joint step within ``max_step``?"""
        sel = np.isin(self.rows, rows)
        out = np.zeros(len(self.rows), dtype=bool)
        pm = sel[self.seg]
        if not pm.any():
            return out[np.searchsorted(self.rows, rows)]
        seg = self.seg[pm]
        col = self.branches.index(branch)
        X = self.Q[pm, col]
        valid = np.ones(len(self.rows), dtype=bool)
        np.logical_and.at(valid, seg, self.V[pm, col])
        # per segment: [q[row - 1], the intermediate solutions...]; unwrap the wrap joints from q[row - 1]
        prev = q[self.rows - 1]
        dq = np.diff(np.concatenate([prev[seg[:1]], X]), axis=0)
        first = np.r_[True, seg[1:] != seg[:-1]]
        dq[first] = X[first] - prev[seg[first]]
        for j in WRAP_JOINTS:
            dq[:, j] = np.mod(dq[:, j] + np.pi, 2 * np.pi) - np.pi
        stepmax = np.zeros(len(self.rows))
        # a branch without a solution at an intermediate pose has NaN joints there: not continuous
        np.maximum.at(stepmax, seg, np.where(np.isfinite(dq), np.abs(dq), np.inf).max(1))
        # arrival: the unwrapped end of each segment equals the waypoint's own joints
        end = prev[seg[first]] + np.add.reduceat(dq, np.flatnonzero(first), axis=0)
        segs = seg[first]
        arrive = np.zeros(len(self.rows), dtype=bool)
        arrive[segs] = np.abs(end - q[self.rows[segs]]).max(1) < 1e-6
        out = valid & arrive & (stepmax <= max_step) & sel
        return out[np.searchsorted(self.rows, rows)]


def _elbow_z(spec: RobotSpec, q: np.ndarray) -> np.ndarray:
    """Height of the elbow (the frame after joint 2) above the base, ``q (N, 6)`` -> ``(N,)`` (NaN rows: NaN):
    ``d1 + sin(alpha1) a2 sin(q2) + cos(alpha1) d2`` (the z row of ``Rz(q1) Rx(alpha1)`` does not depend on q1)."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    a1 = float(spec.alpha_arr[0])
    d1, d2, a2 = float(spec.d_arr[0]), float(spec.d_arr[1]), float(spec.a_arr[1])
    return d1 + np.sin(a1) * a2 * np.sin(q[:, 1]) + np.cos(a1) * d2


def _branch_score(spec: RobotSpec, q: np.ndarray, reason: np.ndarray, m: dict) -> tuple[tuple, dict]:
    """``((-bad waypoints, elbow height rounded to cm, singularity margin), branch_scores entry)`` of one
    branch's solution: the path's branch is the one with the highest score (elbow up keeps the upper arm and
    forearm away from the part and the platform)."""
    n_bad = int(np.count_nonzero(reason))
    fin = np.isfinite(q).all(1)
    margin = min(float(m["wrist"][fin].min()), float(m["elbow"][fin].min()) * 2) if fin.any() else -1.0
    elbow_z = float(_elbow_z(spec, q[fin]).min()) if fin.any() else -9.0
    return (-n_bad, round(elbow_z, 2), margin), {"bad": n_bad, "margin": margin, "elbow_z_m": elbow_z}


def _solve_branches(spec: RobotSpec, T_flange: np.ndarray, branches: list[int], cfg: IKConfig, breaks, home,
                    sh: np.ndarray, Q: np.ndarray | None = None, V: np.ndarray | None = None) -> list:
    """Every one of ``branches`` along the whole path: ``[(score, b, q, reason, step, margins, entry)]``
    (``Q``, ``V``: their closed-form solutions if already computed, ``(N, len(branches), 6)``)."""
    if Q is None:
        Q, V = ik_closed_form(spec, T_flange, branches)
    QB, RB, SB, MB = evaluate_branches(spec, Q, V, cfg, breaks, home, sh)
    # large joint steps where the plan's tool frame turns fast: a reorientation the branch performs
    # continuously (the trajectory stage inserts knots there) is not a branch flip
    big_all = np.flatnonzero(((RB & 8) != 0).any(axis=1))
    sub = _SubPoses(spec, T_flange, big_all, branches=branches) if len(big_all) else None
    out = []
    for i, b in enumerate(branches):
        q, reason, step = QB[:, i], RB[:, i], SB[:, i]
        m = {"wrist": MB["wrist"][:, i], "elbow": MB["elbow"][:, i], "shoulder": MB["shoulder"]}
        big = np.flatnonzero((reason & 8) != 0)
        reo = np.zeros(len(q), dtype=bool)
        if len(big) and sub is not None:
            cont = sub.continuous(q, b, cfg.max_joint_step_rad, big)
            reason[big[cont]] &= np.uint8(0xFF ^ 8)
            reo[big[cont]] = True
        m["reoriented"] = reo
        score, entry = _branch_score(spec, q, reason, m)
        out.append((score, b, q, reason, step, m, {"branch": b, **entry}))
    return out


_SAMPLE_ABOVE = 20_000  # paths with more waypoints bound every branch's score on a sample first
_SAMPLE_ROWS = 4096


def _sample_bounds(spec: RobotSpec, T_flange: np.ndarray, cfg: IKConfig, sh: np.ndarray,
                   extra: np.ndarray | None = None) -> dict[int, tuple]:
    """Per branch, an upper bound of its score on the whole path from a sample of waypoints (evenly spread,
    plus the rows ``extra``): the unreachable or singular ones among them (bad on the whole path too: those
    tests are per waypoint), their lowest elbow height and smallest margin (the whole path's are at most
    these); with the branch's entry for ``branch_scores`` estimated from the even sample."""
    n = len(T_flange)
    even = np.unique(np.linspace(0, n - 1, _SAMPLE_ROWS).astype(np.int64))
    rows = even if extra is None or not len(extra) else np.union1d(even, extra)
    in_even = np.isin(rows, even)
    Q, V = ik_closed_form(spec, T_flange[rows])
    out = {}
    for b in range(8):
        q, v = Q[:, b], V[:, b]
        wrist, elbow = np.abs(np.sin(q[:, 4])), np.abs(np.sin(q[:, 2]))
        sing = v & _near_singular(wrist, elbow, sh[rows], cfg)
        bad = ~v | sing
        lb = int(np.count_nonzero(bad))
        if v.any():
            margin = min(float(wrist[v].min()), float(elbow[v].min()) * 2)
            elbow_z = float(_elbow_z(spec, q[v]).min())
            bound = (-lb, round(elbow_z, 2), margin)
        else:  # no sampled solution: nothing bounds its height and margin
            margin, elbow_z = -1.0, -9.0
            bound = (-lb, np.inf, np.inf)
        est = int(round(np.count_nonzero(bad[in_even]) * n / len(even)))
        out[b] = (bound, {"branch": b, "bad": est, "margin": margin, "elbow_z_m": elbow_z, "estimated": True})
    return out


def solve_path(spec: RobotSpec, T_flange: np.ndarray, cfg: IKConfig | None = None,
               breaks: np.ndarray | None = None, home: np.ndarray | None = None, polish: bool = True) -> PathIK:
    """IK for flange poses ``T_flange (N, 4, 4)`` (base frame, m) along a path.

    The branch is chosen by (fewest bad waypoints, highest elbow, largest singularity margin; on a tie the
    lower branch number); ``branch_scores`` lists every branch so a caller can try the next one (e.g. when
    it collides). On a long path every branch's score is first bounded on a sample of waypoints; a branch
    whose bound cannot beat the best one solved along the whole path is not solved (its entry in
    ``branch_scores`` is the sample's estimate, marked ``estimated``): the choice is the same as solving all.

    ``breaks[i]`` true means a travel move precedes waypoint ``i`` (its joint step is not limited).
    """
    cfg = IKConfig() if cfg is None else cfg
    T_flange = np.asarray(T_flange, dtype=np.float64)
    n = len(T_flange)
    sh = shoulder_margin(spec, T_flange)
    if cfg.branch is not None:
        results = _solve_branches(spec, T_flange, [int(cfg.branch)], cfg, breaks, home, sh)
        scores = [results[0][6]]
    elif n <= _SAMPLE_ABOVE:
        Q, V = ik_closed_form(spec, T_flange)
        results = _solve_branches(spec, T_flange, list(range(8)), cfg, breaks, home, sh, Q, V)
        scores = [r[6] for r in results]
    else:
        bounds = _sample_bounds(spec, T_flange, cfg, sh)
        b0 = max(range(8), key=lambda b: (bounds[b][0], -b))
        results = [_solve_branches(spec, T_flange, [b0], cfg, breaks, home, sh)[0]]
        entries = {b0: results[0][6]}
        bad0 = np.flatnonzero(results[0][3])
        if len(bad0):  # the bounds count the other branches at the waypoints where this one is bad, too
            bounds = _sample_bounds(spec, T_flange, cfg, sh, extra=bad0)
        for b in sorted((b for b in range(8) if b != b0), key=lambda b: (bounds[b][0], -b), reverse=True):
            top = max(results, key=lambda r: (r[0], -r[1]))
            if (bounds[b][0], -b) < (top[0], -top[1]):
                entries[b] = bounds[b][1]  # cannot win: not solved
                continue
            r = _solve_branches(spec, T_flange, [b], cfg, breaks, home, sh)[0]
            results.append(r)
            entries[b] = r[6]
        scores = [entries[b] for b in range(8)]
    _, b, q, reason, step, m, _ = max(results, key=lambda r: (r[0], -r[1]))
    q, reason, step = q.copy(), reason.copy(), step.copy()
    m = {k: np.array(v, copy=True) for k, v in m.items()}
    pos_err = np.full(n, np.inf)
    rot_err = np.full(n, np.inf)
    fin = np.isfinite(q).all(1)
    if fin.any():
        R, p = flange_pose(spec, q[fin])
        ep, er = _pose_errors(T_flange[fin], R, p)
        if polish:
            # Newton steps only where the closed form left a residual (dls_polish's own tolerance)
            redo = (ep > 1e-9) | (er > 1e-9)
            if redo.any():
                rows = np.flatnonzero(fin)[redo]
                q[rows], ep[redo], er[redo] = dls_polish(spec, q[rows], T_flange[rows], iters=2)
        pos_err[fin], rot_err[fin] = ep, er
    bad_res = fin & ((pos_err > cfg.tol_pos_m) | (rot_err > cfg.tol_rot_rad))
    reason[bad_res] |= 1
    return PathIK(q=q, branch=int(b), ok=reason == 0, reason=reason, step=step, margins=m,
                  pos_err_m=pos_err, rot_err_rad=rot_err, branch_scores=scores)


def summarize_reasons(reason: np.ndarray) -> dict[str, int]:
    return {name: int(((reason & bit) != 0).sum()) for bit, name in REASONS.items()}


# ------------------------------------------------------------------------------------------------
# placement

@dataclass
class Placement:
    """Where the part sits in the robot base frame: part-frame origin at (x, y, z) m, rotated by yaw about z."""

    x_m: float = 0.45
    y_m: float = 0.0
    z_m: float = 0.0
    yaw_deg: float = 0.0

    def matrix(self) -> np.ndarray:
        c, s = np.cos(np.radians(self.yaw_deg)), np.sin(np.radians(self.yaw_deg))
        T = np.eye(4)
        T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1.0]]
        T[:3, 3] = [self.x_m, self.y_m, self.z_m]
        return T


def placement_candidates(default: Placement, spec: RobotSpec) -> list[Placement]:
    """The default first, then radii around the base (near the default's first, then a fixed set scaled by
    the robot's reach), angles around the base and part yaws."""
    cands = [default]
    r0 = float(np.hypot(default.x_m, default.y_m))
    k = spec.reach_m / 0.85
    radii = [r0 + dr for dr in (0.0, -0.05, 0.05, -0.1, 0.1)] + [k * r for r in (0.4, 0.5, 0.35, 0.55, 0.6, 0.3)]
    seen = []
    for r in radii:
        if r <= 0.2 * k or r > 0.8 * spec.reach_m or any(abs(r - x) < 0.02 for x in seen):
            continue
        seen.append(r)
        for ang in (0.0, 30.0, -30.0, 60.0, -60.0, 90.0, -90.0):
            for yaw in (0.0, 90.0, 180.0, 270.0):
                a = np.radians(ang) + np.arctan2(default.y_m, default.x_m)
                p = Placement(r * np.cos(a), r * np.sin(a), default.z_m, (default.yaw_deg + yaw) % 360.0)
                if p != default:
                    cands.append(p)
    return cands
