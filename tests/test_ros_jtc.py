"""The JointTrajectoryController model (Jazzy semantics, UR speed scaling), the extruder that follows its
trajectory time, and the receding-horizon stream: all ROS-free."""

from __future__ import annotations

import numpy as np
import pytest

from inf3dp_ros.ros_io.horizon import ControllerProgress, HorizonConfig, HorizonStream, StreamSchedule
from inf3dp_ros.ros_io.jtc import (
    ExtruderModel,
    ExtrusionPlan,
    ScaledJointTrajectoryController,
    TrajectoryCommand,
    safety_check,
    validate,
)
from inf3dp_ros.ros_io.mock import MockController
from inf3dp_ros.ros_io.stream import approach, concat, sample
from inf3dp_ros.ros_io.topics import JOINT_NAMES

HOME = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])
MS = 1_000_000


def cmd(q, tfs, qd=None, stamp=0, names=JOINT_NAMES):
    return TrajectoryCommand.from_arrays(stamp, tfs, q, qd, joint_names=names)


def test_validation_refuses_as_the_controller_does():
    now = 10_000 * MS
    q = np.tile(HOME, (3, 1))
    t = [0.1, 0.2, 0.3]
    assert validate(cmd(q, t), now) == ""
    assert "don't match the controller joints" in validate(cmd(q[:, :5], t, names=JOINT_NAMES[:5]), now)
    bad = list(JOINT_NAMES[:5]) + ["gripper_joint"]
    assert "Incoming joint gripper_joint doesn't match" in validate(cmd(q, t, names=bad), now)
    assert validate(TrajectoryCommand(list(JOINT_NAMES), 0, np.zeros(0, np.int64), []), now) == \
        "Empty trajectory received."
    assert "not strictly increasing" in validate(cmd(q, [0.1, 0.1, 0.3]), now)
    qd = np.zeros((3, 6))
    qd[-1, 2] = 1e-3
    assert "Velocity of last trajectory point of joint elbow_joint is not zero" in validate(cmd(q, t, qd), now)
    qd[-1, 2] = 1e-9  # below float epsilon: accepted
    assert validate(cmd(q, t, qd), now) == ""
    assert "ends in the past" in validate(cmd(q, t, stamp=now - 400 * MS), now)
    assert validate(cmd(q, t, stamp=now - 250 * MS), now) == ""  # started in the past, ends in the future
    c = cmd(q, t)
    c.positions[1] = c.positions[1][:4]
    assert validate(c, now) == "Mismatch between joint_names size (6) and positions (4) at point #1."
    # the controller itself does not look for NaN: the mock's safety check does
    qn = q.copy()
    qn[1, 1] = np.nan
    assert validate(cmd(qn, t), now) == ""
    assert "NaN" in safety_check(HOME, cmd(qn, t), now)
    jump = q.copy()
    jump[1:, 0] += 0.5
    assert "discontinuous" in safety_check(HOME, cmd(jump, t), now)
    far = np.tile(HOME, (3, 1))
    far[:, 2] = 3.3
    assert "beyond its limit" in safety_check(HOME, cmd(far, t), now)
    assert "beyond its limit" in safety_check(far[0], cmd(far, t), now)


def test_start_stamp_replacement_interpolation_and_hold():
    ctl = ScaledJointTrajectoryController(HOME, dt_ns=2 * MS)
    t = 1_000 * MS
    goal = HOME + np.r_[0.1, 0, 0, 0, 0, 0]
    # positions only, start now (stamp 0): linear from the current state to the first point at 0.1 s
    assert ctl.receive(cmd([goal], [0.1]), t) == ""
    qs = []
    for k in range(60):
        ctl.update(t + k * 2 * MS)
        qs.append(ctl.q[0])
    qs = np.array(qs)
    assert qs[0] == pytest.approx(0.0)  # the first sample is the state before the trajectory
    assert qs[25] == pytest.approx(0.05, abs=1e-12)  # halfway at 50 ms
    assert qs[50:] == pytest.approx(0.1) and ctl.finished  # then it holds the last point
    # a stamp in the future: nothing moves before it (interpolation starts from the state at arrival)
    t2 = t + 60 * 2 * MS
    assert ctl.receive(cmd([HOME], [0.1], stamp=t2 + 100 * MS), t2) == ""
    ctl.update(t2)
    assert ctl.q[0] == pytest.approx(0.1)
    # replacement on arrival: a new message takes over at the next cycle, from the current state
    for k in range(1, 51):
        ctl.update(t2 + k * 2 * MS)
    mid = ctl.q[0]
    assert 0.0 < mid < 0.1
    t3 = t2 + 51 * 2 * MS
    assert ctl.receive(cmd([goal], [0.05]), t3) == ""
    ctl.update(t3)
    assert ctl.q[0] == pytest.approx(mid, abs=0.005)
    for k in range(1, 30):
        ctl.update(t3 + k * 2 * MS)
    assert ctl.q[0] == pytest.approx(0.1)
    # a refused message changes nothing
    assert ctl.receive(cmd([HOME], [0.1], qd=[np.ones(6)]), t3) != ""
    ctl.update(t3 + 31 * 2 * MS)
    assert ctl.q[0] == pytest.approx(0.1)


def test_spline_by_the_fields_given():
    ctl = ScaledJointTrajectoryController(HOME)
    # cubic: positions and velocities at both ends reproduce a cubic exactly
    tt = np.array([0.0, 0.4])
    def p(x):
        return 0.3 * x**3 - 0.2 * x**2 + 0.05 * x
    def dp(x):
        return 0.9 * x**2 - 0.4 * x + 0.05
    q = np.tile(HOME, (2, 1))
    q[:, 1] += p(tt)
    qd = np.zeros((2, 6))
    qd[:, 1] = dp(tt)
    qd[-1, 1] = 0.0
    q[-1, 1] = HOME[1] + p(0.4)
    t0 = 5_000 * MS
    assert ctl.receive(cmd(q, tt, qd, stamp=t0), t0) == ""
    ctl.update(t0)
    for k in range(1, 100):
        ctl.update(t0 + k * 2 * MS)
    # end velocity 0 instead of dp(0.4): the cubic is the Hermite one; check it against its definition
    from inf3dp_ros.ros_io.jtc import interpolate

    x, v = interpolate(0.0, q[0], qd[0], None, 0.4, q[1], qd[1], None, 0.198)
    ctl2 = ScaledJointTrajectoryController(HOME)
    ctl2.receive(cmd(q, tt, qd, stamp=t0), t0)
    for k in range(100):
        ctl2.update(t0 + k * 2 * MS)
        if k == 99:
            assert ctl2.q == pytest.approx(x, abs=1e-12) and ctl2.qd == pytest.approx(v, abs=1e-12)
    # with velocities the motion is C1 at the points; without, linear
    xl, _ = interpolate(0.0, q[0], None, None, 0.4, q[1], None, None, 0.2)
    assert xl[1] == pytest.approx(HOME[1] + 0.5 * p(0.4))


def test_speed_scaling_slows_the_trajectory_time():
    ctl = ScaledJointTrajectoryController(HOME)
    q = np.tile(HOME, (2, 1))
    q[1, 0] += 1.0
    t0 = 100 * MS
    ctl.receive(cmd(q, [0.0, 1.0], stamp=t0), t0)
    for k in range(101):
        ctl.update(t0 + k * 2 * MS)
    assert ctl.q[0] == pytest.approx(0.2, abs=1e-9)  # 0.2 s at full speed
    ctl.set_scaling(0.3)
    for k in range(101, 201):
        ctl.update(t0 + k * 2 * MS)
    assert ctl.q[0] == pytest.approx(0.26, abs=1e-9)  # 0.2 s of clock at 30 %: 0.06 s of trajectory
    ctl.set_scaling(0.0)
    for k in range(201, 260):
        ctl.update(t0 + k * 2 * MS)
    assert ctl.q[0] == pytest.approx(0.26, abs=1e-9) and np.all(ctl.qd == 0)
    with pytest.raises(ValueError):
        ctl.set_scaling(1.5)


def _plan(duration=3.0):
    t = np.linspace(0, duration, 301)
    q = HOME + np.outer(np.sin(np.pi * t / duration) ** 2, [0.3, 0.1, -0.2, 0.05, 0.1, 0.4])
    flow = np.where((t > 0.4 * duration) & (t < 0.5 * duration), 0.0, 2.0)  # mm^3/s, a travel gap
    s = sample(t, q, flow)
    return concat(approach(HOME, s.q[0], max_vel=0.5), s) if np.max(np.abs(s.q[0] - HOME)) > 1e-9 else s


def _run_stream(s, scaling_at, cfg=None, latency_cycles=1, error_cycles=0, window_s=0.0, late=None, ext_delay=0,
                overestimate=None):
    """The controller fed by the stream as the trajectory node feeds it (messages due by the plan time predicted
    from the controller's latest state, stamped on its clock, arriving ``latency_cycles`` later; the arrival is
    predicted ``error_cycles`` off; under speed scaling each message's warp covers arrivals up to ``window_s``
    late; ``late`` = (k, cycles): message k arrives that much later; each message's extrusion trajectory
    arrives ``ext_delay`` cycles after its JointTrajectory (the mock hardware's controller, which runs the
    stream here, waits for it); ``overestimate(s)``: how far ahead of the reported
    plan time ``s`` the sender believes the controller is when it decides which message is due, as when it
    extrapolates the clock of a simulator that stalled). The log holds, per cycle, the plan time reached (from
    the active message's progress), the positions, the flow, the scaling and the volume laid."""
    hs = HorizonStream(s, cfg or HorizonConfig())
    sched = StreamSchedule(hs)
    t = 1_700_000_000 * 10**9
    dt = 2 * MS
    mock = MockController(s.q[0], time_ns=t - dt)
    ctl, ext = mock.jtc, mock.ext
    inflight = []
    ext_inflight = []
    log = []
    where = ControllerProgress(sched)
    for k in range(200_000):
        now = t + k * dt
        mock.set_scaling(scaling_at(now - t))
        c = mock.user_scaling
        where.observe(now - dt, ctl.reference_time_ns * 1e-9, c)  # the latest state: the previous cycle's
        s_now = where.plan_time(now, c)
        if sched.due(s_now + (overestimate(s_now) if overestimate is not None else 0.0)):
            arrive = now + latency_cycles * dt
            if late is not None and sched.next == late[0]:
                arrive += late[1] * dt
            stamp, m = where.take(arrive + error_cycles * dt, c, window_s, sent_ns=now)
            inflight.append((arrive, stamp, m))
        while inflight and inflight[0][0] <= now:
            _, stamp, m = inflight.pop(0)
            c = TrajectoryCommand.from_arrays(stamp, m.tfs, m.q, m.qd)
            et = np.round(m.tfs * 1e9).astype(np.int64)
            plan = ExtrusionPlan(stamp, et, m.flow, m.feed_rate, m.extruding, "x", m.index, m.count,
                                 np.round(m.progress * 1e9).astype(np.int64))
            assert mock.receive(c) == "", validate(c, now)
            ext_inflight.append((now + ext_delay * dt, plan))
        while ext_inflight and ext_inflight[0][0] <= now:
            mock.add_extrusion(ext_inflight.pop(0)[1])
        mock.step()
        tag = ctl.active.tag if ctl.active is not None else None
        active = ext.plan_for(tag)
        rel_ns = ctl.reference_time_ns
        p_now = rel_ns * 1e-9 if active is None or rel_ns < active.tfs_ns[0] else active.progress_at(rel_ns) * 1e-9
        log.append((p_now, ctl.q.copy(), ext.flow, mock.scaling, ext.volume))
        if sched.done and ctl.finished:
            break
    return log, hs


def test_receding_horizon_executes_the_plan_exactly():
    s = _plan()
    log, hs = _run_stream(s, lambda t: 1.0, HorizonConfig(period_s=0.25, horizon_s=1.0))
    assert hs.count >= 5
    ref = np.array([r[0] for r in log])
    q = np.array([r[1] for r in log])
    # at every cycle the robot is on the plan at the controller's plan time (cubic through the 2 ms samples)
    j = np.clip(np.round(ref / s.dt).astype(int), 0, len(s.t) - 1)
    on_grid = np.abs(ref - j * s.dt) < 1e-8
    started = ref >= 0  # before: holding where it stands until the first message's start
    assert np.max(np.abs(q[~started] - s.q[0])) < 1e-12
    assert on_grid[started].mean() > 0.99
    assert np.max(np.abs(q[on_grid] - s.q[j[on_grid]])) < 1e-9
    assert q[-1] == pytest.approx(s.q[-1], abs=1e-12)
    vol = log[-1][4]
    assert vol == pytest.approx(np.sum(s.flow[:-1]) * s.dt, rel=1e-3)


@pytest.mark.parametrize("error_cycles,window_s", [(0, 0.0), (2, 0.0), (-2, 0.0), (0, 0.03), (-12, 0.03), (-15, 0.03),
                                                   (12, 0.03), (60, 0.03), (-100, 0.3), (100, 0.3)])
def test_speed_scaling_keeps_the_path_and_the_volume_per_length(error_cycles, window_s):
    s = _plan()

    def sc(t):
        return 1.0 if t < 1.2e9 else (0.3 if t < 3.0e9 else 1.0)

    log, hs = _run_stream(s, sc, HorizonConfig(period_s=0.25, horizon_s=1.0), error_cycles=error_cycles,
                          window_s=window_s)
    ref = np.array([r[0] for r in log])
    q = np.array([r[1] for r in log])
    vol = np.array([r[4] for r in log])
    # on the path: each message re-stamped for the slowed-down controller is sampled inside at once, at the plan
    # time predicted for its arrival: a misprediction moves the robot along the path, unless the message's warp
    # covers it (an arrival earlier than predicted, or later by up to the window)
    from scipy.spatial import cKDTree

    dense = np.stack([np.interp(np.arange(0, s.duration, s.dt / 20), s.t, s.q[:, i]) for i in range(6)], axis=1)
    dist, _ = cKDTree(dense).query(q)
    assert np.max(dist) < 5e-5, np.max(dist)  # rad: under 0.05 mm at the UR5e's 0.85 m reach
    step = np.max(np.abs(np.diff(q, axis=0)), axis=1)
    assert np.max(step) < 0.01  # no jump
    started = ref >= 0
    if error_cycles == 0 and window_s == 0 or window_s > 0 and -error_cycles * 0.002 <= window_s:  # covered
        # the plan's cubic at the plan time reached (as the extruder reads it: linear between the message's
        # points, so to within 1e-5 rad in a warp's ramp), and no cycle moves further than the plan's fastest
        # (except within 0.5 s of a change of the scaling: a message in flight then skips along the path)
        qp, _ = hs._hermite(np.clip(ref[started], 0.0, s.duration))
        assert np.max(np.abs(q[started] - qp)) < 1e-5
        scal = np.array([r[3] for r in log])
        changed = np.r_[False, np.diff(scal) != 0]
        near = np.convolve(changed.astype(float), np.ones(250), mode="full")[:len(scal)] > 0
        assert np.max(step[~near[1:]]) <= 1.001 * np.max(np.abs(np.diff(s.q, axis=0)))
    # the extruder follows the plan time reached: the volume laid up to each plan time is the plan's, so the
    # volume per length of path is as planned everywhere (bins of 50 ms of plan time)
    planned_cum = np.r_[0.0, np.cumsum(s.flow[:-1] * s.dt)]
    vplan = np.interp(ref, s.t, planned_cum)
    bins = np.arange(0.0, s.duration, 0.05)
    v_at = np.interp(bins, np.maximum.accumulate(ref), vol)
    p_at = np.interp(bins, s.t, planned_cum)
    dv, dp = np.diff(v_at), np.diff(p_at)
    printing = dp > 0.5 * np.max(dp)
    assert np.max(np.abs(dv[printing] / dp[printing] - 1)) < 0.01
    assert vol[-1] == pytest.approx(planned_cum[-1], rel=1e-6)
    assert np.max(np.abs(vol - vplan)) < 0.01 * planned_cum[-1]
    # the print took longer on the clock than its plan
    assert len(log) * s.dt > s.duration + 1.0


def test_messages_sent_early_still_hold_where_the_robot_is():
    """The sender overestimates the controller's progress by 0.6 s for a while (a stalled simulator's clock,
    extrapolated): three messages go out at once, each before its send point. Each one still starts before the
    plan time the controller reported, so the controller samples inside it (no blend off the path) and the
    path and the volume per length are executed exactly."""
    s = _plan()
    cfg = HorizonConfig(period_s=0.25, horizon_s=1.0)
    log, hs = _run_stream(s, lambda t: 1.0, cfg, overestimate=lambda s_now: 0.6 if 1.0 < s_now < 1.3 else 0.0)
    ref = np.array([r[0] for r in log])
    q = np.array([r[1] for r in log])
    vol = np.array([r[4] for r in log])
    j = np.clip(np.round(ref / s.dt).astype(int), 0, len(s.t) - 1)
    on_grid = (ref >= 0) & (np.abs(ref - j * s.dt) < 1e-8)
    assert on_grid[ref >= 0].mean() > 0.99
    assert np.max(np.abs(q[on_grid] - s.q[j[on_grid]])) < 1e-9
    planned = np.interp(ref, s.t, np.r_[0.0, np.cumsum(s.flow[:-1] * s.dt)])
    assert np.max(np.abs(vol - planned)) < 1e-3 * planned[-1]


def test_a_late_message_after_a_braking_tail_keeps_the_volume():
    """The stream is late: the robot brakes along the path in a message's tail, then the next message takes
    over; the extruder follows the plan time reached (slower in the tail), so the total volume is the plan's and
    the robot never jumps beyond 0.01 rad. What this does not hold: the late message, stamped before the robot
    braked, is sampled ahead of it (a skip along the path of up to ``stop_s / 2`` of plan time, a per-cycle
    step a few times the plan's, the skipped volume laid within a few cycles)."""
    s = _plan()
    cfg = HorizonConfig(period_s=0.25, horizon_s=1.0, stop_s=0.2)
    log, hs = _run_stream(s, lambda t: 1.0, cfg, late=(3, 450))  # 0.9 s late: past the horizon, into the tail
    q = np.array([r[1] for r in log])
    vol = log[-1][4]
    assert np.max(np.abs(np.diff(q, axis=0))) < 0.01  # no jump
    # (the tail lays the flow of the 2 ms sample it passes: within a sample's worth of the plan)
    assert vol == pytest.approx(np.sum(s.flow[:-1]) * s.dt, rel=1e-3)
    assert len(log) * s.dt > s.duration + 0.3  # it did wait


def test_extruder_stops_in_the_same_cycle_and_retracts():
    ext = ExtruderModel(retract_m=1e-3, retract_speed=0.04)
    p = ExtrusionPlan(7, np.arange(1, 101) * 2 * MS, np.full(100, 2e-9), np.full(100, 1e-3), np.ones(100, bool))
    ext.add(p)
    for k in range(10):
        ext.step(7, k * 2 * MS + 2 * MS, 1.0, True)
    assert ext.flow == pytest.approx(2e-9) and ext.extruding
    ext.step(7, 20_600_000, 0.3, True)  # speed scaling 30 %: 0.6 ms of trajectory time in 2 ms, flow follows at once
    assert ext.flow == pytest.approx(0.6e-9)
    fed = ext.filament_fed
    ext.step(7, 20_600_000, 0.3, True, halted=True)  # paused: flow 0 in this very cycle, retracting
    assert ext.flow == 0.0 and not ext.extruding and ext.feed < 0
    for _ in range(50):
        ext.step(7, 20_600_000, 0.0, True, halted=True)
    assert ext.filament_fed == pytest.approx(fed - 1e-3) and ext.priming
    ext.step(7, 20_600_000, 1.0, True)  # resume: primes before flowing
    assert ext.flow == 0.0 and ext.feed > 0
    n = 1
    while ext.priming:
        assert ext.flow == 0.0
        ext.step(7, 20_600_000, 1.0, True)
        n += 1
    assert n == 13 and ext.filament_fed == pytest.approx(fed, abs=1e-12)  # 1 mm at 40 mm/s: 25 ms
    ext.step(7, 24 * MS, 1.0, True)
    assert ext.extruding


@pytest.mark.parametrize("scaled,delays", [(False, (0, 20, 40)), (True, (0, 20))])
def test_extrusion_arriving_after_its_motion_keeps_the_volume_per_length(scaled, delays):
    # each ExtrusionTrajectory comes 40 or 80 ms after its JointTrajectory (two topics): the mock's controller
    # waits up to 50 ms for it (the pair runs as one command, later: the warp of a message sent under speed
    # scaling covers that, its window learnt from the delays); beyond, the extruder goes on with the previous
    # message's (same plan-time axis at full speed) meanwhile; no gap in the flow, no catch-up blob
    s = _plan()

    def sc(t):
        return 1.0 if not scaled or t < 1.2e9 else (0.3 if t < 3.0e9 else 1.0)

    runs = {d: _run_stream(s, sc, HorizonConfig(period_s=0.25, horizon_s=1.0), ext_delay=d, window_s=0.1)[0]
            for d in delays}
    ref_plan = {d: np.array([r[0] for r in log]) for d, log in runs.items()}
    for d, log in runs.items():
        ref = ref_plan[d]
        flow = np.array([r[2] for r in log])
        vol = np.array([r[4] for r in log])
        assert vol[-1] == pytest.approx(np.sum(s.flow[:-1]) * s.dt, rel=1e-3)
        # the volume laid against the plan time reached: the plan's, at every cycle after the start
        planned = np.interp(ref, s.t, np.r_[0.0, np.cumsum(s.flow[:-1] * s.dt)])
        started = ref > 0.05
        assert np.max(np.abs(vol[started] - planned[started])) < 0.01 * np.max(s.flow) * 0.25, d
        # the flow never exceeds the planned flow (times the scaling) by more than one sample's rounding
        assert np.max(flow) <= 1.01 * np.max(s.flow)


def test_arrival_window_covers_the_latest_arrivals_seen():
    from inf3dp_ros.ros_io.horizon import arrival_window

    assert arrival_window([0.02, 0.021], 1.0) == pytest.approx(0.1)  # too few delays seen: a safe default
    steady = [0.020] * 12
    assert arrival_window(steady, 1.0) == pytest.approx(0.04)  # the floor
    late = steady + [0.070]  # one message 50 ms later than the median
    assert arrival_window(late, 1.0) == pytest.approx(1.5 * 0.050 + 0.02)
    assert arrival_window(late, 3.0) == pytest.approx(1.5 * 0.050 + 0.06)  # a faster simulated clock: more margin
    assert arrival_window(steady + [5.0], 1.0) == pytest.approx(0.3)  # capped


def test_warp_follows_the_robot_through_the_arrival_window():
    from inf3dp_ros.ros_io.horizon import Warp

    c, window, ramp = 0.3, 0.08, 0.05
    w = Warp.for_arrival(2.0, c, window, ramp)
    assert float(w.plan_time(w.u)) == pytest.approx(2.0)  # at the predicted arrival: the predicted plan time
    # over the window the message's plan time grows at c per second of its own time, as the robot's plan time
    # grows per second of the clock while the message is in flight: any arrival in it lands where the robot is
    late = np.linspace(0.0, window, 9)
    assert np.allclose(w.plan_time(w.u + late), 2.0 + c * late, atol=1e-12)
    early = np.linspace(-0.5, 0.0, 6)
    assert np.allclose(w.plan_time(w.u + early), 2.0 + c * early, atol=1e-12)
    # then the rate rises smoothly to 1 and the message's time is plan time again
    tau = np.linspace(w.u - 0.2, w.t2 + 0.2, 20001)
    f, r = w.plan_time(tau), w.rate(tau)
    assert np.allclose(f[tau >= w.t2], tau[tau >= w.t2])
    assert np.allclose(np.gradient(f, tau)[1:-1], r[1:-1], atol=1e-6)  # rate is df/dtau, continuous
    assert np.max(np.abs(np.diff(r))) < 1e-3 and r.min() == pytest.approx(c) and r.max() == pytest.approx(1.0)
    for p in (1.5, 2.0, float(w.plan_time(w.t1 + 0.02)), w.t2 + 0.1):
        assert float(w.plan_time(w.message_time(p))) == pytest.approx(p, abs=1e-9)


def test_warped_message_lies_on_the_plan_and_keeps_its_volume():
    s = _plan()
    hs = HorizonStream(s, HorizonConfig(period_s=0.25, horizon_s=1.0))
    from inf3dp_ros.ros_io.horizon import Warp

    k = 4
    w = Warp.for_arrival(k * 0.25 - 0.02, 0.3, 0.06, 0.05)
    m = hs.warped_message(k, w, reached=k * 0.25 - 0.05)
    plain = hs.message(k, reached=k * 0.25 - 0.05)
    assert m.warp is w
    assert np.all(np.diff(m.tfs) > 0) and m.tfs[0] >= 0
    assert np.allclose(np.diff(m.tfs), s.dt)  # every dt of message time
    assert m.progress[0] <= plain.progress[0] + 1e-9  # it holds where the robot may be on arrival
    # the positions on the plan's cubic at their plan times, the velocities the plan's times the warp's rate
    qp, dqp = hs._hermite(m.progress)
    on_path = m.progress <= m.path_end_s + 1e-9
    assert np.max(np.abs(m.q[on_path] - qp[on_path])) < 1e-12
    warped = m.tfs < w.t2
    assert np.allclose(m.qd[warped], dqp[warped] * w.rate(m.tfs[warped])[:, None], atol=1e-12)
    # from t2 on, the plain message's own points
    same = np.isin(np.round(plain.tfs, 9), np.round(m.tfs[~warped], 9))
    assert np.array_equal(m.q[~warped], plain.q[same])
    # each point's volume is the plan's between its plan time and the next one's: the path part's volume
    cum = np.r_[0.0, np.cumsum(s.flow[:-1] * s.dt)]
    j = int(np.searchsorted(m.tfs, m.path_end_s - 1e-9))  # the last point of the path part (the tail follows)
    vol = np.sum((m.flow * np.r_[np.diff(m.tfs), 0.0] * m.extruding)[:j])
    assert vol == pytest.approx(np.interp(m.progress[j], s.t, cum) - np.interp(m.progress[0], s.t, cum), rel=1e-9)


def test_mock_controller_runs_a_message_with_its_extrusion():
    """While a stream runs, a trajectory that comes before its extrusion trajectory waits for it (up to
    ``pair_wait_ns``), so the extruder never runs a message's motion on the previous message's time axis."""
    s = _plan()
    hs = HorizonStream(s, HorizonConfig(period_s=0.25, horizon_s=1.0))
    t0 = 10**12
    mock = MockController(s.q[0], time_ns=t0)

    def pair(k, stamp):
        m = hs.message(k)
        cmd_k = TrajectoryCommand.from_arrays(stamp, m.tfs, m.q, m.qd)
        plan = ExtrusionPlan(stamp, np.round(m.tfs * 1e9).astype(np.int64), m.flow, m.feed_rate, m.extruding, "x",
                             k, hs.count, np.round(m.progress * 1e9).astype(np.int64))
        return cmd_k, plan

    c0, p0 = pair(0, t0 + 100 * MS)
    mock.add_extrusion(p0)
    assert mock.receive(c0) == "" and mock.jtc.pending is not None
    for _ in range(200):
        mock.step()
    c1, p1 = pair(1, t0 + 100 * MS)
    assert mock.receive(c1) == ""
    held = mock.jtc.pending
    mock.step()
    assert mock.jtc.pending is held  # not applied: its extrusion has not come
    mock.add_extrusion(p1)
    assert mock.jtc.pending is not held  # applied with it
    c2, _p2 = pair(2, t0 + 100 * MS)
    mock.receive(c2)
    key2 = (c2.stamp_ns, int(c2.tfs_ns[-1]))
    n = 0
    while all(tr is None or tr.tag != key2 for tr in (mock.jtc.pending, mock.jtc.active)):
        mock.step()
        n += 1
    assert n * 2 * MS >= mock.pair_wait_ns  # its extrusion never came: it runs after the wait
