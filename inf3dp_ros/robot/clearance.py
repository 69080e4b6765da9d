"""Whole-arm clearance: every link and the extruder against the partly printed part and the platform.

Model (part frame, mm):

* **Material** deposited before waypoint ``k`` (motion order): one sphere per earlier waypoint ``j < k``, of the
  bead's width (diameter ``d_j = max(w_j, h_j)``), lying on the layer below the tip: centred ``d_j/2``
  below the tip along the layer normal ``n_j`` (``c_j = p_j - d_j/2 n_j``), so its top is the layer surface
  the tip moves on, as the bead's is. (The nozzle's LPD may be tilted from the layer normal; the bead is
  not.)
* **Robot**: surface samples of every link's capsules (:data:`~inf3dp_ros.robot.description.RobotSpec.capsules`)
  and of the extruder + adapter, rigid in their DH frames, placed by FK and ``T_base_part``; the nozzle's solid
  is filled with lattices of samples too (``tip_spacing_mm`` apart below ``tip_zone_mm``,
  ``interior_spacing_mm`` above), so that beads it engulfs count (:func:`extruder_samples`).
* **Platform**: the plane z = 0 (every link except ``base_link``, which stands on it).

The nozzle's own tip zone (tool z < ``tip_exclude_mm``) touches the bead it deposits and the layer below by
design and is left out. Checking ~10^4 points at ~10^5 waypoints point by point would be slow, so points are
grouped in clusters (per rigid body, ~``cluster_mm`` cells), culled in three levels:

1. voxel grids store for every cell the *first* print index of a bead within reach of it (box minimum filters of
   the deposit-time grid), one grid per class of cluster radius (powers of two), so the extruder's small
   clusters are culled at their own reach, not the shoulder's;
2. a cluster that passes is kept when a bead printed before ``k`` may lie within its radius plus the reporting
   distance of its centre (the nearest bead centre of KD-trees over the earlier beads; only the last beads
   before the rows are filtered by print index);
3. each surface sample of a kept cluster is culled on a finer grid (``point_grid_mm``: the cells that a bead's
   sphere grown by the reporting distance reaches, by the exact sphere-cube test).

Surviving points get exact distances to the earlier beads (KD-trees, nearest 8 filtered by print index, more
where that does not decide; never larger than the true clearance).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from .description import LINK_NAMES, MOUNT_MM, RobotSpec
from .kinematics import dh_frames

BODY_NAMES: tuple[str, ...] = LINK_NAMES + ("extruder",)
"""Names used in clearance reports: the 7 links, then the extruder (nozzle + adapter, rigid with the flange)."""
TOOL_RIGID_BODIES: tuple[str, ...] = ("wrist_2_link", "wrist_3_link", "extruder")
"""Bodies whose pose in the part frame is fixed by the waypoint's tool frame alone (the extruder and the flange
are rigid with it; the wrist-2 housing is coaxial with the tool axis). Their clearance does not depend on the
part placement or the IK branch: it is the motion stage's business (they are in its head model)."""
PLACEMENT_BODIES: tuple[str, ...] = tuple(b for b in BODY_NAMES if b not in TOOL_RIGID_BODIES)
"""Bodies whose clearance a different part placement or IK branch can change."""


@dataclass
class ClearanceConfig:
    """Whole-arm clearance check settings."""

    link_spacing_mm: float = 12.0
    """Sample spacing on the link capsules (mm)."""
    nozzle_spacing_mm: float = 1.5
    """Sample spacing on the extruder's surface above ``tip_zone_mm`` and on the adapter (mm). The beads are
    about 2 mm wide: one can sink into the nozzle's side unseen between samples 4 mm apart; a sphere of
    radius r sinks at most r - sqrt(r^2 - (s/sqrt(2))^2) between samples s apart (~0.6 mm for r = 1.25 mm,
    s = 1.5 mm)."""
    interior_spacing_mm: float = 4.0
    """Spacing of the lattice of samples that fills the nozzle's solid above ``tip_zone_mm`` (below it the
    lattice is ``tip_spacing_mm`` apart): beads the nozzle engulfs are contacts (0 = the surface only)."""
    tip_spacing_mm: float = 1.5
    """Finer sample spacing on the extruder's lower part (below ``tip_zone_mm``), where it comes closest."""
    tip_zone_mm: float = 25.0
    """Height (tool z) below which the extruder is sampled at ``tip_spacing_mm``."""
    tip_exclude_mm: float = 3.0
    """Extruder samples closer than this to the tip (tool z) are not checked against the material."""
    report_mm: float = 5.0
    """Clearances are computed exactly up to this distance; beyond it they are reported as >= report_mm."""
    safety_mm: float = 0.0
    """A clearance below this counts as a collision."""
    grid_mm: float = 2.0
    """Voxel size of the deposit-time grid used for culling."""
    cluster_mm: float = 12.0
    """Cluster cell size for culling (mm)."""
    chunk: int = 1024
    """Waypoints processed together."""
    point_grid_mm: float = 0.5
    """Voxel size of the finer deposit-time grid that culls single surface samples (radius 0) before their
    exact distances: a sample is measured only if material printed before its waypoint may lie within
    ``report_mm`` of it. Coarsened automatically to keep the grid under ``point_grid_cells``; used only when
    ``report_mm`` <= 1 mm (a collision check: with a wider reporting distance it culls little and costs its
    build; 0 = off)."""
    point_grid_cells: float = 40e6
    """Most cells of that grid."""
    extruder_report_mm: float = 1.0
    """The extruder's clearances are computed exactly up to this distance when it is below ``report_mm``
    (beyond, reported as >= it): its tens of thousands of samples sit next to the beads all the time, so a
    reach as long as the links' would dominate the check's time; contacts are found alike."""


@dataclass
class ClearanceResult:
    """Per-waypoint minimum clearance and the body that has it."""

    clearance_mm: np.ndarray  # (N,) min over bodies of the clearance to earlier material / the platform
    body: np.ndarray  # (N,) index into BODY_NAMES of the closest body
    part_clearance_mm: np.ndarray  # (N,) to the printed material only
    platform_clearance_mm: np.ndarray  # (N,) to the platform plane only
    per_body_min_mm: dict[str, float]
    collides: np.ndarray  # (N,) bool
    colliding_bodies: dict[str, int]  # body -> number of waypoints where it collides
    collides_body: np.ndarray | None = None  # (N, len(BODY_NAMES)) bool: which body collides where

    def collides_any(self, bodies: tuple[str, ...]) -> np.ndarray:
        """(N,) bool: one of ``bodies`` collides at that row."""
        cols = [BODY_NAMES.index(b) for b in bodies]
        return self.collides_body[:, cols].any(1)

    def summary(self) -> dict:
        return {
            "min_clearance_mm": float(np.min(self.clearance_mm)) if len(self.clearance_mm) else None,
            "min_part_clearance_mm": float(np.min(self.part_clearance_mm)) if len(self.clearance_mm) else None,
            "min_platform_clearance_mm": float(np.min(self.platform_clearance_mm)) if len(self.clearance_mm)
            else None,
            "colliding_waypoints": int(self.collides.sum()),
            "colliding_bodies": self.colliding_bodies,
            "per_body_min_clearance_mm": self.per_body_min_mm,
        }


class _Bodies:
    """Sample points of every rigid body in its DH frame (mm), each with a radius, grouped in clusters.

    Capsules are represented exactly-enough by spheres along their axis (point radius = capsule radius, axis
    spacing <= radius); flat-ended parts and the extruder by surface samples (radius 0).
    """

    def __init__(self, spec: RobotSpec, cfg: ClearanceConfig, extruder_pts_mm: np.ndarray,
                 extruder_tipzone: np.ndarray):
        from .description import sample_capsule_surface

        Minv = np.linalg.inv(MOUNT_MM)
        ext6 = extruder_pts_mm @ Minv[:3, :3].T + Minv[:3, 3]  # tool frame -> DH frame 6 (tool0), mm
        self.frame, self.body, self.centers, self.radii, self.points, self.prad, self.tipzone = ([] for _ in range(7))

        def add_cluster(pts, prad, frame, body, tz=None):
            ctr = pts.mean(0)
            self.centers.append(ctr)
            self.radii.append(float((np.linalg.norm(pts - ctr, axis=1) + prad).max()))
            self.points.append(pts)
            self.prad.append(prad)
            self.tipzone.append(np.zeros(len(pts), bool) if tz is None else tz)
            self.frame.append(frame)
            self.body.append(body)

        def add_cells(pts, prad, frame, body, tz=None):
            cell = np.floor(pts / cfg.cluster_mm).astype(np.int64)
            _, inv = np.unique(cell, axis=0, return_inverse=True)
            inv = inv.reshape(-1)
            for c in range(inv.max() + 1):
                sel = inv == c
                add_cluster(pts[sel], prad[sel], frame, body, None if tz is None else tz[sel])

        for cap in spec.capsules:
            p0, p1, r = np.asarray(cap.p0) * 1e3, np.asarray(cap.p1) * 1e3, cap.radius * 1e3
            L = float(np.linalg.norm(p1 - p0))
            if cap.kind == "cylinder":
                sp = sample_capsule_surface(p0, p1, r, cfg.link_spacing_mm, "cylinder")
                add_cells(sp, np.zeros(len(sp)), cap.link, cap.link)
                continue
            end = p1
            if cap.kind == "half" and r < L:  # flat end at p1: spheres up to p1 - r, surface samples after
                end = p0 + (p1 - p0) * (L - r) / L
                sp = sample_capsule_surface(end, p1, r, cfg.link_spacing_mm, "cylinder")
                add_cells(sp, np.zeros(len(sp)), cap.link, cap.link)
            Le = float(np.linalg.norm(end - p0))
            m = max(2, int(np.ceil(Le / min(r, cfg.link_spacing_mm))) + 1)
            ax = p0 + np.linspace(0, 1, m)[:, None] * (end - p0)
            for i in range(0, m, 6):
                add_cluster(ax[i:i + 6], np.full(len(ax[i:i + 6]), r), cap.link, cap.link)
        add_cells(ext6, np.zeros(len(ext6)), 6, 7, extruder_tipzone)
        self.centers = np.asarray(self.centers)
        self.radii = np.asarray(self.radii)
        self.frame = np.asarray(self.frame)
        self.body = np.asarray(self.body)
        self._pieces()
        self.all_tip = np.array([bool(tz.all()) for tz in self.tipzone])  # clusters wholly in the tip zone

    PIECE = 128
    """Most samples of a piece: a cluster's samples are checked in pieces of this many, padded."""

    def _pieces(self) -> None:
        """Each cluster's samples in pieces of at most :attr:`PIECE` (padded arrays, one row per piece), so
        that the samples of many (waypoint, cluster) pairs are placed and checked in one batch: ``piece_start``
        (C + 1,) the first piece of each cluster; ``piece_pts`` (K, PIECE, 3), ``piece_prad`` (K, PIECE),
        ``piece_valid`` (K, PIECE) (a sample, not padding and outside the nozzle's tip zone)."""
        P = self.PIECE
        n_of = [max(1, -(-len(pts) // P)) for pts in self.points]
        self.piece_start = np.concatenate([[0], np.cumsum(n_of)]).astype(np.int64)
        K = int(self.piece_start[-1])
        self.piece_pts = np.zeros((K, P, 3))
        self.piece_prad = np.zeros((K, P))
        self.piece_valid = np.zeros((K, P), dtype=bool)
        for c, (pts, pr, tz) in enumerate(zip(self.points, self.prad, self.tipzone)):
            for i in range(n_of[c]):
                k = self.piece_start[c] + i
                sl = slice(i * P, min(len(pts), (i + 1) * P))
                m = sl.stop - sl.start
                self.piece_pts[k, :m] = pts[sl]
                self.piece_prad[k, :m] = pr[sl]
                self.piece_valid[k, :m] = ~tz[sl]
        self.spheres = np.array([bool(np.any(pr > 0)) for pr in self.prad])  # capsule spheres, not surface samples


_CACHE: dict = {}
_TREES: dict = {}
PREFIX_BLOCK = 8192
"""Rows are checked in groups whose print indices share one multiple of this below them: the KD-tree of the
beads before that multiple is built once and kept (so many small calls at scattered print indices, as the
motion stage's repair makes, do not rebuild it), the beads from there on are a small tree per group."""


GROUP_MM = 48.0
"""Level 0 of the check: the moving clusters of each DH frame are grouped by cells of this size (mm), and a
group's clusters are looked at only where material or the platform may lie within the group's sphere."""


MID_BLOCK = 1024
"""Within a prefix block, rows are grouped by this multiple of print indices below them as well: the beads
from the block's start up to it are a small unfiltered tree, and only the last few (fewer than 2 x this) are
filtered by each row's print index (filtering costs more neighbours per query)."""


def _cached_tree(key, make, keep_points: int = 12_000_000):
    """The KD-tree ``make()`` under ``key``; the oldest trees are dropped beyond ``keep_points`` points."""
    if key not in _TREES:
        tree = make()
        size = lambda t: 0 if t is None else t.n  # noqa: E731
        while _TREES and sum(size(t) for t in _TREES.values()) + size(tree) > keep_points:
            _TREES.pop(next(iter(_TREES)))
        _TREES[key] = tree
    return _TREES[key]


def _digest(a: np.ndarray) -> str:
    import hashlib

    return hashlib.sha1(np.ascontiguousarray(a).tobytes()).hexdigest()


def _cached(key, make):
    """A small cache (the placement search and the motion stage's bead check check the same beads many times:
    their grids, the bodies, the extruder samples and the cluster groups; the oldest entry goes first)."""
    if key not in _CACHE:
        if len(_CACHE) > 23:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = make()
    return _CACHE[key]


class _BeadSet:
    """Distances from points to the beads of one subset (sorted global indices ``idx``) printed before a given
    index, for the waypoints of block ``[s, e)``: a KD-tree over the subset's beads before ``s`` (all earlier)
    and one over its beads in the block (filtered by index). Each tree is asked for the nearest ``K`` centres,
    then 8x and 64x as many where the answer is not yet decided: a bead beyond the last one returned is at
    least ``d_last - rmax`` away, so the result is a lower bound that is exact wherever it is below the
    reach that was asked for (a conservative check: never a clearance larger than the true one)."""

    def __init__(self, centers, rad, idx, s, e, K=8, key=None, m=None):
        self.rad, self.centers = rad, centers
        m = s if m is None else m
        a, c, b = np.searchsorted(idx, [s, m, e])
        self.pre_idx, self.mid_idx, self.blk_idx = idx[:a], idx[a:c], idx[c:b]
        # the tree over everything before s is the expensive one: kept for the next call (key: the beads)
        make = (lambda: cKDTree(centers[self.pre_idx])) if a > 0 else (lambda: None)
        self.pre = make() if key is None else _cached_tree((key, s), make)
        # the beads in [s, m) are all earlier than every row too (a small tree); only those in [m, e) are
        # filtered by each row's print index
        self.mid = cKDTree(centers[self.mid_idx]) if c > a else None
        self.blk = cKDTree(centers[self.blk_idx]) if b > c else None
        self.K = K
        self.rmax = float(rad[idx].max()) if len(idx) else 0.0
        self.workers = -1  # KD-tree queries on every core (the check is the trajectory stage's largest cost)

    def _query(self, tree, idx, x, k_of, reach):
        out = np.full(len(x), np.inf)
        ub = reach + self.rmax
        todo = np.arange(len(x))
        for kq in (self.K, 8 * self.K, 64 * self.K):
            kq = min(kq, tree.n)
            # threads pay off only for large queries (starting them costs more than a small query)
            d, i = tree.query(x[todo], k=kq, distance_upper_bound=ub, workers=self.workers if len(todo) > 20_000 else 1)
            d = d.reshape(len(todo), kq)
            i = i.reshape(len(todo), kq)
            hit = np.isfinite(d)
            gi = idx[np.minimum(i, tree.n - 1)]
            ok = hit if k_of is None else hit & (gi < k_of[todo, None])
            c = np.where(ok, d - self.rad[gi], np.inf).min(1)
            full = hit[:, -1] & (kq < tree.n)  # more centres may lie beyond the last one returned
            bound = np.where(full, d[:, -1] - self.rmax, np.inf)
            out[todo] = np.minimum(c, bound)
            amb = full & (bound < c) & (bound < reach)
            todo = todo[amb]
            if len(todo) == 0:
                break
        return out

    def near(self, x, k_of, reach):
        """(M,) bool: a bead of the subset printed before ``k_of`` may lie within ``reach`` (M,) of ``x`` (a
        conservative test: never False where one does). The beads before the block need only the nearest
        centre (one within ``reach + rmax`` decides), the block's its filtered lower bound."""
        out = np.zeros(len(x), dtype=bool)
        if len(x) == 0:
            return out
        for tree in (self.pre, self.mid):
            todo = np.flatnonzero(~out)
            if tree is None or len(todo) == 0:
                continue
            ub = float(reach[todo].max()) + self.rmax
            d, _ = tree.query(x[todo], k=1, distance_upper_bound=ub,
                              workers=self.workers if len(todo) > 20_000 else 1)
            out[todo] = d < reach[todo] + self.rmax
        if self.blk is not None:
            todo = np.flatnonzero(~out)
            if len(todo):  # first unfiltered (no bead of the block near: decided), then filtered by index
                d, _ = self.blk.query(x[todo], k=1, distance_upper_bound=float(reach[todo].max()) + self.rmax)
                todo = todo[d < reach[todo] + self.rmax]
            if len(todo):  # the block's beads just before each row's index, most often the near ones
                j = np.searchsorted(self.blk_idx, k_of[todo])[:, None] - np.arange(1, 9)[None]  # (t, 8)
                ok = j >= 0
                jj = np.maximum(j, 0)
                gi = self.blk_idx[jj]
                dd = np.linalg.norm(self.centers[gi] - x[todo][:, None], axis=-1) - self.rad[gi]
                hit = (ok & (dd < reach[todo][:, None])).any(1)
                out[todo[hit]] = True
                todo = todo[~hit]
            if len(todo):
                out[todo] = self._query(self.blk, self.blk_idx, x[todo], k_of[todo], float(reach[todo].max())) \
                    < reach[todo]
        return out

    def clearance(self, x, k_of, reach):
        out = np.full(len(x), np.inf)
        if self.pre is not None:
            out = self._query(self.pre, self.pre_idx, x, None, reach)
        if self.mid is not None:
            out = np.minimum(out, self._query(self.mid, self.mid_idx, x, None, reach))
        if self.blk is not None:
            out = np.minimum(out, self._query(self.blk, self.blk_idx, x, k_of, reach))
        return out


class _EarlierBeads:
    """Distances from points to the beads printed before a given index, exactly, one block of waypoints
    ``[s, e)`` at a time (see :class:`_BeadSet`). The few unusually wide beads (radius above the 99.9th
    percentile) are a set of their own, so that they do not widen every query's search radius."""

    def __init__(self, centers: np.ndarray, rad: np.ndarray, s: int, e: int, ub: float, K: int = 8,
                 key: str | None = None, m: int | None = None):
        self.s, self.ub = s, ub
        self.rmax = float(rad.max())
        cap = float(np.quantile(rad, 0.999)) if len(rad) else 0.0
        wide = rad > cap + 1e-9
        self.sets = [_BeadSet(centers, rad, np.flatnonzero(w), s, e, K, None if key is None else (key, j), m)
                     for j, w in enumerate((~wide, wide)) if w.any()]

    def clearance(self, x: np.ndarray, k_of: np.ndarray, ub: float | None = None) -> np.ndarray:
        """Clearance of ``x`` to beads ``< k_of``: exact where it is below ``ub - rmax`` (default ``ub``: the
        tree's bound), else a value at least that large (beads farther than that are not looked at)."""
        out = np.full(len(x), np.inf)
        if len(x) == 0:
            return out
        reach = (self.ub if ub is None else ub) - self.rmax
        for bs in self.sets:
            out = np.minimum(out, bs.clearance(x, k_of, reach))
        return out

    def near(self, x: np.ndarray, k_of: np.ndarray, reach: np.ndarray) -> np.ndarray:
        """(M,) bool: a bead printed before ``k_of`` may lie within ``reach`` of ``x`` (conservative)."""
        out = np.zeros(len(x), dtype=bool)
        for bs in self.sets:
            todo = np.flatnonzero(~out)
            if len(todo) == 0:
                break
            out[todo] = bs.near(x[todo], k_of[todo], reach[todo])
        return out


class _PointGrid:
    """For every cell of a voxel grid, the first print index of a bead whose sphere grown by ``report_mm``
    reaches into the cell (the exact sphere-cube test, so only cells that a bead's grown sphere touches are
    marked): a point in a cell whose value is >= k is at least ``report_mm`` away from every bead printed
    before k."""

    def __init__(self, centers: np.ndarray, rad: np.ndarray, cfg: ClearanceConfig):
        reach = float(rad.max()) + cfg.report_mm
        g = float(cfg.point_grid_mm)
        g = max(g, float(np.prod(np.ptp(centers, 0) + 2 * reach + 2.0) / cfg.point_grid_cells) ** (1 / 3))
        lo = centers.min(0) - reach - 2 * g  # every cell a grown sphere reaches lies inside the grid
        hi = centers.max(0) + reach + 2 * g
        self.g, self.lo = g, lo
        self.shape = np.ceil((hi - lo) / g).astype(np.int64) + 1
        big = np.iinfo(np.int32).max
        flat_T = np.full(int(np.prod(self.shape)), big, dtype=np.int32)
        ijk = np.floor((centers - lo) / g).astype(np.int64)
        frac = (centers - lo) / g - ijk  # position of the centre inside its cell, in cells
        strides = np.array([self.shape[1] * self.shape[2], self.shape[2], 1], dtype=np.int64)
        # beads grouped by the half-width of cells their grown sphere can reach (a few wide beads must not
        # widen every bead's search)
        grown = (rad + cfg.report_mm) / g  # in cells
        half = np.ceil(grown).astype(np.int64)
        for hw in np.unique(half):
            hw = int(hw)
            off = np.arange(-hw, hw + 1)
            for sel in np.array_split(np.flatnonzero(half == hw), max(1, int(np.sum(half == hw)) * len(off) ** 3
                                                                        // 4_000_000)):
                if len(sel) == 0:
                    continue
                # per axis, the gap between the centre and the cell `off` away (0 inside the centre's own cell)
                f = frac[sel][:, :, None]  # (n, 3, 1)
                gap = np.maximum(np.maximum(off[None, None, :] - f, f - (off[None, None, :] + 1)), 0.0)
                d2 = (gap[:, 0, :, None, None] ** 2 + gap[:, 1, None, :, None] ** 2
                      + gap[:, 2, None, None, :] ** 2)  # (n, m, m, m)
                b, ox, oy, oz = np.nonzero(d2 < (grown[sel] ** 2)[:, None, None, None])
                cell = ijk[sel[b]] + np.column_stack([off[ox], off[oy], off[oz]])
                np.minimum.at(flat_T, cell @ strides, sel[b].astype(np.int32))
        self.T = flat_T.reshape(self.shape)

    def may_be_near(self, x: np.ndarray, k: np.ndarray) -> np.ndarray:
        """(...,) bool: a bead printed before ``k`` may lie within report_mm of ``x`` (..., 3)."""
        v = np.floor((x - self.lo) / self.g).astype(np.int64)
        inside = np.all((v >= 0) & (v < self.shape), axis=-1)
        out = np.zeros(x.shape[:-1], dtype=bool)
        vi = v[inside]
        out[inside] = self.T[vi[:, 0], vi[:, 1], vi[:, 2]] < k[inside]
        return out


def _merge(a: ClearanceResult, b: ClearanceResult, cap_b: float) -> ClearanceResult:
    """One result from the check of the links (``a``) and of the extruder (``b``, reported up to ``cap_b``:
    a value at the cap means "at least that"; the merged clearance keeps it, a lower bound). The closest
    body is the extruder only where it reports a value below its cap and below the links'."""
    part = np.fmin(a.part_clearance_mm, b.part_clearance_mm)
    plat = np.fmin(a.platform_clearance_mm, b.platform_clearance_mm)
    va = np.fmin(a.part_clearance_mm, a.platform_clearance_mm)
    vb = np.fmin(b.part_clearance_mm, b.platform_clearance_mm)
    body = np.where((vb < cap_b - 1e-12) & (vb < va), b.body, a.body)
    cb = a.collides_body | b.collides_body
    per = {n: (b if n == "extruder" else a).per_body_min_mm[n] for n in BODY_NAMES}  # each body's own check
    return ClearanceResult(
        clearance_mm=np.fmin(part, plat), body=body, part_clearance_mm=part, platform_clearance_mm=plat,
        per_body_min_mm=per, collides=cb.any(1),
        colliding_bodies={BODY_NAMES[i]: int(cb[:, i].sum()) for i in range(len(BODY_NAMES)) if cb[:, i].any()},
        collides_body=cb)


def extruder_samples(robot: str, cfg: ClearanceConfig) -> np.ndarray:
    """The extruder's samples used by :func:`check_clearance` (tool frame, mm): the nozzle's surface every
    ``tip_spacing_mm`` below ``tip_zone_mm`` and every ``nozzle_spacing_mm`` above, its solid filled with
    lattices as far apart (``interior_spacing_mm`` above the tip zone), and the adapter plate."""
    from .head import HeadConfig, _nozzle_interior, head_parts

    zc = cfg.tip_zone_mm
    hp = head_parts(HeadConfig(spacing_mm=cfg.nozzle_spacing_mm, include_links=True, robot=robot,
                               interior_below_mm=0.0))
    fine = head_parts(HeadConfig(spacing_mm=cfg.tip_spacing_mm, include_links=False, robot=robot,
                                 interior_below_mm=zc))["nozzle"]
    parts = [hp["nozzle"][hp["nozzle"][:, 2] >= zc], fine[fine[:, 2] < zc], hp["adapter"]]
    if cfg.interior_spacing_mm > 0:
        inner = _nozzle_interior(HeadConfig().nozzle_mesh, float(cfg.interior_spacing_mm), np.inf)
        parts.append(inner[inner[:, 2] >= zc])
    return np.concatenate(parts)


@dataclass
class _Groups:
    frame: np.ndarray  # (G,) DH frame of each group
    center: np.ndarray  # (G, 3) in that frame (mm)
    radius: np.ndarray  # (G,) a sphere holding every member cluster's sphere
    cls: np.ndarray  # (G,) radius class whose deposit-time grid culls the group (-1: none, always looked at)
    start: np.ndarray  # (G + 1,) members of group g: cols[start[g]:start[g + 1]]
    cols: np.ndarray  # columns (indices into the checked clusters)


def _cluster_groups(bodies, ucl, moving, fr_u, class_radius: dict) -> _Groups:
    """The moving clusters grouped per DH frame by cells of :data:`GROUP_MM`. A group is culled with the grid
    of the smallest radius class whose clusters' largest radius (``class_radius``) holds the group's sphere; a
    group larger than every class is always looked at."""
    cen = bodies.centers[ucl[moving]]
    key = np.column_stack([fr_u[moving], np.floor(cen / GROUP_MM).astype(np.int64)])
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    G = int(inv.max()) + 1 if len(inv) else 0
    start = np.searchsorted(inv[order], np.arange(G + 1))
    frame = np.zeros(G, dtype=np.int64)
    center = np.zeros((G, 3))
    radius = np.zeros(G)
    for gi in range(G):
        mem = order[start[gi]:start[gi + 1]]
        c = cen[mem]
        frame[gi] = fr_u[moving[mem[0]]]
        center[gi] = 0.5 * (c.min(0) + c.max(0))
        radius[gi] = float((np.linalg.norm(c - center[gi], axis=1) + bodies.radii[ucl[moving[mem]]]).max())
    cls = np.full(G, -1, dtype=np.int64)
    for c, r in sorted(class_radius.items(), key=lambda cr: cr[1], reverse=True):  # the smallest last
        cls[radius <= r] = c
    return _Groups(frame, center, radius, cls, start, moving[order])


def _point_grid(centers, rad, cfg):
    return _PointGrid(centers, rad, cfg) if cfg.point_grid_mm > 0 and cfg.report_mm <= 1.0 else None


PAIR_POINTS = 262_144
"""Most samples placed at once by :func:`_check_pairs` (memory)."""


def _check_pairs(bodies: _Bodies, ucl, rows, cols, near_mat, near_plat, Rw, tw, kq, r0, eb, fine,
                 cfg: ClearanceConfig, rmax: float, record, part, plat) -> None:
    """The samples of every kept (row, cluster) pair of a chunk (``rows``, ``cols``), placed and checked in
    batches of pieces: against the platform (where ``near_plat``) and against the beads printed before the row
    (where ``near_mat``; surface samples culled by the ``fine`` grid first). Results go to ``record`` as one
    value per (row, piece)."""
    if len(rows) == 0:
        return
    cl_of = ucl[cols]
    nps = np.diff(bodies.piece_start)[cl_of]
    pr_row = np.repeat(rows, nps)
    pr_col = np.repeat(cols, nps)
    first = np.repeat(bodies.piece_start[cl_of], nps)
    piece = first + (np.arange(len(pr_row)) - np.repeat(np.cumsum(nps) - nps, nps))
    pr_mat = np.repeat(near_mat, nps)
    pr_plat = np.repeat(near_plat, nps)
    step = max(1, PAIR_POINTS // bodies.PIECE)
    for a in range(0, len(pr_row), step):
        r, c, k = pr_row[a:a + step], pr_col[a:a + step], piece[a:a + step]
        cid = ucl[c]
        b = bodies.body[cid]
        f = bodies.frame[cid]
        X = bodies.piece_pts[k] @ Rw[r, f].transpose(0, 2, 1) + tw[r, f][:, None, :]  # (n, PIECE, 3)
        valid = bodies.piece_valid[k]
        prad = bodies.piece_prad[k]
        kk = r0 + r
        mp = pr_plat[a:a + step]
        if mp.any():
            zz = np.where(valid[mp], X[mp][..., 2] - prad[mp], np.inf).min(1)
            record(kk[mp], zz, b[mp], c[mp], *plat)
        mm = np.flatnonzero(pr_mat[a:a + step])
        if len(mm) == 0:
            continue
        Xm, vm, pm = X[mm], valid[mm], prad[mm]
        kpt = np.broadcast_to(kq[r[mm]][:, None], vm.shape)
        cl = np.full(vm.shape, cfg.report_mm)
        sph = bodies.spheres[cid[mm]]
        for group in (~sph, sph):  # surface samples, then capsule spheres (their own search radius)
            if not group.any():
                continue
            cand = vm & group[:, None]
            if fine is not None and not sph[group].any():
                cand &= fine.may_be_near(Xm, kpt)  # surface samples the fine grid finds near earlier beads
            if cand.any():
                ubp = cfg.report_mm + rmax + float(pm[cand].max(initial=0.0))
                cl[cand] = eb.clearance(Xm[cand], kpt[cand], ub=ubp)
        cl = np.where(vm, cl - pm, np.inf).min(1)
        record(kk[mm], np.minimum(cl, cfg.report_mm), b[mm], c[mm], *part)


def check_clearance(spec: RobotSpec, q: np.ndarray, T_base_part: np.ndarray, position_mm: np.ndarray,
                    direction: np.ndarray, width_mm: np.ndarray, height_mm: np.ndarray,
                    cfg: ClearanceConfig | None = None, extruder_pts_mm: np.ndarray | None = None,
                    progress=None, k_of: np.ndarray | None = None,
                    only_bodies: tuple[str, ...] | None = None,
                    flange_part_mm: np.ndarray | None = None) -> ClearanceResult:
    """Clearance of the whole arm for the configurations ``q (M, 6)`` against the beads (waypoint arrays of
    length N, in print order) and the platform.

    ``k_of[m]`` is the number of beads already printed when the robot is at ``q[m]`` (default: ``q`` are the
    waypoints themselves, ``k_of = arange(N)``; travel samples use the index of the next waypoint).
    ``direction``: each bead's layer normal (``waypoints.npz`` ``direction``; the bead lies below the tip along
    it). ``q`` rows that are NaN (unreachable) get NaN clearance. ``only_bodies`` (names from :data:`BODY_NAMES`)
    restricts the check to those bodies (the others report ``report_mm``); default: all of them.
    ``flange_part_mm`` (M, 4, 4): the flange (DH frame 6) poses in the part frame (mm) instead of FK of ``q``
    and ``T_base_part`` -- for a caller without a robot placement (the motion stage checks its tool frames
    against this bead model); only the bodies rigid with the flange (``extruder``) may then be checked.
    """
    from scipy.ndimage import minimum_filter

    cfg = ClearanceConfig() if cfg is None else cfg
    wanted = BODY_NAMES if only_bodies is None else tuple(only_bodies)
    if ("extruder" in wanted and len(wanted) > 1 and cfg.extruder_report_mm < cfg.report_mm
            and flange_part_mm is None):
        # the extruder at its own (shorter) reporting distance, the links at report_mm; then merged
        from dataclasses import replace as _replace

        kw = dict(extruder_pts_mm=extruder_pts_mm, progress=progress, k_of=k_of)
        a = check_clearance(spec, q, T_base_part, position_mm, direction, width_mm, height_mm, cfg,
                            only_bodies=tuple(b for b in wanted if b != "extruder"), **kw)
        b = check_clearance(spec, q, T_base_part, position_mm, direction, width_mm, height_mm,
                            _replace(cfg, report_mm=cfg.extruder_report_mm), only_bodies=("extruder",), **kw)
        return _merge(a, b, cfg.extruder_report_mm)

    pos = np.asarray(position_mm, dtype=np.float64)
    n = len(pos)
    q = np.asarray(q, dtype=np.float64)
    M = len(q)
    k_of = np.arange(n) if k_of is None else np.asarray(k_of, dtype=np.int64)
    if len(k_of) != M:
        raise ValueError("k_of must have one entry per row of q")
    if M > 1 and np.any(np.diff(k_of) < 0):
        raise ValueError("k_of must be non-decreasing (rows of q in print order)")
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    w = np.asarray(width_mm, dtype=np.float64)
    h = np.asarray(height_mm, dtype=np.float64)
    rad = 0.5 * np.maximum(w, h)
    centers = pos - rad[:, None] * d
    if extruder_pts_mm is None:
        extruder_pts_mm = _cached(("extruder", spec.name, cfg.nozzle_spacing_mm, cfg.tip_spacing_mm, cfg.tip_zone_mm,
                                   cfg.interior_spacing_mm), lambda: extruder_samples(spec.name, cfg))
    ext = np.asarray(extruder_pts_mm, dtype=np.float64)
    bkey = ("bodies", spec.name, cfg.link_spacing_mm, cfg.cluster_mm, cfg.tip_exclude_mm, _digest(ext))
    bodies = _cached(bkey, lambda: _Bodies(spec, cfg, ext, ext[:, 2] < cfg.tip_exclude_mm))
    if only_bodies is not None:
        unknown = [b for b in only_bodies if b not in BODY_NAMES]
        if unknown:
            raise ValueError(f"unknown bodies {unknown}; known: {list(BODY_NAMES)}")
        use_cluster = np.isin(bodies.body, [BODY_NAMES.index(b) for b in only_bodies])
    else:
        use_cluster = np.ones(len(bodies.body), dtype=bool)
    if flange_part_mm is not None:
        flange_part_mm = np.asarray(flange_part_mm, dtype=np.float64)
        if flange_part_mm.shape != (M, 4, 4):
            raise ValueError("flange_part_mm must be (M, 4, 4), one pose per row of q")
        if only_bodies is None or any(b != "extruder" for b in only_bodies):
            raise ValueError("with flange_part_mm only the extruder can be checked (only_bodies=('extruder',))")

    # ---- deposit-time grids (first print index within reach of each voxel), box-dilated for culling: one per
    # class of cluster radius (powers of two), so that the extruder's small clusters cull tightly however large
    # the links' are
    g = cfg.grid_mm
    rmax = float(rad.max()) if n else 0.0
    rcls = np.ceil(np.log2(np.maximum(bodies.radii, 1.0))).astype(np.int64)
    used_cls = np.unique(rcls[use_cluster])
    cull_of = {int(c): float(bodies.radii[use_cluster & (rcls == c)].max()) + cfg.report_mm + g for c in used_cls}
    cull = max(cull_of.values()) + rmax
    lo = centers.min(0) - cull - g
    hi = centers.max(0) + cull + g
    shape = np.ceil((hi - lo) / g).astype(int) + 1
    big32 = np.iinfo(np.int32).max  # "no bead" in the grids (print indices are below 2^31)
    if np.prod(shape) > 120e6:
        raise ValueError(f"clearance grid too large ({shape}); raise ClearanceConfig.grid_mm")
    ijk0 = np.floor((centers - lo) / g).astype(np.int64)

    def build_grid(reach):
        """First print index of a bead j within ``reach + r_j`` of each voxel (beads grouped by their box's
        half-width, so a few wide beads do not widen every bead's box)."""
        T = np.full(shape, big32, dtype=np.int32)
        half = np.ceil((reach + rad) / g).astype(np.int64)
        for hw in np.unique(half):
            sel = np.flatnonzero(half == hw)
            T0 = np.full(shape, big32, dtype=np.int32)
            np.minimum.at(T0, tuple(ijk0[sel].T), sel.astype(np.int32))
            np.minimum(T, minimum_filter(T0, size=2 * int(hw) + 1, mode="constant", cval=big32), out=T)
        return T

    bead_key = _digest(np.concatenate([centers.ravel(), rad]))  # the beads, once per call (hashing costs)
    Tc = {int(c): _cached(("grid", bead_key, g, cull_of[int(c)], tuple(shape)), lambda c=c: build_grid(cull_of[int(c)]))
          for c in used_cls}
    cls_u = rcls[np.flatnonzero(use_cluster)]
    fr_u = bodies.frame[np.flatnonzero(use_cluster)]  # the DH frame each checked cluster is rigid with
    strides = np.array([shape[1] * shape[2], shape[2], 1], dtype=np.int64)
    fine = _cached(("fine", bead_key, cfg.point_grid_mm, cfg.point_grid_cells, cfg.report_mm),
                   lambda: _point_grid(centers, rad, cfg)) if n else None
    ub = cfg.report_mm + rmax + float(bodies.radii.max())
    clear_part = np.full(M, np.inf)
    clear_plat = np.full(M, np.inf)
    body_part = np.full(M, -1)
    body_plat = np.full(M, -1)
    per_body = np.full(len(BODY_NAMES), np.inf)
    collide_body = np.zeros((M, len(BODY_NAMES)), dtype=bool)
    T_pb = np.linalg.inv(T_base_part).copy()
    T_pb[:3, 3] *= 1e3  # base (m) -> part (mm) for points given in mm
    R_pb = T_pb[:3, :3]
    ucl = np.flatnonzero(use_cluster)
    all_tip = bodies.all_tip
    shape_hi = shape - 1

    def first_index(pts, Tg):
        """The grid value at points ``pts (..., 3)``; outside the grid that of the nearest border voxel (no
        bead nearer, or one that the finer levels then rule out: this level only culls)."""
        v = np.floor((pts - lo) / g)
        np.clip(v, 0, shape_hi, out=v)
        return Tg.ravel()[(v[..., 0] * strides[0] + v[..., 1] * strides[1] + v[..., 2]).astype(np.int64)]

    # the clusters rigid with the base (DH frame 0) stand still: placed and looked up once
    static = np.flatnonzero(fr_u == 0) if flange_part_mm is None else np.zeros(0, dtype=np.int64)
    moving = np.setdiff1d(np.arange(len(ucl)), static)
    cc_static = bodies.centers[ucl[static]] @ R_pb.T + T_pb[:3, 3]
    tf_static = np.empty(len(static), dtype=np.int64)
    for c, Tg in Tc.items():
        in_c = cls_u[static] == c
        tf_static[in_c] = first_index(cc_static[in_c], Tg)
    if len(static) and M:
        # a still cluster that no row's earlier beads come near (nor the platform: the base stands on it) is
        # not looked at again
        live = np.ones(len(ucl), dtype=bool)
        live[static[tf_static >= int(k_of.max())]] = False
        if not live.all():
            keep_s = live[static]
            ucl, cls_u, fr_u = ucl[live], cls_u[live], fr_u[live]
            new_col = np.cumsum(live) - 1
            static, cc_static, tf_static = new_col[static[keep_s]], cc_static[keep_s], tf_static[keep_s]
            moving = new_col[moving]
    # a class's grid culls a group when it reaches as far around the group's centre as the group's sphere
    class_radius = {c: r - cfg.report_mm - g for c, r in cull_of.items()}
    grp = _cached(("groups", bkey, ucl.tobytes(), moving.tobytes(), tuple(sorted(class_radius.items()))),
                  lambda: _cluster_groups(bodies, ucl, moving, fr_u, class_radius))
    if progress is not None:
        progress.stage("clearance", M)

    def record(kk, vals, b, order, arr, who):
        """Per-row minimum of ``vals`` (one per (row, cluster) pair, rows ``kk``, bodies ``b``); the closest
        body of a row is that of the last pair (in cluster ``order``) reaching the minimum."""
        np.minimum.at(arr, kk, vals)
        hit = np.flatnonzero(vals <= arr[kk] + 1e-12)
        last = np.full(len(arr), -1, dtype=np.int64)
        np.maximum.at(last, kk[hit], order[hit])
        rows_hit = np.flatnonzero(last >= 0)
        sel = hit[np.argsort(order[hit], kind="stable")]
        wb = np.full(len(arr), -1, dtype=np.int64)
        wb[kk[sel]] = b[sel]  # sorted by order: where the same row repeats, the last (largest order) lands last
        who[rows_hit] = wb[rows_hit]
        np.minimum.at(per_body, b, vals)
        col = vals < cfg.safety_mm
        collide_body[kk[col], b[col]] = True

    # chunks of at most `chunk` rows within one PREFIX_BLOCK of print indices: the beads before the block's
    # start are one cached tree, the rest (< PREFIX_BLOCK + chunk beads) a small tree per chunk
    bounds = [0]
    while bounds[-1] < M:
        r0 = bounds[-1]
        s2 = (int(k_of[r0]) // PREFIX_BLOCK) * PREFIX_BLOCK
        s3 = (int(k_of[r0]) // MID_BLOCK) * MID_BLOCK
        r1 = min(M, r0 + cfg.chunk, int(np.searchsorted(k_of, min(s2 + PREFIX_BLOCK, s3 + MID_BLOCK), side="left")))
        bounds.append(max(r1, r0 + 1))
    eb_prev = None
    for r0, r1 in zip(bounds[:-1], bounds[1:]):
        kq = k_of[r0:r1]
        qc = q[r0:r1]
        fin = np.isfinite(qc).all(1)
        if flange_part_mm is not None:  # only frame 6 is used (the extruder)
            Rw = np.zeros((len(qc), 7, 3, 3))
            tw = np.zeros((len(qc), 7, 3))
            Rw[:, 6] = flange_part_mm[r0:r1, :3, :3]
            tw[:, 6] = flange_part_mm[r0:r1, :3, 3]
        else:
            F = dh_frames(spec, np.where(fin[:, None], qc, 0.0))  # (m, 7, 4, 4) metres
            Rw = np.einsum("ij,mfjk->mfik", R_pb, F[:, :, :3, :3])  # part-frame rotation of each DH frame
            tw = np.einsum("ij,mfj->mfi", R_pb, F[:, :, :3, 3] * 1e3) + T_pb[:3, 3]
        m_rows = len(qc)
        kidx = kq[:, None]
        # level 0: the groups of moving clusters that may be near material or the platform
        gc = np.einsum("mij,mj->mi", Rw[:, grp.frame].reshape(-1, 3, 3),
                       np.broadcast_to(grp.center, (m_rows,) + grp.center.shape).reshape(-1, 3))
        gc = gc.reshape(m_rows, -1, 3) + tw[:, grp.frame]
        g_near = np.ones(gc.shape[:2], dtype=bool)
        for c in np.unique(grp.cls[grp.cls >= 0]):
            cols = np.flatnonzero(grp.cls == c)
            g_near[:, cols] = first_index(gc[:, cols], Tc[int(c)]) < kidx
        g_near |= gc[..., 2] - grp.radius[None] < cfg.report_mm
        g_near &= fin[:, None]
        gr, gg = np.nonzero(g_near)
        cnt = grp.start[gg + 1] - grp.start[gg]
        pr = np.repeat(gr, cnt)  # candidate (row, moving cluster) pairs
        pc = grp.cols[np.repeat(grp.start[gg] - np.cumsum(cnt) + cnt, cnt) + np.arange(int(cnt.sum()))]
        fp = fr_u[pc]
        ccp = np.einsum("pij,pj->pi", Rw[pr, fp], bodies.centers[ucl[pc]]) + tw[pr, fp]  # their centres
        # level 1: material deposited before k within `cull` of the cluster centre (deposit-time grid)?
        tfp = np.empty(len(pr), dtype=np.int64)
        cls_p = cls_u[pc]
        for c, Tg in Tc.items():  # each class's pairs looked up in its own grid
            sel = np.flatnonzero(cls_p == c)
            tfp[sel] = first_index(ccp[sel], Tg)
        mat = (tfp < kq[pr]) & ~all_tip[ucl[pc]]
        # platform (base_link stands on it; only the pairs' clusters can be near it)
        plat = (ccp[:, 2] - bodies.radii[ucl[pc]] < cfg.report_mm) & (bodies.body[ucl[pc]] != 0)
        # the still clusters near material (never the platform)
        sr, si = np.nonzero((tf_static[None] < kidx) & fin[:, None] & ~all_tip[ucl[static]][None])
        if len(sr):
            pr, pc = np.r_[pr, sr], np.r_[pc, static[si]]
            ccp = np.concatenate([ccp, cc_static[si]])
            mat, plat = np.r_[mat, np.ones(len(sr), bool)], np.r_[plat, np.zeros(len(sr), bool)]
        ks = min((int(kq.min()) // PREFIX_BLOCK) * PREFIX_BLOCK, n)
        ke = int(min(n, max(kq.max(), ks + 1)))
        km = min(max((int(kq.min()) // MID_BLOCK) * MID_BLOCK, ks), n)
        if eb_prev is None or eb_prev[0] != (ks, km, ke):  # many rows at one print index (candidate frames)
            eb_prev = ((ks, km, ke), _EarlierBeads(centers, rad, ks, ke, ub, key=bead_key, m=km))
        eb = eb_prev[1]
        # level 2: may a bead printed before k lie within the cluster's radius + report_mm of its centre?
        im = np.flatnonzero(mat)
        if len(im):
            mat[im] = eb.near(ccp[im], kq[pr[im]], bodies.radii[ucl[pc[im]]] + cfg.report_mm)
        live = mat | plat
        _check_pairs(bodies, ucl, pr[live], pc[live], mat[live], plat[live], Rw, tw, kq, r0, eb, fine, cfg, rmax,
                     record, (clear_part, body_part), (clear_plat, body_plat))
        if progress is not None:
            progress.update(r1 - r0)
    clear_part = np.minimum(clear_part, cfg.report_mm)
    clear_plat = np.minimum(clear_plat, cfg.report_mm)
    fin_all = np.isfinite(q).all(1)
    clear_part[~fin_all] = np.nan
    clear_plat[~fin_all] = np.nan
    clearance = np.fmin(clear_part, clear_plat)
    body = np.where(clear_part <= clear_plat, body_part, body_plat)
    collides = collide_body.any(1)
    return ClearanceResult(
        clearance_mm=clearance, body=body, part_clearance_mm=clear_part, platform_clearance_mm=clear_plat,
        per_body_min_mm={BODY_NAMES[i]: float(min(per_body[i], cfg.report_mm)) for i in range(len(BODY_NAMES))},
        collides=collides,
        colliding_bodies={BODY_NAMES[i]: int(collide_body[:, i].sum()) for i in range(len(BODY_NAMES))
                          if collide_body[:, i].any()},
        collides_body=collide_body,
    )
