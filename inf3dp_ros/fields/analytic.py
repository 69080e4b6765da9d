"""Analytic fields with the :class:`ScalarField` interface, for tests, examples and ground truth."""

from __future__ import annotations

import torch

from .siren import ScalarField


class SphereSDF(ScalarField):
    """Signed distance to a sphere: |x - c| - r."""

    def __init__(self, radius: float = 0.5, center=(0.0, 0.0, 0.0)):
        super().__init__()
        self.radius = float(radius)
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32))

    def forward(self, x):
        return (x - self.center.to(x.dtype)).norm(dim=-1) - self.radius


class TorusSDF(ScalarField):
    """Signed distance to a torus around the z axis with radii R (tube centre) and r (tube)."""

    def __init__(self, R: float = 0.5, r: float = 0.2):
        super().__init__()
        self.R, self.r = float(R), float(r)

    def forward(self, x):
        q = torch.stack([torch.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2 + 1e-18) - self.R, x[:, 2]], dim=-1)
        return q.norm(dim=-1) - self.r


class CylinderSDF(ScalarField):
    """Signed distance to a finite cylinder around the z axis, radius r, z in [z0, z1]."""

    def __init__(self, radius: float = 0.4, z0: float = -0.8, z1: float = 0.8):
        super().__init__()
        self.radius, self.z0, self.z1 = float(radius), float(z0), float(z1)

    def forward(self, x):
        dr = torch.sqrt(x[:, 0] ** 2 + x[:, 1] ** 2 + 1e-18) - self.radius
        zc, zh = 0.5 * (self.z0 + self.z1), 0.5 * (self.z1 - self.z0)
        dz = (x[:, 2] - zc).abs() - zh
        outside = torch.stack([dr.clamp_min(0), dz.clamp_min(0)], -1).norm(dim=-1)
        return outside + torch.minimum(torch.maximum(dr, dz), torch.zeros_like(dr))


class LinearField(ScalarField):
    """g(x) = a . x + b (a planar guidance field: g = z for a = (0, 0, 1))."""

    def __init__(self, a=(0.0, 0.0, 1.0), b: float = 0.0):
        super().__init__()
        self.register_buffer("a", torch.tensor(a, dtype=torch.float32))
        self.b = float(b)

    def forward(self, x):
        return x @ self.a.to(x.dtype) + self.b


class RadialField(ScalarField):
    """g(x) = |x - c| (a radial guidance field)."""

    def __init__(self, center=(0.0, 0.0, 0.0)):
        super().__init__()
        self.register_buffer("center", torch.tensor(center, dtype=torch.float32))

    def forward(self, x):
        return (x - self.center.to(x.dtype)).norm(dim=-1)


class QuadraticField(ScalarField):
    """f(x) = x^T A x / 2 + b . x + c (constant Hessian A)."""

    def __init__(self, A, b=(0.0, 0.0, 0.0), c: float = 0.0):
        super().__init__()
        self.register_buffer("A", torch.as_tensor(A, dtype=torch.float32))
        self.register_buffer("b", torch.as_tensor(b, dtype=torch.float32))
        self.c = float(c)

    def forward(self, x):
        A, b = self.A.to(x.dtype), self.b.to(x.dtype)
        return 0.5 * ((x @ A) * x).sum(-1) + x @ b + self.c
