"""Travel moves: candidate geometry, and the replanning of a move whose plain hop collides."""

from types import SimpleNamespace

import numpy as np

import inf3dp_ros.robot.travel as travel
from inf3dp_ros.robot.clearance import BODY_NAMES
from inf3dp_ros.robot.ik import quat_to_rot, rot_to_quat
from inf3dp_ros.robot.travel import TravelConfig, candidate_moves, plan_travels, upright


def _tilted(deg: float) -> np.ndarray:
    """Tool frame whose z axis leans ``deg`` from vertical towards -x."""
    a = np.radians(deg)
    R = np.array([[np.cos(a), 0, -np.sin(a)], [0, 1, 0], [np.sin(a), 0, np.cos(a)]])
    return rot_to_quat(R[None])[0]


def _axis(q):
    return quat_to_rot(np.asarray(q)[None])[0][:, 2]


def test_candidates_start_and_end_on_the_waypoints_and_back_out_along_the_tool_axis():
    q0, q1 = _tilted(60.0), _tilted(30.0)
    p0, p1 = np.zeros(3), np.array([30.0, 5.0, 2.0])
    moves = candidate_moves(p0, q0, p1, q1, z_safe=10.0, cfg=TravelConfig(retreats_mm=(15.0,)))
    assert [m[0] for m in moves] == ["hop", "retreat_15", "upright_15", "high", "lift_40", "lift_250"]
    for name, legs in moves[4:]:
        # lifts: straight up with the orientation held, transfer at the top turning, straight down held
        P = np.concatenate([L[0] for L in legs])
        assert np.allclose(P[0], p0) and np.allclose(P[-1], p1), name
        h = float(name.split("_")[1])
        rise, top, down = legs
        assert np.allclose(rise[0][:, :2], p0[:2]) and np.allclose(rise[0][-1, 2], 10.0 + h)
        assert np.allclose(np.abs(rise[1] @ q0), 1.0) and np.allclose(np.abs(down[1] @ q1), 1.0)
        assert np.allclose(down[0][:, :2], p1[:2]) and np.allclose(top[0][:, 2], 10.0 + h)
        assert np.all(np.linalg.norm(np.diff(P, axis=0), axis=1) <= 2.0 + 1e-9), name
    for name, legs in moves[:4]:
        P = np.concatenate([L[0] for L in legs])
        Q = np.concatenate([L[1] for L in legs])
        assert np.allclose(P[0], p0) and np.allclose(P[-1], p1), name
        assert abs(abs(np.dot(Q[0], q0)) - 1) < 1e-9 and abs(abs(np.dot(Q[-1], q1)) - 1) < 1e-9, name
        assert np.all(np.linalg.norm(np.diff(P, axis=0), axis=1) <= 2.0 + 1e-9), name  # knot spacing
        if name == "hop":
            continue
        # the first leg backs out 15 mm along the tool axis with the orientation held; the last approaches
        first, last = legs[0], legs[-1]
        r = 40.0 if name == "high" else 15.0
        assert np.allclose(first[0][-1], p0 + r * _axis(q0))
        assert np.allclose(np.abs(first[1] @ q0), 1.0)
        assert np.allclose(last[0][0], p1 + r * _axis(q1))
        assert np.allclose(np.abs(last[1] @ q1), 1.0)
    up = moves[2][1]
    top = np.concatenate([L[1] for L in up[2:3]])  # the transfer at the top
    assert np.allclose([_axis(q)[2] for q in top], 1.0)  # travels upright
    high = moves[3][1]
    assert np.allclose(high[2][0][:, 2], 10.0 + 250.0)  # the high move's transfer, 250 mm above the print
    assert np.allclose(_axis(upright(q0)), [0, 0, 1])
    assert np.allclose(_axis(upright(_tilted(180.0))), [0, 0, 1])  # pointing down: turned over


def test_a_colliding_hop_is_replanned(monkeypatch):
    # two runs on either side of a printed block, the tool leaning away from it; the plain hop's transfer
    # runs through the block, backing out along the tilted tool axes passes above it
    q0, q1 = _tilted(60.0), _tilted(-60.0)
    pos = np.array([[0.0, 0, 0], [1.0, 0, 0], [10.0, 0, 0], [11.0, 0, 0]])
    path = SimpleNamespace(position=pos, quat=np.array([q0, q0, q1, q1]), layer_normal=np.tile([0, 0, 1.0], (4, 1)),
                           width=np.ones(4), height=np.ones(4))
    starts, ends = np.array([0, 2]), np.array([1, 3])

    def joints_of(legs, qs, qe, i):  # "joints" = the nozzle tip position (a stand-in robot)
        return legs, [np.c_[L[0], np.zeros((len(L[0]), 3))] for L in legs]

    def fake_check(spec, q, T, p, n, w, h, cfg, k_of=None):
        x = q[:, :3]
        inside = (x[:, 0] > 4) & (x[:, 0] < 8) & (x[:, 2] < 6)  # the block
        cl = np.where(inside, -1.0, 5.0)
        cb = np.zeros((len(q), len(BODY_NAMES)), bool)
        cb[:, BODY_NAMES.index("extruder")] = inside
        return SimpleNamespace(clearance_mm=cl, collides_body=cb)

    monkeypatch.setattr(travel, "check_clearance", fake_check)
    cfg = TravelConfig(clear_mm=5.0, retreats_mm=(15.0,))
    tp = plan_travels(None, path, starts, ends, np.zeros((4, 6)), np.eye(4), 0, joints_of, cfg, None)
    assert tp.candidate_names[tp.candidate[0]] == "retreat_15"
    assert tp.colliding_knots[0] == 0 and tp.metrics()["travel_colliding_samples"] == 0
    assert tp.metrics()["travel_replanned_moves"] == 1
    P = np.concatenate([L[0] for L in tp.legs[0]])
    assert not np.any((P[:, 0] > 4) & (P[:, 0] < 8) & (P[:, 2] < 6))
    # unverified: the hop is kept and its collisions are reported
    tp0 = plan_travels(None, path, starts, ends, np.zeros((4, 6)), np.eye(4), 0, joints_of,
                       TravelConfig(clear_mm=5.0, verify=False), None)
    assert tp0.candidate[0] == 0 and tp0.metrics()["travel_colliding_samples"] > 0
    assert tp0.metrics()["travel_colliding_bodies"] == {"extruder": tp0.metrics()["travel_colliding_samples"]}


def _plan(tmp_path):
    from inf3dp_ros.robot.synthetic import layered_cylinder, write_plan

    return write_plan(tmp_path, layered_cylinder(radius_mm=20.0, layers=3, rings=1, spacing_mm=2.0), xaxis="fixed")


def test_a_run_colliding_in_the_print_branch_switches_branch(tmp_path, monkeypatch):
    import inf3dp_ros.robot.pipeline as rp
    from inf3dp_ros.robot.description import get_robot
    from inf3dp_ros.robot.ik import Placement, flange_targets
    from inf3dp_ros.robot.kinematics import fk

    spec = get_robot("ur5e")
    path = rp.load_print_path(_plan(tmp_path))
    starts, ends = rp._run_bounds(path)
    assert len(starts) == 3
    cfg = rp.TrajectoryConfig()
    res = rp._score_placement(spec, path, Placement(), cfg, None)
    b0 = res["ik"].branch
    wrist0 = np.sign(res["ik"].q[starts[1], 4])
    run1 = np.arange(starts[1], ends[1] + 1)
    q_before = res["ik"].q.copy()

    real = rp.check_clearance

    def fake(spec_, q, T, *a, k_of=None, **kw):  # the print's wrist configuration "collides" on run 1
        out = real(spec_, q, T, *a, k_of=k_of, **kw)
        hit = np.isin(k_of, run1) & (np.sign(q[:, 4]) == wrist0)
        out.collides = out.collides | hit
        return out

    monkeypatch.setattr(rp, "check_clearance", fake)
    left = rp._switch_run_branches(spec, path, res, run1, cfg)
    assert len(left) == 0
    rb = res["run_branch"]
    assert rb[0] == b0 and rb[2] == b0 and rb[1] != b0
    q = res["ik"].q
    assert np.all(np.sign(q[run1, 4]) == -wrist0) and res["ik"].ok.all()
    # the switched run's joints reach the same tool poses
    T = flange_targets(path.position, path.quat, Placement().matrix())
    assert np.abs(fk(spec, q[run1])[:, :3, 3] - T[run1, :3, 3]).max() < 1e-6
    others = np.setdiff1d(np.arange(len(q)), run1)
    assert np.array_equal(q[others], q_before[others])  # the other runs keep the print's branch


def test_reconfiguration_leg_between_two_branches(tmp_path):
    import inf3dp_ros.robot.pipeline as rp
    from inf3dp_ros.robot.description import get_robot
    from inf3dp_ros.robot.ik import Placement, flange_targets
    from inf3dp_ros.robot.kinematics import fk, ik_closed_form
    from inf3dp_ros.robot.travel import retreat_move

    spec = get_robot("ur5e")
    path = rp.load_print_path(_plan(tmp_path))
    T_bp = Placement().matrix()
    a, b = 10, 40
    Q, V = ik_closed_form(spec, flange_targets(path.position[[a, b]], path.quat[[a, b]], T_bp))
    ba = int(np.flatnonzero(V[0] & V[1])[0])
    bb = next(int(k) for k in np.flatnonzero(V[0] & V[1]) if np.sign(Q[0, k, 4]) != np.sign(Q[0, ba, 4]))
    legs = retreat_move(path.position[a], path.quat[a], path.position[b], path.quat[b], 10.0, 40.0, 2.0, True)
    legs2, lq = rp._travel_joints(spec, legs, T_bp, ba, Q[0, ba], Q[1, bb], bb, 0.005)
    assert len(legs2) == len(legs) + 1 and len(lq) == len(legs2)
    assert all(len(L[0]) == len(x) for L, x in zip(legs2, lq))
    Qall = np.concatenate(lq)
    assert np.allclose(Qall[0], Q[0, ba]) and np.allclose(Qall[-1], Q[1, bb])
    k = next(i for i, x in enumerate(lq)
             if np.abs(np.diff(x, axis=0)).max() > 0 and np.sign(x[0, 4]) != np.sign(x[-1, 4]))
    rec = lq[k]
    assert np.abs(np.diff(rec, axis=0)).max() <= 0.005 + 1e-12  # every knot within the step
    # both ends of the reconfiguration are the same tool pose (the start of the transfer leg), the knots the
    # nozzle tip's positions along the joint line; every other leg's knots reach their Cartesian targets
    tip = legs2[k][0]
    assert np.allclose(tip[0], tip[-1], atol=1e-6) and np.allclose(tip[0], legs[k][0][0], atol=1e-6)
    for i, (L, x) in enumerate(zip(legs2, lq)):
        if i == k:
            continue
        Tt = flange_targets(L[0], L[1], T_bp)
        assert np.abs(fk(spec, x)[:, :3, 3] - Tt[:, :3, 3]).max() < 1e-6, i
