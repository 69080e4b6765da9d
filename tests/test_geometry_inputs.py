"""Inputs as users have them: several bodies, holes, non-manifold edges, handles, UV seams, inverted faces,
scans with noisy normals. Each loads into one closed, outward-oriented solid or is refused with a message
(and a non-zero exit on the command line). Models are made here with trimesh, small and exact."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from inf3dp_ros.cli import main
from inf3dp_ros.errors import InputError
from inf3dp_ros.geometry.part import PartConfig, load_part


def _solid(part):
    return trimesh.Trimesh(part.vertices_mm, part.faces, process=False)


def _inside(part, q) -> np.ndarray:
    import igl

    w = igl.fast_winding_number(part.vertices_mm.astype(np.float64), part.faces.astype(np.int64),
                                np.asarray(q, dtype=np.float64).reshape(-1, 3))
    return np.asarray(w) > 0.5


def _assert_closed_outwards(part):
    m = _solid(part)
    assert m.is_watertight and m.is_winding_consistent
    assert m.volume > 0
    return m


def _write(tmp_path: Path, name: str, *meshes) -> Path:
    f = tmp_path / name
    trimesh.util.concatenate(list(meshes)).export(f) if len(meshes) > 1 else meshes[0].export(f)
    return f


def test_torus_genus_one_loads_as_it_is(tmp_path):
    torus = trimesh.creation.torus(major_radius=20.0, minor_radius=6.0, major_sections=48, minor_sections=24)
    part = load_part(_write(tmp_path, "torus.obj", torus), PartConfig(height_mm=40.0))
    m = _assert_closed_outwards(part)
    assert m.euler_number == 0  # genus 1 kept: the hole is not closed
    s = 40.0 / 12.0  # the torus is 12 units tall
    assert m.volume == pytest.approx(torus.volume * s ** 3, rel=1e-6)
    assert part.notes == []


def test_ring_with_a_through_hole(tmp_path):
    ring = trimesh.creation.annulus(r_min=8.0, r_max=15.0, height=10.0, sections=64)
    part = load_part(_write(tmp_path, "ring.stl", ring), PartConfig(height_mm=20.0))
    m = _assert_closed_outwards(part)
    assert m.euler_number == 0
    # STL repeats every corner: merged by position, the ring is one body again
    assert any("merged" in n for n in part.notes)
    # the centre of the hole is outside the solid
    c = part.vertices_mm.mean(0)
    assert not _inside(part, c)[0]


def test_two_separate_boxes_refused_with_their_sizes(tmp_path, capsys):
    a = trimesh.creation.box((10, 10, 10))
    b = trimesh.creation.box((4, 4, 4))
    b.apply_translation((30, 0, 0))
    f = _write(tmp_path, "two.obj", a, b)
    with pytest.raises(InputError, match="2 separate bodies") as e:
        load_part(f)
    msg = str(e.value)
    assert "extent 10 x 10 x 10" in msg and "extent 4 x 4 x 4" in msg and "94.0% of the volume" in msg
    assert main(["fields", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "2 separate bodies" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def test_overlapping_bodies_join_into_their_union(tmp_path):
    a = trimesh.creation.box((10, 10, 10))
    b = trimesh.creation.box((10, 10, 10))
    b.apply_translation((5, 0, 0))
    part = load_part(_write(tmp_path, "overlap.obj", a, b), PartConfig(height_mm=10.0))
    assert any("joined 2 bodies" in n for n in part.notes)
    # no surface is left inside the union: every triangle's centre lies on the union's boundary
    c = part.vertices_mm[part.faces].mean(1)
    lo, hi = part.vertices_mm.min(0), part.vertices_mm.max(0)
    assert np.allclose(hi - lo, (15.0, 10.0, 10.0))
    on_box = np.isclose(c, lo, atol=1e-6) | np.isclose(c, hi, atol=1e-6)
    assert on_box.any(1).all()


def test_cavity_inside_a_body_stays_a_cavity(tmp_path):
    outer = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=4.0)
    cavity = trimesh.Trimesh(inner.vertices, inner.faces[:, ::-1])  # faces pointing into the hollow
    part = load_part(_write(tmp_path, "hollow.obj", outer, cavity), PartConfig(height_mm=20.0))
    m = _solid(part)
    assert m.volume == pytest.approx(outer.volume - inner.volume, rel=1e-6)
    assert not _inside(part, part.vertices_mm.mean(0))[0]  # the centre is in the cavity
    # an outward body inside is a solid enclosed in solid (an eyeball in a head): the union is the outer body
    solid = load_part(_write(tmp_path, "eye.obj", outer, inner), PartConfig(height_mm=20.0))
    assert _solid(solid).volume == pytest.approx(outer.volume, rel=1e-6)
    assert any("enclosed in another solid" in n for n in solid.notes)


def test_partly_overlapping_bodies_join(tmp_path):
    box = trimesh.creation.box((20, 20, 20))
    ball = trimesh.creation.icosphere(subdivisions=3, radius=6.0)
    ball.apply_translation((10.0, 3.0, 2.0))  # pokes out of the box's +x face
    part = load_part(_write(tmp_path, "knob.obj", box, ball), PartConfig(height_mm=20.0))
    assert any("joined 2 bodies" in n for n in part.notes)
    # the half of the ball inside the box is gone: no triangle centre lies inside the box
    c = part.vertices_mm[part.faces].mean(1)
    lo = part.vertices_mm.min(0)
    inside_box = np.all((c > lo + 1e-6) & (c < lo + 20.0 - 1e-6), axis=1)
    assert not inside_box.any()
    assert np.ptp(part.vertices_mm, axis=0)[0] == pytest.approx(26.0, rel=1e-3)


def test_speck_of_scan_debris_removed_with_a_note(tmp_path):
    body = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    speck = trimesh.creation.box((0.2, 0.2, 0.2))
    speck.apply_translation((30, 0, 0))
    part = load_part(_write(tmp_path, "debris.obj", body, speck), PartConfig(height_mm=20.0))
    _assert_closed_outwards(part)
    assert any("speck" in n for n in part.notes)
    assert np.ptp(part.vertices_mm, axis=0).max() == pytest.approx(20.0, rel=1e-3)


def test_hole_closed(tmp_path):
    box = trimesh.creation.box((10, 10, 10))
    top = np.flatnonzero(box.face_normals[:, 2] > 0.9)
    open_box = trimesh.Trimesh(box.vertices, np.delete(box.faces, top, axis=0), process=False)
    assert not open_box.is_watertight
    part = load_part(_write(tmp_path, "open.obj", open_box), PartConfig(height_mm=10.0))
    m = _assert_closed_outwards(part)
    assert m.volume == pytest.approx(1000.0, rel=1e-6)
    assert any("closed 1 hole" in n for n in part.notes)


def test_open_surface_refused(tmp_path, capsys):
    tube = trimesh.creation.cylinder(radius=10.0, height=4.0, sections=32)
    side = np.abs(tube.face_normals[:, 2]) < 0.5
    sheet = trimesh.Trimesh(tube.vertices, tube.faces[side], process=False)
    f = _write(tmp_path, "tube.obj", sheet)
    with pytest.raises(InputError, match=r"open surface, not a solid: closing its 2 hole\(s\)"):
        load_part(f)
    assert main(["fields", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "open surface" in capsys.readouterr().err


def test_non_manifold_edge_refused(tmp_path):
    box = trimesh.creation.box((10, 10, 10))
    e = box.edges_unique[0]
    fin_tip = 3.0 * box.vertices[e].mean(0)  # a fin standing out from the box on one of its edges
    v = np.vstack([box.vertices, fin_tip])
    f = np.vstack([box.faces, [e[0], e[1], len(v) - 1]])
    fin = tmp_path / "fin.obj"
    trimesh.Trimesh(v, f, process=False).export(fin)
    with pytest.raises(InputError, match="not manifold: 1 edges are shared by more than two triangles"):
        load_part(fin)


def test_inverted_faces_turned_outwards(tmp_path):
    box = trimesh.creation.box((10, 20, 30))
    inv = trimesh.Trimesh(box.vertices, box.faces[:, ::-1], process=False)
    assert inv.volume < 0
    part = load_part(_write(tmp_path, "inverted.obj", inv), PartConfig(height_mm=30.0))
    _assert_closed_outwards(part)
    assert any("outwards" in n for n in part.notes)


CUBE_WITH_UV = """# a cube unwrapped into 6 UV islands: each corner appears under 3 texture coordinates
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 0 0 1
v 1 0 1
v 1 1 1
v 0 1 1
""" + "".join(f"vt {u} {w}\n" for u, w in [(i / 6, 0) for i in range(7)] + [(i / 6, 1) for i in range(7)]) + """
f 1/1 3/9 2/2
f 1/1 4/8 3/9
f 5/2 6/3 7/10
f 5/2 7/10 8/9
f 1/3 2/4 6/11
f 1/3 6/11 5/10
f 2/4 3/5 7/12
f 2/4 7/12 6/11
f 3/5 4/6 8/13
f 3/5 8/13 7/12
f 4/6 1/7 5/14
f 4/6 5/14 8/13
"""


def test_uv_seams_merged_before_the_watertight_check(tmp_path):
    f = tmp_path / "cube_uv.obj"
    f.write_text(CUBE_WITH_UV)
    raw = trimesh.load(f, force="mesh", process=False)
    assert len(raw.vertices) > 8 and not raw.is_watertight  # split along the seams, as trimesh reads it
    part = load_part(f, PartConfig(height_mm=10.0))
    m = _assert_closed_outwards(part)
    assert len(part.vertices_mm) == 8
    assert m.volume == pytest.approx(1000.0, rel=1e-6)


def _sphere_scan(n=2000, seed=0):
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return rng, p * 10.0, p.copy()


def test_scan_with_noisy_flipped_non_unit_normals(tmp_path):
    rng, p, n = _sphere_scan()
    noisy = n + 0.15 * rng.normal(size=n.shape)
    flip = rng.random(len(n)) < 0.1
    noisy[flip] *= -1
    noisy *= rng.uniform(0.2, 5.0, size=(len(n), 1))
    f = tmp_path / "scan.xyz"
    np.savetxt(f, np.hstack([p, noisy]))
    part = load_part(f, PartConfig(height_mm=20.0))
    assert np.allclose(np.linalg.norm(part.normals, axis=1), 1.0)
    out = (part.normals * (part.points_mm - part.points_mm.mean(0))).sum(1)
    assert (out > 0).mean() > 0.99
    assert any("flipped" in x for x in part.notes) and any("normalised" in x for x in part.notes)


def test_scan_with_inward_normals_turned_around(tmp_path):
    _, p, n = _sphere_scan()
    f = tmp_path / "inward.xyz"
    np.savetxt(f, np.hstack([p, -n]))
    part = load_part(f, PartConfig(height_mm=20.0))
    assert ((part.normals * part.points_mm - part.normals * part.points_mm.mean(0)).sum(1) > 0).all()
    assert any("turned every normal around" in x for x in part.notes)


def test_scan_zero_normals_refused_with_a_count(tmp_path, capsys):
    _, p, n = _sphere_scan(200)
    n[:7] = 0.0
    f = tmp_path / "zero.xyz"
    np.savetxt(f, np.hstack([p, n]))
    with pytest.raises(InputError, match="7 of 200 points have a zero normal"):
        load_part(f)
    assert main(["fields", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    assert "7 of 200 points have a zero normal" in capsys.readouterr().err
