"""UR kinematics: DH vs Pinocchio (generated URDF, example-robot-data), closed-form IK, DLS, path IK, frames."""

import numpy as np
import pytest

from inf3dp_ros.robot.description import MOUNT_MM, ROBOT_DIR, get_robot
from inf3dp_ros.robot.head import HeadConfig, head_parts
from inf3dp_ros.robot.ik import (
    WRAP_JOINTS,
    IKConfig,
    Placement,
    _fit_limits,
    _unwrap_runs,
    evaluate_branch,
    evaluate_branches,
    flange_pose,
    flange_targets,
    mount_m,
    quat_to_rot,
    rot_to_quat,
    solve_path,
)
from inf3dp_ros.robot.kinematics import dh_frames, dls_polish, fk, ik_closed_form, jacobian, pose_error
from inf3dp_ros.robot.model import PinocchioIK, load_model, pin_fk, urdf_text


def _naive_dh(spec, q):
    T = np.eye(4)
    for i in range(6):
        ct, st = np.cos(q[i]), np.sin(q[i])
        ca, sa = np.cos(spec.alpha[i]), np.sin(spec.alpha[i])
        A = np.array([[ct, -st * ca, st * sa, spec.a[i] * ct],
                      [st, ct * ca, -ct * sa, spec.a[i] * st],
                      [0, sa, ca, spec.d[i]],
                      [0, 0, 0, 1.0]])
        T = T @ A
    return T


@pytest.mark.parametrize("robot", ["ur5e", "ur5", "ur10"])
def test_fk_matches_dh_and_pinocchio(robot):
    spec = get_robot(robot)
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (40, 6))
    T = fk(spec, q)
    for i in range(0, 40, 8):
        np.testing.assert_allclose(T[i], _naive_dh(spec, q[i]), atol=1e-12)
    pm = load_model(robot)
    tol = 1e-13 if robot == "ur5e" else 1e-9  # example-robot-data URDF rounds its numbers
    np.testing.assert_allclose(pin_fk(pm, q), T, atol=tol)
    # the nozzle tip frame is the mount
    np.testing.assert_allclose(pin_fk(pm, q[:5], "nozzle_tip"), T[:5] @ mount_m(), atol=max(tol, 1e-12))


def test_generated_urdf_is_current_and_loads_every_collision_element():
    import pinocchio as pin

    spec = get_robot("ur5e")
    text = (ROBOT_DIR / "ur5e_extruder.urdf").read_text()
    assert text == urdf_text(spec)  # regenerate with `python -m inf3dp_ros.robot.model`
    assert "<capsule" not in text
    pm = load_model("ur5e")
    geom = pin.buildGeomFromUrdf(pm.model, str(pm.urdf), pin.COLLISION, package_dirs=[str(ROBOT_DIR)])
    assert geom.ngeoms == text.count("<collision>") > 20
    assert {pm.model.frames[i].name for i in range(pm.model.nframes)} >= {"base_link", "tool0", "nozzle_tip"}


@pytest.mark.parametrize("robot", ["ur5e", "ur10"])
def test_closed_form_ik_round_trip(robot):
    spec = get_robot(robot)
    q = np.random.default_rng(1).uniform(-np.pi, np.pi, (500, 6))
    T = fk(spec, q)
    Q, V = ik_closed_form(spec, T)
    assert V.sum(1).min() >= 1 and V.mean() > 0.75
    Tq = fk(spec, np.nan_to_num(Q.reshape(-1, 6))).reshape(-1, 8, 4, 4)
    dp, dr = pose_error(np.repeat(T[:, None], 8, 1), Tq)
    assert np.max(np.where(V, dp, 0)) < 1e-9 and np.max(np.where(V, dr, 0)) < 1e-9
    # the original configuration is one of the branches (angles modulo 2 pi)
    dq = np.abs((Q - q[:, None] + np.pi) % (2 * np.pi) - np.pi).max(-1)
    assert np.all(np.nanmin(np.where(V, dq, 9), 1) < 1e-6)


def test_jacobian_matches_finite_differences_and_polish_converges():
    spec = get_robot("ur5e")
    q = np.random.default_rng(2).uniform(-2, 2, (6, 6))
    J = jacobian(spec, q)
    eps = 1e-6
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = eps
        Tp, Tm = fk(spec, q + dq), fk(spec, q - dq)
        np.testing.assert_allclose((Tp[:, :3, 3] - Tm[:, :3, 3]) / (2 * eps), J[:, :3, j], atol=1e-7)
    T = fk(spec, q)
    qp, ep, er = dls_polish(spec, q + 1e-3, T, iters=4)
    assert ep.max() < 1e-9 and er.max() < 1e-9


def test_pinocchio_dls_round_trip_warm_started():
    spec = get_robot("ur5e")
    rng = np.random.default_rng(3)
    q = rng.uniform(-2.5, 2.5, (20, 6))
    ik = PinocchioIK("ur5e")
    for i in range(20):
        qs, ok, it = ik.solve(fk(spec, q[i : i + 1])[0], q[i] + rng.normal(0, 0.05, 6))
        assert ok and it < 20
        dp, dr = pose_error(fk(spec, q[i : i + 1]), fk(spec, qs[None]))
        assert dp[0] < 1e-9 and dr[0] < 1e-9


def test_quaternion_round_trip():
    rng = np.random.default_rng(4)
    qq = rng.normal(size=(200, 4))
    qq /= np.linalg.norm(qq, axis=1, keepdims=True)
    qq *= np.sign(qq[:, :1])
    R = quat_to_rot(qq)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(rot_to_quat(R), qq, atol=1e-10)


def _helix(n=3000, r=35.0, turns=4.0, tilt_deg=15.0):
    t = np.linspace(0, turns * 2 * np.pi, n)
    pos = np.stack([r * np.cos(t), r * np.sin(t), 1.0 + 0.8 * t / (2 * np.pi)], 1)
    a = np.radians(tilt_deg)
    z = np.stack([np.sin(a) * np.cos(t), np.sin(a) * np.sin(t), np.full(n, np.cos(a))], 1)
    x = np.array([1.0, 0, 0]) - z[:, :1] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    R = np.stack([x, np.cross(z, x), z], axis=2)
    return pos, rot_to_quat(R)


def test_waypoint_to_flange_frames():
    """A waypoint (tip position, tool quaternion) becomes tool0 = T_base_part * T_part_tool * MOUNT."""
    pos, quat = _helix(n=5)
    P = Placement(0.4, 0.1, 0.02, 30.0)
    T = flange_targets(pos, quat, P.matrix())
    tip = (T @ np.linalg.inv(mount_m()))[:, :3, 3]
    expect = (P.matrix()[:3, :3] @ (pos.T * 1e-3)).T + P.matrix()[:3, 3]
    np.testing.assert_allclose(tip, expect, atol=1e-12)
    # tool +z (into the head) points opposite to the flange's z (out of the flange, towards the nozzle)
    lpd = P.matrix()[:3, :3] @ quat_to_rot(quat)[:, :, 2].T
    np.testing.assert_allclose(T[:, :3, 2], -lpd.T, atol=1e-12)
    # the flange sits 137 mm up the tool axis
    np.testing.assert_allclose(np.linalg.norm(T[:, :3, 3] - tip, axis=1), MOUNT_MM[2, 3] * 1e-3, atol=1e-12)


def test_head_link_points_agree_with_fk_of_the_wrist():
    """head_points' wrist_2_link (tool frame) lies on the capsule around DH z5 for any wrist angle."""
    spec = get_robot("ur5e")
    parts = head_parts(HeadConfig())
    w2 = parts["wrist_2_link"] * 1e-3
    rng = np.random.default_rng(5)
    for _ in range(3):
        q = rng.uniform(-np.pi, np.pi, (1, 6))
        F = dh_frames(spec, q)[0]
        T_tool = F[6] @ np.linalg.inv(mount_m())
        pw = (T_tool[:3, :3] @ w2.T).T + T_tool[:3, 3]
        p5 = (pw - F[5][:3, 3]) @ F[5][:3, :3]  # in DH frame 5
        rho = np.hypot(p5[:, 0], p5[:, 1])
        z, r, zend = p5[:, 2], 0.045, spec.d[5] - 0.012
        side = (np.abs(rho - r) < 1e-9) & (z > -1e-9) & (z < zend + 1e-9)
        flat = (np.abs(z - zend) < 1e-9) & (rho < r + 1e-9)
        cap = (z < 1e-9) & (np.abs(np.linalg.norm(p5, axis=1) - r) < 1e-9)
        assert np.all(side | flat | cap)
        assert side.any() and flat.any() and cap.any()


def test_path_ik_helix_continuous_within_limits():
    spec = get_robot("ur5e")
    pos, quat = _helix()
    T = flange_targets(pos, quat, Placement().matrix())
    res = solve_path(spec, T)
    assert res.reachable_fraction == 1.0
    assert res.step.max() < 0.02  # 0.06 mm spacing... continuous, no branch flip
    assert np.all(res.q >= np.asarray(spec.q_lower)) and np.all(res.q <= np.asarray(spec.q_upper))
    assert res.pos_err_m.max() < 1e-9
    # one branch for the whole path; the other branches are reported
    assert len(res.branch_scores) == 8
    # singularity margins respected
    assert res.margins["wrist"].min() > IKConfig().min_wrist_margin


def test_unreachable_waypoints_are_reported():
    spec = get_robot("ur5e")
    pos, quat = _helix(n=400)
    T = flange_targets(pos, quat, Placement(0.45, 0, 0).matrix())
    far = flange_targets(pos[:100] + np.array([900.0, 0, 0]), quat[:100], Placement(0.45, 0, 0).matrix())
    T[100:200] = far
    res = solve_path(spec, T)
    assert not res.ok[100:200].any()
    assert (res.reason[100:200] & 1).all()
    assert res.ok[:100].all() and res.ok[200:].all()
    assert np.isnan(res.q[150]).all()


def test_branch_flip_detected_by_joint_step():
    spec = get_robot("ur5e")
    pos, quat = _helix(n=200)
    T = flange_targets(pos, quat, Placement().matrix())
    # an abrupt 120 degree self-rotation in the middle of a run: the wrist must jump
    Rz = np.array([[np.cos(2.1), -np.sin(2.1), 0, 0], [np.sin(2.1), np.cos(2.1), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    T[100:] = T[100:] @ Rz
    res = solve_path(spec, T)
    # the wrist turns 120 degrees continuously through the intermediate poses: a fast reorientation,
    # reported, not a flip
    assert res.step[100] > 0.25 and res.ok[100] and res.margins["reoriented"][100]
    assert res.margins["reoriented"].sum() == 1
    brk = np.zeros(200, bool)
    brk[100] = True  # after a travel move the jump is allowed
    assert solve_path(spec, T, breaks=brk).ok.all()
    # a real flip: waypoint 100 on another branch (same pose, other arm posture) -- no continuous way there
    from inf3dp_ros.robot.ik import _SubPoses
    from inf3dp_ros.robot.kinematics import ik_closed_form

    q = res.q.copy()
    Qc, Vc = ik_closed_form(spec, T[100:101])
    other = next(b for b in range(8) if b != res.branch and Vc[0, b])
    q[100] = Qc[0, other]
    sub = _SubPoses(spec, T, np.array([100]))
    assert not sub.continuous(q, res.branch, 0.25, np.array([100]))[0]
    assert sub.continuous(res.q, res.branch, 0.25, np.array([100]))[0]


@pytest.mark.parametrize("robot", ["ur5e", "ur10"])
def test_elbow_height_matches_dh_frames(robot):
    from inf3dp_ros.robot.ik import _elbow_z

    spec = get_robot(robot)
    q = np.random.default_rng(4).uniform(-np.pi, np.pi, (200, 6))
    assert np.allclose(_elbow_z(spec, q), dh_frames(spec, q)[:, 2, 2, 3], atol=1e-12)


def test_flange_pose_matches_dh_frames():
    spec = get_robot("ur5e")
    q = np.random.default_rng(3).uniform(-np.pi, np.pi, (500, 6))
    R, p = flange_pose(spec, q)
    F = dh_frames(spec, q)[:, 6]
    assert np.abs(R - F[:, :3, :3]).max() < 1e-12 and np.abs(p - F[:, :3, 3]).max() < 1e-12


def _unwrap_reference(q, breaks):
    """np.unwrap of the wrap joints over each run's finite rows."""
    out = q.copy()
    starts = np.r_[0, np.flatnonzero(breaks[1:]) + 1]
    for s, e in zip(starts, np.r_[starts[1:], len(q)]):
        good = np.flatnonzero(np.isfinite(q[s:e, 0])) + s
        for j in WRAP_JOINTS:
            if len(good):
                out[good, j] = np.unwrap(q[good, j])
    return out


def test_unwrap_and_fit_of_many_branches_match_one_branch_at_a_time():
    spec = get_robot("ur5e")
    rng = np.random.default_rng(5)
    n, B = 3000, 3
    # angles wandering across +-pi (a run spans less than the limits allow), NaN stretches (no solution),
    # travel breaks
    q = np.cumsum(rng.normal(0.0, 0.08, (n, B, 6)), axis=0)
    q = (q + np.pi) % (2 * np.pi) - np.pi
    V = np.ones((n, B), dtype=bool)
    for b in range(B):
        for s in rng.choice(n - 40, 6, replace=False):
            V[s:s + rng.integers(1, 30), b] = False
    V[:5, 1] = False  # a branch starting without a solution
    q[~V] = np.nan
    breaks = np.zeros(n, dtype=bool)
    breaks[rng.choice(np.arange(1, n), 25, replace=False)] = True
    lo, hi = np.asarray(spec.q_lower), np.asarray(spec.q_upper)
    uw = _unwrap_runs(q, breaks)
    home = np.array([0.0, -1.5, 1.4, -1.5, -1.5, 7.0])
    fit = _fit_limits(uw, lo, hi, home, breaks)
    sh = np.full(n, 0.5)
    QB, RB, SB, MB = evaluate_branches(spec, q, V, IKConfig(), breaks, home, sh)
    for b in range(B):
        ref = _unwrap_reference(q[:, b], breaks)
        np.testing.assert_allclose(uw[:, b], ref, atol=1e-12, rtol=0)
        np.testing.assert_allclose(fit[:, b], _fit_limits(ref, lo, hi, home, breaks), atol=1e-12, rtol=0)
        qb, rb, sb, mb = evaluate_branch(spec, q[:, b], V[:, b], IKConfig(), breaks, home, sh)
        np.testing.assert_array_equal(QB[:, b], qb)
        np.testing.assert_array_equal(RB[:, b], rb)
        np.testing.assert_array_equal(SB[:, b], sb)
        np.testing.assert_array_equal(MB["wrist"][:, b], mb["wrist"])
    # unwrapped runs are continuous and fitted ones stay inside the limits, shifted by whole turns
    fin = np.isfinite(fit).all(-1)
    assert ((fit[fin] >= lo - 1e-9) & (fit[fin] <= hi + 1e-9)).all()
    k = (fit - q) / (2 * np.pi)
    assert np.abs(k[fin] - np.rint(k[fin])).max() < 1e-9
    assert (RB[~V] & 1).all() and not (RB[V] & 1).any()


@pytest.mark.parametrize("case", ["reachable", "partly unreachable", "near the wrist singularity"])
def test_long_path_branch_choice_on_a_sample_equals_solving_every_branch(monkeypatch, case):
    # a path above the sampling threshold: the branch, joints and reasons are those of solving all 8 branches
    # along the whole path; branches not solved are marked estimated
    import inf3dp_ros.robot.ik as ik_mod

    spec = get_robot("ur5e")
    pos, quat = _helix(n=30_000, turns=12.0)
    P = Placement(0.45, 0, 0)
    T = flange_targets(pos, quat, P.matrix())
    if case == "partly unreachable":  # a block out of reach for every branch
        T[12_000:12_500] = flange_targets(pos[:500] + np.array([900.0, 0, 0]), quat[:500], P.matrix())
    elif case == "near the wrist singularity":  # tilt the tool so that wrist 2 passes near zero on some branches
        _, quat2 = _helix(n=30_000, turns=12.0, tilt_deg=60.0)
        T = flange_targets(pos, quat2, P.matrix())
    fast = solve_path(spec, T)
    monkeypatch.setattr(ik_mod, "_SAMPLE_ABOVE", 10**9)
    full = solve_path(spec, T)
    assert fast.branch == full.branch
    assert np.array_equal(fast.reason, full.reason)
    assert np.allclose(fast.q, full.q, equal_nan=True)
    solved = [d for d in fast.branch_scores if not d.get("estimated")]
    assert any(d["branch"] == fast.branch for d in solved) and len(fast.branch_scores) == 8
    for d in solved:
        ref = next(e for e in full.branch_scores if e["branch"] == d["branch"])
        assert d["bad"] == ref["bad"] and d["elbow_z_m"] == ref["elbow_z_m"]
    assert len(solved) < 8  # some branches were bounded away
