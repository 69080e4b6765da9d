"""Growth from the base: the geodesic distance d_b through the part from its base band, and its direction.

A print can only grow from material already there: every point of the part is reached from the platform
through the part itself. The layers of g must therefore sweep away from the base *through the part*; a local
minimum of g anywhere else (a layer that starts as an island in mid-air, e.g. under a cow's belly between
its legs) cannot be printed without support, whatever the head does. The support-free condition is local
(|∇g·n| against the surface normal) and sign-free, so it does not see this; the sign of ∇g relative to
∇d_b does. ``growth_direction`` gives ∇d_b/|∇d_b| at given points, for the guidance field's growth term
(``GuidanceConfig.w_grow``).

d_b is computed on a voxel grid of the SDF (cells inside the part or within one cell of its surface) with
Dijkstra's algorithm over the 26-neighbourhood (``scipy.sparse.csgraph``); cells not connected to the base
(a separate piece of the part) get no direction (zero), so the term leaves them alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class BaseDistance:
    """d_b on a regular grid of the normalised domain (NaN outside the part or where not connected)."""

    lo: np.ndarray  # (3,) grid origin (normalised units)
    h: float  # cell size (normalised units)
    d: np.ndarray  # (nx, ny, nz)
    grad: np.ndarray  # (3, nx, ny, nz) unit ∇d_b (0 where undefined)

    def direction(self, x: np.ndarray) -> np.ndarray:
        """(N, 3) unit growth direction at normalised points ``x`` (trilinear; 0 where undefined)."""
        from scipy.ndimage import map_coordinates

        c = ((np.asarray(x, dtype=np.float64) - self.lo) / self.h).T
        v = np.stack([map_coordinates(self.grad[k], c, order=1, mode="nearest") for k in range(3)], 1)
        nrm = np.linalg.norm(v, axis=1, keepdims=True)
        return np.where(nrm > 0.3, v / np.maximum(nrm, 1e-12), 0.0)

    def distance(self, x: np.ndarray) -> np.ndarray:
        """(N,) d_b at normalised points (nearest cell; NaN where undefined)."""
        idx = np.clip(np.round((np.asarray(x) - self.lo) / self.h).astype(np.int64), 0, np.array(self.d.shape) - 1)
        return self.d[idx[:, 0], idx[:, 1], idx[:, 2]]


def base_distance(phi_fn, base_z: float, res: int = 96, lo: float = -1.05, hi: float = 1.05) -> BaseDistance:
    """d_b of the part ``phi_fn(x) < 0`` (``phi_fn``: (N, 3) normalised points -> (N,) SDF, normalised units)
    from the cells below ``base_z``, on a ``res``^3 grid over [lo, hi]^3."""
    from scipy.ndimage import distance_transform_edt, gaussian_filter
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    h = (hi - lo) / (res - 1)
    ax = lo + h * np.arange(res)
    X = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
    phi = np.asarray(phi_fn(X), dtype=np.float64).reshape(res, res, res)
    inside = phi < h  # the part and one cell around it: surface samples lie in it
    ids = -np.ones(inside.shape, dtype=np.int64)
    ids[inside] = np.arange(int(inside.sum()))
    rows, cols, wts = [], [], []
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            for dk in (-1, 0, 1):
                if (di, dj, dk) <= (0, 0, 0):
                    continue  # each undirected edge once
                sa = tuple(slice(max(0, -o), res - max(0, o)) for o in (di, dj, dk))
                sb = tuple(slice(max(0, o), res - max(0, -o)) for o in (di, dj, dk))
                a, b = ids[sa], ids[sb]
                m = (a >= 0) & (b >= 0)
                rows.append(a[m])
                cols.append(b[m])
                wts.append(np.full(int(m.sum()), h * np.sqrt(di * di + dj * dj + dk * dk)))
    n = int(inside.sum())
    G = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n, n)).tocsr()
    seeds = ids[inside & (ax[None, None, :] < base_z)]
    if len(seeds) == 0:  # the lowest cells of the part
        zmin = np.argmax(inside.any((0, 1)))
        seeds = ids[:, :, zmin][inside[:, :, zmin]]
    dist = dijkstra(G, directed=False, indices=seeds, min_only=True)
    d = np.full(inside.shape, np.nan)
    d[inside] = np.where(np.isfinite(dist), dist, np.nan)
    ok = np.isfinite(d)
    # gradient: fill undefined cells with their nearest defined value, smooth lightly, central differences
    _, near = distance_transform_edt(~ok, return_indices=True)
    filled = d[tuple(near)] if ok.any() else np.zeros_like(d)
    filled = gaussian_filter(filled, 0.7)
    gr = np.stack(np.gradient(filled, h), 0)
    nrm = np.linalg.norm(gr, axis=0)
    gr = np.where((nrm > 1e-9) & ok, gr / np.maximum(nrm, 1e-12), 0.0)
    return BaseDistance(lo=np.full(3, lo), h=h, d=d, grad=gr)
