"""Arc-length resampling of many polylines at once (vectorised)."""

from __future__ import annotations

import numpy as np


def resample(points: np.ndarray, offsets: np.ndarray, closed: np.ndarray, spacing: float | np.ndarray,
             min_points_closed: int = 3, exact_below: float = 10.0,
             merge_tol: float = 0.05, return_interp: bool = False):
    """Arc-length resampling.

    Closed curves and open curves of at least ``exact_below`` spacings get ``n = round(L / spacing)``
    equal segments of length ``L / n`` (within ±5 % of the spacing once ``n >= 10``); closed curves
    return ``n`` points (the closing segment is implied), open ones ``n + 1`` including both ends.
    Shorter open curves (infill lines near the wall) get points exactly ``spacing`` apart from their
    start and keep their end point: only the last segment is shorter (or up to ``merge_tol`` longer).
    Returns (points, offsets, exact) with ``exact`` (C,) flagging the curves sampled the second way;
    with ``return_interp`` also ``(a, b, t)``: each new point is ``(1 - t) points[a] + t points[b]``
    (to interpolate per-point attributes such as gradients)."""
    C = len(offsets) - 1
    if C == 0:
        e = (np.zeros((0, 3)), np.zeros(1, np.int64), np.zeros(0, bool))
        return e + ((np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0)),) if return_interp else e
    sizes = np.diff(offsets)
    closed = np.asarray(closed, dtype=bool)
    ext = sizes + closed.astype(np.int64)
    ext_off = np.concatenate([[0], np.cumsum(ext)])
    total = int(ext_off[-1])
    local = np.arange(total) - np.repeat(ext_off[:-1], ext)
    src = np.repeat(offsets[:-1], ext) + local
    wrap = local >= np.repeat(sizes, ext)
    src[wrap] = np.repeat(offsets[:-1], ext)[wrap]
    P = points[src]
    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    if C > 1:
        seg[ext_off[1:-1] - 1] = 0.0  # no length between curves
    S = np.concatenate([[0.0], np.cumsum(seg)])
    s0 = S[ext_off[:-1]]
    L = S[ext_off[1:] - 1] - s0
    sp = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (C,))
    nseg = np.maximum(1, np.rint(L / sp)).astype(np.int64)
    nseg = np.where(closed, np.maximum(nseg, min_points_closed), nseg)
    exact = (~closed) & (exact_below * sp > L)
    nfull = np.floor(L / sp).astype(np.int64)
    rem = L - nfull * sp
    merge = exact & (nfull >= 1) & (rem < merge_tol * sp)
    npts = np.where(closed, nseg, nseg + 1)
    npts = np.where(exact, np.where(merge, nfull + 1, nfull + 2), npts)
    new_off = np.concatenate([[0], np.cumsum(npts)])
    cid = np.repeat(np.arange(C), npts)
    j = np.arange(int(new_off[-1])) - new_off[:-1][cid]
    step = np.where(exact, sp, L / nseg)
    t = s0[cid] + np.minimum(j * step[cid], L[cid])
    ex = exact[cid]
    last = j == (npts[cid] - 1)
    t[ex & last] = (s0 + L)[cid][ex & last]
    idx = np.searchsorted(S, t, side="right") - 1
    lo = ext_off[:-1][cid]
    hi = np.maximum(lo, ext_off[1:][cid] - 2)
    idx = np.clip(idx, lo, hi)
    nxt = np.minimum(idx + 1, ext_off[1:][cid] - 1)
    d = S[nxt] - S[idx]
    frac = np.clip(np.where(d > 0, (t - S[idx]) / np.where(d > 0, d, 1.0), 0.0), 0.0, 1.0)
    out = P[idx] + frac[:, None] * (P[nxt] - P[idx])
    ia, ib = src[idx], src[nxt]
    # open curves keep their exact end points
    op = np.nonzero(~closed)[0]
    if len(op):
        out[new_off[1:][op] - 1] = P[ext_off[1:][op] - 1]
        out[new_off[:-1][op]] = P[ext_off[:-1][op]]
        for k_new, k_old in ((new_off[1:][op] - 1, ext_off[1:][op] - 1), (new_off[:-1][op], ext_off[:-1][op])):
            ia[k_new], ib[k_new], frac[k_new] = src[k_old], src[k_old], 0.0
    if return_interp:
        return out, new_off, exact, (ia, ib, frac)
    return out, new_off, exact


def spacings(points: np.ndarray, offsets: np.ndarray, closed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive distances within each curve (closing segment included for closed curves) and the
    curve index of each distance."""
    C = len(offsets) - 1
    if C == 0 or len(points) == 0:
        return np.zeros(0), np.zeros(0, np.int64)
    sizes = np.diff(offsets)
    d = np.linalg.norm(np.diff(points, axis=0), axis=1)
    cid_pt = np.repeat(np.arange(C), sizes)
    within = cid_pt[1:] == cid_pt[:-1]
    dist = d[within]
    cid = cid_pt[1:][within]
    cl = np.nonzero(closed & (sizes > 1))[0]
    if len(cl):
        dc = np.linalg.norm(points[offsets[1:][cl] - 1] - points[offsets[:-1][cl]], axis=1)
        dist = np.concatenate([dist, dc])
        cid = np.concatenate([cid, cl])
    return dist, cid
