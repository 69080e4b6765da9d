"""The recording check's controller replay on a recording made here without ROS: the mock controller executes a
receding-horizon stream whose messages all share one stamp (so only ``~/execution``'s naming of the executing
message tells them apart), some of them sent within one 50 Hz window, under changing speed scaling."""

from types import SimpleNamespace as NS

import numpy as np

from inf3dp_ros.ros_io.jtc import TrajectoryCommand
from inf3dp_ros.ros_io.mock import HOME_Q, MockController
from inf3dp_ros.ros_io.recording_check import replay
from inf3dp_ros.ros_io.topics import (
    CONTROLLER_STATE_TOPIC,
    EXECUTION_TOPIC,
    EXTRUSION_TRAJECTORY_TOPIC,
    JOINT_NAMES,
    JOINT_TRAJECTORY_TOPIC,
)

DT = 2_000_000


def _t(ns: int) -> NS:
    return NS(sec=int(ns) // 10**9, nanosec=int(ns) % 10**9)


def _path(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    q0 = np.array(HOME_Q)
    w = np.array([0.7, 0.5, 0.3, 0.9, 0.4, 0.6])
    return q0 + 0.05 * np.sin(np.outer(t, w)), 0.05 * w * np.cos(np.outer(t, w))


def _record(sends: dict[int, float], scaling: dict[int, float], cycles: int):
    """Runs the mock for ``cycles`` control cycles; at cycle k in ``sends`` a message covering the path from
    0.1 s ahead of the controller's trajectory time to ``sends[k]`` s beyond it arrives; at a cycle in
    ``scaling`` the user's speed scaling changes. Returns the recording as :func:`read_bag` gives it."""
    t0 = 1_000 * 10**9
    ctl = MockController(HOME_Q, time_ns=t0)
    stamp = t0 + 50 * DT  # every message: trajectory time 0 at the same controller time
    rec = {k: [] for k in ("/joint_states", JOINT_TRAJECTORY_TOPIC, EXECUTION_TOPIC, EXTRUSION_TRAJECTORY_TOPIC,
                           CONTROLLER_STATE_TOPIC)}
    progress = 0.0  # trajectory time reached (s), what the sender reads from the controller
    for k in range(cycles):
        if k in scaling:
            ctl.set_scaling(scaling[k])
        if k in sends:
            a = max(progress, (ctl.time_ns - stamp) * 1e-9) + 0.1
            tfs = np.arange(a, a + sends[k], 0.01)
            q, qd = _path(tfs)
            qd[-1] = 0.0  # the controller refuses a message that ends moving (replaced before it ends)
            cmd = TrajectoryCommand.from_arrays(stamp, tfs, q, qd)
            assert ctl.receive(cmd) == "", ctl.message
            rec[JOINT_TRAJECTORY_TOPIC].append(NS(
                header=NS(stamp=_t(stamp)), joint_names=list(JOINT_NAMES),
                points=[NS(time_from_start=_t(round(ti * 1e9)), positions=list(qi), velocities=list(vi))
                        for ti, qi, vi in zip(tfs, q, qd)]))
        ctl.step(boundary=k % 10 == 1)  # as the mock hardware node: a window is cycles 10n+1 .. 10n+10
        rec["/joint_states"].append(NS(header=NS(stamp=_t(ctl.time_ns)), position=ctl.q.tolist(),
                                       velocity=ctl.qd.tolist()))
        tr = ctl.jtc.active
        if tr is not None and tr.sampled:
            progress = max(progress, ctl.jtc.reference_time_ns * 1e-9)
        if k % 10 == 0:  # 50 Hz, at the last cycle of a window
            rec[CONTROLLER_STATE_TOPIC].append(NS(header=NS(stamp=_t(ctl.time_ns)),
                                                  reference=NS(time_from_start=_t(max(ctl.jtc.reference_time_ns,
                                                                                      0)))))
            tag = tr.tag if tr is not None and isinstance(tr.tag, tuple) else (0, 0)
            rec[EXECUTION_TOPIC].append(NS(
                header=NS(stamp=_t(ctl.time_ns)), executing_chunk_stamp=_t(tag[0]),
                executing_since=_t(tr.before_t if tr is not None and tr.sampled else 0),
                executing_chunk_end=_t(tag[1]), activations=ctl.jtc.activations, state=ctl.state))
    return rec


def test_replay_pairs_messages_sharing_one_stamp_and_skips_unreported_ones():
    sends = {5: 1.0}
    sends.update({k: 1.0 for k in range(40, 2000, 37)})  # one every 74 ms
    sends.update({503: 1.0, 505: 1.0, 1207: 1.0, 1208: 1.0})  # two within one window, twice
    rec = _record(sends, scaling={0: 1.0, 600: 0.3, 1300: 1.0}, cycles=2200)
    rp = replay(rec)
    assert rp["unpaired"] == 0
    ok = np.isfinite(rp["replay"][:, 0])
    err = np.abs(rp["replay"][ok] - rp["q"][ok]).max()
    assert err < 1e-9, err
    # the cycles where an unreported message ran are left out, and only those: two windows, at most 20 ms each
    assert 0 < rp["gap_cycles"] <= 2 * 10
    # all but the wait for the first message's start (trajectory time 0 at cycle 50) and the window before a
    # message that starts at a window's last cycle: that window's scaling shows in no state
    at_end = sum(1 for k in sends if k % 10 == 0 and k > 5)
    assert rp["compared"] >= 2200 - 45 - rp["gap_cycles"] - 9 * at_end


def test_replay_with_a_wrong_pairing_would_differ():
    # the same recording with ~/execution naming each message's predecessor: the replay no longer matches
    # (the check can fail)
    sends = {5: 1.0, **{k: 1.0 for k in range(40, 1200, 37)}}
    rec = _record(sends, scaling={0: 1.0, 300: 0.3, 800: 1.0}, cycles=1300)
    ends = [int(round(m.points[-1].time_from_start.sec * 1e9 + m.points[-1].time_from_start.nanosec))
            for m in rec[JOINT_TRAJECTORY_TOPIC]]
    prev = {b: a for a, b in zip(ends[:-1], ends[1:])}
    for e in rec[EXECUTION_TOPIC]:
        end = e.executing_chunk_end.sec * 10**9 + e.executing_chunk_end.nanosec
        if end in prev:
            e.executing_chunk_end = _t(prev[end])
    rp = replay(rec)
    ok = np.isfinite(rp["replay"][:, 0])
    assert np.abs(rp["replay"][ok] - rp["q"][ok]).max() > 1e-3
