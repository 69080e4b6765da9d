"""The printing head M_e as points in the tool frame, grouped into clusters for fast culling.

The geometry comes from ``inf3dp_ros.robot.head.head_points`` (shared with the robot stage; frame: mm, tip at
the origin, +z = local printing direction into the head, +x = self-rotation axis).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError


def load_head_points(spacing_mm: float = 3.0, include_links: bool = True,
                     extra_links: tuple[str, ...] = (), tip_spacing_mm: float = 0.0,
                     tip_zone_mm: float = 25.0, band_spacing_mm: float = 0.0,
                     band_mm: tuple[float, float] = (24.0, 32.0)) -> tuple[np.ndarray, str]:
    """Head points (N, 3) in the tool frame (mm) and a word on where they came from. With ``tip_spacing_mm``
    > 0 the nozzle below ``tip_zone_mm`` (tool z) is sampled at that finer spacing: it moves right next to
    the printed beads, and a 2 mm bead can reach between samples 3 mm apart (the robot stage's clearance
    check samples the same zone at 1.5 mm). With ``band_spacing_mm`` > 0 the nozzle's samples with tool z in
    ``band_mm`` are replaced by ones that far apart (the wide block's bottom face, where the robot stage's
    check found most contacts that 3 mm samples let through)."""
    from ..robot.head import HeadConfig, head_parts, head_points  # the robot stage's shared model

    cfg = HeadConfig(spacing_mm=spacing_mm, include_links=include_links, extra_links=tuple(extra_links))
    src = "inf3dp_ros.robot.head.head_points"
    zones = []  # (z0, z1, spacing): the nozzle's samples there replaced by finer ones
    if tip_spacing_mm > 0:
        zones.append((-np.inf, float(tip_zone_mm), float(tip_spacing_mm)))
        src += f" (nozzle below {tip_zone_mm:g} mm every {tip_spacing_mm:g} mm)"
    if band_spacing_mm > 0:
        z0, z1 = float(band_mm[0]), float(band_mm[1])
        if tip_spacing_mm > 0:
            z0 = max(z0, float(tip_zone_mm))
        if z1 > z0:
            zones.append((z0, z1, float(band_spacing_mm)))
            src += f" (nozzle at {z0:g}-{z1:g} mm every {band_spacing_mm:g} mm)"
    if zones:
        parts = head_parts(cfg)
        noz = parts["nozzle"]
        keep = np.ones(len(noz), dtype=bool)
        pieces = []
        for z0, z1, sp in zones:
            keep &= ~((noz[:, 2] >= z0) & (noz[:, 2] < z1))
            # the finer samples of the zone (surface, and the solid's lattice where the default has one)
            zone_cfg = HeadConfig(spacing_mm=sp, include_links=False, interior_below_mm=cfg.interior_below_mm)
            fine = head_parts(zone_cfg)["nozzle"]
            pieces.append(fine[(fine[:, 2] >= z0) & (fine[:, 2] < z1)])
        parts["nozzle"] = np.concatenate([noz[keep]] + pieces)
        pts = np.concatenate(list(parts.values()))
    else:
        pts = head_points(cfg)
    return np.asarray(pts, dtype=np.float64), src + (f" + {', '.join(extra_links)}" if extra_links else "")


@dataclass
class HeadClusters:
    """Head points grouped into spatial clusters (tool frame, mm).

    ``points[k, j]`` is point j of cluster k (padded; ``valid`` marks real points); ``center[k]`` and
    ``radius[k]`` bound cluster k (every valid point lies within ``radius`` of ``center``).
    """

    points: np.ndarray  # (K, P, 3)
    valid: np.ndarray  # (K, P) bool
    center: np.ndarray  # (K, 3)
    radius: np.ndarray  # (K,)
    super_cell_mm: float = 40.0
    """Clusters are grouped again by cells of this size (super-clusters) for a first, coarser cull."""

    def __post_init__(self):
        key = np.floor(self.center / self.super_cell_mm).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        self.super_of = inv.reshape(-1)  # (K,) super-cluster of each cluster
        S = int(self.super_of.max()) + 1 if len(self.super_of) else 0
        self.super_center = np.stack([self.center[self.super_of == j].mean(0) for j in range(S)]) \
            if S else np.zeros((0, 3))
        # bounding sphere of its clusters' spheres
        self.super_radius = np.array([
            (np.linalg.norm(self.center[self.super_of == j] - self.super_center[j], axis=1)
             + self.radius[self.super_of == j]).max() for j in range(S)]) + 1e-6

    @property
    def n_points(self) -> int:
        return int(self.valid.sum())

    def all_points(self) -> np.ndarray:
        return self.points[self.valid]

    @classmethod
    def build(cls, pts: np.ndarray, cell_mm: float = 10.0, tip_clearance_mm: float = 0.5,
              super_cell_mm: float = 40.0, max_points: int = 24) -> HeadClusters:
        """Cluster ``pts`` by cubic cells of ``cell_mm`` (and the clusters by cells of ``super_cell_mm``).
        Points closer than ``tip_clearance_mm`` to the tip along +z (the orifice that touches the bead it
        deposits) are left out."""
        pts = np.asarray(pts, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0 or not np.isfinite(pts).all():
            raise InputError("head points must be a non-empty finite (N, 3) array")
        pts = pts[pts[:, 2] >= tip_clearance_mm]
        if len(pts) == 0:
            raise InputError("no head points left above the tip clearance")
        key = np.floor(pts / cell_mm).astype(np.int64)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        # split crowded cells (the finely sampled nozzle) into pieces of at most max_points along their
        # longest axis: fewer padded slots, tighter spheres
        inv = inv.copy()
        nxt = int(inv.max()) + 1
        for k in np.flatnonzero(np.bincount(inv) > max_points):
            idx = np.flatnonzero(inv == k)
            q = pts[idx] - pts[idx].mean(0)
            axis = np.linalg.svd(q, full_matrices=False)[2][0]
            srt = idx[np.argsort(q @ axis, kind="stable")]
            m = int(np.ceil(len(idx) / max_points))
            for j, part in enumerate(np.array_split(srt, m)):
                if j:
                    inv[part] = nxt
                    nxt += 1
        K = inv.max() + 1
        counts = np.bincount(inv, minlength=K)
        P = counts.max()
        order = np.argsort(inv, kind="stable")
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.empty(len(pts), dtype=np.int64)
        slot[order] = np.arange(len(pts)) - starts[inv[order]]
        points = np.zeros((K, P, 3))
        valid = np.zeros((K, P), dtype=bool)
        points[inv, slot] = pts
        valid[inv, slot] = True
        center = np.stack([pts[inv == k].mean(0) for k in range(K)])
        radius = np.array([np.linalg.norm(pts[inv == k] - center[k], axis=1).max() for k in range(K)])
        # padded slots repeat the cluster centre (harmless, masked by ``valid``)
        points[~valid] = np.repeat(center[:, None, :], P, axis=1)[~valid]
        return cls(points, valid, center, radius + 1e-6, super_cell_mm=float(super_cell_mm))
