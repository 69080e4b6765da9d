"""Adaptive partial layers: iso-values of g on a dyadic lattice, each printed only where its rule says.

The regular layers are iso-values of g spaced by Δu; their bead height at x is h0(x) = Δu · scale / ‖∇g(x)‖.
The lattice refines the regular step r times: u_i = u_0 + i·δ with δ = Δu / 2^r (i = k·2^r is regular layer
k). At x an exponent q(x) ∈ [0, r + m] is chosen so that 2^q(x)·δ · scale / ‖∇g(x)‖ lies in the printer's
range (q < r: refined, q > r: merged), and level i is printed at x iff 2^q(x) divides i. The previous level
printed at x is then i − 2^q(x), and the bead height is 2^q(x)·δ · scale / ‖∇g(x)‖.

q is the exponent that puts the height into the band (b/2, b] with b = clip(√2·target, 2·lo, hi): the band
closest to the target layer height that lies in the range [lo, hi] (it exists when hi/lo ≥ 2). Where two
zones meet, the heights on either side are near b/2 and b, both inside the range.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

COORD_MAX = 64.0
"""Lattice coordinates are clipped to ±this (a step 2^64 times the lattice step is beyond any part)."""


@dataclass
class Lattice:
    """The dyadic lattice of iso-values and the rule of where each level is printed."""

    base: float  # u_0: the first regular level
    du: float  # the regular layers' g step
    refine: int  # r: δ = du / 2^r
    merge: int  # m: at most 2^m regular layers merged
    band_hi_mm: float  # b: the exponent puts the bead height into (b/2, b]
    scale: float  # mm per normalised unit

    @property
    def delta(self) -> float:
        """The lattice step δ of g."""
        return self.du / 2 ** self.refine

    @property
    def top(self) -> int:
        """The largest exponent, r + m."""
        return self.refine + self.merge

    def values(self, i: np.ndarray) -> np.ndarray:
        """The iso-values u_i of lattice indices ``i``."""
        return self.base + np.asarray(i, dtype=np.float64) * self.delta

    def coordinate(self, gnorm: np.ndarray) -> np.ndarray:
        """c = log2(b / (δ · scale / ‖∇g‖)) where ‖∇g‖ = ``gnorm`` (normalised units), within ±``COORD_MAX``: the
        step 2^q·δ gives a bead height in (b/2, b] for q = floor(c), a continuous field whose level sets
        c = q + 1 are the borders of the zones."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            c = np.log2(self.band_hi_mm * np.asarray(gnorm, dtype=np.float64) / (self.delta * self.scale))
        return np.clip(np.nan_to_num(c, nan=0.0, posinf=COORD_MAX, neginf=-COORD_MAX), -COORD_MAX, COORD_MAX)

    def exponent_unclamped(self, gnorm: np.ndarray) -> np.ndarray:
        """floor(c) (float, may lie outside [0, r + m]): the exponent the bead height in (b/2, b] asks for."""
        return np.floor(self.coordinate(gnorm))

    def exponent(self, gnorm: np.ndarray) -> np.ndarray:
        """The exponent q ∈ [0, r + m] (int) of the printed levels where ‖∇g‖ = ``gnorm``."""
        return self.exponent_of(self.coordinate(gnorm))

    def exponent_of(self, c: np.ndarray) -> np.ndarray:
        """The exponent q = floor(c) clamped to [0, r + m] (int) of coordinates ``c``."""
        return np.clip(np.floor(c), 0, self.top).astype(np.int64)

    def clip_offsets(self, rank: np.ndarray) -> np.ndarray:
        """Per level of rank ``rank``: the coordinate c below which it is printed (rank + 1; for the levels of
        the largest rank, printed everywhere, a value above every coordinate)."""
        rank = np.asarray(rank)
        return np.where(rank >= self.top, 2 * COORD_MAX, rank + 1.0)

    def rank(self, i: np.ndarray) -> np.ndarray:
        """The largest q ≤ r + m with 2^q dividing ``i`` (lattice indices; 0 has rank r + m): level i is
        printed where q(x) ≤ rank(i)."""
        i = np.asarray(i, dtype=np.int64)
        out = np.zeros(i.shape, dtype=np.int64)
        for t in range(1, self.top + 1):
            out += (i % (1 << t)) == 0
        return out


def make_lattice(base: float, du: float, scale: float, target_mm: float, range_mm: tuple[float, float],
                 refine: int, merge: int) -> Lattice:
    """The lattice of the regular layers ``base + k·du`` for a printer range ``range_mm`` (mm) and a target
    layer height ``target_mm``: the band (b/2, b] nearest the target within the range (for a range narrower
    than a factor 2, the band centred on it in log scale)."""
    lo, hi = float(range_mm[0]), float(range_mm[1])
    if hi >= 2 * lo:
        b = min(max(math.sqrt(2.0) * float(target_mm), 2 * lo), hi)
    else:
        b = math.sqrt(2.0 * lo * hi)
    return Lattice(float(base), float(du), int(refine), int(merge), b, float(scale))


def lattice_index_range(lat: Lattice, gmin: float, gmax: float) -> np.ndarray:
    """The lattice indices i with gmin < u_i < gmax."""
    d = lat.delta
    i0 = int(math.floor((gmin - lat.base) / d)) + 1
    i1 = int(math.ceil((gmax - lat.base) / d)) - 1
    return np.arange(i0, max(i0, i1 + 1), dtype=np.int64)


def level_usage(lat: Lattice, idx: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Which lattice levels ``idx`` (sorted, consecutive) are printed on some element, and which are skipped on
    some other element they cross. Element e spans g ∈ [``lo[e]``, ``hi[e]``] and has exponent ``q[e]``
    (it prints level i iff q[e] ≤ rank(i)). Returns (used, partial) boolean masks over ``idx``."""
    n = len(idx)
    if n == 0 or len(lo) == 0:
        return np.zeros(n, bool), np.zeros(n, bool)
    d = lat.delta
    a = np.clip(np.ceil((lo - lat.base) / d).astype(np.int64) - idx[0], 0, n)
    b = np.clip(np.floor((hi - lat.base) / d).astype(np.int64) - idx[0] + 1, 0, n)
    ok = b > a
    cover = np.zeros((lat.top + 1, n + 1), dtype=np.int64)
    np.add.at(cover, (q[ok], a[ok]), 1)
    np.add.at(cover, (q[ok], b[ok]), -1)
    cover = np.cumsum(cover, axis=1)[:, :n] > 0  # (q, level): some element of exponent q crosses the level
    rk = lat.rank(idx)
    qq = np.arange(lat.top + 1)[:, None]
    used = (cover & (qq <= rk[None, :])).any(axis=0)
    partial = used & (cover & (qq > rk[None, :])).any(axis=0)
    return used, partial


def waypoint_exponents(lat: Lattice, rank: np.ndarray, gnorm: np.ndarray) -> np.ndarray:
    """The exponent of the step below each waypoint: its own q(x) from ‖∇g‖ = ``gnorm``, at most the rank of
    its level (``rank``; a level printed where the rule of the point itself would skip it, on the border of
    its zone, lies on the previous level of its own rank)."""
    return np.minimum(lat.exponent(gnorm), rank)


def dilate_cells(nodes: np.ndarray) -> np.ndarray:
    """Cell mask (indexed by the cell's lowest node, as marching cubes reads its mask) of the cells with at
    least one node in ``nodes``."""
    out = nodes.copy()
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                if dx or dy or dz:
                    out[:nodes.shape[0] - dx, :nodes.shape[1] - dy, :nodes.shape[2] - dz] |= \
                        nodes[dx:, dy:, dz:]
    return out
