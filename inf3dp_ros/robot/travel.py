"""Travel moves between extrusion runs, checked against the print and replanned where they collide.

A travel move leaves the last waypoint of a run and reaches the first waypoint of the next one with the
extruder retracted. Candidates, tried in this order (the first whose every knot clears the material printed so
far and the platform, for every link and the extruder, is kept):

0. **hop**: lift ``hop_mm`` along the tool axis, rise to the safe height (``travel_clear_mm`` above the highest
   waypoint printed so far) when the gap is long, transfer, descend, lower; the orientation turns along the
   whole move (by arc length). Short and fast, and enough for most moves.
1. **retreat** ``r`` mm along the tool axis (the nozzle backs out the way it points, which sweeps the head
   through space it nearly occupies already), then the same rise/transfer/descend, and approach the next
   waypoint along its tool axis; the orientation holds on the retreat and the approach and turns on the
   middle legs.
2. **upright**: retreat ``r`` mm, rise to the safe height plus ``r``, turning the tool axis to vertical on the
   way up (the head is then above its tip, clear of the part below), transfer upright, descend turning to the
   next frame, approach along its tool axis.

3. **high**: back out 40 mm and rise upright to ``high_mm`` above the print before the transfer (where the arm
   changes IK branch between two runs it reconfigures at the top of the move; the other candidates are
   usually too low for the swing of the wrist).
4. **lift** ``h`` mm (``lifts_mm``): rise straight up to ``h`` above the print with the orientation held, turn
   during the transfer and come straight down (backing out along a tool axis that points towards the robot
   can leave its workspace; a vertical lift does not).

Retreat lengths come from ``retreats_mm``; each (kind, length) pair is one candidate. Every candidate is
turned into joint knots by the IK of the print's branch (continuous; a joint-space line where a leg has no
IK solution) and checked with :func:`~inf3dp_ros.robot.clearance.check_clearance` (beads printed before the
next run's first waypoint). Moves that collide with every candidate keep the one with the fewest colliding
knots (then the largest clearance) and are reported.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .clearance import BODY_NAMES, ClearanceConfig, check_clearance
from .ik import quat_to_rot, rot_to_quat

Leg = tuple[np.ndarray, np.ndarray]  # positions (n, 3) mm, quaternions (n, 4) w, x, y, z


@dataclass
class TravelPlan:
    """The chosen travel move of every run boundary and its clearance check."""

    legs: list[list[Leg]]  # per boundary: Cartesian legs
    leg_q: list[list[np.ndarray]]  # per boundary: joint knots of every leg
    candidate: np.ndarray  # (B,) index of the candidate kept (0 = hop)
    colliding_knots: np.ndarray  # (B,) knots of the kept candidate that collide
    min_clearance_mm: np.ndarray  # (B,) its smallest clearance (nan where not checked)
    knot_clearance_mm: np.ndarray  # (K,) every checked knot of the kept candidates, in order
    knot_collides_body: np.ndarray  # (K, len(BODY_NAMES)) bool
    candidate_names: list[str] = field(default_factory=list)
    checked_knots: int = 0  # knots checked over every round
    reconfigure: np.ndarray | None = None  # (B,) the arm changes IK branch on that move
    next_waypoint: np.ndarray | None = None  # (B,) print index of the waypoint the move leads to

    def metrics(self) -> dict:
        K = len(self.knot_clearance_mm)
        bodies = {BODY_NAMES[i]: int(self.knot_collides_body[:, i].sum()) for i in range(len(BODY_NAMES))
                  if K and self.knot_collides_body[:, i].any()}
        used = {}
        for c in self.candidate:
            used[self.candidate_names[c]] = used.get(self.candidate_names[c], 0) + 1
        return {
            "travel_moves": int(len(self.candidate)),
            "travel_min_clearance_mm": float(np.nanmin(self.knot_clearance_mm)) if K else None,
            "travel_colliding_samples": int(self.knot_collides_body.any(1).sum()) if K else 0,
            "travel_colliding_moves": int((self.colliding_knots > 0).sum()),
            "travel_colliding_bodies": bodies,
            "travel_replanned_moves": int((self.candidate > 0).sum()),
            "travel_candidates_used": used,
            "travel_checked_knots": int(self.checked_knots),
            "travel_reconfigurations": int(self.reconfigure.sum()) if self.reconfigure is not None else 0,
            "travel_reconfigurations_colliding": int((self.reconfigure & (self.colliding_knots > 0)).sum())
            if self.reconfigure is not None else 0,
            "travel_colliding_next_waypoints": (self.next_waypoint[self.colliding_knots > 0][:50].tolist()
                                                if self.next_waypoint is not None else []),
        }


def slerp(q0: np.ndarray, q1: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Quaternion slerp (w, x, y, z) at parameters ``u`` (m,), shortest arc."""
    d = float(np.dot(q0, q1))
    if d < 0:
        q1, d = -q1, -d
    if d > 0.9995:
        out = q0[None] + u[:, None] * (q1 - q0)[None]
    else:
        th = np.arccos(d)
        out = (np.sin((1 - u) * th)[:, None] * q0 + np.sin(u * th)[:, None] * q1) / np.sin(th)
    return out / np.linalg.norm(out, axis=1, keepdims=True)


def upright(quat: np.ndarray) -> np.ndarray:
    """The frame ``quat`` turned by the smallest rotation that makes its z axis vertical (+z)."""
    R = quat_to_rot(quat[None])[0]
    z = R[:, 2]
    axis = np.cross(z, [0.0, 0.0, 1.0])
    s = float(np.linalg.norm(axis))
    c = float(z[2])
    if s < 1e-9:
        if c > 0:
            return quat.copy()
        axis, s = R[:, 0], 0.0  # pointing straight down: half a turn about the frame's x axis
    axis = axis / max(np.linalg.norm(axis), 1e-12)
    ang = np.arctan2(s, c)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rr = np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K
    return rot_to_quat((Rr @ R)[None])[0]


def _legs(pts: list[np.ndarray], quats: list[np.ndarray], turn: list[bool], step: float) -> list[Leg]:
    """Straight legs through ``pts``; the orientation goes from ``quats[i]`` to ``quats[i+1]`` on leg ``i``
    (by arc length over the legs flagged in ``turn`` between two given orientations)."""
    legs = []
    for i in range(len(pts) - 1):
        L = float(np.linalg.norm(pts[i + 1] - pts[i]))
        if L < 1e-6 and np.allclose(np.abs(np.dot(quats[i], quats[i + 1])), 1.0, atol=1e-9):
            continue
        m = max(2, int(np.ceil(L / step)) + 1)
        u = np.linspace(0.0, 1.0, m)
        P = pts[i][None] + u[:, None] * (pts[i + 1] - pts[i])[None]
        Q = slerp(quats[i], quats[i + 1], u) if turn[i] else np.repeat(quats[i][None], m, 0)
        legs.append((P, Q))
    return legs


def hop_move(p0, quat0, p1, quat1, z_safe: float, hop: float, step: float) -> list[Leg]:
    """Candidate 0: lift, (rise, transfer, descend), lower; the orientation turns by arc length throughout."""
    z0 = quat_to_rot(quat0[None])[0][:, 2]
    z1 = quat_to_rot(quat1[None])[0][:, 2]
    a = p0 + hop * z0
    b = p1 + hop * z1
    pts = [p0, a]
    if np.linalg.norm(b - a) > 3 * hop and z_safe > max(a[2], b[2]):
        pts += [np.array([a[0], a[1], z_safe]), np.array([b[0], b[1], z_safe])]
    pts += [b, p1]
    lens = np.array([np.linalg.norm(pts[i + 1] - pts[i]) for i in range(len(pts) - 1)])
    f = np.r_[0.0, np.cumsum(lens)] / max(float(lens.sum()), 1e-9)
    legs = []
    for i in range(len(pts) - 1):
        if lens[i] < 1e-6:
            continue
        m = max(2, int(np.ceil(lens[i] / step)) + 1)
        u = np.linspace(0.0, 1.0, m)
        P = pts[i][None] + u[:, None] * (pts[i + 1] - pts[i])[None]
        legs.append((P, slerp(quat0, quat1, f[i] + u * (f[i + 1] - f[i]))))
    return legs


def retreat_move(p0, quat0, p1, quat1, z_safe: float, r: float, step: float, up: bool) -> list[Leg]:
    """Candidates 1 and 2: back out ``r`` mm along the tool axis, (rise, transfer, descend), approach along
    the next tool axis; ``up``: turn the tool upright on the way up and travel upright at ``z_safe + r``."""
    z0 = quat_to_rot(quat0[None])[0][:, 2]
    z1 = quat_to_rot(quat1[None])[0][:, 2]
    a = p0 + r * z0
    b = p1 + r * z1
    if up:
        zt = max(z_safe + r, a[2], b[2])
        ua, ub = upright(quat0), upright(quat1)
        pts = [p0, a, np.array([a[0], a[1], zt]), np.array([b[0], b[1], zt]), b, p1]
        quats = [quat0, quat0, ua, ub, quat1, quat1]
        return _legs(pts, quats, [False, True, True, True, False], step)
    pts = [p0, a]
    if z_safe > max(a[2], b[2]):
        pts += [np.array([a[0], a[1], z_safe]), np.array([b[0], b[1], z_safe])]
    pts += [b, p1]
    nmid = len(pts) - 3  # legs between the retreat and the approach
    lens = np.array([np.linalg.norm(pts[i + 1] - pts[i]) for i in range(1, len(pts) - 2)])
    f = np.r_[0.0, np.cumsum(lens)] / max(float(lens.sum()), 1e-9)
    mid_q = list(slerp(quat0, quat1, f))
    quats = [quat0] + mid_q + [quat1]
    return _legs(pts, quats, [False] + [True] * nmid + [False], step)


def lift_move(p0, quat0, p1, quat1, z_top: float, step: float) -> list[Leg]:
    """Rise straight up (world z) to ``z_top`` with the tool's orientation held, transfer there while it turns
    to the next one, come straight down onto ``p1`` with that held: the wrist keeps its distance from the
    robot's base on the way up and down (backing out along a tool axis that points towards the robot can
    leave the workspace), and an IK branch change happens at the top before the tool turns."""
    a = np.array([p0[0], p0[1], max(z_top, p0[2])])
    b = np.array([p1[0], p1[1], max(z_top, p1[2])])
    return _legs([p0, a, b, p1], [quat0, quat0, quat1, quat1], [False, True, False], step)


@dataclass
class TravelConfig:
    """How travel moves are made and checked."""

    hop_mm: float = 2.0
    clear_mm: float = 5.0
    step_mm: float = 2.0
    retreats_mm: tuple[float, ...] = (15.0, 40.0, 80.0)
    verify: bool = True
    high_mm: float = 250.0
    """Candidate ``high``: back out 40 mm, rise upright to this far above the print, transfer, come back down
    (where the arm changes IK branch, it reconfigures up there, away from the part)."""
    lifts_mm: tuple[float, ...] = (40.0, 250.0)
    """The last candidates (``lift_H``): straight up to H above the print with the orientation held, transfer,
    straight down (:func:`lift_move`)."""


def candidate_names(cfg: TravelConfig) -> list[str]:
    """Names of the candidate travel moves, in the order they are tried."""
    names = ["hop"]
    for r in cfg.retreats_mm:
        names += [f"retreat_{r:g}", f"upright_{r:g}"]
    return names + (["high"] if cfg.high_mm > 0 else []) + [f"lift_{h:g}" for h in cfg.lifts_mm]


def candidate_move(k: int, p0, quat0, p1, quat1, z_safe: float, cfg: TravelConfig) -> list[Leg]:
    """Candidate ``k`` of :func:`candidate_names` (only that one is built)."""
    if k == 0:
        return hop_move(p0, quat0, p1, quat1, z_safe, cfg.hop_mm, cfg.step_mm)
    if k <= 2 * len(cfg.retreats_mm):
        r = cfg.retreats_mm[(k - 1) // 2]
        return retreat_move(p0, quat0, p1, quat1, z_safe, r, cfg.step_mm, up=(k - 1) % 2 == 1)
    k -= 2 * len(cfg.retreats_mm) + 1
    if cfg.high_mm > 0:
        if k == 0:
            return retreat_move(p0, quat0, p1, quat1, z_safe + cfg.high_mm - 40.0, 40.0, cfg.step_mm, True)
        k -= 1
    return lift_move(p0, quat0, p1, quat1, z_safe + cfg.lifts_mm[k], cfg.step_mm)


def candidate_moves(p0, quat0, p1, quat1, z_safe: float, cfg: TravelConfig) -> list[tuple[str, list[Leg]]]:
    """Every candidate travel move, in the order they are tried."""
    return [(n, candidate_move(k, p0, quat0, p1, quat1, z_safe, cfg)) for k, n in enumerate(candidate_names(cfg))]


def plan_travels(spec, path, starts: np.ndarray, ends: np.ndarray, q_all: np.ndarray, T_bp: np.ndarray,
                 branch: int, joints_of, cfg: TravelConfig, clearance: ClearanceConfig, progress=None,
                 reconfigure: np.ndarray | None = None) -> TravelPlan:
    """The travel move of every boundary between runs ``(ends[r], starts[r + 1])``.

    ``joints_of(legs, q_start, q_end, i)`` turns the Cartesian legs of boundary ``i`` into ``(legs, joint
    knots of every leg)`` (the trajectory stage's IK of the runs' branches; it may insert a reconfiguration
    leg). Every knot of the hop moves is checked; with ``cfg.verify`` the moves that collide try the
    other candidates in turn and keep the first clean one."""
    B = max(0, len(starts) - 1)
    zrun = np.array([path.position[a:b + 1, 2].max() for a, b in zip(starts, ends)]) if len(starts) else np.zeros(0)
    z_safe = np.maximum.accumulate(zrun) + cfg.clear_mm if len(zrun) else zrun
    names = candidate_names(cfg)
    legs_all: list = [None] * B
    q_all_legs: list = [None] * B
    cand = np.zeros(B, dtype=np.int64)
    ncol = np.zeros(B, dtype=np.int64)
    mincl = np.full(B, np.nan)
    knot_cl: list = [np.zeros(0)] * B
    knot_cb: list = [np.zeros((0, len(BODY_NAMES)), bool)] * B
    pending = np.arange(B)
    checked = 0
    level = 0
    n_levels = len(names) if cfg.verify else 1  # unverified: the hop, checked for the report
    if progress is not None:
        progress.stage("travel", n_levels)
    while len(pending):
        made = {}
        for i in pending:
            b, a2 = ends[i], starts[i + 1]
            legs = candidate_move(level, path.position[b], path.quat[b], path.position[a2], path.quat[a2],
                                  float(z_safe[i]), cfg)
            made[i] = joints_of(legs, q_all[b], q_all[a2], i)
        # every knot but the move's two ends (they are the runs' waypoints, checked with them)
        kq, kk, owner = [], [], []
        for i in pending:
            lq = made[i][1]
            kn = np.concatenate([lq[0][1:]] + [x[1:] for x in lq[1:]])[:-1] if lq else np.zeros((0, 6))
            kq.append(kn)
            kk.append(np.full(len(kn), starts[i + 1]))
            owner.append(np.full(len(kn), i))
        Kq = np.concatenate(kq) if kq else np.zeros((0, 6))
        if len(Kq):
            cr = check_clearance(spec, Kq, T_bp, path.position, path.layer_normal, path.width, path.height,
                                 clearance, k_of=np.concatenate(kk))
            checked += len(Kq)
            own = np.concatenate(owner)
            cl_all, cb_all = cr.clearance_mm, cr.collides_body
        else:
            own = np.zeros(0, dtype=np.int64)
            cl_all, cb_all = np.zeros(0), np.zeros((0, len(BODY_NAMES)), bool)
        still = []
        for i in pending:
            sel = own == i
            cl, cb = cl_all[sel], cb_all[sel]
            n_i = int(cb.any(1).sum())
            m_i = float(np.nanmin(cl)) if len(cl) else np.inf
            better = legs_all[i] is None or (n_i, -m_i) < (ncol[i], -mincl[i])
            if better:
                legs_all[i], q_all_legs[i] = made[i]
                cand[i], ncol[i], mincl[i] = level, n_i, m_i
                knot_cl[i], knot_cb[i] = cl, cb
            if ncol[i] > 0:
                still.append(i)
        if progress is not None:
            progress.update(1, colliding_moves=len(still))
        level += 1
        pending = np.asarray(still, dtype=np.int64)
        if level >= n_levels:
            break
    return TravelPlan(
        legs=legs_all, leg_q=q_all_legs, candidate=cand, colliding_knots=ncol, min_clearance_mm=mincl,
        knot_clearance_mm=np.concatenate(knot_cl) if B else np.zeros(0),
        knot_collides_body=np.concatenate(knot_cb) if B else np.zeros((0, len(BODY_NAMES)), bool),
        candidate_names=names, checked_knots=checked,
        reconfigure=np.zeros(B, bool) if reconfigure is None else np.asarray(reconfigure, bool),
        next_waypoint=np.asarray(starts[1:], dtype=np.int64))
