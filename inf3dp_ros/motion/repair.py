"""Orientation repair of the waypoints the trained q field leaves colliding.

The q field is smooth by construction, so where a collision-free orientation exists only in a narrow cone
(a branch tip printed next to a taller branch, the first layers next to the platform) training can stall
with a few colliding waypoints while most of the print is fine. Whether a waypoint collides depends only on
its own tool frame (φ_T depends on the print order, not on the other waypoints' orientations), so each
colliding waypoint can be repaired on its own: candidate tool frames around the current one (the LPD tilted
by a few angles in several azimuths, and rotations about the LPD, which matter for an asymmetric nozzle) are
checked exactly with φ_T, and the collision-free candidate with the smallest rotation from the current frame
is kept, preferring candidates whose LPD is still support-free at shell waypoints. The frames around the
repaired ones are then smoothed under the same check (:func:`smooth_frames`), so that a repair's tilt spreads
over its neighbourhood instead of jumping between two waypoints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .quat import frames_from_directions, matrix_to_quat, quat_to_matrix


def _rot_axis_angle(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def support_free_lpd(z: np.ndarray, shell: np.ndarray, normal: np.ndarray, sin_a: float) -> np.ndarray:
    """The LPD ``z`` (..., 3) is support-free: |z . n| <= sin(alpha) at shell waypoints, always at infill
    (``shell``, ``normal`` broadcast against ``z``'s leading axes)."""
    return ~shell | (np.abs((z * normal).sum(-1)) <= sin_a + 1e-9)


def local_candidates(tilts_deg, azimuths: int, spins_deg) -> tuple[np.ndarray, np.ndarray]:
    """Rotations in the tool frame, ``R_local = R_tilt(azimuth, tilt) @ R_z(spin)``, and the rotation angle of
    each (rad), sorted by that angle. The identity is not included."""
    mats, angles = [], []
    spins = [np.radians(s) for s in spins_deg]
    tilts = [0.0] + [np.radians(t) for t in tilts_deg]
    for t in tilts:
        azs = [0.0] if t == 0 else [2 * np.pi * k / azimuths for k in range(azimuths)]
        for a in azs:
            Rt = _rot_axis_angle((np.cos(a), np.sin(a), 0.0), t) if t else np.eye(3)
            for s in spins:
                if t == 0 and s == 0:
                    continue
                R = Rt @ _rot_axis_angle((0, 0, 1.0), s)
                mats.append(R)
                angles.append(float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    order = np.argsort(angles, kind="stable")
    return np.asarray(mats)[order], np.asarray(angles)[order]


@dataclass
class RepairResult:
    quaternion: np.ndarray  # (C, 4) the chosen frames of the rows asked for (unchanged where none was found)
    fixed: np.ndarray  # (C,) a collision-free candidate was found
    support_free: np.ndarray  # (C,) the chosen candidate's LPD is support-free (shell) or the row is infill
    angle_deg: np.ndarray  # (C,) rotation from the current frame
    candidates_checked: int
    exhausted: np.ndarray | None = None  # (C,) every candidate of the row was checked (not cut short)


def repair_orientations(rows: np.ndarray, Q: np.ndarray, check_rows, shell: np.ndarray, normal: np.ndarray,
                        sin_a: float, tilts_deg=(10, 20, 30, 45, 60), azimuths: int = 8,
                        spins_deg=(0, 45, 90, 135, 180, 225, 270, 315), vertical: bool = True,
                        budget: int = 400_000, need_sf: np.ndarray | None = None,
                        centres: np.ndarray | None = None, stop=None, progress=None) -> RepairResult:
    """Search collision-free tool frames for waypoints ``rows`` (current frames ``Q[rows]``, quaternions).

    ``check_rows(rows, Q)`` returns the exact collision flags (bool array) of waypoints ``rows`` with frames
    ``Q`` (the same row may appear many times). ``shell``/``normal``: per waypoint, for the support-free
    preference. ``need_sf`` (C,): rows for which only a support-free candidate counts (rows that are
    collision-free already but whose LPD is not support-free). ``centres`` (C, 3, 3): further frames that the
    local set is also applied around (e.g. the layer-normal frame), ranked by their rotation from the current
    frame like the others. ``stop()``: when it returns true the search ends early (time limit). Candidates: the
    local set of :func:`local_candidates` around the current frame, plus
    (``vertical``) the frames whose LPD is world +z, at every spin. At most ``budget`` candidate checks.
    """
    rows = np.asarray(rows, dtype=np.int64)
    C = len(rows)
    Rl, ang = local_candidates(tilts_deg, azimuths, spins_deg)
    R0 = quat_to_matrix(torch.as_tensor(Q[rows], dtype=torch.float64)).numpy()
    cand = np.einsum("cij,kjl->ckil", R0, Rl)  # (C, K, 3, 3)
    cang = np.broadcast_to(ang, (C, len(ang)))
    if centres is not None:
        c2 = np.einsum("cij,kjl->ckil", np.asarray(centres, dtype=np.float64), Rl)
        rel = np.einsum("cji,ckjl->ckil", R0, c2)  # R0^T R
        a2 = np.arccos(np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1))
        cand = np.concatenate([cand, c2], 1)
        cang = np.concatenate([cang, a2], 1)
    if vertical:
        Rv = frames_from_directions(np.tile([0.0, 0.0, 1.0], (1, 1)))[0]
        Rvs = np.stack([Rv @ _rot_axis_angle((0, 0, 1.0), np.radians(s)) for s in spins_deg])
        cand = np.concatenate([cand, np.broadcast_to(Rvs, (C,) + Rvs.shape)], 1)
        rel = np.einsum("cji,kjl->ckil", R0, Rvs)  # R0^T Rv
        va = np.arccos(np.clip((np.trace(rel, axis1=2, axis2=3) - 1) / 2, -1, 1))
        cang = np.concatenate([cang, va], 1)
    K = cand.shape[1]
    best = np.full(C, -1)
    best_sf = np.zeros(C, dtype=bool)
    best_ang = np.full(C, np.inf)
    done = 0
    # check in order of increasing rotation; a row stops once it has a support-free collision-free candidate
    order = np.argsort(cang, axis=1, kind="stable")
    need = np.zeros(C, dtype=bool) if need_sf is None else np.asarray(need_sf, dtype=bool)
    step = max(1, min(K, 16))
    open_rows = np.ones(C, dtype=bool)
    n_checked = np.zeros(C, dtype=np.int64)  # candidates checked per row
    for k0 in range(0, K, step):
        live = np.flatnonzero(open_rows)
        if len(live) == 0 or done >= budget or (stop is not None and stop()):
            break
        ks = order[live, k0:k0 + step]  # (L, s)
        L, s = ks.shape
        if done + L * s > budget:
            L = max(1, (budget - done) // s)
            live, ks = live[:L], ks[:L]
        Rc = cand[live[:, None], ks].reshape(-1, 3, 3)
        qc = matrix_to_quat(Rc)
        rr = np.repeat(rows[live], s)
        col = np.asarray(check_rows(rr, qc)).reshape(L, s)
        done += L * s
        n_checked[live] += s
        z = Rc[:, :, 2].reshape(L, s, 3)
        sf = support_free_lpd(z, shell[rows[live]][:, None], normal[rows[live]][:, None], sin_a)
        a = cang[live[:, None], ks]
        for j in range(s):
            ok = ~col[:, j] & (sf[:, j] | ~need[live])
            better = ok & ((sf[:, j] & ~best_sf[live]) | ((sf[:, j] == best_sf[live]) & (a[:, j] < best_ang[live])))
            sel = live[better]
            best[sel] = ks[better, j]
            best_sf[sel] = sf[better, j]
            best_ang[sel] = a[better, j]
        open_rows[live[best_sf[live]]] = False
        if progress is not None:
            progress.check()
    fixed = best >= 0
    out = Q[rows].copy()
    if fixed.any():
        out[fixed] = matrix_to_quat(cand[np.flatnonzero(fixed), best[fixed]])
    return RepairResult(quaternion=out, fixed=fixed, support_free=best_sf & fixed,
                        angle_deg=np.degrees(np.where(fixed, best_ang, 0.0)), candidates_checked=int(done),
                        exhausted=n_checked >= K)


@dataclass
class SmoothResult:
    quaternion: np.ndarray  # (N, 4) the smoothed frames
    iterations: int
    moves_accepted: int
    moves_rejected: int
    candidates_checked: int


def _geodesic_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(2 * np.arccos(np.clip(np.abs((a * b).sum(-1)), 0, 1)))


def smooth_frames(Q: np.ndarray, P: np.ndarray, base: np.ndarray, seeds: np.ndarray, check_rows,
                  shell: np.ndarray, normal: np.ndarray, sin_a: float, radius_mm: float, neighbours: int = 12,
                  iterations: int = 30, step: float = 0.7, anchor: float = 0.1, tol_deg: float = 0.25,
                  stop=None, progress=None, movable: np.ndarray | None = None) -> SmoothResult:
    """Collision-constrained smoothing of the tool frames around the waypoints ``seeds`` (the repaired ones).

    A repaired frame is the nearest collision-free frame of its waypoint alone, so it differs from its
    neighbours' frames by up to the repair's tilt. Each iteration moves every active frame towards the
    sign-aligned mean of its spatial neighbours' frames (``neighbours`` nearest within ``radius_mm``) blended
    with its ``base`` frame (weight ``anchor``: where nothing constrains a frame it relaxes back to the
    field's), by ``step`` of the way; every moved frame is checked exactly and kept only if it is
    collision-free and does not lose support-freeness at a shell waypoint (a rejected move is retried at half
    the step). Active frames: the seeds and their neighbours, then the neighbours of every frame that moved.
    So the result is collision-free wherever ``Q`` was, and the tilt that a repair needs spreads smoothly
    into the neighbourhood instead of a jump between two waypoints. ``stop()`` ends it early (time limit).
    ``movable`` (N,) bool: only these frames may move (default: all). Frames that are not at this
    smoothing's fixed point (e.g. smoothed along the path instead) keep the active set growing from
    iteration to iteration; a mask around the seeds keeps the work local.
    """
    from scipy.spatial import cKDTree

    Q = np.array(Q, dtype=np.float64, copy=True)
    base = np.asarray(base, dtype=np.float64)
    N = len(Q)
    tree = cKDTree(P)
    dist, nb = tree.query(P, k=min(N, neighbours + 1), distance_upper_bound=radius_mm)
    nb = np.where(np.isfinite(dist), nb, N)[:, 1:]  # N = no neighbour
    has = nb < N
    nbc = np.where(has, nb, 0)

    def sf_of(rows, q):
        return support_free_lpd(quat_to_matrix(torch.as_tensor(q)).numpy()[:, :, 2], shell[rows], normal[rows], sin_a)

    allow = np.ones(N, dtype=bool) if movable is None else np.asarray(movable, dtype=bool)
    active = np.zeros(N, dtype=bool)
    active[seeds] = True
    active[nb[seeds][has[seeds]]] = True
    active &= allow
    acc = rej = checked = 0
    it = 0  # iterations run
    for _ in range(iterations):
        rows = np.flatnonzero(active)
        if len(rows) == 0 or (stop is not None and stop()):
            break
        it += 1
        q = Q[rows]
        qn = Q[nbc[rows]]  # (R, k, 4)
        s = np.sign((qn * q[:, None]).sum(-1))
        s[s == 0] = 1
        w = has[rows].astype(np.float64)
        mean = (qn * (s * w)[..., None]).sum(1)
        qb = base[rows] * np.sign((base[rows] * q).sum(-1, keepdims=True) + 1e-12)
        cnt = w.sum(1, keepdims=True)
        mean = mean / np.maximum(cnt, 1) * (1 - anchor) + anchor * qb
        mean /= np.maximum(np.linalg.norm(mean, axis=1, keepdims=True), 1e-12)
        moved = np.zeros(len(rows), dtype=bool)
        tried = np.zeros(len(rows), dtype=bool)
        todo = np.ones(len(rows), dtype=bool)
        for frac in (step, 0.5 * step):
            t = q + frac * (mean - q)
            t /= np.linalg.norm(t, axis=1, keepdims=True)
            big = todo & (_geodesic_deg(t, q) > tol_deg)
            if not big.any():
                break
            tried |= big
            br = rows[big]
            ok = ~np.asarray(check_rows(br, t[big])) & (sf_of(br, t[big]) | ~sf_of(br, q[big]))
            checked += len(br)
            idx = np.flatnonzero(big)
            Q[br[ok]] = t[big][ok]
            moved[idx[ok]] = True
            todo[idx[ok]] = False
            todo &= big
        acc += int(moved.sum())
        rej += int((tried & ~moved).sum())  # refused at both steps (rows already smooth are not counted)
        mv = rows[moved]
        active = np.zeros(N, dtype=bool)
        active[mv] = True
        active[nb[mv][has[mv]]] = True
        active &= allow
        if progress is not None:
            progress.update(1, moved=int(moved.sum()), active=len(rows))
        if not moved.any():
            break
    return SmoothResult(quaternion=Q, iterations=it, moves_accepted=acc, moves_rejected=rej,
                        candidates_checked=checked)
