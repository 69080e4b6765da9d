"""Shell waypoints snapped onto the input mesh (toolpath/snap.py): on the mesh, on their layer, spacing kept,
holes left alone."""

import numpy as np
import pytest
import trimesh

from inf3dp_ros.fields.analytic import LinearField, SphereSDF
from inf3dp_ros.plan import PartTransform
from inf3dp_ros.toolpath import ToolpathConfig, generate_toolpath
from inf3dp_ros.toolpath.snap import MeshSurface

SCALE = 50.0
TR = PartTransform(scale_mm=SCALE, center_mm=(0.0, 0.0, 25.0))
R_N = 0.5  # sphere radius, normalised (25 mm)


def _sphere_mesh(open_cap: bool = False) -> MeshSurface:
    m = trimesh.creation.icosphere(subdivisions=5, radius=R_N * SCALE)
    V = m.vertices + np.array(TR.center_mm)
    F = m.faces
    if open_cap:  # a hole around the top: the faces above z = centre + 0.8 r removed
        keep = V[F].mean(axis=1)[:, 2] < TR.center_mm[2] + 0.8 * R_N * SCALE
        F = F[keep]
    return MeshSurface(V, F)


def _cfg(**kw):
    base = dict(spacing_mm=1.0, layer_height_mm=1.5, grid_resolution=48, infill=False, pictures=False)
    base.update(kw)
    return ToolpathConfig(**base)


@pytest.fixture(scope="module")
def biased():
    """The fields' sphere is 0.3 mm larger than the mesh: without the snap the shell is 0.3 mm off."""
    sdf = SphereSDF(R_N + 0.3 / SCALE)
    g = LinearField((0, 0, 1))
    mesh = _sphere_mesh()
    off = generate_toolpath(sdf, g, [], TR, _cfg(snap_to_mesh=False), mesh=mesh)
    on = generate_toolpath(sdf, g, [], TR, _cfg(), mesh=mesh)
    return mesh, off, on


def test_snap_puts_shell_on_the_mesh_and_the_layer(biased):
    mesh, off, on = biased
    d_off = mesh.closest(off.position)[0]
    d_on = mesh.closest(on.position)[0]
    assert np.median(d_off) > 0.25  # the bias shows without the snap
    # every waypoint where the layer crosses the surface (not near the poles, where g = z is tangent)
    nz = np.abs(on.position[:, 2] - TR.center_mm[2]) / (R_N * SCALE)
    crossing = nz < 0.9
    assert on.metrics["snapped_to_mesh"] >= crossing.sum()
    assert d_on[crossing].max() < 1e-5  # mm
    # still on the layer: g = z is the layer's iso-value (normalised) at every snapped waypoint
    z_n = TR.to_normalized(on.position)[:, 2]
    assert np.abs(z_n - on.g).max() < 1e-5
    # the move stays in the layer (z fixed), so it is the horizontal gap between the two spheres:
    # 0.3 mm at the equator, more towards the poles (and the facets' sag inside the sphere)
    assert 0.29 < on.metrics["snap_move_mean_mm"] < 0.6


def test_snap_keeps_the_spacing(biased):
    _, off, on = biased
    ok = []
    for tp in (off, on):
        d = np.linalg.norm(np.diff(tp.position, axis=0), axis=1)[~tp.travel_before[1:]]
        ok.append((np.abs(d - 1.0) <= 0.05).mean())
    assert ok[1] >= ok[0] - 0.005 and ok[1] > 0.95
    # the snap moves each waypoint within the plane normal to its curve: the curve's arc-length
    # positions are kept (a 0.3 mm larger circle has 1.2 % longer spacings at r = 25 mm, no more)
    d_on = np.linalg.norm(np.diff(on.position, axis=0), axis=1)[~on.travel_before[1:]]
    d_off = np.linalg.norm(np.diff(off.position, axis=0), axis=1)[~off.travel_before[1:]]
    assert abs(np.median(d_on) / np.median(d_off) - 1) < 0.02


def test_snap_leaves_holes_and_far_points_alone():
    sdf = SphereSDF(R_N)
    g = LinearField((0, 0, 1))
    mesh = _sphere_mesh(open_cap=True)
    tp = generate_toolpath(sdf, g, [], TR, _cfg(), mesh=mesh)
    top = TR.center_mm[2] + 0.8 * R_N * SCALE
    d = mesh.closest(tp.position)[0]
    above = tp.position[:, 2] > top + 1.0  # over the hole: its closest mesh point is on the rim
    assert above.any()
    assert (d[above] > 0.5).all()  # not pulled onto the rim
    # exactly on the sphere field there (unchanged waypoints)
    r = np.linalg.norm(tp.position[above] - np.array(TR.center_mm), axis=1)
    assert np.abs(r - R_N * SCALE).max() < 1e-3
    # a mesh 2 mm smaller than the fields: the moves exceed snap_max_move_mm and nothing moves
    small = MeshSurface(mesh.V * 0 + (mesh.V - np.array(TR.center_mm)) * (1 - 2.0 / 25.0) + np.array(TR.center_mm),
                        mesh.F)
    tp2 = generate_toolpath(sdf, g, [], TR, _cfg(snap_max_move_mm=1.0), mesh=small)
    assert tp2.metrics["snapped_to_mesh"] == 0
