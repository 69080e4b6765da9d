"""The mesh SDF's training data and batches: exact-distance supervision, gradient terms on a subset of the
batch, and residual-driven (importance) sampling."""

import numpy as np
import torch
import trimesh

from inf3dp_ros.fields.config import SDFConfig
from inf3dp_ros.fields.sdf import SDFData, _draw, sdf_loss
from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig
from inf3dp_ros.geometry import PartConfig, load_part


def _sphere_part(tmp_path):
    f = tmp_path / "sphere.obj"
    trimesh.creation.icosphere(subdivisions=5, radius=1.0).export(f)
    return load_part(f, PartConfig(height_mm=100.0))


def _sphere_center_radius_n(part):
    # 100 mm sphere on the platform: centre (0, 0, 50) mm, radius 50 mm, in normalised units
    c = part.transform.to_normalized(np.array([[0.0, 0.0, 50.0]]))[0]
    return c, 50.0 / part.transform.scale_mm


def test_supervision_pool_holds_exact_signed_distances(tmp_path):
    part = _sphere_part(tmp_path)
    cfg = SDFConfig(pool_surface=2000, pool_space=4000, uniform_fraction=0.25)
    data = SDFData.build(part, cfg, np.random.default_rng(0), torch.device("cpu"))
    c, r = _sphere_center_radius_n(part)
    q = data.space_p.numpy().astype(np.float64)
    exact = np.linalg.norm(q - c, axis=1) - r
    d = data.space_d.numpy()
    # the icosphere's faces lie at most r (1 - cos(half the edge angle)) inside the sphere
    assert np.abs(d - exact).max() < 2e-3 * r
    far = np.abs(exact) > 0.01
    assert np.all(np.sign(d[far]) == np.sign(exact[far]))
    # the pool's mix: a quarter uniform in the cube, the rest near the surface
    near = np.abs(exact) < 0.2
    assert 0.7 < near.mean() < 0.9
    # the surface pool lies on the surface with outward unit normals
    s, n = data.surf_p.numpy(), data.surf_n.numpy()
    assert np.abs(np.linalg.norm(s - c, axis=1) - r).max() < 2e-3 * r
    radial = (s - c) / np.linalg.norm(s - c, axis=1, keepdims=True)
    assert (n * radial).sum(1).min() > 0.99


def _sphere_data(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p = 0.5 * p / np.linalg.norm(p, axis=1, keepdims=True)
    q = rng.uniform(-1, 1, size=(n, 3))
    t = lambda a: torch.as_tensor(a, dtype=torch.float32)  # noqa: E731
    return SDFData(t(p), t(2 * p), t(q), t(np.linalg.norm(q, axis=1) - 0.5))


def test_gradient_terms_on_a_subset_leave_the_value_terms_unchanged():
    torch.manual_seed(0)
    field = ScalarField(Siren(SirenConfig(width=32, depth=3)))
    data = _sphere_data()
    base = dict(surface_batch=300, space_batch=300, w_laplacian=0.0, w_normal=10.0, w_eikonal=10.0)
    full = sdf_loss(field, data, SDFConfig(**base, grad_batch=0), 0.5, torch.Generator().manual_seed(1))
    sub = sdf_loss(field, data, SDFConfig(**base, grad_batch=50), 0.5, torch.Generator().manual_seed(1))
    for k in ("surface", "supervised"):  # the same points, every one of them, whether it carries a gradient
        assert torch.allclose(full[k], sub[k], rtol=1e-5, atol=1e-6), k
    for k in ("normal", "eikonal"):
        assert torch.isfinite(sub[k]) and sub[k] > 0
    # the subset's gradient terms are a sample of the full batch's: same order of magnitude
    assert 0.3 < float(sub["eikonal"].detach() / full["eikonal"].detach()) < 3.0
    # and the loss trains: the gradient reaches every weight
    sum(sub.values()).backward()
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in field.parameters())


def test_importance_draws_follow_the_residuals():
    gen = torch.Generator().manual_seed(0)
    err = torch.full((10_000,), 1e-6)
    hard = torch.arange(20)
    err[hard] = 1.0
    idx = _draw(10_000, 1000, err, 0.5, gen, torch.device("cpu"))
    assert len(idx) == 1000
    in_hard = (idx < 20).float()
    assert in_hard[500:].mean() > 0.95  # the importance half goes to the large residuals
    assert in_hard[:500].mean() < 0.05  # the uniform half covers the pool
    assert len(_draw(10_000, 1000, None, 0.5, gen, torch.device("cpu"))) == 1000  # no residuals: uniform


def test_value_terms_only_without_gradient_weights():
    torch.manual_seed(0)
    field = ScalarField(Siren(SirenConfig(width=32, depth=3)))
    data = _sphere_data()
    cfg = SDFConfig(surface_batch=300, space_batch=300, w_laplacian=0.0, w_normal=0.0, w_eikonal=0.0)
    terms = sdf_loss(field, data, cfg, 0.5, torch.Generator().manual_seed(1))
    assert set(terms) == {"surface", "supervised"}
    with_grad = sdf_loss(field, data, SDFConfig(surface_batch=300, space_batch=300, w_laplacian=0.0,
                                                 w_normal=10.0, w_eikonal=10.0), 0.5, torch.Generator().manual_seed(1))
    for k in ("surface", "supervised"):
        assert torch.allclose(terms[k], with_grad[k], rtol=1e-5, atol=1e-6), k


def test_loss_records_the_residuals_it_sees():
    torch.manual_seed(0)
    field = ScalarField(Siren(SirenConfig(width=32, depth=3)))
    data = _sphere_data()
    data.surf_err, data.space_err = torch.ones(len(data.surf_p)), torch.ones(len(data.space_p))
    cfg = SDFConfig(surface_batch=200, space_batch=200, w_laplacian=0.0, importance=0.5, grad_batch=20)
    sdf_loss(field, data, cfg, 0.5, torch.Generator().manual_seed(2))
    seen = data.surf_err < 1.0
    assert 100 < int(seen.sum()) <= 200
    with torch.no_grad():
        phi = field(data.surf_p[seen])
    assert torch.allclose(data.surf_err[seen], phi.abs(), atol=1e-6)
    seen_o = data.space_err < 1.0
    with torch.no_grad():
        res = (field(data.space_p[seen_o]) - data.space_d[seen_o]).abs()
    assert torch.allclose(data.space_err[seen_o], res, atol=1e-6)
