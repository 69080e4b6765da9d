"""Orientation repair of the waypoints the trained q field leaves colliding.

The q field is smooth by construction, so where a collision-free orientation exists only in a narrow cone
(a branch tip printed next to a taller branch, the first layers next to the platform) training can stall
with a few colliding waypoints while most of the print is fine. Whether a waypoint collides depends only on
its own tool frame (φ_T depends on the print order, not on the other waypoints' orientations), so each
colliding waypoint can be repaired on its own: candidate tool frames around the current one (the LPD tilted
by a few angles in several azimuths, and rotations about the LPD, which matter for an asymmetric nozzle) are
checked exactly with φ_T, and the collision-free candidate with the smallest rotation from the current frame
is kept, preferring candidates whose LPD is still support-free at shell waypoints. The motion stage then
fine-tunes q towards the repaired frames so that neighbouring waypoints follow smoothly, and keeps the
repaired frame at any waypoint the field still cannot fit without colliding.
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


def repair_orientations(rows: np.ndarray, Q: np.ndarray, check_rows, shell: np.ndarray, normal: np.ndarray,
                        sin_a: float, tilts_deg=(10, 20, 30, 45, 60), azimuths: int = 8,
                        spins_deg=(0, 45, 90, 135, 180, 225, 270, 315), vertical: bool = True,
                        budget: int = 400_000, progress=None) -> RepairResult:
    """Search collision-free tool frames for waypoints ``rows`` (current frames ``Q[rows]``, quaternions).

    ``check_rows(rows, Q)`` returns the exact collision flags (bool array) of waypoints ``rows`` with frames
    ``Q`` (the same row may appear many times). ``shell``/``normal``: per waypoint, for the support-free
    preference. Candidates: the local set of :func:`local_candidates` around the current frame, plus
    (``vertical``) the frames whose LPD is world +z, at every spin. At most ``budget`` candidate checks.
    """
    rows = np.asarray(rows, dtype=np.int64)
    C = len(rows)
    Rl, ang = local_candidates(tilts_deg, azimuths, spins_deg)
    R0 = quat_to_matrix(torch.as_tensor(Q[rows], dtype=torch.float64)).numpy()
    cand = np.einsum("cij,kjl->ckil", R0, Rl)  # (C, K, 3, 3)
    cang = np.broadcast_to(ang, (C, len(ang)))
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
    step = max(1, min(K, 16))
    open_rows = np.ones(C, dtype=bool)
    for k0 in range(0, K, step):
        live = np.flatnonzero(open_rows)
        if len(live) == 0 or done >= budget:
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
        z = Rc[:, :, 2].reshape(L, s, 3)
        sf = (~shell[rows[live]])[:, None] | (np.abs((z * normal[rows[live]][:, None]).sum(-1)) <= sin_a + 1e-9)
        a = cang[live[:, None], ks]
        for j in range(s):
            ok = ~col[:, j]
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
                        angle_deg=np.degrees(np.where(fixed, best_ang, 0.0)), candidates_checked=int(done))
