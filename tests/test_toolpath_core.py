"""Toolpath stage on analytic fields, where the exact curves are known."""

import numpy as np
import pytest
import torch

from inf3dp_ros.errors import InputError
from inf3dp_ros.fields.analytic import CylinderSDF, LinearField, QuadraticField, RadialField, SphereSDF
from inf3dp_ros.fields.siren import ScalarField
from inf3dp_ros.plan import PartTransform
from inf3dp_ros.toolpath import ToolpathConfig, generate_toolpath
from inf3dp_ros.toolpath.grid import Grid, Segments, chain_segments, marching_cubes
from inf3dp_ros.toolpath.project import project
from inf3dp_ros.toolpath.resample import resample

SCALE = 50.0
TR = PartTransform(scale_mm=SCALE, center_mm=(0.0, 0.0, 25.0))


class TwoSpheres(ScalarField):
    """Union of two disjoint spheres of different heights (the lower top is a local max of g = z)."""

    def __init__(self):
        super().__init__()
        # g range [-0.4, 0.4]; with 3 mm layers (13 layers) the lower top z = 0.3015 sits 0.4 of a
        # layer above the top of the nearest regular bead
        self.a = SphereSDF(0.35, (-0.45, 0.0, -0.0485))
        self.b = SphereSDF(0.40, (0.45, 0.0, 0.0))

    def forward(self, x):
        return torch.minimum(self.a(x), self.b(x))


def _cfg(**kw):
    base = dict(spacing_mm=1.0, layer_height_mm=1.0, grid_resolution=48, infill=False, pictures=False)
    base.update(kw)
    return ToolpathConfig(**base)


@pytest.fixture(scope="module")
def sphere_tp():
    return generate_toolpath(SphereSDF(0.5), LinearField((0, 0, 1)), [], TR, _cfg())


def _curve_slices(tp):
    starts = np.nonzero(tp.travel_before)[0]
    return [slice(a, b) for a, b in zip(starts, list(starts[1:]) + [len(tp)])]


def test_sphere_shell_on_both_surfaces(sphere_tp):
    tp = sphere_tp
    p = TR.to_normalized(tp.position)
    assert len(tp) > 1000 and (tp.kind == 0).all()
    assert np.abs(np.linalg.norm(p, axis=1) - 0.5).max() < 1e-6  # on φ = 0
    assert np.abs(p[:, 2] - tp.g).max() < 1e-6  # on g = u
    assert tp.residual.max() < 1e-6
    # one loop per layer, each layer at its own iso-value, layers printed in increasing g
    assert tp.metrics["shell_curves"] == tp.metrics["layers"]
    assert np.all(np.diff(tp.g) >= 0)
    assert np.all(np.diff(tp.layer) >= 0)


def test_sphere_spacing_uniform_and_counts(sphere_tp):
    tp = sphere_tp
    within = []
    for sl in _curve_slices(tp):
        P = tp.position[sl]
        d = np.linalg.norm(np.diff(P, axis=0), axis=1)
        assert np.allclose(P[0], P[-1])  # closed loop printed back to its start
        assert np.abs(d / d.mean() - 1).max() <= ToolpathConfig().spacing_tolerance  # uniform along the curve
        # count matches the exact circle length
        u = tp.g[sl.start]
        L = 2 * np.pi * np.sqrt(0.25 - u * u) * SCALE
        n = len(d)
        assert n == max(3, int(np.rint(L / 1.0))) or abs(L / n / 1.0 - 1) <= 0.02
        within.append(np.abs(d / 1.0 - 1) <= 0.05)
    within = np.concatenate(within)
    assert within.mean() >= 0.99
    assert tp.metrics["spacing_within_5pct_of_target"] >= 0.99


def test_sphere_ordering_direction_and_seams(sphere_tp):
    tp = sphere_tp
    p = TR.to_normalized(tp.position)
    # travel moves exactly at curve starts
    assert tp.travel_before[0]
    assert tp.travel_before.sum() == tp.metrics["curves"]
    assert np.all(np.diff(tp.curve)[~tp.travel_before[1:]] == 0)
    # direction = ∇g / ‖∇g‖ = +z, normal = outward radial
    assert np.abs(tp.direction - [0, 0, 1]).max() < 1e-6
    assert np.abs(tp.normal - p / np.linalg.norm(p, axis=1, keepdims=True)).max() < 1e-3
    # counter-clockwise about ∇g: the tangent follows ∇g × n
    t_exact = np.cross(tp.direction, tp.normal)
    t_exact /= np.linalg.norm(t_exact, axis=1, keepdims=True)
    ccw = np.einsum("ij,ij->i", tp.tangent, t_exact)
    assert (ccw > 0.99).mean() > 0.999
    # seams aligned: every loop starts at (nearly) the same azimuth as the previous one
    starts = np.nonzero(tp.travel_before)[0]
    az = np.arctan2(p[starts, 1], p[starts, 0])
    jump = np.abs(np.angle(np.exp(1j * np.diff(az))))
    r = np.hypot(p[starts, 0], p[starts, 1]) * SCALE
    assert np.all(jump * r[1:] < 2.0)  # less than 2 mm of arc between consecutive seams
    # bead height = Δu / ‖∇g‖ (‖∇g‖ = 1): the layer step in mm
    assert np.allclose(tp.height, tp.metrics["layer_step_g"] * SCALE)


def test_cylinder_radial_guidance_and_base():
    """Cylinder standing on its base with a radial g: shell curves are circles on the side wall and
    arcs on the flat top/bottom; curves touching the base rim must not break anything."""
    sdf, g = CylinderSDF(0.4, -0.5, 0.5), RadialField((0.0, 0.0, -1.2))
    tp = generate_toolpath(sdf, g, [], TR, _cfg(grid_resolution=48, layer_height_mm=1.5))
    p = TR.to_normalized(tp.position)
    with torch.no_grad():
        phi = sdf(torch.as_tensor(p)).numpy()
        gv = g(torch.as_tensor(p)).numpy()
    assert len(tp) > 500
    assert np.abs(phi).max() < 1e-6 and np.abs(gv - tp.g).max() < 1e-6
    side = np.abs(np.hypot(p[:, 0], p[:, 1]) - 0.4) < 1e-6
    # on the side wall the exact curve is z = c_z + sqrt(u² - R²)
    z_exact = -1.2 + np.sqrt(tp.g[side] ** 2 - 0.16)
    assert np.abs(p[side, 2] - z_exact).max() < 1e-6
    assert side.mean() > 0.5
    assert tp.metrics["spacing_within_5pct_of_target"] >= 0.95


def test_infill_lines_clipped_and_exact():
    sdf, g = SphereSDF(0.5), LinearField((0, 0, 1))
    psi = [LinearField((1, 0, 0)), LinearField((0, 1, 0))]
    cfg = _cfg(infill=True, layer_height_mm=2.0, bead_width_mm=1.0, infill_spacing_mm=2.0, grid_resolution=48)
    tp = generate_toolpath(sdf, g, psi, TR, cfg)
    p = TR.to_normalized(tp.position)
    inf = tp.kind == 1
    assert inf.sum() > 1000 and (~inf).sum() > 500
    inset = cfg.infill_inset / SCALE
    r = np.linalg.norm(p[inf], axis=1)
    assert r.max() < 0.5 - inset + 1e-6  # inside, off the shell bead
    assert np.abs(p[inf, 2] - tp.g[inf]).max() < 1e-6
    for sl in _curve_slices(tp):
        if tp.kind[sl.start] != 1:
            continue
        P = p[sl]
        lay = tp.layer[sl.start]
        # alternate fields per layer: lines along y (ψ = x) on even layers, along x on odd layers
        const = P[:, 0] if lay % 2 == 0 else P[:, 1]
        assert np.ptp(const) < 1e-6
        # line positions on the ψ grid (v + 0.5) Δv, Δv = infill spacing in normalised units
        k = const[0] / (2.0 / SCALE) - 0.5
        assert abs(k - np.rint(k)) < 1e-4
        # both ends on the inset surface φ = -inset
        assert abs(np.linalg.norm(P[0]) - (0.5 - inset)) < 1e-6
        assert abs(np.linalg.norm(P[-1]) - (0.5 - inset)) < 1e-6
    np.testing.assert_allclose(tp.width[inf], 1.0, rtol=1e-6)  # sparse infill: nominal bead width
    # infill comes after the shell within a layer
    for L in np.unique(tp.layer)[:5]:
        rows = np.nonzero(tp.layer == L)[0]
        k = tp.kind[rows]
        assert np.all(np.diff(k) >= 0)


def test_singular_cap_gets_local_layer():
    g = LinearField((0, 0, 1))
    tp = generate_toolpath(TwoSpheres(), g, [], TR, _cfg(layer_height_mm=3.0, grid_resolution=64))
    assert tp.metrics["singular_clusters"] >= 3
    m = tp.metrics
    p = TR.to_normalized(tp.position)
    assert m["inserted_singular_levels"] == 1
    du = m["layer_step_g"]
    # the local level lies in the cap of the lower sphere only, above its highest regular layer
    extra = [L for L in np.unique(tp.layer) if tp.levels[L] > 0.3015 - 0.5 * du and tp.levels[L] < 0.3015]
    assert len(extra) == 1
    rows = tp.layer == extra[0]
    assert np.all(p[rows, 0] < 0)
    # its bead height is the cap thickness (between a quarter and half a layer): nothing collapses
    assert 0.25 * du * SCALE <= tp.height[rows].min() <= 0.5 * du * SCALE
    assert tp.height.min() >= 0.25 * du * SCALE - 1e-9
    # the cap of the lower sphere is covered to within half a layer + a quarter
    top_a = p[p[:, 0] < 0][:, 2].max()
    assert 0.3015 - top_a < 0.5 * du
    assert np.abs(np.linalg.norm(p - np.where(p[:, :1] < 0, [-0.45, 0, -0.0485], [0.45, 0, 0]), axis=1)
                  - np.where(p[:, 0] < 0, 0.35, 0.40)).max() < 1e-6


def test_degenerate_levels_no_crash():
    sdf, g = SphereSDF(0.5), LinearField((0, 0, 1))
    # tangential contact at the top, a level above the part, a tiny loop, a regular level
    levels = np.array([0.5, 0.7, 0.49999, 0.0])
    tp = generate_toolpath(sdf, g, [], TR, _cfg(), levels=levels)
    assert set(np.round(tp.g, 6)) == {0.0}
    assert tp.metrics["curves"] == 1
    # no intersection at all
    with pytest.raises(InputError, match="no toolpath"):
        generate_toolpath(sdf, g, [], TR, _cfg(), levels=np.array([0.8, 0.9]))


def test_bad_fields_refused():
    g = LinearField((0, 0, 1))
    with pytest.raises(InputError, match="no interior"):
        generate_toolpath(SphereSDF(0.3, (5.0, 5.0, 5.0)), g, [], TR, _cfg())
    with pytest.raises(InputError, match="constant"):
        generate_toolpath(SphereSDF(0.5), LinearField((0, 0, 0), 0.3), [], TR, _cfg())
    with pytest.raises(InputError, match="spacing_mm"):
        generate_toolpath(SphereSDF(0.5), g, [], TR, _cfg(spacing_mm=-1.0))


def test_too_many_waypoints_refused_up_front():
    with pytest.raises(InputError, match=r"about [\d,]+ waypoints.*max_waypoints = 1,000"):
        generate_toolpath(SphereSDF(0.5), LinearField((0, 0, 1)), [], TR, _cfg(max_waypoints=1000))


def test_projection_converges_fast_and_survives_parallel_gradients():
    sdf, g = SphereSDF(0.5), LinearField((0, 0, 1))
    rng = np.random.default_rng(1)
    x0 = rng.normal(size=(2000, 3))
    x0 = 0.5 * x0 / np.linalg.norm(x0, axis=1, keepdims=True) + 0.01 * rng.normal(size=(2000, 3))
    x0 = x0[np.abs(x0[:, 2]) < 0.4]  # candidates within a few grid cells of their curve
    u = np.round(x0[:, 2], 2)
    r = project([g, sdf], np.column_stack([u, np.zeros(len(u))]), x0, dtype=torch.float64,
                device=torch.device("cpu"), tol=1e-10)
    assert r.converged.all() and r.iterations.max() <= 10
    assert np.abs(np.linalg.norm(r.x, axis=1) - 0.5).max() < 1e-9
    assert np.abs(r.x[:, 2] - u).max() < 1e-9
    # closest point: the projection keeps the azimuth of the start point
    dphi = np.arctan2(r.x[:, 1], r.x[:, 0]) - np.arctan2(x0[:, 1], x0[:, 0])
    assert np.abs(np.angle(np.exp(1j * dphi))).max() < 1e-6
    # starting from approximate gradients (a neighbour's, here the exact ones rotated by ~3 degrees):
    # the same points, as accurately
    Jx = r.grads + 0.05 * rng.normal(size=r.grads.shape) * np.linalg.norm(r.grads, axis=2, keepdims=True)
    rj = project([g, sdf], np.column_stack([u, np.zeros(len(u))]), x0, dtype=torch.float64,
                 device=torch.device("cpu"), tol=1e-10, J0=Jx)
    assert rj.converged.all()
    assert np.abs(np.linalg.norm(rj.x, axis=1) - 0.5).max() < 1e-9 and np.abs(rj.x[:, 2] - u).max() < 1e-9
    # convergence is declared on the constraints: along the curve the point may differ by the first
    # step's error (1e-5 of the cube is 1e-3 mm on a 150 mm part, far below the spacing tolerance)
    assert np.abs(rj.x - r.x).max() < 1e-5
    # tangential contact (∇g ∥ ∇φ at the pole): finite result, no NaN
    r2 = project([g, sdf], np.array([[0.5, 0.0]]), np.array([[0.0, 0.0, 0.49]]), dtype=torch.float64,
                 device=torch.device("cpu"), max_iter=10)
    assert np.isfinite(r2.x).all()


def test_resample_uniform_and_chain_orientation():
    t = np.linspace(0, 2 * np.pi, 37)[:-1] ** 1.3 / (2 * np.pi) ** 0.3  # uneven parameter
    P = np.column_stack([np.cos(t), np.sin(t), np.zeros_like(t)])
    out, off, exact = resample(P, np.array([0, len(P)]), np.array([True]), 0.1)
    d = np.linalg.norm(np.diff(np.vstack([out, out[:1]]), axis=0), axis=1)
    assert off[-1] == len(out) and np.abs(d / d.mean() - 1).max() < 0.05 and not exact[0]
    # open lines: a long one uniformly, short ones exactly Δl apart with the remainder at the end
    lines = [np.array([[0, 0, 0], [L, 0, 0]], float) for L in (2.35, 0.7, 3.02, 30.4)]
    out, off, exact = resample(np.concatenate(lines), np.array([0, 2, 4, 6, 8]), np.zeros(4, bool), 1.0)
    segs = [np.diff(out[a:b, 0]) for a, b in zip(off[:-1], off[1:])]
    np.testing.assert_allclose(segs[0], [1, 1, 0.35])
    np.testing.assert_allclose(segs[1], [0.7])
    np.testing.assert_allclose(segs[2], [1, 1, 1.02])
    np.testing.assert_allclose(segs[3], np.full(30, 30.4 / 30))
    assert exact.tolist() == [True, True, True, False]
    # a loop given as shuffled oriented segments chains back in order and is closed
    n = 10
    perm = np.random.default_rng(0).permutation(n)
    seg = Segments(np.arange(n)[:, None] * np.ones(3), np.zeros(n, np.int64), np.zeros(n, bool),
                   perm, (perm + 1) % n, np.zeros(n, np.int64))
    pl = chain_segments(seg)
    assert pl.count == 1 and pl.closed[0]
    seq = pl.points[:, 0].astype(int)
    assert np.all((np.diff(seq) % n) == 1)


@pytest.mark.parametrize("masked", [False, True])
def test_marching_cubes_faces_point_to_increasing_values(masked):
    """Every face's counter-clockwise normal points up the volume's gradient (the contouring's curve
    direction depends on it), with and without a mask, for a field rising along a tilted axis."""
    grid = Grid(np.full(3, -1.0), 2.0 / 15, (16, 16, 16))
    p = grid.points()
    a = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    vol = (p @ a + 0.2 * np.sin(3 * p[:, 0])).reshape(grid.shape)
    mask = (p[:, 2] > -0.5).reshape(grid.shape) if masked else None
    v, f = marching_cubes(vol, 0.1, grid, mask=mask)
    assert len(f) > 50
    c = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    cen = v[f].mean(axis=1)
    grad = a[None, :] + np.column_stack([0.6 * np.cos(3 * cen[:, 0]), np.zeros(len(cen)), np.zeros(len(cen))])
    assert ((c * grad).sum(axis=1) > 0).all()


def test_cancel_stops_the_stage():
    from inf3dp_ros.errors import Cancelled
    from inf3dp_ros.progress import Progress

    class CancelOnProjection(Progress):
        def on_event(self, kind, stage, done, total, info):
            if stage.endswith("projection"):
                self.cancel()

    with pytest.raises(Cancelled):
        generate_toolpath(SphereSDF(0.5), LinearField((0, 0, 1)), [], TR, _cfg(), progress=CancelOnProjection())


def test_fast_siren_matches_scalar_field():
    from inf3dp_ros.fields.siren import Siren, SirenConfig
    from inf3dp_ros.toolpath.grid import FastSiren, prepare_field

    torch.manual_seed(0)
    f = ScalarField(Siren(SirenConfig(width=32, depth=4)))
    fast = prepare_field(f, torch.float64, torch.device("cpu"))
    assert isinstance(fast, FastSiren)
    x = torch.rand(500, 3, dtype=torch.float64) * 2 - 1
    v0, g0 = f.double().value_and_grad(x)
    v1, g1 = fast.value_and_grad(x)
    assert torch.allclose(v0, v1, atol=1e-12) and torch.allclose(g0, g1, atol=1e-10)
    assert torch.allclose(fast(x), v0, atol=1e-12)
    # analytic fields are copied as they are
    assert not isinstance(prepare_field(SphereSDF(0.5), torch.float64, torch.device("cpu")), FastSiren)


def test_groups_refined_in_parallel_threads_give_the_sequential_toolpath():
    sdf, g = SphereSDF(0.5), LinearField((0, 0, 1))
    psi = [LinearField((1, 0, 0)), LinearField((0, 1, 0))]
    cfg = _cfg(infill=True, layer_height_mm=2.0, infill_spacing_mm=2.0, grid_resolution=40)
    n = torch.get_num_threads()
    try:
        torch.set_num_threads(1)  # one group after the other
        seq = generate_toolpath(sdf, g, psi, TR, cfg)
        torch.set_num_threads(2)  # the shell and the two infill groups in two threads
        par = generate_toolpath(sdf, g, psi, TR, cfg)
        assert torch.get_num_threads() == 2  # restored after the parallel section
    finally:
        torch.set_num_threads(n)
    assert len(seq) == len(par) and (par.kind == 1).sum() > 500
    for k, a in seq.arrays().items():
        np.testing.assert_allclose(getattr(par, k), a, atol=1e-9, rtol=0, err_msg=k)
    assert seq.metrics["projected_points"] == par.metrics["projected_points"]
    # infill normals: ∇φ of the sphere, the radial direction
    p = TR.to_normalized(par.position[par.kind == 1])
    np.testing.assert_allclose(par.normal[par.kind == 1], p / np.linalg.norm(p, axis=1, keepdims=True), atol=1e-9)


def test_fast_siren_gradient_in_chunks():
    from inf3dp_ros.fields.siren import Siren, SirenConfig
    from inf3dp_ros.toolpath.grid import FastSiren

    torch.manual_seed(1)
    fast = FastSiren(Siren(SirenConfig(width=16, depth=3)), torch.float64, torch.device("cpu"))
    x = torch.rand(2500, 3, dtype=torch.float64) * 2 - 1
    v0, g0 = fast.value_and_grad(x)
    fast.GRAD_CHUNK = 1000  # three chunks, the last one partial
    v1, g1 = fast.value_and_grad(x)
    assert v1.shape == (2500,) and g1.shape == (2500, 3)
    assert torch.allclose(v0, v1, atol=1e-13) and torch.allclose(g0, g1, atol=1e-13)


# --------------------------------------------------------------------------------------------------
# adaptive layers
# --------------------------------------------------------------------------------------------------
FAN_K = 1.4
ADAPTIVE_RANGE = (0.6, 1.6)


def _fan():
    """g = z + k·x·z: planes fanning out about x = -1/k; ‖∇g‖ = ‖(k z, 0, 1 + k x)‖ varies by more than 5× on
    the sphere of radius 0.5."""
    A = np.zeros((3, 3))
    A[0, 2] = A[2, 0] = FAN_K
    return QuadraticField(A, (0.0, 0.0, 1.0))


def _fan_grad(p):
    return np.column_stack([FAN_K * p[:, 2], np.zeros(len(p)), 1 + FAN_K * p[:, 0]])


def _fan_cfg(**kw):
    return _cfg(**{"infill": True, "bead_width_mm": 1.0, "infill_spacing_mm": 3.0,
                   "layer_height_range_mm": ADAPTIVE_RANGE, **kw})


@pytest.fixture(scope="module")
def fan_tps():
    psi = [LinearField((1, 0, 0)), LinearField((0, 1, 0))]
    return {ad: generate_toolpath(SphereSDF(0.5), _fan(), psi, TR, _fan_cfg(adaptive_layers=ad))
            for ad in (False, True)}


def _lattice_of(tp, cfg):
    """The lattice index, rank and coordinate c of every waypoint, from the documented rule (not the code's)."""
    m = tp.metrics
    b, d, base = m["adaptive_height_band_mm"][1], m["adaptive_lattice_step_g"], m["adaptive_lattice_base_g"]
    top = cfg.adaptive_max_refine + cfg.adaptive_max_merge
    u = tp.levels[tp.layer]
    i = np.rint((u - base) / d).astype(np.int64)
    assert np.abs(u - base - i * d).max() < 1e-9 * max(1.0, abs(base))  # every level on the lattice
    rank = sum(((i % (1 << t)) == 0).astype(np.int64) for t in range(1, top + 1))
    gn = np.linalg.norm(_fan_grad(TR.to_normalized(tp.position)), axis=1)
    c = np.log2(b * gn / (d * SCALE))
    return i, rank, c, gn, d, top


def test_adaptive_layers_hold_the_height_range(fan_tps):
    off, on = fan_tps[False], fan_tps[True]
    lo, hi = ADAPTIVE_RANGE
    gn = np.linalg.norm(_fan_grad(TR.to_normalized(off.position)), axis=1)
    assert gn.max() / gn.min() > 3
    assert ((off.height >= lo) & (off.height <= hi)).mean() < 0.95  # the regular layers leave the range
    assert on.metrics["inserted_singular_levels"] == 0
    assert (on.height >= lo).all() and (on.height <= hi).all()
    m = on.metrics
    assert m["adaptive_layers"] and not off.metrics["adaptive_layers"]
    assert m["adaptive_refined_fraction"] > 0.05 and m["adaptive_merged_fraction"] > 0.01
    assert m["adaptive_extra_levels"] > 0 and m["adaptive_partial_levels"] > 0
    assert sum(m["height_out_of_range_causes"].values()) == 0
    # both kinds, layer by layer in increasing g
    assert (on.kind == 1).sum() > 1000 and (on.kind == 0).sum() > 1000
    assert np.all(np.diff(on.levels) > 0) and np.all(np.diff(on.layer) >= 0) and np.all(np.diff(on.g) >= 0)
    p = TR.to_normalized(on.position)
    assert np.abs(p[:, 2] + FAN_K * p[:, 0] * p[:, 2] - on.g).max() < 1e-6


def test_adaptive_levels_printed_where_their_rule_says(fan_tps):
    tp = fan_tps[True]
    cfg = _fan_cfg()
    i, rank, c, gn, d, top = _lattice_of(tp, cfg)
    assert len(np.unique(rank)) >= 3  # refined, regular and merged levels
    # level i is printed where c < rank(i) + 1 (up to the linear interpolation of c on the contoured meshes)
    part = rank < top
    assert (c[part] < rank[part] + 1 + 0.02).all()
    assert (c[part] >= rank[part] + 1 - 0.5).any()  # a level stops at its zone's border, not before
    # the bead height is the step to the previous level printed there, i - 2^q, q = min(floor(c), rank)
    q = np.minimum(np.clip(np.floor(c), 0, top), rank)
    expect = 2.0 ** q * d * SCALE / gn
    away = np.abs(c - np.rint(c)) > 0.01  # not on a border, where the floor flips within the gradients' error
    assert away.mean() > 0.9
    np.testing.assert_allclose(tp.height[away], expect[away], rtol=1e-2)
    # ... and that level is printed there: a shell waypoint of it lies just below, on steep walls (off the
    # borders by more than c changes over a layer)
    from scipy.spatial import cKDTree

    p = tp.position
    nrm = TR.to_normalized(p) / 0.5
    sin_t = np.sqrt(np.maximum(1 - np.einsum("ij,ij->i", nrm, _fan_grad(TR.to_normalized(p)) / gn[:, None]) ** 2, 0))
    sh = (tp.kind == 0) & (np.abs(c - np.rint(c)) > 0.05) & (sin_t > 0.7)
    trees = {L: cKDTree(p[(tp.kind == 0) & (tp.layer == L)]) for L in np.unique(tp.layer[tp.kind == 0])}
    index_of = {int(v): L for v, L in zip(i[tp.kind == 0], tp.layer[tp.kind == 0])}
    checked = 0
    for w in np.nonzero(sh)[0]:
        prev = int(i[w] - 2 ** q[w])
        if prev not in index_of:  # below the part's lowest level there
            continue
        dist, _ = trees[index_of[prev]].query(p[w])
        assert dist < 2.0 * tp.height[w] / sin_t[w] + 1.0
        checked += 1
    assert checked > 1000


def test_adaptive_off_is_the_regular_layers(fan_tps):
    off = fan_tps[False]
    psi = [LinearField((1, 0, 0)), LinearField((0, 1, 0))]
    plain = generate_toolpath(SphereSDF(0.5), _fan(), psi, TR, _fan_cfg(layer_height_range_mm=None))
    for k, v in plain.arrays().items():
        assert np.array_equal(v, off.arrays()[k]), k
    du = off.metrics["layer_step_g"]
    np.testing.assert_allclose(np.diff(off.levels), du, rtol=1e-9)
    gn = np.linalg.norm(_fan_grad(TR.to_normalized(off.position)), axis=1)
    np.testing.assert_allclose(off.height, du * SCALE / gn, rtol=1e-2)


def test_contour_level_clip_cuts_each_level_at_its_offset():
    from inf3dp_ros.toolpath.grid import contour_segments

    n = 21
    X, Y = np.meshgrid(np.linspace(0, 1, n), np.linspace(0, 1, n), indexing="ij")
    verts = np.column_stack([X.ravel(), Y.ravel(), np.zeros(n * n)])
    ids = np.arange(n * n).reshape(n, n)
    a, b, c_, d_ = ids[:-1, :-1].ravel(), ids[1:, :-1].ravel(), ids[1:, 1:].ravel(), ids[:-1, 1:].ravel()
    faces = np.concatenate([np.column_stack([a, b, c_]), np.column_stack([a, c_, d_])])
    levels = np.array([0.23, 0.61])
    clip = verts[:, 0] + verts[:, 1] - 1.6  # x + y < 1.6, flagged
    seg = contour_segments(verts, faces, verts[:, 0], levels, clip=clip,
                           level_clip=(verts[:, 1], np.array([0.37, 2.0])))
    used = np.unique(np.concatenate([seg.src, seg.dst]))  # the nodes of the kept segments
    y, lev, flag = seg.node_pos[used, 1], seg.node_level[used], seg.node_clip[used]
    assert np.isclose(y[lev == 0].max(), 0.37) and np.isclose(y[lev == 1].max(), 1.6 - 0.61)
    assert not flag[lev == 0].any()  # level 0 ends at its level clip: not flagged
    assert flag[(lev == 1) & np.isclose(y, 0.99)].all() and flag[lev == 1].sum() == 1  # the clip's end: flagged
    assert np.isclose(y[lev == 0].min(), 0.0) and np.isclose(y[lev == 1].min(), 0.0)
    assert len(chain_segments(seg).offsets) == 3  # one line per level


def test_out_of_range_regions_cluster_the_waypoints():
    from inf3dp_ros.toolpath.pipeline import height_range_metrics

    ax = np.arange(0.0, 101.0, 5.0)
    pos = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), axis=-1).reshape(-1, 3)
    height = np.full(len(pos), 1.0)
    a = np.linalg.norm(pos - [20, 20, 20], axis=1) < 7.5  # a thin patch (19 points)
    b = np.linalg.norm(pos - [80, 70, 60], axis=1) < 6  # a thick one (7 points)
    height[a], height[b] = 0.3, 2.0
    layer = np.rint(pos[:, 2]).astype(int)
    metrics, notes = {}, []
    height_range_metrics(height, layer, (0.625, 1.625), metrics, notes, position=pos)
    reg = metrics["height_out_of_range_regions"]
    assert [r["waypoints"] for r in reg] == [int(a.sum()), int(b.sum())]
    lo, hi = np.array(reg[0]["bbox_mm"])
    np.testing.assert_allclose([lo, hi], [[15, 15, 15], [25, 25, 25]])
    assert reg[1]["layers"] == [int(layer[b].min()), int(layer[b].max())]
