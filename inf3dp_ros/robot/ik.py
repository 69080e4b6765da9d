"""Inverse kinematics along the print: waypoint -> flange pose, one configuration family for the whole path,
joint limits, bounded joint steps (no branch flip), singularity margins, unreachable waypoints, placement search.

Frames: a waypoint is a tool pose in the *part frame* (mm): position = nozzle tip, rotation = the quaternion
(w, x, y, z) taking tool axes to part axes (tool +z = local printing direction, tip -> head). The part sits in
the robot base frame at ``T_base_part`` (metres). The flange pose the IK solves for is::

    T_base_tool0 = T_base_part * T_part_tool(mm -> m) * MOUNT        (MOUNT = tool0 in the tool frame)

Method: the closed-form UR solution gives all 8 branches for every waypoint at once (vectorised); the branch
(shoulder/wrist/elbow family) is chosen once for the path (all reachable, within limits, smallest joint steps,
largest singularity margin); angles are unwrapped along the path and shifted by 2 pi into the joint limits;
a batched damped-least-squares step polishes any residual, and Pinocchio verifies the result (FK on its model).
Waypoints the chosen family cannot reach, that break a limit or a singularity margin, are reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .description import MOUNT_MM, RobotSpec
from .kinematics import dh_frames, dls_polish, ik_closed_form, pose_error

WRAP_JOINTS = (0, 1, 3, 5)  # joints whose closed-form angle can jump by 2 pi along a path


@dataclass
class IKConfig:
    """Path IK settings."""

    max_joint_step_rad: float = 0.25
    """Largest allowed joint change between consecutive waypoints of one extrusion run (branch-flip guard)."""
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
    margins: dict[str, np.ndarray] = field(default_factory=dict)
    pos_err_m: np.ndarray | None = None
    rot_err_rad: np.ndarray | None = None
    branch_scores: list = field(default_factory=list)

    @property
    def reachable_fraction(self) -> float:
        return float(self.ok.mean()) if len(self.ok) else 1.0


REASONS = {1: "unreachable", 2: "joint limit", 4: "near singularity", 8: "joint step (branch flip)"}


def quat_to_rot(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(N, 3, 3)`` from unit quaternions ``(N, 4)`` (w, x, y, z); normalises them."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) ``(N, 4)`` from rotation matrices ``(N, 3, 3)``."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    q = np.empty((len(R), 4))
    cands = np.stack([tr, R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], 1)
    k = np.argmax(cands, 1)
    for case in range(4):
        m = k == case
        if not m.any():
            continue
        Rm = R[m]
        if case == 0:
            s = np.sqrt(1.0 + tr[m]) * 2
            q[m] = np.stack([0.25 * s, (Rm[:, 2, 1] - Rm[:, 1, 2]) / s, (Rm[:, 0, 2] - Rm[:, 2, 0]) / s,
                             (Rm[:, 1, 0] - Rm[:, 0, 1]) / s], 1)
        else:
            i = case - 1
            j, kk = (i + 1) % 3, (i + 2) % 3
            s = np.sqrt(1.0 + Rm[:, i, i] - Rm[:, j, j] - Rm[:, kk, kk]) * 2
            qq = np.empty((m.sum(), 4))
            qq[:, 0] = (Rm[:, kk, j] - Rm[:, j, kk]) / s
            qq[:, 1 + i] = 0.25 * s
            qq[:, 1 + j] = (Rm[:, j, i] + Rm[:, i, j]) / s
            qq[:, 1 + kk] = (Rm[:, kk, i] + Rm[:, i, kk]) / s
            q[m] = qq
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q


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


def _unwrap_runs(q: np.ndarray) -> np.ndarray:
    """np.unwrap along axis 0 for the wrap joints, skipping NaN rows (each NaN gap restarts nothing)."""
    out = q.copy()
    good = np.isfinite(q[:, 0])
    if good.sum() < 2:
        return out
    idx = np.flatnonzero(good)
    for j in WRAP_JOINTS:
        out[idx, j] = np.unwrap(q[idx, j])
    return out


def _fit_limits(q: np.ndarray, lo: np.ndarray, hi: np.ndarray, home: np.ndarray | None) -> np.ndarray:
    """Shift each wrap joint by a multiple of 2 pi so that the path fits the limits (closest to ``home``)."""
    out = q.copy()
    for j in WRAP_JOINTS:
        col = q[:, j]
        fin = np.isfinite(col)
        if not fin.any():
            continue
        cmin, cmax = col[fin].min(), col[fin].max()
        ref = 0.0 if home is None else home[j]
        best, best_cost = 0.0, None
        for k in range(-3, 4):
            sh = 2 * np.pi * k
            over = max(0.0, lo[j] - (cmin + sh)) + max(0.0, (cmax + sh) - hi[j])
            cost = (over, abs(0.5 * (cmin + cmax) + sh - ref))
            if best_cost is None or cost < best_cost:
                best, best_cost = sh, cost
        out[:, j] = col + best
    return out


def _steps(q: np.ndarray, breaks: np.ndarray | None) -> np.ndarray:
    st = np.zeros(len(q))
    if len(q) > 1:
        d = np.abs(np.diff(q, axis=0)).max(axis=1)
        st[1:] = np.where(np.isfinite(d), d, 0.0)
    if breaks is not None:
        st[np.asarray(breaks, dtype=bool)] = 0.0
    return st


def shoulder_margin(spec: RobotSpec, T_flange: np.ndarray) -> np.ndarray:
    """Branch-independent shoulder singularity margin of flange poses (see ``singularity_margins``)."""
    p05 = T_flange[:, :3, 3] - spec.d[5] * T_flange[:, :3, 2]
    r2 = p05[:, 0] ** 2 + p05[:, 1] ** 2
    return np.sqrt(np.maximum(r2 - spec.d[3] ** 2, 0.0)) / spec.reach_m


def evaluate_branch(spec: RobotSpec, Qb: np.ndarray, Vb: np.ndarray, cfg: IKConfig, breaks=None, home=None,
                    shoulder: np.ndarray | None = None):
    """Unwrap/fit one branch's solutions and classify every waypoint; returns ``(q, reason, step, margins)``."""
    lo, hi = np.asarray(spec.q_lower), np.asarray(spec.q_upper)
    q = np.where(Vb[:, None], Qb, np.nan)
    q = _fit_limits(_unwrap_runs(q), lo, hi, home)
    reason = np.zeros(len(q), dtype=np.uint8)
    reason[~Vb] |= 1
    fin = np.isfinite(q).all(1)
    lim = np.zeros(len(q), dtype=bool)
    lim[fin] = ((q[fin] < lo - 1e-9) | (q[fin] > hi + 1e-9)).any(1)
    reason[lim] |= 2
    m = {"wrist": np.abs(np.sin(q[:, 4])), "elbow": np.abs(np.sin(q[:, 2])),
         "shoulder": np.full(len(q), np.inf) if shoulder is None else shoulder}
    sing = fin & ((m["wrist"] < cfg.min_wrist_margin) | (m["elbow"] < cfg.min_elbow_margin)
                  | (m["shoulder"] < cfg.min_shoulder_margin))
    reason[sing] |= 4
    step = _steps(q, breaks)
    reason[step > cfg.max_joint_step_rad] |= 8
    return q, reason, step, m


def solve_path(spec: RobotSpec, T_flange: np.ndarray, cfg: IKConfig = IKConfig(), breaks: np.ndarray | None = None,
               home: np.ndarray | None = None, polish: bool = True) -> PathIK:
    """IK for flange poses ``T_flange (N, 4, 4)`` (base frame, m) along a path.

    The branch is chosen by (fewest bad waypoints, highest elbow, largest singularity margin);
    ``branch_scores`` lists every branch so a caller can try the next one (e.g. when it collides).

    ``breaks[i]`` true means a travel move precedes waypoint ``i`` (its joint step is not limited).
    """
    T_flange = np.asarray(T_flange, dtype=np.float64)
    n = len(T_flange)
    Q, V = ik_closed_form(spec, T_flange)
    branches = range(8) if cfg.branch is None else [int(cfg.branch)]
    best = None
    scores = []
    sh = shoulder_margin(spec, T_flange)
    for b in branches:
        q, reason, step, m = evaluate_branch(spec, Q[:, b], V[:, b], cfg, breaks, home, sh)
        n_bad = int((reason != 0).sum())
        fin = np.isfinite(q).all(1)
        margin = min(float(m["wrist"][fin].min()), float(m["elbow"][fin].min()) * 2) if fin.any() else -1.0
        # elbow height: an elbow-up arm keeps the upper arm and forearm away from the part and the platform
        elbow_z = float(dh_frames(spec, q[fin][:: max(1, fin.sum() // 512)])[:, 2, 2, 3].min()) if fin.any() else -9.0
        score = (-n_bad, round(elbow_z, 2), margin)
        scores.append({"branch": b, "bad": n_bad, "margin": margin, "elbow_z_m": elbow_z})
        if best is None or score > best[0]:
            best = (score, b, q, reason, step, m)
    _, b, q, reason, step, m = best
    pos_err = np.full(n, np.inf)
    rot_err = np.full(n, np.inf)
    fin = np.isfinite(q).all(1)
    if fin.any():
        if polish:
            qp, ep, er = dls_polish(spec, q[fin], T_flange[fin], iters=2)
            q[fin] = qp
        else:
            ep, er = pose_error(T_flange[fin], dh_frames(spec, q[fin])[:, 6])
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
