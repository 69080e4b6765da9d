"""Shell waypoints onto the input triangle mesh, staying on their layer (mesh inputs only).

The shell curves are {g = u, φ = 0}; φ is a neural fit of the part, so a shell waypoint lies off the input
surface by the fit's error (a few hundredths of a millimetre on a 150 mm part with the CPU preset, twice
that at 300 mm: the fit's error is a fraction of the normalised cube). Where the input is a mesh, the
exact surface is known, and each shell waypoint can be moved onto it while keeping g = u: alternate a
closest-point step onto the mesh (libigl AABB tree) with a step in the closest face's plane along the
tangential part of ∇g that corrects g. Each face is flat, so the second step keeps the point on the mesh
as long as it stays on its face; three rounds bring both residuals to the projection tolerance.

Waypoints are left where the fields put them when the snap would not be meaningful: where the closest
mesh point lies on an open boundary (a hole in the input that the solid spans), where the layer is
tangent to the surface (no tangential ∇g to correct g with), where the move would be longer than
``max_move_mm`` (the fields disagree with the mesh there; they, not the mesh, made the curve), or where
the rounds do not converge. The result says how many moved and how far.
"""

from __future__ import annotations

from dataclasses import dataclass

import igl
import numpy as np
import torch
from scipy.spatial import cKDTree


@dataclass
class SnapResult:
    position_n: np.ndarray  # (M,) normalised positions (unchanged rows where not snapped)
    snapped: np.ndarray  # (M,) bool
    move_mm: np.ndarray  # (M,) distance moved (0 where not snapped)
    mesh_distance_mm: np.ndarray  # (M,) distance to the mesh after the snap (of every row)
    g_residual: np.ndarray  # (M,) |g - u| / ‖∇g‖ after the snap, normalised (NaN where not snapped)
    resampled_curves: int = 0  # curves resampled along their snapped polyline and snapped again


class MeshSurface:
    """A triangle mesh in the part frame (mm) with an AABB tree and its open-boundary edges."""

    def __init__(self, vertices_mm: np.ndarray, faces: np.ndarray):
        self.V = np.ascontiguousarray(vertices_mm, dtype=np.float64)
        self.F = np.ascontiguousarray(faces, dtype=np.int64)
        if self.V.ndim != 2 or self.V.shape[1] != 3 or self.F.ndim != 2 or self.F.shape[1] != 3 or len(self.F) == 0:
            raise ValueError("MeshSurface needs (V, 3) vertices and (F, 3) triangles")
        self.tree = igl.AABB()
        self.tree.init(self.V, self.F)
        e = np.sort(np.concatenate([self.F[:, [0, 1]], self.F[:, [1, 2]], self.F[:, [2, 0]]]), axis=1)
        nv = np.int64(len(self.V))
        key, cnt = np.unique(e[:, 0] * nv + e[:, 1], return_counts=True)
        b = key[cnt == 1]
        self.boundary_edges = np.stack([b // nv, b % nv], axis=1)
        fn = np.cross(self.V[self.F[:, 1]] - self.V[self.F[:, 0]], self.V[self.F[:, 2]] - self.V[self.F[:, 0]])
        self.face_normal = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)
        on_rim = np.zeros(len(self.V), dtype=bool)
        on_rim[self.boundary_edges.reshape(-1)] = True
        self.face_on_rim = on_rim[self.F].any(axis=1)  # faces with a vertex on an open boundary
        if len(self.boundary_edges):
            a, b = self.V[self.boundary_edges[:, 0]], self.V[self.boundary_edges[:, 1]]
            self._edge_a, self._edge_ab = a, b - a
            mid = 0.5 * (a + b)
            self._edge_tree = cKDTree(mid)
        else:
            self._edge_tree = None

    def closest(self, x_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(distance, face index, closest point) of every point (mm)."""
        d2, face, c = self.tree.squared_distance(self.V, self.F, np.ascontiguousarray(x_mm, dtype=np.float64))
        return np.sqrt(d2), np.asarray(face, dtype=np.int64), np.asarray(c)

    def boundary_distance(self, x_mm: np.ndarray) -> np.ndarray:
        """Distance (mm) of points to the nearest of the 8 open-boundary edges whose midpoints are nearest
        (inf for a closed mesh): exact for a point on or next to a rim edge, which is what the snap asks."""
        if self._edge_tree is None or len(x_mm) == 0:
            return np.full(len(x_mm), np.inf)
        k = min(8, len(self._edge_a))
        _, j = self._edge_tree.query(x_mm, k=k)
        j = np.atleast_2d(j.reshape(len(x_mm), -1))
        a, ab = self._edge_a[j], self._edge_ab[j]  # (M, k, 3)
        t = np.clip(((x_mm[:, None] - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-300), 0.0, 1.0)
        d = np.linalg.norm(x_mm[:, None] - (a + t[..., None] * ab), axis=-1).min(1)
        return d


def snap_to_mesh(mesh: MeshSurface, x_n: np.ndarray, targets: np.ndarray, tangent_n: np.ndarray, guidance,
                 transform, *, dtype: torch.dtype, device: torch.device, batch: int = 32768, rounds: int = 3,
                 tol_n: float = 3e-6, max_move_mm: float = 1.0, rim_mm: float = 0.02,
                 min_sin: float = 0.3, grad_n: np.ndarray | None = None) -> SnapResult:
    """Move shell waypoints ``x_n`` (normalised, on {g = targets}, curve tangents ``tangent_n``) onto
    ``mesh``, keeping g = targets and staying in the plane normal to the curve at the original point
    (so the spacing along the curve is kept: the moved point is where the mesh's layer curve crosses
    that plane). Each round: closest point on the mesh, then one Newton step for the three linear
    conditions ∇g·δ = u - g, t·δ = -t·(x - x0), n·δ = 0 (n: the closest face's normal, so the step stays
    in the face's plane). ∇g is taken once, at the start (``grad_n``: the projection's, else evaluated
    at ``x_n``): the moves are a fraction of a millimetre, over which ∇g does not change enough to slow
    the iteration down, and each round then needs only values of g. A row is accepted once the closest-point
    distance, |g - u|/‖∇g‖ and the
    distance from its plane are all within the tolerance (normalised ``tol_n``; twice it for g, whose
    float32 evaluation carries ~1e-6 of noise)."""
    from .grid import eval_values, eval_values_grads

    x0 = np.asarray(x_n, dtype=np.float64)
    M = len(x0)
    targets = np.asarray(targets, dtype=np.float64)
    t = np.asarray(tangent_n, dtype=np.float64)
    t = t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)
    out = x0.copy()
    snapped = np.zeros(M, dtype=bool)
    gres = np.full(M, np.nan)
    sface = np.zeros(M, dtype=np.int64)
    x = x0.copy()
    G = (np.asarray(grad_n, dtype=np.float64) if grad_n is not None
         else eval_values_grads(guidance, x0, dtype, device, batch)[1])
    active = np.arange(M)
    for r in range(int(rounds) + 1):
        if len(active) == 0:
            break
        _, face, c_mm = mesh.closest(transform.to_mm(x[active]))
        c = transform.to_normalized(c_mm)
        dist = np.linalg.norm(c - x[active], axis=1)  # normalised
        gv = eval_values(guidance, c, dtype, device, batch)
        gg = G[active]
        gnorm = np.maximum(np.linalg.norm(gg, axis=1), 1e-12)
        rg = np.abs(gv - targets[active]) / gnorm
        rp = np.abs(((c - x0[active]) * t[active]).sum(1))
        done = (dist <= tol_n) & (rg <= 2 * tol_n) & (rp <= tol_n)
        if done.any():
            a = active[done]
            out[a], snapped[a], gres[a], sface[a] = c[done], True, rg[done], face[done]
        if r == rounds:
            break
        keep = ~done
        a, c, gg, gv = active[keep], c[keep], gg[keep], gv[keep]
        n = mesh.face_normal[face[keep]]
        A = np.stack([gg, t[a], n], axis=1)  # (K, 3, 3)
        b = np.stack([targets[a] - gv, -((c - x0[a]) * t[a]).sum(1), np.zeros(len(a))], axis=1)
        # well posed only where the layer crosses the surface and the curve is not along the normal
        gt = gg - (gg * n).sum(1, keepdims=True) * n
        tt = t[a] - (t[a] * n).sum(1, keepdims=True) * n
        cross = np.linalg.norm(np.cross(gt, tt), axis=1)
        good = cross > min_sin * np.linalg.norm(gg, axis=1) * np.linalg.norm(t[a], axis=1)
        d = np.zeros((len(a), 3))
        if good.any():
            d[good] = np.linalg.solve(A[good], b[good][..., None])[..., 0]
        x[a] = c + d
        active = a[good]
    # a snapped row is its own closest mesh point (distance 0 up to rounding)
    move = np.linalg.norm(transform.to_mm(out) - transform.to_mm(x0), axis=1)
    if snapped.any():
        si = np.flatnonzero(snapped)
        # a hole-spanning point's closest mesh point lies on the rim, so on a face with a boundary
        # vertex: only those are measured
        near_rim = si[mesh.face_on_rim[sface[si]]]
        rim = np.zeros(M, dtype=bool)
        if len(near_rim):
            rim[near_rim] = mesh.boundary_distance(transform.to_mm(out[near_rim])) < rim_mm
        drop = si[rim[si] | (move[si] > max_move_mm)]
        out[drop], snapped[drop], gres[drop] = x0[drop], False, np.nan
    move[~snapped] = 0.0
    dist_all = np.zeros(M)
    if (~snapped).any():
        dist_all[~snapped] = mesh.closest(transform.to_mm(out[~snapped]))[0]
    return SnapResult(position_n=out, snapped=snapped, move_mm=move, mesh_distance_mm=dist_all, g_residual=gres)
