"""Rotations in numpy, on scipy's :class:`~scipy.spatial.transform.Rotation` where it fits: the one place for
quaternion and matrix conversions (the motion stage's differentiable torch versions live in
:mod:`inf3dp_ros.motion.quat`).

Two quaternion orders are in use: the plan files store ``(w, x, y, z)`` (scalar first), ROS messages carry
``(x, y, z, w)`` (scalar last, as scipy). Quaternions returned here have ``w >= 0``.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def _canonical(q_xyzw: np.ndarray) -> np.ndarray:
    """``w >= 0`` and unit norm to the last bit (callers compare frames by |q1 · q2| = 1)."""
    q = q_xyzw / np.linalg.norm(q_xyzw, axis=1, keepdims=True)
    return q * np.where(q[:, 3:] < 0, -1.0, 1.0)


def quat_to_rot(quat_wxyz: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` from quaternions ``(..., 4)`` (w, x, y, z); normalises them."""
    q = np.asarray(quat_wxyz, dtype=np.float64)
    flat = q.reshape(-1, 4)
    if len(flat) == 0:
        return np.empty(q.shape[:-1] + (3, 3))
    return Rotation.from_quat(flat[:, [1, 2, 3, 0]]).as_matrix().reshape(q.shape[:-1] + (3, 3))


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternions (w, x, y, z) ``(N, 4)`` with ``w >= 0`` from rotation matrices ``(N, 3, 3)`` (Shepperd's
    method in numpy, not scipy: the motion stage tells frames apart by |q1 · q2| = 1, which needs this rounding)."""
    R = np.asarray(R, dtype=np.float64).reshape(-1, 3, 3)
    n = R.shape[0]
    q = np.empty((n, 4))
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], 1)
    case = np.where(tr > diag.max(1), 3, diag.argmax(1))
    for c in range(4):
        m = case == c
        if not m.any():
            continue
        r = R[m]
        if c == 3:
            s = np.sqrt(1.0 + r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2]) * 2
            q[m] = np.stack([0.25 * s, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s,
                             (r[:, 1, 0] - r[:, 0, 1]) / s], 1)
        elif c == 0:
            s = np.sqrt(1.0 + r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2]) * 2
            q[m] = np.stack([(r[:, 2, 1] - r[:, 1, 2]) / s, 0.25 * s, (r[:, 0, 1] + r[:, 1, 0]) / s,
                             (r[:, 0, 2] + r[:, 2, 0]) / s], 1)
        elif c == 1:
            s = np.sqrt(1.0 + r[:, 1, 1] - r[:, 0, 0] - r[:, 2, 2]) * 2
            q[m] = np.stack([(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, 0.25 * s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s], 1)
        else:
            s = np.sqrt(1.0 + r[:, 2, 2] - r[:, 0, 0] - r[:, 1, 1]) * 2
            q[m] = np.stack([(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s,
                             (r[:, 1, 2] + r[:, 2, 1]) / s, 0.25 * s], 1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q


def rot_to_quat_xyzw(R: np.ndarray) -> np.ndarray:
    """Quaternions in ROS order (x, y, z, w), ``w >= 0``: ``(4,)`` for one matrix ``(3, 3)``, else ``(N, 4)``."""
    R = np.asarray(R, dtype=np.float64)
    if R.ndim == 2:
        return _one_quat_xyzw(R)
    return rot_to_quat(R)[:, [1, 2, 3, 0]]


def _one_quat_xyzw(m: np.ndarray) -> np.ndarray:
    """One matrix, without the batch path's masking (the ROS nodes convert one pose per control cycle)."""
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = np.sqrt(tr + 1.0) * 2
        q = (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s
    elif m[1, 1] > m[2, 2]:
        s = np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s
    else:
        s = np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quat_z_to(d: np.ndarray) -> np.ndarray:
    """Quaternions (x, y, z, w) of the shortest rotations taking +z onto the directions ``d`` ``(N, 3)``."""
    d = np.asarray(d, dtype=np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    z = np.broadcast_to(np.array([0.0, 0.0, 1.0]), d.shape)
    axis = np.cross(z, d)
    s = np.linalg.norm(axis, axis=1)
    ang = np.arctan2(s, d[:, 2])
    # antiparallel (d = -z): any axis perpendicular to z; x as the ROS helpers always used
    axis = np.where(s[:, None] > 1e-12, axis / np.maximum(s, 1e-300)[:, None], np.array([1.0, 0.0, 0.0]))
    return _canonical(Rotation.from_rotvec(axis * ang[:, None]).as_quat())
