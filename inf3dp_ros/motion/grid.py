"""The SDF and the guidance field cached on a voxel grid in the part frame (mm).

Collision queries touch millions of head points per pass, far more than the SIRENs can be evaluated on
a CPU; the grid is evaluated once (coarse everywhere, then at full resolution in a band around the
surface) and queried by trilinear interpolation (``torch.nn.functional.grid_sample``, differentiable
with respect to the query points, which the collision loss needs).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from ..plan import PartTransform


def eval_field(field, pts_n: np.ndarray, batch: int = 65536, device: torch.device | str = "cpu") -> np.ndarray:
    """Evaluate a ScalarField at (N, 3) normalised points (no gradient)."""
    out = np.empty(len(pts_n), dtype=np.float64)
    with torch.no_grad():
        for i in range(0, len(pts_n), batch):
            x = torch.as_tensor(pts_n[i:i + batch], dtype=torch.float32, device=device)
            out[i:i + batch] = field(x).reshape(-1).double().cpu().numpy()
    return out


def eval_field_grad(field, pts_n: np.ndarray, batch: int = 32768,
                    device: torch.device | str = "cpu") -> tuple[np.ndarray, np.ndarray]:
    """Value (N,) and gradient (N, 3) of a ScalarField at normalised points."""
    val = np.empty(len(pts_n))
    grad = np.empty((len(pts_n), 3))
    for i in range(0, len(pts_n), batch):
        x = torch.as_tensor(pts_n[i:i + batch], dtype=torch.float32, device=device)
        v, g = field.value_and_grad(x)
        val[i:i + batch] = v.double().cpu().numpy()
        grad[i:i + batch] = g.double().cpu().numpy()
    return val, grad


@dataclass
class FieldGrid:
    """phi (mm, negative inside), g and grad g (per mm) on a regular grid ``origin + index * h`` (mm)."""

    origin: np.ndarray  # (3,) mm
    h: float  # voxel size, mm
    shape: tuple[int, int, int]  # (nx, ny, nz)
    phi: np.ndarray  # (nx, ny, nz) mm
    g: np.ndarray  # (nx, ny, nz)

    def __post_init__(self):
        gx, gy, gz = np.gradient(self.g, self.h)
        self.grad_g = np.stack([gx, gy, gz], -1)
        data = np.stack([self.phi, self.g, gx, gy, gz], 0)  # (5, nx, ny, nz)
        # grid_sample wants (N, C, D, H, W) with the query's (x, y, z) mapped to (W, H, D)
        self._data = torch.as_tensor(data.transpose(0, 3, 2, 1).copy(), dtype=torch.float32)[None]
        self._scale = torch.as_tensor(2.0 / ((np.asarray(self.shape) - 1) * self.h), dtype=torch.float32)
        self._origin = torch.as_tensor(self.origin, dtype=torch.float32)
        self._hi_f = torch.as_tensor(self.shape, dtype=torch.float32)  # u < n  <=>  round index <= n - 1
        self._hi_c = self._hi_f - 0.5
        self._zero3 = torch.zeros(3)

    @property
    def upper(self) -> np.ndarray:
        return self.origin + (np.asarray(self.shape) - 1) * self.h

    def sample(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """phi (mm), g, grad g (per mm) at points ``x`` (..., 3) mm; differentiable w.r.t. ``x``.
        Outside the grid the border values are used (phi > 0 there: the grid has a margin of free space)."""
        shp = x.shape[:-1]
        u = (x.reshape(-1, 3).float() - self._origin) * self._scale - 1.0
        out = F.grid_sample(self._data, u.view(1, 1, 1, -1, 3), mode="bilinear", padding_mode="border",
                            align_corners=True)  # (1, 5, 1, 1, M)
        out = out.view(5, -1)
        phi = out[0].reshape(shp)
        g = out[1].reshape(shp)
        gg = out[2:].T.reshape(shp + (3,))
        return phi, g, gg

    def flat_index(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Linear index (C order) of the nearest voxel of points ``x`` (..., 3) mm, clamped into the grid, and
        a mask of points inside it: one gather instead of three for per-voxel lookups."""
        u = (x.float() - self._origin) * (1.0 / self.h) + 0.5
        hi = self._hi_f
        inside = (u >= 0).all(-1) & (u < hi).all(-1)
        idx = torch.minimum(u.clamp_min(0), self._hi_c).long()
        ny, nz = self.shape[1], self.shape[2]
        return (idx[..., 0] * ny + idx[..., 1]) * nz + idx[..., 2], inside

    def clamped_flat_index(self, x: torch.Tensor) -> torch.Tensor:
        """Linear index of the nearest voxel of points ``x`` (..., 3) mm, points outside the grid taken to
        the nearest voxel of the grid's border (fewer passes than :meth:`flat_index`). For per-voxel data
        that is non-material on the border (the grid has a margin of free space) this gives the same
        answers as an explicit inside test, and for lower bounds over a neighbourhood it stays
        conservative (clamping onto the box moves a point no farther from any voxel in it)."""
        u = torch.clamp((x.float() - self._origin) * (1.0 / self.h) + 0.5, min=self._zero3, max=self._hi_c)
        idx = u.long()
        ny, nz = self.shape[1], self.shape[2]
        return (idx[..., 0] * ny + idx[..., 1]) * nz + idx[..., 2]

    @classmethod
    def build(cls, sdf, guidance, transform: PartTransform, lo_mm, hi_mm, h: float = 1.0,
              margin_mm: float = 3.0, device: torch.device | str = "cpu", progress=None) -> FieldGrid:
        """Evaluate ``sdf`` (normalised units, times ``scale_mm`` = mm) and ``guidance`` over the box
        [lo, hi] (mm) grown by ``margin_mm``: both fields on a grid of spacing 2h, upsampled, then phi
        re-evaluated at spacing h where it is within 4h of the surface."""
        lo = np.asarray(lo_mm, dtype=np.float64) - margin_mm
        hi = np.asarray(hi_mm, dtype=np.float64) + margin_mm
        nc = np.maximum(np.ceil((hi - lo) / (2 * h)).astype(int) + 1, 2)
        nf = 2 * nc - 1
        axes_c = [lo[k] + np.arange(nc[k]) * 2 * h for k in range(3)]
        pc = np.stack(np.meshgrid(*axes_c, indexing="ij"), -1).reshape(-1, 3)
        pcn = transform.to_normalized(pc)
        s = transform.scale_mm
        phi_c = eval_field(sdf, pcn, device=device).reshape(tuple(nc)) * s
        if progress is not None:
            progress.update(1, step="sdf coarse")
        g_c = eval_field(guidance, pcn, device=device).reshape(tuple(nc))
        if progress is not None:
            progress.update(1, step="guidance")

        def up(a):
            t = torch.as_tensor(a, dtype=torch.float64)[None, None]
            return F.interpolate(t, size=tuple(int(v) for v in nf), mode="trilinear", align_corners=True)[0, 0].numpy()

        phi = up(phi_c)
        g = up(g_c)
        band = np.abs(phi) < 4 * h
        band[::2, ::2, ::2] = False  # coarse nodes are already exact
        idx = np.argwhere(band)
        if len(idx):
            pf = lo + idx * h
            phi[band] = eval_field(sdf, transform.to_normalized(pf), device=device) * s
        if progress is not None:
            progress.update(1, step="sdf band")
        return cls(origin=lo, h=float(h), shape=tuple(int(v) for v in nf), phi=phi, g=g)
