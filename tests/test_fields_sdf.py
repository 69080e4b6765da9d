"""SDF training recovers analytic SDFs; the part loader rejects bad input clearly."""

import numpy as np
import pytest
import torch
import trimesh

from inf3dp_ros.errors import InputError
from inf3dp_ros.fields.config import SDFConfig
from inf3dp_ros.fields.sdf import evaluate, exact_signed_distance, point_cloud_signed_distance, train_sdf
from inf3dp_ros.fields.siren import SirenConfig
from inf3dp_ros.geometry import PartConfig, load_part


def _small_cfg(steps=400):
    return SDFConfig(net=SirenConfig(width=64, depth=3), steps=steps, surface_batch=2000, space_batch=2000,
                     pool_surface=20_000, pool_space=20_000, lr=1e-3)


def _fit_and_compare(tmp_path, mesh, analytic, name):
    f = tmp_path / f"{name}.obj"
    mesh.export(f)
    part = load_part(f, PartConfig(height_mm=100.0))
    field, hist = train_sdf(part, _small_cfg(), torch.device("cpu"))
    assert hist["total"][-1] < 0.2 * hist["total"][0]
    rng = np.random.default_rng(3)
    # compare in the part frame (mm) against the analytic SDF of the scaled shape, near the surface
    q_n = rng.uniform(-0.9, 0.9, size=(4000, 3))
    q_mm = part.transform.to_mm(q_n)
    exact = analytic(q_mm)
    near = np.abs(exact) < 10.0
    phi_mm = evaluate(field, q_n) * part.transform.scale_mm
    err = np.abs(phi_mm - exact)[near]
    assert np.median(err) < 1.0, np.median(err)  # mm, on a 100 mm part after a few seconds of training
    assert np.mean(np.sign(phi_mm[np.abs(exact) > 3]) == np.sign(exact[np.abs(exact) > 3])) > 0.995
    return part, field


def test_sdf_training_recovers_sphere(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    # scaled to 100 mm height, bottom at z=0: centre (0, 0, 50) mm, radius 50 mm
    _fit_and_compare(tmp_path, sphere, lambda p: np.linalg.norm(p - [0, 0, 50.0], axis=1) - 50.0, "sphere")


def test_sdf_training_recovers_torus(tmp_path):
    torus = trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=64, minor_sections=32)
    # height 0.8 -> 100 mm: scale 125; R = 125 mm, r = 50 mm, centre z = 50 mm
    def sd(p):
        q = np.stack([np.hypot(p[:, 0], p[:, 1]) - 125.0, p[:, 2] - 50.0], 1)
        return np.linalg.norm(q, axis=1) - 50.0

    _fit_and_compare(tmp_path, torus, sd, "torus")


def test_point_cloud_signed_distance_of_a_sphere_scan():
    """Oriented points on a unit sphere: near it the distance to the tangent discs is the distance to the
    sphere within a small fraction of the point spacing (about 0.03 here); the winding number gives the sign."""
    rng = np.random.default_rng(0)
    p = rng.normal(size=(20_000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    q = rng.uniform(-1.5, 1.5, (20_000, 3))
    d = point_cloud_signed_distance(p, p.copy(), q)
    exact = np.linalg.norm(q, axis=1) - 1.0
    near = np.abs(exact) < 0.05
    assert np.abs(d - exact)[near].mean() < 2e-3 and np.abs(d - exact).max() < 0.03
    assert np.all(np.sign(d[np.abs(exact) > 0.02]) == np.sign(exact[np.abs(exact) > 0.02]))
    flipped = point_cloud_signed_distance(p, -p, q)  # consistently inward normals: the same inside
    assert np.all(np.sign(flipped[np.abs(exact) > 0.02]) == np.sign(exact[np.abs(exact) > 0.02]))


def test_scan_supervised_sdf_training_recovers_a_sphere(tmp_path):
    """A point cloud with normals trains through the scan recipe (tangent-disc distances, winding-number
    sign): the points lie on φ = 0 and the centre is inside."""
    from dataclasses import replace

    from inf3dp_ros.fields.config import FieldsConfig

    rng = np.random.default_rng(1)
    p = rng.normal(size=(8000, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    f = tmp_path / "sphere.xyz"
    np.savetxt(f, np.hstack([p, p]))
    part = load_part(f, PartConfig(height_mm=100.0))
    cfg = replace(FieldsConfig().sdf_scan, net=SirenConfig(width=64, depth=3), steps=400, surface_batch=2000,
                  space_batch=2000, pool_surface=20_000, pool_space=20_000)
    field, _ = train_sdf(part, cfg, torch.device("cpu"))
    s = part.transform.scale_mm
    on = np.abs(evaluate(field, part.transform.to_normalized(part.points_mm))) * s
    assert on.mean() < 0.5, on.mean()  # mm, on a 100 mm sphere
    c = part.transform.to_normalized(np.array([[0.0, 0.0, 50.0], [0.0, 0.0, 80.0], [0.0, 0.0, 110.0]]))
    phi = evaluate(field, c) * s
    assert phi[0] < -30.0 and phi[1] == pytest.approx(-20.0, abs=2.0) and phi[2] > 5.0  # deep inside: coarser


def test_unsupervised_sdf_without_gradient_terms_is_refused():
    from dataclasses import replace

    from inf3dp_ros.fields.config import FieldsConfig

    cfg = FieldsConfig()
    cfg.sdf_scan = replace(cfg.sdf_scan, supervised=False)
    with pytest.raises(InputError, match="sdf_scan.supervised = false needs a gradient term"):
        cfg.validate()
    cfg.sdf_scan = replace(cfg.sdf_scan, w_normal=100.0, w_eikonal=50.0)
    cfg.validate()
    from inf3dp_ros.fields.config import preset

    preset("paper").validate()


def test_exact_signed_distance_open_mesh_sign(models_dir):
    part = load_part(f"{models_dir}/stanford-bunny.obj", PartConfig(150, "y"))
    c = part.transform.to_normalized(np.array([[0.0, 0.0, 40.0], [0.0, 0.0, 400.0]]))
    d = exact_signed_distance(part.vertices_n(), part.faces, c)
    assert d[0] < 0 < d[1]  # inside the body despite the open base; far above is outside


def test_part_placement_and_transform(models_dir):
    part = load_part(f"{models_dir}/cow.obj", PartConfig(80.0, "y"))
    lo, hi = part.bounds_mm()
    assert abs(lo[2]) < 1e-9 and abs(hi[2] - 80.0) < 1e-9
    assert np.allclose(0.5 * (lo[:2] + hi[:2]), 0, atol=1e-9)
    n = part.vertices_n()
    assert np.abs(n).max() <= 0.9 + 1e-9
    assert np.allclose(part.transform.to_mm(n), part.vertices_mm)


def test_point_cloud_normals_are_normalised(models_dir):
    part = load_part(f"{models_dir}/bunny_scan.xyz", PartConfig(150.0, "z"))
    assert part.kind == "points" and len(part.points_mm) == 16018
    assert np.allclose(np.linalg.norm(part.normals, axis=1), 1.0)


@pytest.mark.parametrize("content,suffix,msg", [
    (None, ".obj", "no such file"),
    ("", ".obj", "empty"),
    ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", ".obj", "degenerate"),
    ("v 0 0 0\nv 1 0 0\nv 0 nan 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n", ".obj", "NaN"),
    ("garbage that is not a mesh", ".obj", "no triangles|cannot read"),
    ("0 0 0 1 0 0\n1 0 0 nan 0 0\n", ".xyz", "NaN"),
    ("0 0 0\n1 1 1\n", ".xyz", "6 columns"),
    ("0 0 0 1 0 0\n1 0 0 0 0 0\n0 1 0 1 0 0\n0 0 1 1 0 0\n", ".xyz", "zero normal"),
    ("solid", ".step", "unsupported"),
])
def test_loader_errors(tmp_path, content, suffix, msg):
    f = tmp_path / f"model{suffix}"
    if content is not None:
        f.write_text(content)
    with pytest.raises(InputError, match=msg):
        load_part(f, PartConfig(100.0))


def test_loader_rejects_bad_height(models_dir):
    with pytest.raises(InputError, match="height"):
        load_part(f"{models_dir}/cow.obj", PartConfig(-5.0))
    with pytest.raises(InputError, match="height"):
        load_part(f"{models_dir}/cow.obj", PartConfig(float("nan")))


def test_unreadable_file(tmp_path):
    import os

    f = tmp_path / "locked.obj"
    f.write_text("v 0 0 0\n")
    os.chmod(f, 0)
    if os.access(f, os.R_OK):  # running as root: permissions are not enforced
        pytest.skip("cannot make a file unreadable as root")
    with pytest.raises(InputError, match="cannot open"):
        load_part(f, PartConfig(100.0))


def test_directory_is_not_a_model(tmp_path):
    d = tmp_path / "dir.obj"
    d.mkdir()
    with pytest.raises(InputError, match="not a regular file"):
        load_part(d, PartConfig(100.0))
