"""Smoothing of the tool frames along the print order under an exact check (motion/pathsmooth.py)."""

import numpy as np
import torch

from inf3dp_ros.motion.pathsmooth import align_signs, roughness_deg, run_ids, second_difference, smooth_along_path
from inf3dp_ros.motion.quat import matrix_to_quat, quat_to_matrix
from inf3dp_ros.motion.repair import _geodesic_deg


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _noisy_line(n=400, seed=0):
    """Waypoints 1 mm apart along x, two runs (a 10 mm travel gap in the middle); frames tilted about x by a
    slow 20 degree wave plus 3 degree jitter, random quaternion signs."""
    rng = np.random.default_rng(seed)
    x = np.arange(n, dtype=float)
    x[n // 2:] += 10.0
    P = np.stack([x, np.zeros(n), np.full(n, 5.0)], 1)
    tilt = np.radians(20) * np.sin(2 * np.pi * x / 80.0) + np.radians(3) * rng.standard_normal(n)
    R = np.stack([_rx(t) @ _rz(0.3) for t in tilt])
    Q = matrix_to_quat(R)
    Q *= rng.choice([-1.0, 1.0], size=(n, 1))
    return P, Q, tilt


def test_run_ids_and_align_signs():
    P, Q, _ = _noisy_line()
    run = run_ids(P, gap_mm=3.0)
    assert run.max() == 1 and (run[:200] == 0).all() and (run[200:] == 1).all()
    A = align_signs(Q, run)
    assert np.allclose(np.abs(A), np.abs(Q))
    same = run[1:] == run[:-1]
    assert ((A[1:] * A[:-1]).sum(1)[same] > 0).all()
    D = second_difference(run)
    assert D.shape == (len(P) - 4, len(P))  # two runs of 200: 198 interior points each
    assert np.allclose(D @ np.ones(len(P)), 0) and np.allclose(D @ np.arange(len(P), dtype=float), 0)
    assert np.allclose(D @ np.arange(len(P), dtype=float) ** 2, 2)


def test_smoothing_removes_jitter_and_keeps_every_frame_feasible():
    P, Q, tilt = _noisy_line()
    n = len(P)
    forbidden = np.zeros(n, dtype=bool)
    forbidden[50:70] = True  # here any frame but the given one "collides"

    def check(rows, q):
        rows = np.asarray(rows)
        same = _geodesic_deg(np.asarray(q), Q[rows]) < 1e-6
        return forbidden[rows] & ~same

    shell = np.zeros(n, dtype=bool)
    normal = np.zeros((n, 3))
    order = np.arange(n)
    r = smooth_along_path(Q, P, order, check, shell, normal, np.sin(np.radians(40)), length_mm=10.0, gap_mm=3.0)
    out = r.quaternion
    assert not check(np.arange(n), out).any()  # every final frame passes the check
    assert np.allclose(_geodesic_deg(out[forbidden], Q[forbidden]), 0, atol=1e-6)  # refused -> kept
    run = run_ids(P, 3.0)
    assert r.roughness_after_deg < r.roughness_before_deg  # p99: the kept jitter at the pinned rows dominates
    assert roughness_deg(out, run, 50) < 0.2 * roughness_deg(Q, run, 50)
    assert roughness_deg(out, run) == r.roughness_after_deg
    # the slow wave (a deliberate reorientation) survives: the smoothed tilt follows it within the jitter
    z = quat_to_matrix(torch.as_tensor(out)).numpy()[:, :, 2]
    t_out = np.arctan2(-z[:, 1], z[:, 2])
    x = P[:, 0]
    wave = np.radians(20) * np.sin(2 * np.pi * x / 80.0)
    free = ~forbidden
    assert np.abs(t_out - wave)[free].mean() < np.abs(tilt - wave)[free].mean() * 0.5
    assert r.pinned >= forbidden.sum() - 2 and r.moved > n // 2


def test_support_free_is_not_lost():
    P, Q, _ = _noisy_line(seed=1)
    n = len(P)
    shell = np.ones(n, dtype=bool)
    # normals such that the given LPDs are support-free with hardly any margin: |z.n| <= sin 40 just holds
    z = quat_to_matrix(torch.as_tensor(Q)).numpy()[:, :, 2]
    sin_a = np.sin(np.radians(40))
    perp = np.cross(z, [1.0, 0, 0])
    perp /= np.linalg.norm(perp, axis=1, keepdims=True)
    normal = sin_a * 0.999 * z + np.sqrt(1 - (sin_a * 0.999) ** 2) * perp

    r = smooth_along_path(Q, P, np.arange(n), lambda rows, q: np.zeros(len(rows), bool), shell, normal, sin_a,
                          length_mm=10.0, gap_mm=3.0)
    zo = quat_to_matrix(torch.as_tensor(r.quaternion)).numpy()[:, :, 2]
    assert (np.abs((zo * normal).sum(1)) <= sin_a + 1e-9).all()
