"""Collision-constrained smoothing of the tool frames along the print order.

The repaired and spatially smoothed frames are collision-free, but from one waypoint to the next along the
nozzle's path they still jitter by a few degrees (repairs pick discrete candidate frames; the spatial
smoothing averages over neighbours of other layers). A robot following the path at constant nozzle speed
turns that jitter into joint accelerations: at 20 mm/s, a 2 degree zig-zag over 1 mm needs about
0.035 rad / (1 mm)^2 x (20 mm/s)^2 = 14 rad/s^2, beyond a UR5e's 8 rad/s^2 budget, so the timing has to slow
down. Here each extrusion run's frame sequence is low-passed as a smoothing spline over the waypoint index,

    minimise  sum_i w_i |x_i - x0_i|^2 + lambda sum_i |x_{i-1} - 2 x_i + x_{i+1}|^2,

(component-wise on sign-aligned quaternions, then normalised; ``lambda = (L / (2 pi h))^4`` puts the cut-off
wavelength at ``L`` mm for a waypoint spacing ``h``), and every smoothed frame is checked exactly. A frame
that collides, or loses support-freeness at a shell waypoint, is pinned (weight ``pin_weight``) half way
to its smoothed frame if that is feasible, else to its previous frame, and the spline is solved again so
that its neighbours bend smoothly around it. After the last round a frame still refused keeps that feasible
frame, and frames that would move by less than ``tol_deg`` keep theirs unchecked, so the result is
collision-free wherever the input was (a waypoint's collision depends only on its own frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.linalg import spsolve

from .quat import quat_to_matrix
from .repair import _geodesic_deg, support_free_lpd


@dataclass
class PathSmoothResult:
    quaternion: np.ndarray  # (N, 4) in waypoint order
    rounds: int
    pinned: int  # frames pinned after a refusal (half way to the smoothed frame, or the previous frame)
    moved: int  # frames changed by more than the tolerance
    candidates_checked: int
    roughness_before_deg: float  # p99 of the second difference of the frames along the runs (degrees)
    roughness_after_deg: float


def run_ids(P_ordered: np.ndarray, gap_mm: float, breaks: np.ndarray | None = None) -> np.ndarray:
    """Run index of each waypoint in print order: a new run starts after a step longer than ``gap_mm`` (a
    travel move) or where ``breaks`` is true."""
    n = len(P_ordered)
    new = np.zeros(n, dtype=bool)
    if n:
        new[0] = True
        new[1:] = np.linalg.norm(np.diff(P_ordered, axis=0), axis=1) > gap_mm
        if breaks is not None:
            new |= np.asarray(breaks, dtype=bool)
    return np.cumsum(new) - 1


def align_signs(Qo: np.ndarray, run: np.ndarray) -> np.ndarray:
    """Flip quaternions (in print order) so that consecutive ones of a run lie in the same hemisphere."""
    Q = np.array(Qo, dtype=np.float64, copy=True)
    if len(Q) < 2:
        return Q
    same = run[1:] == run[:-1]
    flip = np.r_[False, same & ((Q[1:] * Q[:-1]).sum(1) < 0)]
    # a flip of q_i relative to q_{i-1} composes along the run: parity of the flips since the run start
    par = np.cumsum(flip)
    start = np.r_[True, ~same]
    par_at_start = np.maximum.accumulate(np.where(start, np.arange(len(Q)), 0))
    odd = ((par - par[par_at_start]) % 2) == 1
    Q[odd] *= -1
    return Q


def second_difference(run: np.ndarray) -> sp.csr_matrix:
    """Sparse (M, n) operator of the second differences x_{i-1} - 2 x_i + x_{i+1} within runs."""
    n = len(run)
    if n < 3:
        return sp.csr_matrix((0, n))
    c = np.flatnonzero((run[:-2] == run[1:-1]) & (run[1:-1] == run[2:])) + 1
    m = len(c)
    rows = np.repeat(np.arange(m), 3)
    cols = np.stack([c - 1, c, c + 1], 1).ravel()
    vals = np.tile([1.0, -2.0, 1.0], m)
    return sp.csr_matrix((vals, (rows, cols)), shape=(m, n))


def smoothing_spline(X0: np.ndarray, w: np.ndarray, D: sp.csr_matrix, lam: float) -> np.ndarray:
    """argmin sum w |x - x0|^2 + lam |D x|^2 for every column of ``X0`` (a banded sparse solve)."""
    A = (sp.diags(w) + lam * (D.T @ D)).tocsc()
    return np.asarray(spsolve(A, w[:, None] * X0)).reshape(X0.shape)


def roughness_deg(Qo: np.ndarray, run: np.ndarray, pct: float = 99.0) -> float:
    """Percentile of the angle of the second difference of the (sign-aligned) frames along the runs (deg)."""
    D = second_difference(run)
    if D.shape[0] == 0:
        return 0.0
    d2 = np.linalg.norm(D @ align_signs(Qo, run), axis=1)
    return float(np.percentile(np.degrees(2 * np.arcsin(np.clip(d2 / 2, 0, 1))), pct))


def smooth_along_path(Q: np.ndarray, P: np.ndarray, order: np.ndarray, check_rows, shell: np.ndarray,
                      normal: np.ndarray, sin_a: float, length_mm: float, gap_mm: float, turn_deg: float = 30.0,
                      rounds: int = 6,
                      pin_weight: float = 1e6, tol_deg: float = 0.05, stop=None, progress=None) -> PathSmoothResult:
    """Smooth the frames ``Q`` (N, 4, waypoint order) along the print ``order`` under the exact check
    ``check_rows(rows, quats) -> collides`` (see the module docstring). Runs end at steps longer than
    ``gap_mm`` and at frame turns above ``turn_deg``. ``stop()`` ends it early (time limit)."""
    Q = np.asarray(Q, dtype=np.float64)
    N = len(Q)
    order = np.asarray(order, dtype=np.int64)
    Po = P[order]
    # a frame turn above turn_deg between two waypoints ends the run (the robot stage splits its extrusion
    # runs there too): the spline does not smear a deliberate reorientation over its neighbours
    turn = np.r_[False, _geodesic_deg(Q[order][1:], Q[order][:-1]) > turn_deg]
    run = run_ids(Po, gap_mm, turn)
    cur = align_signs(Q[order], run)  # current (feasible) frames, print order
    steps = np.linalg.norm(np.diff(Po, axis=0), axis=1)
    ok_steps = steps[(run[1:] == run[:-1]) & (steps > 1e-9)]
    h = float(np.median(ok_steps)) if len(ok_steps) else 1.0
    lam = (length_mm / (2 * np.pi * h)) ** 4
    D = second_difference(run)
    rough0 = roughness_deg(cur, run)
    pinned = np.zeros(N, dtype=bool)
    shell_o, normal_o = shell[order], normal[order]

    def sf(rows, q):
        z = quat_to_matrix(torch.as_tensor(q)).numpy()[:, :, 2]
        return support_free_lpd(z, shell_o[rows], normal_o[rows], sin_a)

    checked, done = 0, 0
    accepted = cur.copy()
    for _ in range(rounds):
        if stop is not None and stop():
            break
        done += 1
        w = np.where(pinned, pin_weight, 1.0)
        X = smoothing_spline(cur, w, D, lam)
        X /= np.maximum(np.linalg.norm(X, axis=1, keepdims=True), 1e-12)
        X[pinned] = cur[pinned]
        ch = np.flatnonzero(~pinned & (_geodesic_deg(X, cur) > tol_deg))
        if len(ch) == 0:
            accepted = cur.copy()  # nothing moves by more than the tolerance: keep the checked frames
            break
        bad = np.asarray(check_rows(order[ch], X[ch]), dtype=bool) | (~sf(ch, X[ch]) & sf(ch, cur[ch]))
        checked += len(ch)
        rb = ch[bad]
        if len(rb):
            # a refused frame is pinned half way to its smoothed frame where that is feasible, else where it was
            mid = cur[rb] + X[rb]
            mid /= np.maximum(np.linalg.norm(mid, axis=1, keepdims=True), 1e-12)
            ok = ~np.asarray(check_rows(order[rb], mid), dtype=bool) & ~(~sf(rb, mid) & sf(rb, cur[rb]))
            checked += len(rb)
            cur[rb[ok]] = mid[ok]
        # only checked frames change (a frame within the tolerance of its previous one keeps it, unchecked)
        accepted = cur.copy()
        accepted[ch] = X[ch]
        accepted[rb] = cur[rb]  # refused: a feasible frame (half way, or the previous one)
        if progress is not None:
            progress.update(1, checked=len(ch), refused=int(bad.sum()))
        if not bad.any():
            break
        pinned[ch[bad]] = True
    out = np.array(Q, dtype=np.float64, copy=True)
    out[order] = accepted
    moved = int((_geodesic_deg(out, Q) > tol_deg).sum())
    return PathSmoothResult(quaternion=out, rounds=done, pinned=int(pinned.sum()), moved=moved,
                            candidates_checked=checked, roughness_before_deg=rough0,
                            roughness_after_deg=roughness_deg(accepted, run))
