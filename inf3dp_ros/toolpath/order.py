"""Print order: layers in increasing g, shell loops then infill lines per layer, seams aligned.

Shell loops keep the direction they were extracted with (counter-clockwise about ∇g, i.e. along
∇g × n) and start at the point closest to a seam of the previous layer; infill lines are chained
greedily (nearest free end next, reversed when that end is closer).
"""

from __future__ import annotations

import numpy as np


def order_curves(points: np.ndarray, offsets: np.ndarray, closed: np.ndarray, layer: np.ndarray,
                 kind: np.ndarray, progress=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns ``(index, curve_offsets, curve_source)``: ``points[index]`` is the print order; curve i
    of the output spans ``index[curve_offsets[i]:curve_offsets[i+1]]`` and comes from input curve
    ``curve_source[i]``. Closed curves repeat their start point at the end (the loop is printed to the
    end)."""
    from scipy.spatial import cKDTree

    C = len(offsets) - 1
    if C == 0:
        return np.zeros(0, np.int64), np.zeros(1, np.int64), np.zeros(0, np.int64)
    pieces: list[np.ndarray] = []
    src: list[int] = []
    cur = None
    prev_starts: np.ndarray | None = None
    for L in np.unique(layer):
        ids = np.nonzero(layer == L)[0]
        shell = ids[kind[ids] == 0]
        infill = ids[kind[ids] != 0]
        starts_this: list[np.ndarray] = []
        if len(shell):
            # seam candidate of each loop: nearest point to the previous layer's starts (all loops of the
            # layer in one query), else the point of largest x (+ 1e-3 y)
            cl = shell[closed[shell]]
            seam = np.zeros(len(shell), dtype=np.int64)
            if len(cl):
                lo, hi = offsets[cl], offsets[cl + 1]
                rows = np.concatenate([np.arange(a, b) for a, b in zip(lo, hi)])
                P = points[rows]
                if prev_starts is not None and len(prev_starts):
                    key = cKDTree(prev_starts).query(P)[0]
                else:
                    key = -(P[:, 0] + 1e-3 * P[:, 1])
                seam[closed[shell]] = _segment_argmin(key, hi - lo)
            left = list(range(len(shell)))
            while left:
                if cur is None:
                    pick = 0
                else:
                    d = [np.linalg.norm(points[offsets[shell[a]] + seam[a]] - cur) for a in left]
                    pick = int(np.argmin(d))
                a = left.pop(pick)
                c = shell[a]
                base = np.arange(offsets[c], offsets[c + 1])
                if closed[c]:
                    idx = np.roll(base, -seam[a])
                    idx = np.concatenate([idx, idx[:1]])
                else:
                    idx = base
                pieces.append(idx)
                src.append(int(c))
                starts_this.append(points[idx[0]])
                cur = points[idx[-1]]
        if len(infill):
            e0 = points[offsets[infill]]
            e1 = points[offsets[infill + 1] - 1]
            free = np.ones(len(infill), dtype=bool)
            for _ in range(len(infill)):
                if cur is None:
                    a, rev = int(np.argmin(np.where(free, e0[:, 2], np.inf))), False
                else:
                    d0 = np.where(free, np.linalg.norm(e0 - cur, axis=1), np.inf)
                    d1 = np.where(free & ~closed[infill], np.linalg.norm(e1 - cur, axis=1), np.inf)
                    a0, a1 = int(np.argmin(d0)), int(np.argmin(d1))
                    a, rev = (a1, True) if d1[a1] < d0[a0] else (a0, False)
                free[a] = False
                c = infill[a]
                idx = np.arange(offsets[c], offsets[c + 1])
                if rev:
                    idx = idx[::-1]
                if closed[c]:
                    idx = np.concatenate([idx, idx[:1]])
                pieces.append(idx)
                src.append(int(c))
                cur = points[idx[-1]]
        if starts_this:
            prev_starts = np.array(starts_this)
        if progress is not None:
            progress.check()
    lens = np.array([len(p) for p in pieces], dtype=np.int64)
    return np.concatenate(pieces), np.concatenate([[0], np.cumsum(lens)]), np.array(src, dtype=np.int64)


def _segment_argmin(values: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """First position of the minimum within each consecutive segment of ``values`` (segment sizes >= 1),
    as ``np.argmin`` of each segment."""
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    mins = np.minimum.reduceat(values, starts)
    seg = np.repeat(np.arange(len(sizes)), sizes)
    hit = np.flatnonzero(values == mins[seg])
    _, first = np.unique(seg[hit], return_index=True)
    return hit[first] - starts
