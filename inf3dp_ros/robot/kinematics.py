"""Vectorised UR kinematics in numpy: forward kinematics of every DH frame, the geometric Jacobian, the
closed-form inverse kinematics with all 8 branches, and a batched damped-least-squares polish.

Pinocchio (see :mod:`inf3dp_ros.robot.model`) is the reference model; these functions are the batched fast
path (Pinocchio has no batched FK/IK) and are tested against it and against each other.
Units: metres and radians. Poses are 4x4 homogeneous matrices, batched as ``(..., 4, 4)``.
"""

from __future__ import annotations

import numpy as np

from .description import RobotSpec


def dh_frames(spec: RobotSpec, q: np.ndarray) -> np.ndarray:
    """Poses of DH frames 0..6 in the base frame: ``(N, 7, 4, 4)`` for ``q`` of shape ``(N, 6)``."""
    q = np.atleast_2d(np.asarray(q, dtype=np.float64))
    n = q.shape[0]
    d, a, al = spec.d_arr, spec.a_arr, spec.alpha_arr
    ct, st = np.cos(q), np.sin(q)
    ca, sa = np.cos(al), np.sin(al)
    A = np.zeros((n, 6, 4, 4))
    A[..., 0, 0] = ct
    A[..., 0, 1] = -st * ca
    A[..., 0, 2] = st * sa
    A[..., 0, 3] = a * ct
    A[..., 1, 0] = st
    A[..., 1, 1] = ct * ca
    A[..., 1, 2] = -ct * sa
    A[..., 1, 3] = a * st
    A[..., 2, 1] = sa
    A[..., 2, 2] = ca
    A[..., 2, 3] = d
    A[..., 3, 3] = 1.0
    F = np.empty((n, 7, 4, 4))
    F[:, 0] = np.eye(4)
    for i in range(6):
        F[:, i + 1] = F[:, i] @ A[:, i]
    return F


def fk(spec: RobotSpec, q: np.ndarray) -> np.ndarray:
    """Flange (tool0 = DH frame 6) poses ``(N, 4, 4)``."""
    return dh_frames(spec, q)[:, 6]


def jacobian(spec: RobotSpec, q: np.ndarray, frames: np.ndarray | None = None) -> np.ndarray:
    """Geometric Jacobian of the flange in the base frame, rows (v, w): ``(N, 6, 6)``."""
    F = dh_frames(spec, q) if frames is None else frames
    z = F[:, :6, :3, 2]  # joint i+1 axis = z of frame i
    o = F[:, :6, :3, 3]
    pe = F[:, 6, :3, 3]
    J = np.empty((F.shape[0], 6, 6))
    J[:, :3, :] = np.cross(z, pe[:, None, :] - o).transpose(0, 2, 1)
    J[:, 3:, :] = z.transpose(0, 2, 1)
    return J


def rotation_error(R_target: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Rotation vector (base frame) taking ``R`` to ``R_target``: ``(N, 3)``."""
    E = R_target @ np.swapaxes(R, -1, -2)
    cos = np.clip((np.trace(E, axis1=-2, axis2=-1) - 1.0) * 0.5, -1.0, 1.0)
    ang = np.arccos(cos)
    v = np.stack([E[..., 2, 1] - E[..., 1, 2], E[..., 0, 2] - E[..., 2, 0], E[..., 1, 0] - E[..., 0, 1]], -1)
    s = np.sin(ang)
    scale = np.where(s > 1e-9, ang / np.maximum(2 * s, 1e-300), 0.5)
    out = v * scale[..., None]
    # near pi the antisymmetric part vanishes: fall back to the symmetric part's axis
    near_pi = ang > np.pi - 1e-4
    if np.any(near_pi):
        Ep = E[near_pi]
        B = (Ep + np.eye(3)) * 0.5
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = B[np.arange(len(k)), :, k]
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        out[near_pi] = axis * ang[near_pi, None]
    return out


def pose_error(T_target: np.ndarray, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(position error (N,) m, orientation error (N,) rad) between batched poses."""
    dp = np.linalg.norm(T_target[..., :3, 3] - T[..., :3, 3], axis=-1)
    dr = np.linalg.norm(rotation_error(T_target[..., :3, :3], T[..., :3, :3]), axis=-1)
    return dp, dr


def ik_closed_form(spec: RobotSpec, T: np.ndarray, branches=None) -> tuple[np.ndarray, np.ndarray]:
    """The 8 closed-form solutions for flange poses ``T (N, 4, 4)``.

    Returns ``(q (N, 8, 6), valid (N, 8))``. Branch ``b = 4*s + 2*w + e`` picks the shoulder (``s``),
    wrist (``w``: sign of wrist_2) and elbow (``e``: sign of the elbow angle) solution. Angles are in
    (-pi, pi]; invalid branches (out of reach, wrist singular) are NaN with ``valid`` False.
    ``branches``: only these (a sequence of branch numbers), returned in that order as ``(N, B, 6)``,
    ``(N, B)`` (the others are not computed).
    """
    T = np.asarray(T, dtype=np.float64).reshape(-1, 4, 4)
    n = T.shape[0]
    d1, _, _, d4, d5, d6 = spec.d
    a2, a3 = spec.a[1], spec.a[2]
    R = T[:, :3, :3]
    p = T[:, :3, 3]
    p05 = p - d6 * R[:, :, 2]
    r05 = np.hypot(p05[:, 0], p05[:, 1])
    c1 = d4 / np.maximum(r05, 1e-12)
    ok1 = np.abs(c1) <= 1.0
    phi1 = np.arctan2(p05[:, 1], p05[:, 0])
    psi1 = np.arccos(np.clip(c1, -1.0, 1.0))
    order = list(range(8)) if branches is None else [int(b) for b in branches]
    want = set(order)
    Q = np.full((n, len(order), 6), np.nan)
    V = np.zeros((n, len(order)), dtype=bool)
    for i1, sg1 in enumerate((1.0, -1.0)):
        if not any(b // 4 == i1 for b in want):
            continue
        t1 = phi1 + sg1 * psi1 + np.pi / 2
        s1, co1 = np.sin(t1), np.cos(t1)
        c5 = (p[:, 0] * s1 - p[:, 1] * co1 - d4) / d6
        ok5 = ok1 & (np.abs(c5) <= 1.0 + 1e-12)
        a5 = np.arccos(np.clip(c5, -1.0, 1.0))
        for i5, sg5 in enumerate((1.0, -1.0)):
            if not any(b // 2 == 2 * i1 + i5 for b in want):
                continue
            t5 = sg5 * a5
            s5 = np.sin(t5)
            okw = ok5 & (np.abs(s5) > 1e-9)
            s5s = np.where(okw, s5, 1.0)
            # theta6 from the flange axes (x, y columns of R)
            num = (-R[:, 0, 1] * s1 + R[:, 1, 1] * co1) / s5s
            den = (R[:, 0, 0] * s1 - R[:, 1, 0] * co1) / s5s
            t6 = np.arctan2(num, den)
            # T14 = T01^-1 T06 T46^-1, written out element-wise (R46^T p46 = (-d5 s6, -d5 c6, d6),
            # R46^T e_x = (c5 c6, -c5 s6, -s5)); only its position p14 and x axis x14 are needed
            c5, c6, s6 = np.cos(t5), np.cos(t6), np.sin(t6)
            v = np.stack([-d5 * s6, -d5 * c6, np.full(n, d6)], 1)
            pA = p - np.einsum("nij,nj->ni", R, v)
            pA[:, 2] -= d1
            u = np.stack([c5 * c6, -c5 * s6, -s5], 1)
            xA = np.einsum("nij,nj->ni", R, u)
            p14 = np.stack([co1 * pA[:, 0] + s1 * pA[:, 1], pA[:, 2], s1 * pA[:, 0] - co1 * pA[:, 1]], 1)
            x14 = np.stack([co1 * xA[:, 0] + s1 * xA[:, 1], xA[:, 2], s1 * xA[:, 0] - co1 * xA[:, 1]], 1)
            # frames 1..3 share the joint-2 axis (z1): the arm is a planar 2-link chain in frame 1's xy plane
            pxy2 = p14[:, 0] ** 2 + p14[:, 1] ** 2
            c3 = (pxy2 - a2**2 - a3**2) / (2 * a2 * a3)
            ok3 = okw & (np.abs(c3) <= 1.0 + 1e-12)
            a3c = np.arccos(np.clip(c3, -1.0, 1.0))
            for i3, sg3 in enumerate((1.0, -1.0)):
                if 4 * i1 + 2 * i5 + i3 not in want:
                    continue
                t3 = sg3 * a3c
                t2 = np.arctan2(p14[:, 1], p14[:, 0]) - np.arctan2(a3 * np.sin(t3), a2 + a3 * np.cos(t3))
                t4 = _theta4(x14, t2, t3)
                q = np.stack([t1, t2, t3, t4, t5, t6], axis=-1)
                q = (q + np.pi) % (2 * np.pi) - np.pi
                b = 4 * i1 + 2 * i5 + i3
                for k in (k for k, ob in enumerate(order) if ob == b):
                    Q[:, k] = np.where(ok3[:, None], q, np.nan)
                    V[:, k] = ok3
    return Q, V


def _theta4(x, t2, t3):
    # T14 = T12 T23 T34 with T12 T23 a rotation by (t2 + t3) about z (alpha2 = alpha3 = 0) plus translation;
    # the rotation part of T34 is Rz(t4) Rx(pi/2), so x-axis of T34 = (cos t4, sin t4, 0) in frame 3.
    t23 = t2 + t3
    c, s = np.cos(t23), np.sin(t23)
    x3x = c * x[:, 0] + s * x[:, 1]
    x3y = -s * x[:, 0] + c * x[:, 1]
    return np.arctan2(x3y, x3x)


def dls_polish(spec: RobotSpec, q: np.ndarray, T_target: np.ndarray, iters: int = 2, damping: float = 1e-4,
               tol_pos: float = 1e-9, tol_rot: float = 1e-9) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Batched damped-least-squares Newton steps from ``q (N, 6)`` towards flange poses ``T_target``.

    Returns ``(q, pos_err (N,) m, rot_err (N,) rad)`` after at most ``iters`` steps.
    """
    q = np.array(q, dtype=np.float64, copy=True)
    lam2 = damping**2
    for _ in range(iters + 1):
        F = dh_frames(spec, q)
        Tc = F[:, 6]
        ev = T_target[:, :3, 3] - Tc[:, :3, 3]
        ew = rotation_error(T_target[:, :3, :3], Tc[:, :3, :3])
        ep, er = np.linalg.norm(ev, axis=1), np.linalg.norm(ew, axis=1)
        todo = (ep > tol_pos) | (er > tol_rot)
        if _ == iters or not todo.any():
            return q, ep, er
        J = jacobian(spec, q[todo], F[todo])
        e = np.concatenate([ev[todo], ew[todo]], axis=1)
        JJt = J @ np.swapaxes(J, 1, 2) + lam2 * np.eye(6)
        y = np.linalg.solve(JJt, e[..., None])[..., 0]
        q[todo] += np.einsum("nji,nj->ni", J, y)
    return q, ep, er


def singularity_margins(spec: RobotSpec, q: np.ndarray) -> dict[str, np.ndarray]:
    """Distances from the three UR singularities (dimensionless, 0 = singular), each ``(N,)``.

    * ``wrist``: |sin(wrist_2)| (wrist_1 and wrist_3 axes aligned at 0).
    * ``elbow``: |sin(elbow)| (arm stretched/folded).
    * ``shoulder``: horizontal distance of the wrist centre from the base axis beyond d4, over the reach
      (the shoulder singularity puts the wrist centre on the base axis).
    """
    q = np.atleast_2d(q)
    F = dh_frames(spec, q)
    p05 = F[:, 5, :3, 3]
    r = np.hypot(p05[:, 0], p05[:, 1])
    return {
        "wrist": np.abs(np.sin(q[:, 4])),
        "elbow": np.abs(np.sin(q[:, 2])),
        "shoulder": np.maximum(np.sqrt(np.maximum(r**2 - spec.d[3] ** 2, 0.0)), 0.0) / spec.reach_m,
    }
