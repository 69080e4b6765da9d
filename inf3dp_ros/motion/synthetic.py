"""Synthetic prints with analytic fields (tests, examples, benchmark baselines).

Normalised domain: ``scale_mm = 50`` around (0, 0, 50) mm, so the platform z = 0 mm is z_n = -1.
"""

from __future__ import annotations

import numpy as np
import torch

from ..fields.analytic import CylinderSDF, LinearField
from ..fields.siren import ScalarField
from ..plan import PartTransform

TRANSFORM = PartTransform(scale_mm=50.0, center_mm=(0.0, 0.0, 50.0))


class UnionSDF(ScalarField):
    """min of several SDFs (exact outside and on the surface, a bound inside)."""

    def __init__(self, *fields):
        super().__init__()
        self.parts = torch.nn.ModuleList(fields)

    def forward(self, x):
        return torch.stack([f(x) for f in self.parts], 0).min(0).values


class ShiftedCylinderSDF(ScalarField):
    def __init__(self, cx: float, cy: float, radius: float, z0: float, z1: float):
        super().__init__()
        self.c = (cx, cy)
        self.cyl = CylinderSDF(radius, z0, z1)

    def forward(self, x):
        y = x.clone()
        y[:, 0] = x[:, 0] - self.c[0]
        y[:, 1] = x[:, 1] - self.c[1]
        return self.cyl(y)


def _n(mm_z):
    return (mm_z - 50.0) / 50.0


def _rings(cx, cy, r_mm, z_mm, spacing=1.0, infill=True):
    n = max(8, int(2 * np.pi * r_mm / spacing))
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    shell = np.stack([cx + r_mm * np.cos(t), cy + r_mm * np.sin(t), np.full(n, z_mm)], 1)
    pts, kind = [shell], [np.zeros(n, dtype=np.int64)]
    if infill:
        X, Y = np.meshgrid(np.arange(-r_mm + 1.5, r_mm - 1, 1.0), np.arange(-r_mm + 1.5, r_mm - 1, 3.0))
        m = (r_mm - 1.5) ** 2 > X ** 2 + Y ** 2
        ins = np.stack([cx + X[m], cy + Y[m], np.full(m.sum(), z_mm)], 1)
        pts.append(ins)
        kind.append(np.ones(len(ins), dtype=np.int64))
    return np.vstack(pts), np.concatenate(kind)


def _assemble(layers):
    P, K, L, Cv = [], [], [], []
    for li, (pts, kind) in enumerate(layers):
        P.append(pts)
        K.append(kind)
        L.append(np.full(len(pts), li))
        Cv.append(np.full(len(pts), li))
    P = np.vstack(P)
    N = len(P)
    kind = np.concatenate(K)
    normal = np.zeros((N, 3))
    return {"position": P, "direction": np.tile([0.0, 0.0, 1.0], (N, 1)), "normal": normal, "kind": kind,
            "layer": np.concatenate(L), "curve": np.concatenate(Cv), "width": np.full(N, 1.0),
            "height": np.full(N, 1.0), "travel_before": np.zeros(N, dtype=bool)}


def cylinder_print(radius_mm: float = 15.0, height_mm: float = 40.0, layer_mm: float = 1.0):
    """A cylinder on the platform printed bottom-up with g = z. Returns (sdf, guidance, waypoints)."""
    sdf = CylinderSDF(radius_mm / 50.0, _n(0.0), _n(height_mm))
    g = LinearField((0.0, 0.0, 1.0))
    zs = np.arange(layer_mm / 2, height_mm, layer_mm)
    wp = _assemble([_rings(0, 0, radius_mm - 0.5, z) for z in zs])
    return sdf, g, wp


def two_branch_print(gap_mm: float = 20.0, radius_mm: float = 5.0, base_mm: float = 6.0,
                     height_mm: float = 70.0, layer_mm: float = 1.0):
    """Two vertical branches (centres ``gap_mm`` apart on x) on a common base disk, g = z."""
    cx = gap_mm / 2
    base_r = cx + radius_mm + 2.0
    sdf = UnionSDF(CylinderSDF(base_r / 50.0, _n(0.0), _n(base_mm)),
                   ShiftedCylinderSDF(-cx / 50.0, 0.0, radius_mm / 50.0, _n(0.0), _n(height_mm)),
                   ShiftedCylinderSDF(cx / 50.0, 0.0, radius_mm / 50.0, _n(0.0), _n(height_mm)))
    g = LinearField((0.0, 0.0, 1.0))
    layers = []
    for z in np.arange(layer_mm / 2, height_mm, layer_mm):
        if z < base_mm:
            layers.append(_rings(0, 0, base_r - 0.5, z))
        else:
            a = _rings(-cx, 0, radius_mm - 0.5, z)
            b = _rings(cx, 0, radius_mm - 0.5, z)
            layers.append((np.vstack([a[0], b[0]]), np.concatenate([a[1], b[1]])))
    return sdf, g, _assemble(layers)


def box_head(width_mm=(30.0, 30.0), z0_mm: float = 15.0, z1_mm: float = 60.0, spacing_mm: float = 3.0,
             cone: bool = True) -> np.ndarray:
    """A simple head: a cone (half-angle 31 degrees, tip at the origin) below a box, surface samples (mm)."""
    pts = []
    if cone:
        for z in np.arange(1.0, z0_mm, spacing_mm / 2):
            r = 0.6 * z
            n = max(6, int(2 * np.pi * r / spacing_mm))
            t = np.linspace(0, 2 * np.pi, n, endpoint=False)
            pts.append(np.stack([r * np.cos(t), r * np.sin(t), np.full(n, z)], 1))
    wx, wy = width_mm
    xs = np.arange(-wx / 2, wx / 2 + 1e-9, spacing_mm)
    ys = np.arange(-wy / 2, wy / 2 + 1e-9, spacing_mm)
    zs = np.arange(z0_mm, z1_mm + 1e-9, spacing_mm)
    X, Y = np.meshgrid(xs, ys)
    for z in (z0_mm, z1_mm):
        pts.append(np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1))
    for x in (-wx / 2, wx / 2):
        Yz, Zz = np.meshgrid(ys, zs)
        pts.append(np.stack([np.full(Yz.size, x), Yz.ravel(), Zz.ravel()], 1))
    for y in (-wy / 2, wy / 2):
        Xz, Zz = np.meshgrid(xs, zs)
        pts.append(np.stack([Xz.ravel(), np.full(Xz.size, y), Zz.ravel()], 1))
    return np.vstack(pts)
