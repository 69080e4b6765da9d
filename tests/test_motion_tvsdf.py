"""Time-varying SDF against a brute-force reference, and the exact collision check."""

import numpy as np
import pytest
import torch

from inf3dp_ros.motion.config import MotionConfig
from inf3dp_ros.motion.partition import decompose
from inf3dp_ros.motion.pipeline import MotionInputs, MotionProblem
from inf3dp_ros.motion.quat import matrix_to_quat
from inf3dp_ros.motion.synthetic import TRANSFORM, box_head, cylinder_print, two_branch_print
from inf3dp_ros.motion.tvsdf import exact_check, tv_sdf

CFG = MotionConfig(seq_width=64, seq_steps=300, warmup_steps=0, pictures=False)


def _problem(sdf, g, wp):
    return MotionProblem(MotionInputs(sdf, g, TRANSFORM, wp, head_points_mm=box_head(), head_source="box"),
                         CFG).setup()


def _tv(pb, seq, lab, i, X):
    lp = torch.full((len(X),), int(lab[i]))
    gp = torch.full((len(X),), float(pb.gp[i]))
    with torch.no_grad():
        return tv_sdf(torch.as_tensor(X, dtype=torch.float32), lp, gp, pb.grid, seq).numpy()


def _analytic(sdf, X):
    with torch.no_grad():
        return sdf(torch.as_tensor(TRANSFORM.to_normalized(X), dtype=torch.float32)).double().numpy() * 50.0


@pytest.fixture(scope="module")
def cylinder():
    sdf, g, wp = cylinder_print(radius_mm=12.0, height_mm=30.0)
    pb = _problem(sdf, g, wp)
    seq, lab = pb.sequence_for(decompose(pb.graph, (), pb.base), "partition")
    return sdf, wp, pb, seq, lab


def test_cylinder_bottom_up_sign_and_distance(cylinder):
    sdf, wp, pb, seq, lab = cylinder
    assert seq.n_regions == 1
    rng = np.random.default_rng(1)
    X = rng.uniform([-16, -16, -3], [16, 16, 34], size=(40000, 3))
    # printed material is the part grown by half the bead width (the shell beads are centred on the surface)
    delta = seq.material_offset_mm
    assert delta == pytest.approx(0.5 * float(np.median(wp["width"])))
    phi = _analytic(sdf, X) - delta
    for zp in (5.5, 17.5, 29.5):
        i = int(np.flatnonzero(np.isclose(wp["position"][:, 2], zp))[0])
        zc = float(TRANSFORM.to_mm(np.array([[0, 0, pb.gp[i]]]))[0, 2])  # the waypoint's level
        assert abs(zc - zp) < 1e-3
        ref_in = ((phi < 0) & (X[:, 2] < zc)) | (X[:, 2] < 0)
        clear = (np.abs(phi) > 0.75) & (np.abs(X[:, 2] - zc) > 0.75) & (np.abs(X[:, 2]) > 0.1)
        phiT = _tv(pb, seq, lab, i, X)
        assert np.array_equal(phiT[clear] < 0, ref_in[clear])
        # magnitude: exact distance to the printed solid's boundary inside it
        inside = ref_in & clear & (X[:, 2] > 0)
        ref_d = np.minimum(-phi[inside], zc - X[inside, 2])
        err = np.abs(-phiT[inside] - ref_d)
        # deep inside, phi comes from the 2h coarse grid: up to ~h/2 off on the medial axis
        assert np.median(err) < 0.05 and np.percentile(err, 99) < 0.5 and err.max() < 1.5


def test_two_branches_sign(cylinder):
    sdf, g, wp = two_branch_print(gap_mm=20.0, radius_mm=5.0, base_mm=6.0, height_mm=40.0)
    pb = _problem(sdf, g, wp)
    dec = decompose(pb.graph, (), pb.base)
    assert dec.n_regions == 2  # base+first branch climbs in one region, the other branch is the second
    seq, lab = pb.sequence_for(dec, "partition")
    P = wp["position"]
    upper = P[:, 2] > 6.0
    first_x = np.sign(P[upper & (lab == 0), 0].mean())
    assert np.all(np.sign(P[upper & (lab == 1), 0]) == -first_x)
    rng = np.random.default_rng(2)
    X = rng.uniform([-18, -8, -2], [18, 8, 44], size=(60000, 3))
    phi = _analytic(sdf, X)
    in_first = np.sign(X[:, 0]) == first_x
    for branch, zp in ((0, 20.5), (1, 20.5), (1, 35.5)):  # a waypoint of the first / second branch
        cand = np.flatnonzero(np.isclose(P[:, 2], zp) & (lab == branch))
        i = int(cand[0])
        if branch == 0:  # base and first branch up to zp; second branch not started
            ref = (phi < 0) & ((X[:, 2] < 6.0) | (in_first & (X[:, 2] < zp)))
        else:  # base, the whole first branch, second branch up to zp
            ref = (phi < 0) & ((X[:, 2] < 6.0) | in_first | (X[:, 2] < zp))
        ref |= X[:, 2] < 0
        clear = (np.abs(phi) > 0.75) & (np.abs(X[:, 2] - zp) > 0.75) & (np.abs(X[:, 2] - 6.0) > 0.75)
        clear &= np.abs(X[:, 2]) > 0.1
        phiT = _tv(pb, seq, lab, i, X)
        bad = (phiT[clear] < 0) != ref[clear]
        assert bad.sum() == 0, f"branch {branch} z {zp}: {bad.sum()} sign errors"


def test_head_in_printed_material_detected_above_layer_not(cylinder):
    sdf, wp, pb, seq, lab = cylinder
    P = wp["position"]
    i = int(np.flatnonzero(np.isclose(P[:, 2], 15.5) & (wp["kind"] == 0))[0])
    down = np.diag([1.0, -1.0, -1.0])  # LPD = -z: the head dives into the printed part
    inward = -P[i, :2] / np.linalg.norm(P[i, :2])
    zc = np.array([inward[0], inward[1], 0.0])  # LPD horizontal into the part
    xc = np.array([0.0, 0.0, 1.0])
    into = np.stack([xc, np.cross(zc, xc), zc], 1)
    Rs = [np.eye(3), down, into]
    Q = torch.as_tensor(matrix_to_quat(np.stack(Rs)), dtype=torch.float32)
    idx = np.array([i, i, i])
    Tp = torch.as_tensor(seq.T(pb.gp[idx], lab[idx]), dtype=torch.float64)
    r = exact_check(torch.as_tensor(P[idx], dtype=torch.float32), Q, Tp, torch.as_tensor(lab[idx]),
                    torch.as_tensor(pb.gp[idx], dtype=torch.float32), pb.grid, seq, pb.head)
    # vertical head: inside the part's volume but above the current layer -> free
    assert r.collides.tolist() == [False, True, True]
    assert r.platform.tolist() == [False, True, False]  # the 60 mm head pointing down also reaches z < 0
    # the same vertical head at the first layer, tilted 80 degrees, goes below the platform
    j = int(np.flatnonzero(np.isclose(P[:, 2], 0.5) & (wp["kind"] == 0))[0])
    a = np.radians(80)
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    Q2 = torch.as_tensor(matrix_to_quat(np.stack([np.eye(3), tilt])), dtype=torch.float32)
    idx = np.array([j, j])
    Tp = torch.as_tensor(seq.T(pb.gp[idx], lab[idx]), dtype=torch.float64)
    r2 = exact_check(torch.as_tensor(P[idx], dtype=torch.float32), Q2, Tp, torch.as_tensor(lab[idx]),
                     torch.as_tensor(pb.gp[idx], dtype=torch.float32), pb.grid, seq, pb.head)
    assert r2.collides.tolist() == [False, True] and r2.platform.tolist() == [False, True]


def test_exact_check_matches_brute_force(cylinder):
    """The culled check agrees with testing every head point of every waypoint one by one."""
    sdf, wp, pb, seq, lab = cylinder
    rng = np.random.default_rng(3)
    idx = rng.choice(len(wp["position"]), 300, replace=False)
    ang = np.radians(rng.uniform(0, 75, len(idx)))
    az = rng.uniform(0, 2 * np.pi, len(idx))
    d = np.stack([np.sin(ang) * np.cos(az), np.sin(ang) * np.sin(az), np.cos(ang)], 1)
    from inf3dp_ros.motion.quat import frames_from_directions

    R = frames_from_directions(d)
    Q = torch.as_tensor(matrix_to_quat(R), dtype=torch.float32)
    P = wp["position"][idx]
    Tp = torch.as_tensor(seq.T(pb.gp[idx], lab[idx]), dtype=torch.float64)
    r = exact_check(torch.as_tensor(P, dtype=torch.float32), Q, Tp, torch.as_tensor(lab[idx]),
                    torch.as_tensor(pb.gp[idx], dtype=torch.float32), pb.grid, seq, pb.head, chunk=64)
    H = pb.head.all_points()
    ref = np.zeros(len(idx), dtype=bool)
    for k in range(len(idx)):
        X = torch.as_tensor(H @ R[k].T + P[k], dtype=torch.float32)
        lp = torch.full((len(X),), int(lab[idx[k]]))
        gp = torch.full((len(X),), float(np.float32(pb.gp[idx[k]])))
        with torch.no_grad():
            ref[k] = bool((tv_sdf(X, lp, gp, pb.grid, seq) < 0).any())
    assert r.collides.any() and (~r.collides).any()
    assert np.array_equal(r.collides, ref)
