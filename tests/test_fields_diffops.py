"""Differential operators against analytic fields."""

import math

import pytest
import torch

from inf3dp_ros.fields import diffops
from inf3dp_ros.fields.analytic import QuadraticField, SphereSDF, TorusSDF


@pytest.fixture(autouse=True)
def _float64():
    """Analytic checks in double precision; restore the default so other test modules are unaffected."""
    old = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    yield
    torch.set_default_dtype(old)


def _pts(n=200, seed=0, lo=-1.0, hi=1.0):
    g = torch.Generator().manual_seed(seed)
    return (torch.rand(n, 3, generator=g, dtype=torch.float64) * (hi - lo) + lo).requires_grad_(True)


def test_gradient_hessian_laplacian_of_sphere_sdf():
    f = SphereSDF(0.5)
    x = _pts()
    r = x.norm(dim=-1, keepdim=True)
    y = f(x)
    g = diffops.gradient(y, x)
    assert torch.allclose(g, x / r, atol=1e-10)
    H = diffops.hessian(y, x)
    eye = torch.eye(3, dtype=x.dtype)
    H_exact = (eye[None] - (x / r)[:, :, None] * (x / r)[:, None, :]) / r[:, :, None]
    assert torch.allclose(H, H_exact, atol=1e-8)
    lap = diffops.laplacian(y, x)
    assert torch.allclose(lap, 2.0 / r[:, 0], atol=1e-8)


def test_quadratic_field_operators():
    A = torch.tensor([[2.0, 0.5, 0.0], [0.5, -1.0, 0.3], [0.0, 0.3, 4.0]], dtype=torch.float64)
    b = torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64)
    f = QuadraticField(A.float(), b.float())
    f.A.data, f.b.data = A, b
    x = _pts(seed=1)
    y = f(x)
    assert torch.allclose(diffops.gradient(y, x), x @ A + b, atol=1e-12)
    assert torch.allclose(diffops.hessian(y, x), A.expand(len(x), 3, 3), atol=1e-12)
    assert torch.allclose(diffops.laplacian(y, x), torch.full((len(x),), float(A.trace()), dtype=x.dtype))


def test_vector_laplacian_is_componentwise():
    # v(x) = (x^2 y, sin z, x y z): Laplacians (2y, -sin z, 0) -- the authors' code returned only d/dx0 terms.
    x = _pts(seed=2)
    v = torch.stack([x[:, 0] ** 2 * x[:, 1], torch.sin(x[:, 2]), x[:, 0] * x[:, 1] * x[:, 2]], dim=1)
    vl = diffops.vector_laplacian(v, x)
    exact = torch.stack([2 * x[:, 1], -torch.sin(x[:, 2]), torch.zeros_like(x[:, 0])], dim=1)
    assert torch.allclose(vl, exact, atol=1e-10)


def test_divergence_and_jacobian():
    x = _pts(seed=3)
    v = torch.stack([x[:, 0] * x[:, 1], x[:, 1] ** 3, torch.exp(x[:, 2])], dim=1)
    div = diffops.divergence(v, x)
    assert torch.allclose(div, x[:, 1] + 3 * x[:, 1] ** 2 + torch.exp(x[:, 2]), atol=1e-10)
    J = diffops.jacobian(v, x)
    assert torch.allclose(J[:, 0, 1], x[:, 0]) and torch.allclose(J[:, 1, 1], 3 * x[:, 1] ** 2)
    assert torch.allclose(J[:, 2, 0], torch.zeros_like(x[:, 0]))


def test_tangent_projection():
    g = torch.Generator().manual_seed(4)
    v = torch.randn(100, 3, generator=g, dtype=torch.float64)
    n = torch.randn(100, 3, generator=g, dtype=torch.float64) * 3.0  # not unit
    p = diffops.tangent_projection(v, n)
    nh = n / n.norm(dim=-1, keepdim=True)
    assert torch.allclose((p * nh).sum(-1), torch.zeros(100, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(diffops.tangent_projection(p, n), p, atol=1e-12)  # idempotent
    assert torch.allclose(p + (v * nh).sum(-1, keepdim=True) * nh, v, atol=1e-12)


def test_principal_directions_sphere_and_torus():
    # sphere of radius 0.5: both curvatures 1/0.5 = 2
    f = SphereSDF(0.5)
    x = _pts(seed=5)
    x = (x / x.norm(dim=-1, keepdim=True) * 0.5).detach().requires_grad_(True)
    y = f(x)
    k1, k2, d1, d2 = diffops.principal_directions(diffops.gradient(y, x), diffops.hessian(y, x))
    assert torch.allclose(k1, torch.full_like(k1, 2.0), atol=1e-6)
    assert torch.allclose(k2, torch.full_like(k2, 2.0), atol=1e-6)
    # torus (R=0.5, r=0.2) on the outer equator: k_max = 1/r = 5 along the tube's circle (z), k_min =
    # 1/(R+r) around the axis, direction tangent to the big circle
    t = TorusSDF(0.5, 0.2)
    ang = torch.linspace(0, 2 * math.pi, 50, dtype=torch.float64)
    x = torch.stack([0.7 * torch.cos(ang), 0.7 * torch.sin(ang), torch.zeros_like(ang)], 1).requires_grad_(True)
    y = t(x)
    k1, k2, d1, d2 = diffops.principal_directions(diffops.gradient(y, x), diffops.hessian(y, x))
    assert torch.allclose(k2, torch.full_like(k2, 5.0), atol=1e-5)
    assert torch.allclose(k1, torch.full_like(k1, 1 / 0.7), atol=1e-5)
    tangent = torch.stack([-torch.sin(ang), torch.cos(ang), torch.zeros_like(ang)], 1)
    assert torch.allclose((d1 * tangent).sum(-1).abs(), torch.ones_like(ang), atol=1e-6)
    assert torch.allclose(d2[:, 2].abs(), torch.ones_like(ang), atol=1e-6)


def test_scalar_field_helpers_match_diffops():
    f = TorusSDF(0.5, 0.2)
    x = _pts(seed=6).detach()
    v, g = f.value_and_grad(x)
    xr = x.clone().requires_grad_(True)
    assert torch.allclose(g, diffops.gradient(f(xr), xr), atol=1e-12)
    H = f.hessian(x)
    assert torch.allclose(H, diffops.hessian(f(xr), xr), atol=1e-10)
    assert torch.allclose(H, H.transpose(1, 2), atol=1e-10)
