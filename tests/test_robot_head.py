"""Head geometry in the tool frame (consumed by the motion stage's collision checks)."""

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from inf3dp_ros.robot.description import FLANGE_Z_MM, NOZZLE_MESH, get_robot
from inf3dp_ros.robot.head import HeadConfig, head_parts, head_points


def test_head_points_basic_shape_and_tip():
    P = head_points()
    assert P.dtype == np.float64 and P.ndim == 2 and P.shape[1] == 3
    assert np.isfinite(P).all()
    # the nozzle tip is at the origin, the head goes along +z
    assert np.linalg.norm(P, axis=1).min() < 0.5
    assert P[:, 2].min() > -1e-6
    # a fresh copy each time (callers may modify it)
    P[0] = 1e9
    assert head_points()[0, 0] != 1e9


def test_nozzle_samples_lie_on_and_cover_the_mesh():
    mesh = trimesh.load(NOZZLE_MESH, force="mesh")
    cfg = HeadConfig(include_links=False, spacing_mm=3.0, interior_below_mm=0.0)  # the surface samples
    P = head_points(cfg)
    import igl

    d2, _, _ = igl.point_mesh_squared_distance(P, np.asarray(mesh.vertices, float), np.asarray(mesh.faces))
    assert np.sqrt(d2).max() < 1e-3
    q, _ = trimesh.sample.sample_surface(mesh, 5000, seed=3)
    gap, _ = cKDTree(P).query(q)
    assert gap.max() < cfg.spacing_mm  # no hole wider than the spacing
    assert len(head_points(HeadConfig(include_links=False, spacing_mm=6.0, interior_below_mm=0.0))) < len(P)


def test_links_placed_by_the_mount():
    spec = get_robot("ur5e")
    parts = head_parts(HeadConfig())
    assert set(parts) == {"nozzle", "adapter", "wrist_3_link", "wrist_2_link"}
    fl = parts["wrist_3_link"]
    assert fl[:, 2].min() == pytest.approx(FLANGE_Z_MM, abs=1e-6)
    assert np.hypot(fl[:, 0], fl[:, 1]).max() == pytest.approx(31.5, abs=1e-6)
    w2 = parts["wrist_2_link"]
    rho = np.hypot(w2[:, 0], w2[:, 1])
    assert rho.max() == pytest.approx(45.0, abs=1e-6)  # coaxial with tool +z
    # the housing ends at the wrist-2 axis (d6 behind the flange) plus its radius
    assert w2[:, 2].max() == pytest.approx(FLANGE_Z_MM + 1e3 * spec.d[5] + 45.0, abs=1e-6)
    assert w2[:, 2].min() >= FLANGE_Z_MM - 1e-6  # nothing of the arm below the flange
    ad = parts["adapter"]
    assert ad[:, 2].min() == pytest.approx(127.0) and ad[:, 2].max() == pytest.approx(FLANGE_Z_MM)


def test_extra_links_and_bad_names():
    spec = get_robot("ur5e")
    base = head_points()
    more = head_parts(HeadConfig(extra_links=("wrist_1_link",)))
    w1 = more["wrist_1_link"]
    rho = np.hypot(w1[:, 0], w1[:, 1])
    assert rho.max() == pytest.approx(1e3 * spec.d[4] + 45.0, rel=1e-3)
    assert abs(w1[:, 2].mean() - (FLANGE_Z_MM + 1e3 * spec.d[5])) < 1.0
    assert sum(len(v) for v in more.values()) > len(base)
    with pytest.raises(ValueError, match="unknown extra link"):
        head_points(HeadConfig(extra_links=("forearm_link",)))
    with pytest.raises(ValueError, match="spacing"):
        head_points(HeadConfig(spacing_mm=0.0))
    # other robots use their own dimensions
    ur10 = head_parts(HeadConfig(robot="ur10"))["wrist_2_link"]
    assert ur10[:, 2].max() == pytest.approx(FLANGE_Z_MM + 1e3 * get_robot("ur10").d[5] + 48.0, abs=1e-6)


def test_head_config_for_plan_reads_the_feedback(tmp_path):
    from inf3dp_ros.plan import PartTransform, Plan
    from inf3dp_ros.robot.head import head_config_for_plan

    plan = Plan.create(tmp_path / "p", "x", PartTransform(1.0, (0, 0, 0)), 10.0, "mesh")
    assert head_config_for_plan(plan).extra_links == ()
    plan.meta["robot_feedback"] = {"head_extra_links": ["wrist_1_link", "forearm_link"]}
    cfg = head_config_for_plan(plan, HeadConfig(spacing_mm=5.0))
    assert cfg.extra_links == ("wrist_1_link",) and cfg.spacing_mm == 5.0
    assert len(head_points(cfg)) > len(head_points(HeadConfig(spacing_mm=5.0)))


def test_motion_head_with_a_finer_tip_zone():
    from inf3dp_ros.motion.head import load_head_points

    a, _ = load_head_points(3.0, True, ())
    b, src = load_head_points(3.0, True, (), tip_spacing_mm=1.5, tip_zone_mm=25.0)
    assert "1.5 mm" in src
    # above the zone nothing changes; below it the samples are about four times as dense
    assert np.array_equal(np.sort(a[a[:, 2] >= 25.0], axis=0), np.sort(b[b[:, 2] >= 25.0], axis=0))
    assert (b[:, 2] < 25.0).sum() > 2 * (a[:, 2] < 25.0).sum()
    # the coarse samples of the zone are replaced, not kept beside the fine ones
    fine = head_parts(HeadConfig(spacing_mm=1.5, include_links=False))["nozzle"]
    assert (b[:, 2] < 25.0).sum() == (fine[:, 2] < 25.0).sum() + (a[:, 2] < 25.0).sum() - sum(
        head_parts(HeadConfig(spacing_mm=3.0, include_links=False))["nozzle"][:, 2] < 25.0)


def test_motion_head_with_a_finer_band():
    """The nozzle's samples in a band of tool z are replaced by finer ones; nothing changes outside it, and
    with a finer tip zone too the band starts where the zone ends."""
    from inf3dp_ros.motion.head import load_head_points

    a, _ = load_head_points(3.0, True, ())
    b, src = load_head_points(3.0, True, (), band_spacing_mm=1.5, band_mm=(24.0, 32.0))
    assert "24-32 mm every 1.5 mm" in src
    out_a = a[(a[:, 2] < 24.0) | (a[:, 2] >= 32.0)]
    out_b = b[(b[:, 2] < 24.0) | (b[:, 2] >= 32.0)]
    assert np.array_equal(np.sort(out_a, axis=0), np.sort(out_b, axis=0))
    fine = head_parts(HeadConfig(spacing_mm=1.5, include_links=False))["nozzle"]
    in_band = lambda p: (p[:, 2] >= 24.0) & (p[:, 2] < 32.0)  # noqa: E731
    assert in_band(b).sum() == in_band(fine).sum() > 3 * in_band(a).sum()
    c, src = load_head_points(3.0, True, (), tip_spacing_mm=1.5, tip_zone_mm=28.0, band_spacing_mm=1.5)
    assert "28-32 mm" in src and ((c[:, 2] >= 28.0) & (c[:, 2] < 32.0)).sum() == (
        (fine[:, 2] >= 28.0) & (fine[:, 2] < 32.0)).sum()


def test_interior_lattice_of_analytic_solids():
    """Lattice points inside a box are exactly those of the analytic box; inside a (faceted) sphere, every
    point is within the sphere and every point well inside it is found; ``z_below`` cuts the lattice."""
    from inf3dp_ros.robot.head import interior_lattice

    box = trimesh.creation.box(extents=(10.0, 6.0, 8.0))
    P = interior_lattice(box.vertices, box.faces, 1.0)
    assert len(P) == 10 * 6 * 8  # cells centred on half-integer offsets
    assert (np.abs(P) < [5, 3, 4]).all()
    assert len(interior_lattice(box.vertices, box.faces, 1.0, z_below=0.0)) == 10 * 6 * 4
    sph = trimesh.creation.icosphere(subdivisions=4, radius=10.0)
    s = 0.7
    P = interior_lattice(sph.vertices, sph.faces, s)
    assert (np.linalg.norm(P, axis=1) < 10.0).all()
    lo = sph.vertices.min(0)
    ax = [np.arange(lo[i] + 0.5 * s, 10.0, s) for i in range(3)]
    G = np.stack(np.meshgrid(*ax, indexing="ij"), -1).reshape(-1, 3)
    deep = np.linalg.norm(G, axis=1) < 9.9  # the facets lie within 0.04 mm of the sphere
    assert deep.sum() <= len(P) <= (np.linalg.norm(G, axis=1) < 10.0).sum()


def test_an_open_nozzle_mesh_has_no_interior(tmp_path):
    box = trimesh.creation.box(extents=(10.0, 6.0, 8.0))
    path = tmp_path / "open.ply"
    trimesh.Trimesh(box.vertices, box.faces[:-2]).export(path)
    with pytest.raises(ValueError, match="not closed"):
        head_points(HeadConfig(nozzle_mesh=str(path), include_links=False))
    assert len(head_points(HeadConfig(nozzle_mesh=str(path), include_links=False, interior_below_mm=0.0))) > 0


def test_nozzle_interior_samples():
    """The nozzle's samples fill its solid below ``interior_below_mm`` (0: surface only)."""
    mesh = trimesh.load(NOZZLE_MESH, force="mesh")
    surf = head_parts(HeadConfig(include_links=False, spacing_mm=1.5, interior_below_mm=0.0))["nozzle"]
    full = head_parts(HeadConfig(include_links=False, spacing_mm=1.5))["nozzle"]
    extra = len(full) - len(surf)
    inner = full[len(surf):]
    assert extra > 0 and (inner[:, 2] < 25.0).all()
    import igl

    V, F = np.asarray(mesh.vertices, float), np.asarray(mesh.faces)
    assert (igl.winding_number(V, F, inner) > 0.99).all()  # all of them inside the closed mesh
    # as many as the solid's volume below 25 mm (Monte Carlo, by winding numbers) has lattice cells
    lo, hi = V.min(0), np.minimum(V.max(0), [np.inf, np.inf, 25.0])
    x = np.random.default_rng(0).uniform(lo, hi, (40000, 3))
    vol = np.prod(hi - lo) * (igl.winding_number(V, F, x) > 0.5).mean()
    assert extra * 1.5**3 == pytest.approx(vol, rel=0.1)
