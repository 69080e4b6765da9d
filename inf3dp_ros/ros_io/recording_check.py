"""Checks of a recorded execution against its plan and against a model of the controller, ROS-free
(reading a rosbag2 bag needs the message packages, not a running ROS).

- :func:`replay`: the recorded ``JointTrajectory`` messages through a model of Jazzy's JointTrajectoryController
  written here, independently of the mock hardware's (:mod:`~inf3dp_ros.ros_io.jtc`): each message's first
  sample at the controller time the recording's ``~/execution`` gives (``executing_since``), its trajectory
  time from there on at the speed scaling the recorded ``controller_state`` shows in each 50 Hz window, cubic
  Hermite interpolation through its points (before the first point: from the state at the first sample).
- :func:`check_recording`: the replay's worst difference to ``/joint_states``; the nozzle tip (forward
  kinematics of ``/joint_states`` through the URDF on ``/robot_description``) against the planned tip path
  while extruding; the extruded volume (``/inf3dp/extruder/state``) against the plan's per millimetre of
  planned path (overall and where the controller ran at 30 %); the volume extruded while the motion stood
  paused; ``/joint_states`` rate and gaps.
- :func:`verdict`: which of them miss the targets (:class:`RecordingTargets`); ``inf3dp check BAG PLAN``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import PlanError
from .topics import (
    CONTROLLER_STATE_TOPIC,
    EXECUTION_TOPIC,
    EXTRUSION_TRAJECTORY_TOPIC,
    JOINT_NAMES,
    JOINT_TRAJECTORY_TOPIC,
)


# -- reading the recording -------------------------------------------------------------------------------
def read_bag(bag: Path) -> dict:
    from rclpy.serialization import deserialize_message

    from .mcap_io import read_messages
    from .message_values import message_class as get_message

    files = sorted(bag.glob("*.mcap")) if bag.is_dir() else [bag]
    types = {"/joint_states": "sensor_msgs/msg/JointState",
             JOINT_TRAJECTORY_TOPIC: "trajectory_msgs/msg/JointTrajectory",
             EXECUTION_TOPIC: "inf3dp_msgs/msg/ExecutionState",
             EXTRUSION_TRAJECTORY_TOPIC: "inf3dp_msgs/msg/ExtrusionTrajectory",
             CONTROLLER_STATE_TOPIC: "control_msgs/msg/JointTrajectoryControllerState",
             "/inf3dp/extruder/state": "inf3dp_msgs/msg/ExtruderState", "/robot_description": "std_msgs/msg/String"}
    cls = {k: get_message(v) for k, v in types.items()}
    out = {k: [] for k in types}
    for f in files:
        for m in read_messages(f, list(types)):
            out[m.topic].append(deserialize_message(m.data, cls[m.topic]))
    return out


def ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def dur_ns(d) -> int:
    return int(d.sec) * 1_000_000_000 + int(d.nanosec)


# -- the independent controller model ----------------------------------------------------------------------
class ReplayMessage:
    def __init__(self, jt):
        perm = [list(jt.joint_names).index(j) for j in JOINT_NAMES]
        self.stamp = ns(jt.header.stamp)
        self.t = np.array([dur_ns(p.time_from_start) for p in jt.points], np.int64)
        self.q = np.array([np.asarray(p.positions)[perm] for p in jt.points])
        self.qd = np.array([np.asarray(p.velocities)[perm] for p in jt.points])

    def sample(self, rel_ns: np.ndarray, before: tuple | None = None) -> np.ndarray:
        """Positions at trajectory times ``rel_ns``: cubic Hermite through the points; before the first point
        from ``before`` = (trajectory time, positions, velocities) of the state at the first sample to the
        first point (cubic Hermite too), or the first point; after the last: the last point."""
        t = self.t.astype(float) * 1e-9
        xr = np.asarray(rel_ns, float) * 1e-9
        x = np.clip(xr, t[0], t[-1])
        if len(t) == 1:  # one point: held from its time on
            out = np.tile(self.q[0], (len(x), 1))
        else:
            i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, len(t) - 2)
            out = _hermite(t[i], self.q[i], self.qd[i], t[i + 1], self.q[i + 1], self.qd[i + 1], x)
        early = xr < t[0]
        if before is not None and np.any(early):
            tb, qb, vb = before
            n = int(early.sum())
            out[early] = _hermite(np.full(n, tb * 1e-9), np.tile(qb, (n, 1)), np.tile(vb, (n, 1)), np.full(n, t[0]),
                                  np.tile(self.q[0], (n, 1)), np.tile(self.qd[0], (n, 1)), xr[early])
        return out


def _hermite(t0, q0, v0, t1, q1, v1, x):
    h = (t1 - t0)[:, None]
    u = ((x - t0)[:, None]) / h
    h00, h10, h01, h11 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u, -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * q0 + h10 * h * v0 + h01 * q1 + h11 * h * v1


def _activations(rec: dict) -> tuple[list, list, list, int]:
    """The messages the controller executed, paired with when it first sampled each: ``(acts, msgs, gaps,
    unpaired)``, ``acts[k]`` = (first sample time, stamp) of ``msgs[k]`` in time order (``None``: the hold at
    the current position that a stop, a fault or a cancelled goal commands); ``gaps``: (from, to) controller
    times where a message ran that ``~/execution`` did not report (two started within one of its 50 Hz
    windows: its ``activations`` count jumps by more than one), whose cycles are not compared; ``unpaired``:
    how many reported activations match no recorded message.

    ``~/execution`` names the executing message by its stamp and the ``time_from_start`` of its last point
    (``executing_chunk_stamp``, ``executing_chunk_end``); copies of one message are identical."""
    by_key = {}
    for jt in rec[JOINT_TRAJECTORY_TOPIC]:
        m = ReplayMessage(jt)
        by_key.setdefault((m.stamp, int(m.t[-1])), m)
    acts, msgs, gaps, unpaired = [], [], [], 0
    seen = set()
    prev_t, prev_n = None, None  # the previous ~/execution message's time and activation count
    for e in rec[EXECUTION_TOPIC]:
        t_e, since, stamp = ns(e.header.stamp), ns(e.executing_since), ns(e.executing_chunk_stamp)
        end, n = dur_ns(e.executing_chunk_end), int(e.activations)
        if since > 0 and (since, stamp, end) not in seen:
            seen.add((since, stamp, end))
            if stamp == 0 and end == 0:
                m = None  # the controller's hold
            else:
                m = by_key.get((stamp, end))
                if m is None:
                    unpaired += 1
            if m is not None or stamp == 0 and end == 0:
                acts.append((since, stamp))
                msgs.append(m)
            if prev_n is not None and n - prev_n > 1 and prev_t is not None:
                gaps.append((prev_t, since))  # another message ran in this window
        prev_t, prev_n = t_e, n
    order = np.argsort([a[0] for a in acts], kind="stable")
    return [acts[i] for i in order], [msgs[i] for i in order], gaps, unpaired


def replay(rec: dict, dt_ns: int = 2_000_000) -> dict:
    """Replays the recorded messages; returns the recorded and replayed joint positions per cycle."""
    acts, msgs, gaps, unpaired = _activations(rec)
    if not acts:
        raise PlanError("the recording holds no trajectory message that the controller reported executing")
    js_t = np.array([ns(m.header.stamp) for m in rec["/joint_states"]], np.int64)
    js_q = np.array([np.asarray(m.position) for m in rec["/joint_states"]])
    # controller_state: trajectory time reached at 50 Hz boundaries
    cs_t = np.array([ns(m.header.stamp) for m in rec[CONTROLLER_STATE_TOPIC]], np.int64)
    cs_r = np.array([dur_ns(m.reference.time_from_start) for m in rec[CONTROLLER_STATE_TOPIC]], np.int64)
    rel = np.full(len(js_t), np.nan)
    which = np.full(len(js_t), -1)
    act_t = np.array([a[0] for a in acts], np.int64)
    for k, (tu, stamp) in enumerate(acts):
        t_end = acts[k + 1][0] if k + 1 < len(acts) else js_t[-1] + 1
        sel = (js_t >= tu) & (js_t < t_end)
        if not np.any(sel):
            continue
        # trajectory time: tu - stamp at the first sample, then per 50 Hz window the controller_state's rate
        cyc = js_t[sel]
        r0 = tu - stamp if stamp else 0  # a zero stamp starts the trajectory at its first sample
        # (a state before the trajectory's start shows 0: time_from_start cannot be negative; not used)
        keep = (cs_t >= tu) & (cs_t < t_end) & (cs_r > 0)
        bt, br = np.r_[tu, cs_t[keep]], np.r_[r0, cs_r[keep]]
        rel[sel] = np.interp(cyc, bt, br, right=np.nan)
        # after the last state of this message, up to the next message's first sample: still the window that
        # the next message's first state ends (a window runs at one scaling)
        tail = sel & ~np.isfinite(rel)
        if np.any(tail):
            rate = None
            if k + 1 < len(acts):
                tn, sn = acts[k + 1]
                nxt = np.flatnonzero(cs_t >= tn)
                if len(nxt) and cs_t[nxt[0]] - bt[-1] <= 20_000_000 and cs_t[nxt[0]] > tn:
                    rate = (cs_r[nxt[0]] - (tn - sn if sn else 0)) / (cs_t[nxt[0]] - tn)
            # otherwise the window's scaling is not in the recording (it may have changed at the window's start):
            # those cycles are not compared
            if rate is not None:
                rel[tail] = br[-1] + rate * (js_t[tail] - bt[-1])
        which[sel] = k
    in_gap = np.zeros(len(js_t), bool)
    for a, b in gaps:  # a message ran there whose activation ~/execution did not report: not compared
        in_gap |= (js_t >= a) & (js_t < b)
    rel[in_gap] = np.nan
    ok = np.isfinite(rel) & (which >= 0)
    rep = np.full_like(js_q, np.nan)
    js_v = np.array([np.asarray(m.velocity) for m in rec["/joint_states"]])
    for k in np.unique(which[ok]):
        sel = ok & (which == k)
        tu, stamp = acts[k]
        j = int(np.searchsorted(js_t, tu)) - 1  # the state the controller read at the first sample
        if msgs[k] is None:  # the hold: where the controller stood at its first sample
            rep[sel] = js_q[max(j, 0)]
            continue
        before = (tu - stamp if stamp else 0, js_q[j], js_v[j]) if j >= 0 else None
        rep[sel] = msgs[k].sample(rel[sel], before)
    # the messages of the print: those an extrusion trajectory goes with (same stamp, same last point time, as
    # the controller pairs them); others (the hold the trajectory node sends until the controller acknowledges
    # it) carry no plan time
    # plan time: the trajectory time, except in a message's braking tail (a stream that came late), where the
    # extrusion trajectory's ``progress`` says how far along the plan the slowing motion has come
    twins = {}
    for e in rec.get(EXTRUSION_TRAJECTORY_TOPIC, []):
        if len(e.time_from_start):
            et_ns = np.array([dur_ns(d) for d in e.time_from_start], np.int64)
            pr = np.round(np.asarray(e.progress, float) * 1e9) if len(e.progress) == len(et_ns) else et_ns
            twins[(ns(e.header.stamp), int(et_ns[-1]))] = (et_ns.astype(float), np.asarray(pr, float))
    printing = np.array([m is not None and (m.stamp, int(m.t[-1])) in twins for m in msgs], bool)
    plan_rel = np.full(len(js_t), np.nan)
    for k in np.flatnonzero(printing):
        sel = (which == k) & np.isfinite(rel)
        if np.any(sel):
            et_f, pr = twins[(msgs[k].stamp, int(msgs[k].t[-1]))]
            plan_rel[sel] = np.interp(rel[sel], et_f, pr)
    last = [m for m, p in zip(msgs, printing) if p]
    # before the first activation the robot stands where it starts
    return {"t": js_t, "q": js_q, "replay": rep, "rel": rel, "plan_rel": plan_rel, "activations": len(acts),
            "unpaired": unpaired, "gap_cycles": int(in_gap.sum()), "compared": int(ok.sum()), "act_t": act_t,
            "last_point_s": float(last[-1].t[-1]) * 1e-9 if last else 0.0}


# -- the checks ------------------------------------------------------------------------------------------
def tip_positions(urdf: str, q: np.ndarray) -> np.ndarray:
    from .tf import RobotFrames

    fr = RobotFrames(urdf)
    return np.array([fr.pose("nozzle_tip", dict(zip(JOINT_NAMES, qi)))[:3, 3] for qi in q])


def check_recording(rec: dict, plan_dir: Path) -> dict:
    """All the checks of the module docstring on a recording read by :func:`read_bag`, against the plan
    (directory with the ``trajectory.npz`` that was executed)."""
    from scipy.spatial import cKDTree

    res: dict = {}
    rp = replay(rec)
    ok = np.isfinite(rp["replay"][:, 0])
    err = np.abs(rp["replay"][ok] - rp["q"][ok])
    res["replay"] = {"cycles_compared": int(ok.sum()), "cycles": len(rp["t"]), "messages_activated": rp["activations"],
                     "activations_unpaired": rp["unpaired"], "cycles_in_unreported_activations": rp["gap_cycles"],
                     "max_error_rad": float(err.max()) if err.size else float("nan"),
                     "p99_error_rad": float(np.percentile(err.max(axis=1), 99)) if err.size else float("nan")}
    js_t = rp["t"]
    gaps = np.diff(js_t) * 1e-6
    span = (js_t[-1] - js_t[0]) * 1e-9
    res["joint_states"] = {"messages": len(js_t), "rate_hz": (len(js_t) - 1) / span,
                           "gaps_over_10ms": int((gaps > 10).sum()), "max_gap_ms": float(gaps.max()),
                           "missing": int(round(span * 500)) + 1 - len(js_t)}
    # planned tip path and volume along plan time
    urdf = rec["/robot_description"][-1].data
    d = np.load(plan_dir / "trajectory.npz")
    from .stream import sample

    S = sample(d["t"], d["q"], d["flow"])
    plan_tip = tip_positions(urdf, S.q) * 1e3  # mm
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(plan_tip, axis=0), axis=1))]
    vcum = np.r_[0.0, np.cumsum(S.flow[:-1] * S.dt)] * 1e9  # mm^3 along plan time
    # extruder states: volume and plan time reached at that cycle (from the replay's trajectory time; the
    # trajectory node prepends an approach move: plan time = trajectory time of the print's messages)
    ext = rec["/inf3dp/extruder/state"]
    et = np.array([ns(m.header.stamp) for m in ext], np.int64)
    ev = np.array([m.volume_extruded for m in ext]) * 1e9
    eflow = np.array([m.flow for m in ext])
    extruding = np.array([m.extruding for m in ext])
    # tip of the executed motion while extruding
    jt_idx = np.clip(np.searchsorted(js_t, et), 0, len(js_t) - 1)
    on = extruding & (np.abs(js_t[jt_idx] - et) == 0)
    tip = tip_positions(urdf, rp["q"][jt_idx[on]]) * 1e3
    dense = np.concatenate([plan_tip[:-1, None, :] + (plan_tip[1:] - plan_tip[:-1])[:, None, :]
                            * np.linspace(0, 1, 8, endpoint=False)[None, :, None]], axis=0).reshape(-1, 3)
    dist, _ = cKDTree(dense).query(tip)
    res["path"] = {"samples_extruding": int(on.sum()), "max_tip_deviation_mm": float(dist.max()) if dist.size else 0.0,
                   "p99_tip_deviation_mm": float(np.percentile(dist, 99)) if dist.size else 0.0}
    # volume per mm: the plan time each extruder state was reached at (the replay's trajectory time, minus the
    # approach move the trajectory node puts before the plan: the last message ends where the plan ends)
    rel_at = rp["plan_rel"][jt_idx] * 1e-9
    # a state whose cycle's /joint_states is not in the recording (lost) has no plan time: not mapped
    valid = np.isfinite(rel_at) & (js_t[jt_idx] == et)
    offset = rp["last_point_s"] - S.duration
    s_plan = np.clip(rel_at - offset, 0.0, S.duration)
    s_run = np.maximum.accumulate(np.where(valid, s_plan, 0.0))  # furthest plan time reached
    v_exec = ev - ev[0]
    # volume executed up to each plan time, against the plan's, in bins of 1 mm of planned tip path
    edges_s = np.interp(np.arange(0.0, arc[-1], 1.0), arc, S.t)
    first = np.searchsorted(s_run, edges_s, side="left")  # first state at or beyond each edge
    ok_e = first < len(s_run)
    v_exec_b = np.where(ok_e, v_exec[np.minimum(first, len(v_exec) - 1)], np.nan)
    v_plan_b = np.interp(s_run[np.minimum(first, len(s_run) - 1)], S.t, vcum)
    dv, dp = np.diff(v_exec_b), np.diff(v_plan_b)
    printing = np.isfinite(dv) & (dp > 0.2 * np.median(dp[dp > 0])) if np.any(dp > 0) else dp > 0
    ratio = dv[printing] / dp[printing]
    bins = np.arange(0.0, arc[-1], 1.0)
    a_at = np.interp(s_run, S.t, arc)
    res["volume"] = {"bins_1mm": int(printing.sum()), "max_abs_dev_pct": float(np.max(np.abs(ratio - 1)) * 100),
                     "p99_abs_dev_pct": float(np.percentile(np.abs(ratio - 1), 99) * 100),
                     "total_exec_mm3": float(v_exec[-1]), "total_plan_mm3": float(vcum[-1]),
                     "total_dev_pct": float((v_exec[-1] / vcum[-1] - 1) * 100)}
    # the slowed-down part: bins executed while the controller_state rate was ~0.3
    cs_t = np.array([ns(m.header.stamp) for m in rec[CONTROLLER_STATE_TOPIC]], np.int64)
    cs_r = np.array([dur_ns(m.reference.time_from_start) for m in rec[CONTROLLER_STATE_TOPIC]], np.int64)
    rate = np.diff(cs_r) / np.maximum(np.diff(cs_t), 1)
    slow_t = cs_t[1:][np.abs(rate - 0.3) < 1e-6]
    if len(slow_t):
        a_slow = np.interp([slow_t.min(), slow_t.max()], et, a_at)
        sel = printing & (bins[:-1] >= a_slow[0]) & (bins[1:] <= a_slow[1])
        r_slow = dv[sel] / dp[sel]
        res["volume"]["bins_at_30pct"] = int(sel.sum())
        res["volume"]["max_abs_dev_pct_at_30pct"] = float(np.max(np.abs(r_slow - 1)) * 100) if sel.any() else None
    # pause: from the first cycle the motion stops to the resume, no volume
    moving = np.r_[False, np.any(np.abs(np.diff(rp["q"], axis=0)) > 0, axis=1)]
    pauses = []
    st = [(ns(e.header.stamp), e.state) for e in rec[EXECUTION_TOPIC]]
    p_on = [t for (t, s), (_, s0) in zip(st[1:], st[:-1]) if s == "paused" and s0 != "paused"]
    for tp in p_on:
        # the first cycle at or after the pause request's window start where the robot is still
        k0 = int(np.searchsorted(js_t, tp - 20_000_000))
        k = k0 + int(np.argmax(~moving[k0:]))
        t_stop = js_t[k]
        k1 = k + int(np.argmax(moving[k:])) if np.any(moving[k:]) else len(js_t) - 1
        t_go = js_t[k1]
        inside = (et >= t_stop) & (et < t_go)
        v0 = np.interp(t_stop, et, ev)
        v_in = ev[inside]
        pauses.append({"stopped_at_s": (t_stop - js_t[0]) * 1e-9, "held_s": (t_go - t_stop) * 1e-9,
                       "volume_while_stopped_mm3": float(np.max(np.abs(v_in - v0))) if v_in.size else 0.0,
                       "max_flow_while_stopped": float(np.max(np.abs(eflow[inside]))) if inside.any() else 0.0})
    res["pauses"] = pauses
    return res


@dataclass
class RecordingTargets:
    """What an execution must meet (the bars of :func:`verdict`)."""

    max_replay_error_rad: float = 1e-3
    max_tip_deviation_mm: float = 0.1
    max_volume_dev_pct: float = 1.0
    max_pause_volume_mm3: float = 0.0
    max_joint_state_gap_ms: float = 10.0


def verdict(res: dict, targets: RecordingTargets | None = None) -> list[str]:
    """The checks of :func:`check_recording`'s result ``res`` that miss ``targets``, each as a sentence
    (empty: every check passes)."""
    tg = targets or RecordingTargets()
    bad = []
    rp, pa, vo, js = res["replay"], res["path"], res["volume"], res["joint_states"]
    if not (rp["cycles_compared"] > 0 and rp["max_error_rad"] <= tg.max_replay_error_rad):
        bad.append(f"the replay through the controller model differs from /joint_states by up to "
                   f"{rp['max_error_rad']:.2e} rad over {rp['cycles_compared']} cycles (at most "
                   f"{tg.max_replay_error_rad:g})")
    if pa["max_tip_deviation_mm"] > tg.max_tip_deviation_mm:
        bad.append(f"the nozzle tip leaves the planned path by up to {pa['max_tip_deviation_mm']:.3f} mm while "
                   f"extruding (at most {tg.max_tip_deviation_mm:g})")
    if vo["max_abs_dev_pct"] > tg.max_volume_dev_pct:
        bad.append(f"the volume per mm of path deviates from the plan by up to {vo['max_abs_dev_pct']:.2f} % "
                   f"(at most {tg.max_volume_dev_pct:g} %)")
    for p in res.get("pauses", []):
        if p["volume_while_stopped_mm3"] > tg.max_pause_volume_mm3 + 1e-12:
            bad.append(f"{p['volume_while_stopped_mm3']:.3g} mm^3 extruded while the motion stood paused at "
                       f"{p['stopped_at_s']:.1f} s")
    if js["max_gap_ms"] > tg.max_joint_state_gap_ms or js["missing"] > 0:
        bad.append(f"/joint_states has gaps up to {js['max_gap_ms']:.1f} ms, {js['missing']} messages missing")
    return bad
