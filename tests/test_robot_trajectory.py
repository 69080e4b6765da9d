"""The trajectory stage end to end on synthetic plans, timing, extrusion and whole-arm clearance."""

import json

import numpy as np
import pytest

from inf3dp_ros.errors import PlanError
from inf3dp_ros.plan import Plan
from inf3dp_ros.robot.clearance import PLACEMENT_BODIES, ClearanceConfig, check_clearance
from inf3dp_ros.robot.description import get_robot
from inf3dp_ros.robot.ik import Placement, mount_m
from inf3dp_ros.robot.kinematics import fk
from inf3dp_ros.robot.pipeline import TrajectoryConfig, run_trajectory
from inf3dp_ros.robot.synthetic import helix_path, layered_cylinder, write_plan
from inf3dp_ros.robot.timing import JointLimits, time_segment


@pytest.fixture(scope="module")
def cylinder_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("traj")
    wp = layered_cylinder(radius_mm=20.0, layers=4, rings=2, spacing_mm=1.0)
    plan = write_plan(d, wp, xaxis="fixed")
    m = run_trajectory(plan, TrajectoryConfig(speed_mm_s=25.0))
    return plan, wp, m


def test_trajectory_meets_the_targets(cylinder_run):
    plan, wp, m = cylinder_run
    assert m["ok"]
    assert m["reachable_fraction"] == 1.0 and m["placement_default_ok"]
    assert m["colliding_waypoints"] == 0 and m["travel_colliding_samples"] == 0
    assert m["min_clearance_mm"] > 0
    assert m["limits_ok"]
    assert m["nozzle_speed_dev_max"] < 0.02
    assert abs(m["volume_rel_err"]) < 0.01
    assert abs(m["rows_volume_rel_err"]) < 0.01  # flow linearly interpolated between the rows
    # the path integral is sum(width * height * length) over the extrusion runs
    runs = np.split(np.arange(len(wp["position"])), np.flatnonzero(wp["travel_before"]))
    L = sum(np.linalg.norm(np.diff(wp["position"][r], axis=0), axis=1).sum() for r in runs if len(r) > 1)
    assert m["path_volume_mm3"] == pytest.approx(L * 1.2 * 0.8, rel=1e-9)
    st = json.loads(plan.path("plan.json").read_text())["stages"]["trajectory"]
    assert st["files"][0] == "trajectory.npz" and st["config"]["speed_mm_s"] == 25.0
    assert plan.path("trajectory_joints.png").is_file() and plan.path("trajectory_speed_flow.png").is_file()


def test_trajectory_file_contents(cylinder_run):
    plan, wp, m = cylinder_run
    z = np.load(plan.path("trajectory.npz"))
    t, q, qd, flow, w = z["t"], z["q"], z["qd"], z["flow"], z["waypoint"]
    M = len(t)
    assert q.shape == (M, 6) and qd.shape == (M, 6) and z["qdd"].shape == (M, 6)
    assert list(z["joint_names"])[0] == "shoulder_pan_joint" and len(z["joint_names"]) == 6
    assert np.all(np.diff(t) > 0)
    assert z["T_base_part"].shape == (4, 4) and abs(z["T_base_part"][0, 3] - 0.45) < 1e-12  # metres
    assert np.all(flow[w == -1] == 0) and np.all(flow >= 0)
    assert np.all(w >= -2)
    assert (w >= 0).sum() == len(wp["position"])  # every waypoint appears once
    assert set(w[w >= 0]) == set(range(len(wp["position"])))
    # joints move continuously (no branch flip) and the nozzle tip hits the waypoints
    assert np.abs(np.diff(q, axis=0)).max() < 0.1
    spec = get_robot("ur5e")
    rows = np.flatnonzero(w >= 0)
    tip = (np.linalg.inv(z["T_base_part"]) @ fk(spec, q[rows]) @ mount_m())[:, :3, 3] * 1e3
    np.testing.assert_allclose(tip, wp["position"][w[rows]], atol=1e-6)
    # steady flow = width * height * speed
    assert np.max(flow) == pytest.approx(1.2 * 0.8 * 25.0, rel=1e-3)
    # retract at each run end, prime before each run: the extruder axis returns to the integral of the flow
    assert np.sum(z["retract"]) == pytest.approx(0.0)
    assert z["e"][-1] == pytest.approx(m["rows_volume_mm3"], rel=1e-9)


def test_fast_reorientation_gets_extra_knots(tmp_path):
    """The tool swinging +-20 degrees (up to 6 degrees per mm): knots are inserted so that the joint spline keeps
    the tip at constant speed (without them the speed ripples by ~10 %)."""
    from inf3dp_ros.robot.synthetic import _frames_tilted

    n = 60
    x = np.linspace(-15, 15, n)
    pos = np.stack([x, np.zeros(n), np.full(n, 5.0)], 1)
    ang = np.radians(20.0) * np.sin(np.linspace(0, 3 * np.pi, n))
    d = np.stack([np.sin(ang), np.zeros(n), np.cos(ang)], 1)
    from inf3dp_ros.robot.synthetic import _waypoints

    wp = _waypoints(pos, d, np.tile([1.0, 0, 0], (n, 1)), np.zeros(n, bool), np.zeros(n, int), np.zeros(n, int),
                    1.0, 0.5)
    plan = write_plan(tmp_path / "p", wp, xaxis="fixed")
    del _frames_tilted
    m0 = run_trajectory(plan, TrajectoryConfig(speed_mm_s=5.0, pictures=False, max_knot_rotation_deg=0.0,
                                               knot_speed_tol=0.0))
    assert m0["inserted_knots"] == 0 and m0["nozzle_speed_dev_vs_run_max"] > 0.04
    m = run_trajectory(plan, TrajectoryConfig(speed_mm_s=5.0, pictures=False))
    assert m["inserted_knots"] > 0 and m["reachable_fraction"] == 1.0
    assert m["nozzle_speed_dev_max_unslowed_runs"] is None or m["nozzle_speed_dev_max_unslowed_runs"] < 0.02
    assert m["nozzle_speed_dev_vs_run_max"] < 0.02
    z = np.load(plan.path("trajectory.npz"))
    assert ((z["waypoint"] == -2) & (z["flow"] > 0)).any()


def test_missing_inputs_are_reported(tmp_path):
    wp = helix_path(turns=1)
    plan = write_plan(tmp_path / "p", wp)
    plan.path("motion.npz").unlink()
    with pytest.raises(PlanError, match="inf3dp motion"):
        run_trajectory(Plan.load(tmp_path / "p"))
    plan.path("waypoints.npz").unlink()
    with pytest.raises(PlanError, match="inf3dp toolpath"):
        run_trajectory(Plan.load(tmp_path / "p"))


def test_bad_quaternions_rejected(tmp_path):
    wp = helix_path(turns=1)
    plan = write_plan(tmp_path / "p", wp)
    z = dict(np.load(plan.path("motion.npz")))
    z["quaternion"][3] = 0.0
    np.savez(plan.path("motion.npz"), **z)
    with pytest.raises(PlanError, match="quaternion"):
        run_trajectory(plan)


def test_placement_search_moves_an_unreachable_part(tmp_path):
    wp = helix_path(radius_mm=15.0, turns=1.5, spacing_mm=1.5)
    plan = write_plan(tmp_path / "p", wp, xaxis="fixed")
    cfg = TrajectoryConfig(placement=Placement(1.2, 0.0, 0.0, 0.0), search_samples=60, pictures=False)
    m = run_trajectory(plan, cfg)
    assert not m["placement_default_ok"] and m["placements_tried"] > 1
    assert m["reachable_fraction"] == 1.0 and m["colliding_waypoints"] == 0
    assert np.hypot(m["placement"]["x_m"], m["placement"]["y_m"]) < 0.8


def test_constant_speed_profile_and_joint_limits():
    spec = get_robot("ur5e")
    t = np.linspace(0, 2 * np.pi, 600)
    pos = np.stack([30 * np.cos(t), 30 * np.sin(t), np.full_like(t, 5.0)], 1)
    from inf3dp_ros.robot.ik import flange_targets, solve_path

    quat = np.tile([1.0, 0, 0, 0], (len(t), 1))
    ik = solve_path(spec, flange_targets(pos, quat, Placement().matrix()))
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    lim = JointLimits(np.full(6, np.pi), np.full(6, 8.0), np.full(6, 200.0))
    st = time_segment(s, ik.q, 30.0, 500.0, 1e4, lim)
    assert st.mode == "ruckig" and st.v_run == pytest.approx(30.0)
    cruise = st.dense_sd >= 0.999 * 30.0
    assert cruise.mean() > 0.9 and np.all(st.dense_sd <= 30.0 + 1e-9)
    assert np.all(st.peak_qd <= lim.v) and np.all(st.peak_qdd <= lim.a) and np.all(st.peak_qddd <= lim.j)
    assert st.duration == pytest.approx(s[-1] / 30.0, rel=0.05)
    # a tight joint velocity limit slows the whole run to a feasible constant speed
    slow = time_segment(s, ik.q, 30.0, 500.0, 1e4, JointLimits(np.full(6, 0.05), lim.a, lim.j), "slow")
    assert slow.v_run < 30.0 and np.all(slow.peak_qd <= 0.05 + 1e-9)
    # ... or TOPP-RA gives a feasible, varying speed
    tp = time_segment(s, ik.q, 30.0, 500.0, 1e4, JointLimits(np.full(6, 0.05), lim.a, lim.j), "toppra")
    assert tp.mode == "toppra" and np.all(tp.peak_qd <= 0.05 * 1.02)


def test_clearance_distance_and_collisions():
    """Beads along a vertical line beside the wrist: the wrist_2 housing clearance is the analytic distance."""
    spec = get_robot("ur5e")
    q = np.array([[0.3, -1.6, 1.7, -1.67, -1.57, 0.2]])
    T_tool = fk(spec, q)[0] @ np.linalg.inv(mount_m())  # tool frame in the base (= part) frame, metres
    R, o = T_tool[:3, :3], T_tool[:3, 3] * 1e3
    side = R[:, 0] if abs(R[2, 0]) < 0.9 else R[:, 1]
    side = -side  # the nozzle head is wider towards +y; use -x of the tool
    zs = np.arange(170.0, 270.0, 1.0)  # along the tool axis, above the adapter (tool z 127..137)
    pts = o + zs[:, None] * R[:, 2] + 50.0 * side
    n = len(pts)
    d = np.tile([0, 0, 1.0], (n, 1))
    w = np.full(n, 1.0)
    h = np.full(n, 1e-6)
    cfg = ClearanceConfig(report_mm=8.0, extruder_report_mm=8.0)
    # lift everything off the platform
    T_bp = np.eye(4)
    T_bp[2, 3] = -1.0  # part frame 1 m above the base: platform far below
    pts_part = pts + np.array([0, 0, 1000.0])
    r = check_clearance(spec, q, T_bp, pts_part, d, w, h, cfg, k_of=np.array([n]))
    assert r.per_body_min_mm["wrist_2_link"] == pytest.approx(50.0 - 45.0 - 0.5, abs=0.15)
    assert r.body[0] == 5 and not r.collides[0]
    # nothing printed yet: no material clearance below the report distance
    r0 = check_clearance(spec, q, T_bp, pts_part, d, w, h, cfg, k_of=np.array([0]))
    assert r0.part_clearance_mm[0] == pytest.approx(8.0)
    # move the beads into the housing: a collision of wrist_2_link
    r2 = check_clearance(spec, q, T_bp, pts_part - 10.0 * side, d, w, h, cfg, k_of=np.array([n]))
    assert r2.collides[0] and "wrist_2_link" in r2.colliding_bodies
    assert r2.collides_any(("wrist_2_link",))[0] and not r2.collides_any(("forearm_link",))[0]
    # the placement search checks only the bodies a placement can move: wrist_2 is fixed by the tool frame
    r3 = check_clearance(spec, q, T_bp, pts_part - 10.0 * side, d, w, h, cfg, k_of=np.array([n]),
                         only_bodies=PLACEMENT_BODIES)
    assert "wrist_2_link" not in PLACEMENT_BODIES and "wrist_2_link" not in r3.colliding_bodies, r3.colliding_bodies
    with pytest.raises(ValueError, match="unknown bodies"):
        check_clearance(spec, q, T_bp, pts_part, d, w, h, cfg, k_of=np.array([n]), only_bodies=("elbow",))


def test_platform_collision_is_reported_and_fed_back(tmp_path):
    # a steeply tilted helix at a placement where some arm link dips below the platform or hits the print
    wp = helix_path(radius_mm=30.0, turns=1.0, tilt_deg=75.0, spacing_mm=2.0)
    plan = write_plan(tmp_path / "p", wp, xaxis="fixed")
    cfg = TrajectoryConfig(search_placement=False, pictures=False)
    m = run_trajectory(plan, cfg)
    assert not m["ok"]
    assert m["colliding_waypoints"] > 0 or m["unreachable_waypoints"] > 0
    fb = Plan.load(tmp_path / "p").meta["robot_feedback"]
    assert set(fb["head_extra_links"]) <= {"wrist_1_link"}
    if m["colliding_waypoints"]:
        assert fb["colliding_bodies"] and len(fb["colliding_waypoints"]) > 0


def test_cli_with_another_robot(tmp_path):
    from inf3dp_ros.cli import main

    wp = helix_path(radius_mm=15.0, turns=1.0, spacing_mm=1.5)
    write_plan(tmp_path / "p", wp, xaxis="fixed")
    rc = main(["trajectory", str(tmp_path / "p"), "--robot", "ur10", "--speed", "15", "--no-pictures", "--quiet"])
    assert rc == 0
    z = np.load(tmp_path / "p" / "trajectory.npz")
    assert str(z["robot"]) == "ur10"
    m = Plan.load(tmp_path / "p").stage("trajectory")["metrics"]
    assert m["robot"] == "ur10" and m["reachable_fraction"] == 1.0 and m["pinocchio_max_tip_err_mm"] < 1e-6
    assert main(["trajectory", str(tmp_path / "p"), "--speed", "-1"]) == 2
    assert main(["trajectory", str(tmp_path / "nope")]) == 2


def test_speed_zones_slow_down_only_around_sharp_corners():
    """A path with two 90-degree corners: ``zones`` holds the commanded speed away from the corners (ramps
    and a slow hold only around them), ``slow`` runs the whole path at the corner speed; both meet the
    joint velocity / acceleration / jerk limits."""
    spec = get_robot("ur5e")
    from inf3dp_ros.robot.ik import flange_targets, solve_path

    pts = []
    for a, b in [((-20, -20), (20, -20)), ((20, -20), (20, 20)), ((20, 20), (-20, 20))]:
        u = np.linspace(0, 1, 161)[:-1]
        pts.append(np.array(a)[None] + u[:, None] * (np.array(b) - np.array(a))[None])
    P = np.concatenate(pts)
    pos = np.column_stack([P, np.full(len(P), 5.0)])
    ik = solve_path(spec, flange_targets(pos, np.tile([1.0, 0, 0, 0], (len(pos), 1)), Placement().matrix()))
    s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pos, axis=0), axis=1))]
    lim = JointLimits(np.full(6, np.pi), np.full(6, 8.0), np.full(6, 200.0))
    slow = time_segment(s, ik.q, 30.0, 500.0, 1e4, lim, "slow")
    zo = time_segment(s, ik.q, 30.0, 500.0, 1e4, lim, "zones")
    assert slow.v_run < 20.0  # the corners bound the whole run in "slow"
    assert zo.mode == "zones" and len(zo.zones) == 2
    for a, b, v, *_ in zo.zones:  # each zone sits around one corner, held below the command
        assert v < 30.0 and b - a < 5.0 and any(a <= c <= b for c in (s[159], s[319]))
    dt = np.diff(zo.dense_t)
    at_cmd = (zo.dense_sd[1:] >= 0.999 * 30.0) & (zo.dense_sd[:-1] >= 0.999 * 30.0)
    assert dt[at_cmd].sum() / zo.duration > 0.6
    assert np.all(zo.dense_sd <= 30.0 + 1e-9) and np.all(zo.dense_sd >= -1e-9)
    assert zo.duration < 0.5 * slow.duration
    for st in (slow, zo):
        assert np.all(st.peak_qd <= lim.v * 1.001) and np.all(st.peak_qdd <= lim.a * 1.001)
        assert np.all(st.peak_qddd <= lim.j * 1.001)
    # the dense profile ends at the path end, at rest, and the knot times increase
    assert zo.dense_s[-1] == pytest.approx(s[-1]) and zo.dense_sd[-1] == pytest.approx(0.0, abs=1e-6)
    assert np.all(np.diff(zo.t) >= 0)


def test_plan_zones_merges_close_spots_and_ramps():
    from inf3dp_ros.robot.timing import plan_zones, ramp_distance

    assert ramp_distance(0.0, 40.0, 500.0, 1e4) == pytest.approx(20.0 * (40.0 / 500.0 + 500.0 / 1e4))
    assert ramp_distance(10.0, 0.0, 500.0, 1e4) == pytest.approx(5.0 * 2 * np.sqrt(10.0 / 1e4))
    ss = np.linspace(0.0, 100.0, 1001)
    v = np.full(len(ss), 50.0)
    v[(ss > 30) & (ss < 31)] = 10.0
    v[(ss > 31.3) & (ss < 32)] = 2.0  # too close to the first spot for the ramp from 10 to 2: merged
    v[(ss > 70) & (ss < 71)] = 8.0
    z = plan_zones(ss, v, 20.0, 500.0, 1e4, 100.0)
    assert len(z) == 2
    assert z[0][0] < 30.1 and 31.9 < z[0][1] < 32.1 and z[0][2] == 2.0
    assert z[1][0] <= 70.0 and 71.0 <= z[1][1] < 71.2 and z[1][2] == 8.0
    assert plan_zones(ss, np.full(len(ss), 50.0), 20.0, 500.0, 1e4, 100.0) == []


def test_a_sharp_turn_of_the_tool_frame_ends_the_run(tmp_path):
    """A 90 degree turn of the tool about its axis between two waypoints of one curve is not spun over one
    bead: the run ends there, the head turns on a travel move (no extrusion) and the next run starts."""
    from inf3dp_ros.motion.quat import matrix_to_quat
    from inf3dp_ros.robot.pipeline import load_print_path
    from inf3dp_ros.robot.synthetic import _waypoints

    n = 40
    x = np.linspace(-12, 12, n)
    pos = np.stack([x, np.zeros(n), np.full(n, 5.0)], 1)
    d = np.tile([0.0, 0.0, 1.0], (n, 1))
    wp = _waypoints(pos, d, np.tile([1.0, 0, 0], (n, 1)), np.zeros(n, bool), np.zeros(n, int), np.zeros(n, int),
                    1.0, 0.5)
    plan = write_plan(tmp_path / "p", wp, xaxis="fixed")
    z = dict(np.load(plan.path("motion.npz")))
    R = np.tile(np.eye(3), (n, 1, 1))
    R[n // 2:] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # turned 90 deg about z
    z["quaternion"] = matrix_to_quat(R)
    np.savez(plan.path("motion.npz"), **z)
    assert load_print_path(plan, 3.0, 30.0).reorientation_breaks == 1
    assert load_print_path(plan, 3.0, 0.0).reorientation_breaks == 0
    m = run_trajectory(plan, TrajectoryConfig(speed_mm_s=5.0, pictures=False))
    assert m["reorientation_breaks"] == 1 and m["extrusion_runs"] == 2
    assert m["reachable_fraction"] == 1.0 and m["unreachable_waypoints"] == 0
    tr = np.load(plan.path("trajectory.npz"))
    k = int(np.flatnonzero(tr["waypoint"] == n // 2)[0])
    assert (tr["waypoint"][:k] == -1).any() and (tr["flow"][tr["waypoint"] == -1] == 0).all()


def test_gentle_turns_are_followed_as_a_curve_at_the_commanded_speed():
    """A 6 mm radius ring sampled every 2 mm turns ~19 degrees at each waypoint: a smooth curve, not a row of
    corners. The knots lie on a spline through the waypoints, so the timing needs no slow-down zone and the
    nozzle (forward kinematics of the timed joint spline) moves at the commanded speed within 2 %. With the
    corner threshold below that turn, every waypoint is a corner and the run is slowed down."""
    from scipy.interpolate import CubicSpline

    from inf3dp_ros.robot.ik import flange_targets, solve_path
    from inf3dp_ros.robot.pipeline import _densify

    spec = get_robot("ur5e")
    r, h = 6.0, 2.0
    n = int(2 * np.pi * r / h) * 2  # two turns
    a = np.arange(n) * 2 * np.arcsin(h / (2 * r))
    pos = np.column_stack([r * np.cos(a), r * np.sin(a), np.full(n, 5.0)])
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    T_bp = Placement().matrix()
    ik = solve_path(spec, flange_targets(pos, quat, T_bp))
    assert ik.ok.all()
    lim = JointLimits(np.full(6, np.pi), np.full(6, 8.0), np.full(6, 200.0))
    v = 20.0
    res = {}
    for corner_deg in (45.0, 10.0):
        P, qk, wh, wi = _densify(spec, ik.branch, pos, quat, ik.q, np.ones(n), np.arange(n), T_bp, np.radians(1.0),
                                 corner_angle=np.radians(corner_deg), corner_step_mm=0.25, curve_step_mm=0.5)
        s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))]
        st = time_segment(s, qk, v, 500.0, 1e4, lim, "zones")
        res[corner_deg] = (st, s, qk, P)
    st, s, qk, P = res[45.0]
    assert not st.zones and st.v_run == pytest.approx(v)
    # inserted knots lie on the ring (a spline through points of a circle), not on the chords
    rad = np.linalg.norm(P[:, :2], axis=1)
    sagitta = r - np.sqrt(r * r - h * h / 4)  # the chords' deviation (0.08 mm)
    assert np.abs(rad - r).max() < 0.5 * sagitta  # natural end conditions: the first/last segments
    mid = (s > 10) & (s < s[-1] - 10)
    assert np.abs(rad - r)[mid].max() < 0.1 * sagitta
    sp = CubicSpline(s, qk, axis=0, bc_type="natural")
    T_pb = np.linalg.inv(T_bp)
    at = st.dense_sd >= 0.999 * v
    tip = (T_pb @ fk(spec, sp(st.dense_s)) @ mount_m())[:, :3, 3] * 1e3
    speed = np.linalg.norm(np.diff(tip, axis=0), axis=1) / np.diff(st.dense_t)
    both = at[1:] & at[:-1]
    assert both.mean() > 0.7 and np.abs(speed[both] / v - 1).max() < 0.02
    assert len(res[10.0][0].zones) > 0 or res[10.0][0].v_run < v  # the same ring as a row of corners


def test_a_placement_is_accepted_only_after_the_whole_arm_check_at_every_waypoint(tmp_path):
    """Two sample waypoints see no arm collision on the tilted helix; the whole-arm check of every waypoint
    does, so the default placement is not reported as fine."""
    wp = helix_path(radius_mm=30.0, turns=1.0, tilt_deg=75.0, spacing_mm=2.0)
    plan = write_plan(tmp_path / "p", wp, xaxis="fixed")
    m = run_trajectory(plan, TrajectoryConfig(search_placement=False, pictures=False, search_samples=2))
    assert m["placement_full_arm_checks"] == 1
    assert m["colliding_waypoints_arm"] > 0 and not m["placement_default_ok"] and not m["ok"]


def _beads_around_nozzles():
    """12 arm configurations near the default pose and 40 beads scattered around each nozzle (some inside
    it), printed in order; waypoint m sees the beads before ``k_of[m]``."""
    spec = get_robot("ur5e")
    rng = np.random.default_rng(3)
    q = np.array([0.3, -1.6, 1.7, -1.67, -1.57, 0.2]) + rng.normal(0, 0.05, (12, 6))
    T_bp = np.eye(4)
    T_bp[:3, 3] = [0.05, -0.02, -0.3]
    F_part = np.linalg.inv(T_bp)[None] @ fk(spec, q)  # flange in the part frame, metres
    tip = (F_part @ np.linalg.inv(mount_m()))[:, :3, 3] * 1e3
    beads = np.repeat(tip, 40, 0) + rng.normal(0, 6.0, (40 * len(tip), 3))
    n = len(beads)
    d = np.tile([0, 0, 1.0], (n, 1))
    w, h = np.full(n, 2.0), np.full(n, 0.8)
    k_of = np.sort(rng.integers(n // 4, n, len(q)))
    return spec, q, T_bp, F_part, beads, d, w, h, k_of


def test_extruder_clearance_from_flange_poses_equals_the_fk_check():
    """The motion stage checks its tool frames against the bead model without a robot: the extruder's
    clearance from given flange poses equals the one from FK and a placement, bead by bead."""
    spec, q, T_bp, F_part, beads, d, w, h, k_of = _beads_around_nozzles()
    F_mm = F_part.copy()
    F_mm[:, :3, 3] *= 1e3
    cfg = ClearanceConfig()
    a = check_clearance(spec, q, T_bp, beads, d, w, h, cfg, k_of=k_of, only_bodies=("extruder",))
    b = check_clearance(spec, np.zeros_like(q), np.eye(4), beads, d, w, h, cfg, k_of=k_of, only_bodies=("extruder",),
                        flange_part_mm=F_mm)
    assert a.collides.any() and not a.collides.all()
    np.testing.assert_allclose(b.part_clearance_mm, a.part_clearance_mm, atol=1e-6)
    assert np.array_equal(a.collides, b.collides)
    with pytest.raises(ValueError, match="only the extruder"):
        check_clearance(spec, q, T_bp, beads, d, w, h, cfg, k_of=k_of, flange_part_mm=F_mm)


@pytest.mark.parametrize("report_mm,prefix_block,mid_block", [(5.0, 8192, 1024), (0.01, 8192, 1024),
                                                               (0.01, 256, 64), (5.0, 512, 32)])
def test_extruder_clearance_equals_brute_force(report_mm, prefix_block, mid_block, monkeypatch):
    """The culled, KD-tree clearance of the extruder to the beads printed before each waypoint equals the
    brute-force minimum over every (head sample, earlier bead) pair, capped at the reporting distance --
    with beads of very different sizes (a few wide ones among many narrow ones), with and without the fine
    point grid, with all beads in one block tree and split between cached prefix trees, unfiltered trees of the
    block's earlier beads and filtered trees of its last ones."""
    import inf3dp_ros.robot.clearance as clearance
    from inf3dp_ros.robot.description import MOUNT_MM
    from inf3dp_ros.robot.head import HeadConfig, head_parts

    monkeypatch.setattr(clearance, "PREFIX_BLOCK", prefix_block)  # 256: beads before a block in cached trees
    monkeypatch.setattr(clearance, "MID_BLOCK", mid_block)
    spec = get_robot("ur5e")
    rng = np.random.default_rng(5)
    m = 10
    tip = np.stack([np.arange(m) * 150.0, np.zeros(m), np.full(m, 300.0)], 1)  # apart, far above the platform
    R = np.linalg.qr(rng.normal(size=(m, 3, 3)))[0]
    Tt = np.tile(np.eye(4), (m, 1, 1))
    Tt[:, :3, :3] = R
    Tt[:, :3, 3] = tip
    ext = head_parts(HeadConfig(spacing_mm=3.0, include_links=False, robot="ur5e"))["nozzle"]
    # beads along the tool axes of the waypoints, in print order (so each waypoint sees some of them)
    per = 30
    s = rng.uniform(-5.0, 40.0, (m, per))
    beads = (tip[:, None] + s[..., None] * R[:, None, :, 2] + rng.normal(0, 20.0, (m, per, 3))).reshape(-1, 3)
    # and, printed after every waypoint, a dense clump 5 mm beside each nozzle: the nearest beads of many head
    # samples are all later ones (with wide beads about, a bound from the farthest of them must not pass
    # for a contact)
    side = ext[np.argmin(np.where(np.abs(ext[:, 2] - 8.0) < 1.5, ext[:, 0], np.inf))]
    clump = side + [-5.0, 0.0, 0.0] + rng.uniform(-1.5, 1.5, (m, 200, 3))
    clump = np.einsum("mij,mpj->mpi", R, clump) + tip[:, None]
    beads = np.concatenate([beads.reshape(m, per, 3), clump], 1).reshape(-1, 3)  # cloud i, clump i, cloud i+1...
    n = len(beads)
    d = rng.normal(size=(n, 3))
    w = rng.uniform(0.8, 2.4, n)
    is_clump = np.tile(np.arange(per + 200) >= per, m)
    w[rng.choice(np.flatnonzero(~is_clump), 6, replace=False)] = rng.uniform(5.0, 9.0, 6)  # a few wide beads
    w[is_clump] = 1.0
    h = np.full(n, 0.6)
    k_of = (per + 200) * np.arange(m) + rng.integers(0, per, m)  # part of its own cloud printed, its clump later
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    rad = 0.5 * np.maximum(w, h)
    cen = beads - rad[:, None] * dn
    pts = ext[ext[:, 2] >= ClearanceConfig().tip_exclude_mm]
    bf = []
    for i in range(m):
        x = pts @ R[i].T + tip[i]
        near = np.flatnonzero(np.linalg.norm(cen[:k_of[i]] - tip[i], axis=1) < 200.0)  # the others: > 60 mm away
        bf.append((np.linalg.norm(x[:, None] - cen[None, near], axis=-1) - rad[None, near]).min())
    for pg in (0.0, 0.5):
        cfg = ClearanceConfig(report_mm=report_mm, point_grid_mm=pg)
        r = check_clearance(spec, np.zeros((m, 6)), np.eye(4), beads, d, w, h, cfg, extruder_pts_mm=ext, k_of=k_of,
                            only_bodies=("extruder",), flange_part_mm=Tt @ MOUNT_MM)
        np.testing.assert_allclose(r.part_clearance_mm, np.minimum(bf, report_mm), atol=1e-9, err_msg=str(pg))
        assert r.collides.any() and not r.collides.all()
        assert np.array_equal(r.collides, r.part_clearance_mm < 0)


def test_beads_engulfed_by_the_nozzle_are_contacts():
    """The end of a run lying inside the nozzle's solid, farther than its radius from every surface sample
    (a chain of beads entering between two samples), is a contact: the default extruder model samples the
    nozzle's interior too (the bunny's trajectory stage met this before that)."""
    from inf3dp_ros.robot.description import MOUNT_MM
    from inf3dp_ros.robot.head import HeadConfig, head_parts

    spec = get_robot("ur5e")
    Tt = np.eye(4)
    Tt[:3, 3] = [0.0, 0.0, 300.0]
    # 8 beads (radius 0.9 mm) on an arc inside the nozzle at tool z 12..16 mm, 5 mm off the axis (its wall
    # is ~9 mm out there), printed before the waypoint, far above the platform
    a = np.linspace(0.0, 1.2, 8)
    beads = np.stack([5.0 * np.cos(a), 5.0 * np.sin(a), 12.0 + 4.0 * a / 1.2 + 0.9], 1) + Tt[:3, 3]
    d = np.tile([0, 0, 1.0], (8, 1))
    w, h = np.full(8, 1.8), np.full(8, 0.6)
    args = (spec, np.zeros((1, 6)), np.eye(4), beads, d, w, h, ClearanceConfig(report_mm=5.0))
    kw = dict(k_of=np.array([8]), only_bodies=("extruder",), flange_part_mm=(Tt @ MOUNT_MM)[None])
    surf = head_parts(HeadConfig(spacing_mm=1.5, include_links=False, interior_below_mm=0.0))["nozzle"]
    r_surf = check_clearance(*args, extruder_pts_mm=surf, **kw)
    assert r_surf.part_clearance_mm[0] > 1.0 and not r_surf.collides[0]  # every surface sample is clear
    r = check_clearance(*args, **kw)
    assert r.collides[0] and r.part_clearance_mm[0] < -0.5


def test_extruder_at_its_own_reporting_distance_finds_the_same_contacts():
    """The whole-arm check with the extruder reported only up to ``extruder_report_mm`` flags the same rows
    and bodies as one check at ``report_mm``, with the same clearances wherever they are below that."""
    spec, q, T_bp, _, beads, d, w, h, k_of = _beads_around_nozzles()
    one = check_clearance(spec, q, T_bp, beads, d, w, h, ClearanceConfig(extruder_report_mm=5.0), k_of=k_of)
    two = check_clearance(spec, q, T_bp, beads, d, w, h, ClearanceConfig(extruder_report_mm=1.0), k_of=k_of)
    assert one.collides.any() and not one.collides.all()
    assert np.array_equal(one.collides_body, two.collides_body) and np.array_equal(one.collides, two.collides)
    low = one.clearance_mm < 1.0
    np.testing.assert_allclose(two.clearance_mm[low], one.clearance_mm[low], atol=1e-9)
    assert (two.clearance_mm[~low] >= 1.0 - 1e-9).all()
    assert two.per_body_min_mm["forearm_link"] == one.per_body_min_mm["forearm_link"]


def test_knots_are_added_where_the_tip_speed_is_off_the_command(tmp_path):
    """Waypoints 60 mm apart on a straight line, one run: the joint spline through them (the tool does not
    turn, so no knot is inserted) moves the tip up to ~1.7 % off the commanded speed; with
    ``knot_speed_tol`` the segments where it is off by more than 0.5 % get denser knots and the run is timed
    again, until the speed (forward kinematics of the timed spline) is within that."""
    from inf3dp_ros.robot.synthetic import _waypoints

    n, h = 6, 60.0
    x = np.arange(n) * h
    pos = np.column_stack([x - x.mean(), np.zeros(n), np.full(n, 20.0)])
    wp = _waypoints(pos, np.tile([0.0, 0, 1], (n, 1)), np.tile([1.0, 0, 0], (n, 1)), np.zeros(n, bool),
                    np.zeros(n, int), np.zeros(n, int), 1.0, 0.5)
    plan = write_plan(tmp_path / "p", wp, xaxis="fixed")
    kw = dict(speed_mm_s=20.0, pictures=False, max_gap_mm=100.0)
    m0 = run_trajectory(plan, TrajectoryConfig(**kw, knot_speed_tol=0.0))
    assert m0["extrusion_runs"] == 1 and m0["inserted_knots"] == 0
    assert m0["nozzle_speed_dev_at_command_max"] > 0.01
    m = run_trajectory(plan, TrajectoryConfig(**kw))
    assert m["knot_refinements"] >= 1 and m["inserted_knots"] > 0
    assert m["nozzle_speed_dev_at_command_max"] < 0.005 + 1e-3  # the tolerance (+ the 0.1 % cruise band)
    z = np.load(plan.path("trajectory.npz"))
    kept = z["waypoint"][z["waypoint"] >= 0]
    assert np.array_equal(np.unique(kept), np.arange(n))  # every waypoint is still a knot


@pytest.mark.parametrize("mode", ["zones", "slow"])
def test_joints_moving_over_almost_no_path_stay_within_the_limits(mode):
    # the tool turns in place: the joints move 0.1 rad per micrometre of path; the timing crawls, but its
    # ramps must not take a path acceleration or jerk the joint limits cannot follow
    s = np.array([0.0, 0.001, 0.002, 0.003, 0.004])
    q = np.zeros((5, 6))
    q[:, 5] = [0.0, 0.1, 0.25, 0.3, 0.32]
    q[:, 3] = [0.0, 0.05, 0.05, 0.12, 0.2]
    lim = JointLimits(np.full(6, np.pi), np.full(6, 8.0), np.full(6, 200.0))
    st = time_segment(s, q, 20.0, 500.0, 1e4, lim, mode)
    assert st.duration > 0
    assert np.all(st.peak_qd <= lim.v * 1.001)
    assert np.all(st.peak_qdd <= lim.a * 1.001)
    assert np.all(st.peak_qddd <= lim.j * 1.001)


def test_a_waypoint_repeated_within_a_run_is_not_a_knot():
    from inf3dp_ros.robot.pipeline import _distinct_waypoints

    pos = np.array([[0, 0, 0], [0.5, 0, 0], [0.5, 0, 5e-6], [1.0, 0, 0], [1.5, 0, 0], [1.5, 0, 1e-4]], float)
    assert _distinct_waypoints(pos, 0, 5).tolist() == [0, 1, 3, 5]  # the run still ends at its last waypoint
    assert _distinct_waypoints(pos, 1, 2).tolist() == [1, 2]
    assert _distinct_waypoints(pos, 0, 3).tolist() == [0, 1, 3]


def test_vectorised_profile_evaluation_equals_ruckig():
    """The timing's vectorised evaluation of a one-DOF ruckig trajectory (states, and the first time at a
    position) equals ruckig's own per-sample evaluation, rest to rest and between cruise speeds."""
    from inf3dp_ros.robot.timing import _Eval1D, _ruckig_1dof, _ruckig_to

    rng = np.random.default_rng(0)
    for trial in range(60):
        if trial % 2:
            tr = _ruckig_1dof(rng.uniform(0.01, 50), rng.uniform(0.01, 3), rng.uniform(0.1, 10),
                              rng.uniform(1, 100))
        else:
            v0, v1 = rng.uniform(0, 2, 2)
            tr = _ruckig_to(rng.uniform(0.5, 50), v0, v1, max(v0, v1) + rng.uniform(0, 1), rng.uniform(0.5, 10),
                            rng.uniform(1, 100))
        ev = _Eval1D(tr)
        assert ev.vectorised
        t = np.linspace(0, tr.duration, 101)
        ref = np.array([tr.at_time(float(x)) for x in t]).reshape(-1, 3)
        np.testing.assert_allclose(ev.at(t), ref, rtol=0, atol=1e-9)
        xs = np.linspace(0, ref[-1, 0], 23)[1:-1]
        rt = np.array([tr.get_first_time_at_position(0, float(x)) for x in xs], dtype=float)
        np.testing.assert_allclose(ev.first_time_at(xs), rt, rtol=0, atol=1e-9)


def test_whole_arm_clearance_equals_brute_force():
    """The culled clearance of every body (the still base, the links grouped for culling, the extruder) to the
    beads printed before each row, and to the platform, equals the brute-force minimum over every sample of
    every body, capped at the reporting distance -- with beads placed beside links of some rows and rows far
    from every bead."""
    import inf3dp_ros.robot.clearance as clearance
    from inf3dp_ros.robot.kinematics import dh_frames

    spec = get_robot("ur5e")
    cfg = ClearanceConfig(report_mm=5.0, extruder_report_mm=5.0, grid_mm=5.0)  # beads across the workspace
    ext = clearance.extruder_samples(spec.name, cfg)
    bodies = clearance._Bodies(spec, cfg, ext, ext[:, 2] < cfg.tip_exclude_mm)
    rng = np.random.default_rng(3)
    m = 14
    q = rng.uniform(-np.pi, np.pi, (m, 6))
    q[:, 1] = rng.uniform(-2.6, -0.5, m)  # mostly above the platform
    T_bp = np.eye(4)
    T_bp[:3, 3] = [0.35, 0.1, 0.02]
    T_pb = np.linalg.inv(T_bp)
    F = dh_frames(spec, q)
    # every sample of every cluster in the part frame (mm), per row
    X, PR, B, V = [], [], [], []
    for c in range(len(bodies.radii)):
        f = bodies.frame[c]
        Rw = np.einsum("ij,mjk->mik", T_pb[:3, :3], F[:, f, :3, :3])
        tw = (np.einsum("ij,mj->mi", T_pb[:3, :3], F[:, f, :3, 3]) + T_pb[:3, 3]) * 1e3
        X.append(np.einsum("mij,pj->mpi", Rw, bodies.points[c]) + tw[:, None])
        PR.append(bodies.prad[c])
        B.append(np.full(len(bodies.prad[c]), bodies.body[c]))
        V.append(~bodies.tipzone[c])
    X, PR, B, V = np.concatenate(X, 1), np.concatenate(PR), np.concatenate(B), np.concatenate(V)
    # beads beside random samples of some rows (links and extruder alike), in print order
    near_rows = rng.choice(m, 8, replace=False)
    pick = [X[r, rng.choice(np.flatnonzero(V & (B > 0)), 25)] for r in near_rows]
    beads = np.concatenate(pick) + rng.normal(0.0, 6.0, (25 * len(near_rows), 3))
    n = len(beads)
    d = rng.normal(size=(n, 3))
    w = rng.uniform(0.8, 2.4, n)
    h = np.full(n, 0.6)
    k_of = np.sort(rng.integers(0, n + 1, m))
    r = check_clearance(spec, q, T_bp, beads, d, w, h, cfg, k_of=k_of)
    dn = d / np.linalg.norm(d, axis=1, keepdims=True)
    rad = 0.5 * np.maximum(w, h)
    cen = beads - rad[:, None] * dn
    part = np.full(m, cfg.report_mm)
    plat = np.full(m, cfg.report_mm)
    for i in range(m):
        if k_of[i]:
            dist = np.linalg.norm(X[i][V][:, None] - cen[None, :k_of[i]], axis=-1) - rad[None, :k_of[i]]
            part[i] = min(part[i], float((dist.min(1) - PR[V]).min()))
        s = V & (B != 0)
        plat[i] = min(plat[i], float((X[i][s, 2] - PR[s]).min()))
    np.testing.assert_allclose(r.part_clearance_mm, part, atol=1e-9)
    np.testing.assert_allclose(r.platform_clearance_mm, plat, atol=1e-9)
    assert (part < 0).any() and (part >= cfg.report_mm).any()  # contacts, and rows far from every bead
    assert np.array_equal(r.collides, (part < 0) | (plat < 0))


def test_joint_spline_equals_scipys_natural_cubic_spline():
    """The timing's directly built natural cubic spline equals scipy's CubicSpline (values and derivatives,
    inside and beyond the knots)."""
    from scipy.interpolate import CubicSpline

    from inf3dp_ros.robot.timing import _spline

    rng = np.random.default_rng(1)
    for n in (4, 5, 17, 300):
        s = np.cumsum(rng.uniform(0.05, 3.0, n))
        q = rng.normal(size=(n, 6))
        ref, sp = CubicSpline(s, q, axis=0, bc_type="natural"), _spline(s, q)
        x = np.linspace(s[0] - 0.5, s[-1] + 0.5, 777)
        for nu in range(4):
            np.testing.assert_allclose(sp(x, nu), ref(x, nu), atol=1e-9 * max(1.0, np.abs(ref(x, nu)).max()))
