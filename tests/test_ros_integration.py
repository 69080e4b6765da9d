"""Multi-process integration of the node suite: mock hardware, trajectory node, planner and recorder each in
their own process, services called from this (separate) process, rates measured, the MCAP read back with
``rosbags`` and ``mcap_ros2``. Uses a pre-made tiny plan (no training) to keep CI short."""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from ros_fixtures import REPO, Client, NodeProc, make_tiny_plan, private_ros_env, ros_available

pytestmark = [pytest.mark.ros, pytest.mark.skipif(not ros_available(), reason="rclpy / inf3dp_msgs not installed")]
SPEED = 2.0


@pytest.fixture(scope="module")
def suite(tmp_path_factory):
    env = private_ros_env()
    root = tmp_path_factory.mktemp("ros_suite")
    plan = make_tiny_plan(root, duration_s=4.0)
    models = root / "models"
    models.mkdir()
    (models / "broken.obj").write_text("this is not a mesh\n")
    mcap = root / "print.mcap"
    procs = {
        "recorder": NodeProc("nodes.recorder", ["--out", str(mcap), "--stats", str(root / "rec.json")], root, env),
        "mock": NodeProc("nodes.mock_hardware", ["--speed", str(SPEED)], root, env),
        "trajectory": NodeProc("nodes.trajectory", ["--plan-root", str(root), "--wait-subscribers", "2"], root, env),
        "planner": NodeProc("nodes.planner", ["--model-root", str(models), "--plan-root", str(root)], root, env),
    }
    procs["recorder"].start()
    time.sleep(1.0)
    for k in ("mock", "trajectory", "planner"):
        procs[k].start()
    client = Client()
    yield dict(env=env, root=root, plan=plan, models=models, mcap=mcap, procs=procs, client=client)
    client.close()
    for p in procs.values():
        p.stop()


def test_robot_stage_through_the_service(suite):
    """~/compute_trajectory runs the real robot stage on the pre-made waypoints/motion and executes it (with the
    approach move from wherever the robot stands)."""
    import shutil

    from inf3dp_msgs.msg import ExecutionState
    from inf3dp_msgs.srv import ComputeTrajectory, GetStatus

    pytest.importorskip("inf3dp_ros.robot.pipeline")
    c: Client = suite["client"]
    plan = suite["root"] / "tiny_robot"
    shutil.copytree(suite["plan"], plan)
    (plan / "trajectory.npz").unlink()
    execs = []
    sub = c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
    r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", timeout=240.0, plan_dir=str(plan),
               options_json="{}", execute=True)
    assert r.success, r.message
    assert (plan / "trajectory.npz").is_file() and json.loads(r.metrics_json)["reachable_fraction"] == 1.0
    assert c.spin_until(lambda: any(e.trajectory_id == r.trajectory_id and e.state == "idle"
                                    and e.chunks_done == r.chunk_count for e in execs), 120.0)
    assert execs[-1].refused_chunks == 0
    last = {}

    def stream_done():
        last["st"] = c.call(GetStatus, "/inf3dp/trajectory/get_status")
        return last["st"].state != "streaming"
    assert c.spin_until(stream_done, 10.0)
    assert last["st"].state == "succeeded" and not last["st"].busy, last["st"].message
    c.node.destroy_subscription(sub)


def test_pipeline_executes_and_records(suite):
    from inf3dp_msgs.msg import ExecutionState
    from inf3dp_msgs.srv import ComputeTrajectory, GetStatus
    from sensor_msgs.msg import JointState

    c: Client = suite["client"]
    st = c.call(GetStatus, "/inf3dp/trajectory/get_status", plan_dir=str(suite["plan"]))
    assert not st.busy and "trajectory" in list(st.completed_stages)

    stamps, wall = [], []
    execs = []
    c.node.create_subscription(JointState, "/joint_states",
                               lambda m: (stamps.append(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9),
                                          wall.append(time.monotonic())), 1000)
    c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
    assert c.spin_until(lambda: len(stamps) > 50, 20.0), "no /joint_states from the mock hardware"

    t0 = time.monotonic()
    r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(suite["plan"]),
               options_json=json.dumps({"reuse_existing": True}), execute=True)
    rtt = time.monotonic() - t0
    assert r.success, r.message
    assert r.trajectory_id and r.chunk_count >= 4 and r.point_count >= 2000  # messages of the receding horizon
    tid = r.trajectory_id

    def finished():
        return any(e.trajectory_id == tid and e.state == "idle" and e.chunks_done == r.chunk_count for e in execs)

    assert c.spin_until(finished, 60.0), f"not executed; last state: {execs[-1] if execs else None}"
    last = [e for e in execs if e.trajectory_id == tid][-1]
    assert last.refused_chunks == 0 and last.message == ""
    # moved along the plan: the final position is the trajectory's end point
    d = np.load(suite["plan"] / "trajectory.npz")
    q_end = d["q"][-1]
    c.spin_for(0.3)
    js = []
    sub = c.node.create_subscription(JointState, "/joint_states", js.append, 10)
    assert c.spin_until(lambda: len(js) > 0, 5.0)
    c.node.destroy_subscription(sub)
    assert np.allclose(np.array(js[-1].position), q_end, atol=1e-6)

    # rates seen by this (Python, test) subscriber: stamps advance 2 ms per message on the simulated clock;
    # a busy test process may drop some (its queue overflows), so the loss-free figures are asserted on the
    # recorder below
    s = np.array(stamps)
    assert np.all(np.diff(s) > 0)
    assert np.min(np.diff(s)) == pytest.approx(0.002, abs=1e-6)
    rate = (len(s) - 1) / (s[-1] - s[0])
    w = np.array(wall)
    print(f"joint states at the test subscriber: {rate:.1f} Hz on stamps, {(len(w) - 1) / (w[-1] - w[0]):.0f} Hz "
          f"wall; compute_trajectory round trip {rtt * 1e3:.0f} ms")

    # stop the recorder: SIGINT finalises the MCAP
    rec = suite["procs"]["recorder"]
    assert rec.stop() == 0, rec.text()
    _check_recording(suite["mcap"], tid, r.chunk_count)
    _check_replay_through_controller_model(suite["mcap"], tid, suite["plan"])
    stats = json.loads((suite["root"] / "rec.json").read_text())
    assert stats["joint_states"]["gaps_over_10ms"] == 0
    assert stats["joint_states"]["lost_by_sequence_number"] == 0
    assert stats["joint_states"]["largest_gap_ms"] <= 2.01
    assert stats["joint_states"]["rate_hz_on_stamps"] > 495.0


def _check_recording(path: Path, tid: str, chunk_count: int) -> None:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    from inf3dp_ros.ros_io.mcap_io import is_finalised

    assert is_finalised(path)
    counts: dict[str, int] = {}
    js_stamps = []
    ext_ids = set()
    jt_stamps = set()
    tid_stamps = set()
    tid_indices = []
    with AnyReader([path]) as reader:
        types = {c.topic: c.msgtype for c in reader.connections}
        assert types["/joint_states"] == "sensor_msgs/msg/JointState"
        assert types["/scaled_joint_trajectory_controller/joint_trajectory"] == "trajectory_msgs/msg/JointTrajectory"
        assert types["/inf3dp/extruder/trajectory"] == "inf3dp_msgs/msg/ExtrusionTrajectory"
        for conn, _, raw in reader.messages():
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic == "/joint_states":
                m = reader.deserialize(raw, conn.msgtype)
                js_stamps.append(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)
            elif conn.topic == "/scaled_joint_trajectory_controller/joint_trajectory":
                m = reader.deserialize(raw, conn.msgtype)
                jt_stamps.add((m.header.stamp.sec, m.header.stamp.nanosec))
                assert len(m.points) > 0 and list(m.joint_names)[0] == "shoulder_pan_joint"
            elif conn.topic == "/inf3dp/extruder/trajectory":
                e = reader.deserialize(raw, conn.msgtype)
                ext_ids.add(e.trajectory_id)
                if e.trajectory_id == tid:
                    tid_stamps.add((e.header.stamp.sec, e.header.stamp.nanosec))
                    tid_indices.append(e.chunk_index)
    # every message of the receding-horizon stream recorded, each with its extrusion (same header stamp)
    assert sorted(tid_indices) == list(range(chunk_count)) and tid_stamps <= jt_stamps
    assert tid in ext_ids
    assert counts.get("/robot_description", 0) == 1
    s = np.array(js_stamps)
    assert len(s) > 1000 and np.max(np.diff(s)) <= 0.0021 and np.min(np.diff(s)) > 0
    # the same file through mcap_ros2's decoder
    n = 0
    flows = []
    with open(path, "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            n += 1
            if channel.topic == "/inf3dp/extruder/state":
                flows.append(msg.flow)
    assert n == sum(counts.values())
    assert max(flows) > 0  # the extruder ran (flows in m^3/s)
    assert max(flows) < 1e-6


def _hermite(t0, q0, v0, t1, q1, v1, t):
    """Cubic Hermite between (t0, q0, v0) and (t1, q1, v1): the JointTrajectoryController's spline for points
    with positions and velocities (written here from its definition, independently of inf3dp_ros.ros_io.jtc)."""
    h = t1 - t0
    x = (t - t0) / h
    h00, h10, h01, h11 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x, -2 * x**3 + 3 * x**2, x**3 - x**2
    return h00 * q0 + h10 * h * v0 + h01 * q1 + h11 * h * v1


def _check_replay_through_controller_model(path: Path, tid: str, plan: Path) -> None:
    """The recorded JointTrajectory messages, replayed through an independent model of the controller (each
    message replaces the previous one on arrival, stamp = start, cubic by positions and velocities), give the
    recorded /joint_states; the nozzle tip (FK of /joint_states) stays on the planned path while extruding."""
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    from scipy.spatial import cKDTree

    from inf3dp_ros.ros_io.stream import load_trajectory, sample
    from inf3dp_ros.ros_io.tf import RobotFrames
    from inf3dp_ros.ros_io.topics import JOINT_NAMES

    ts = get_typestore(Stores.ROS2_JAZZY)
    ours, msgs, js, ext_on = set(), [], [], []
    with open(path, "rb") as f:  # publish times (the senders' system clock) order the messages as sent
        for _, channel, rec in make_reader(f).iter_messages():
            topic = channel.topic
            if topic == "/inf3dp/extruder/trajectory":
                continue
            if topic == "/scaled_joint_trajectory_controller/joint_trajectory":
                m = ts.deserialize_cdr(rec.data, "trajectory_msgs/msg/JointTrajectory")
                stamp = m.header.stamp.sec * 10**9 + m.header.stamp.nanosec
                t = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in m.points])
                msgs.append((rec.publish_time, stamp, t, np.array([p.positions for p in m.points]),
                             np.array([p.velocities for p in m.points])))
            elif topic == "/joint_states":
                m = ts.deserialize_cdr(rec.data, "sensor_msgs/msg/JointState")
                js.append((rec.publish_time, m.header.stamp.sec * 10**9 + m.header.stamp.nanosec,
                           np.array(m.position)))
    with AnyReader([path]) as reader:
        for conn, _, raw in reader.messages():
            if conn.topic == "/inf3dp/extruder/trajectory":
                e = reader.deserialize(raw, conn.msgtype)
                if e.trajectory_id == tid:
                    ours.add(e.header.stamp.sec * 10**9 + e.header.stamp.nanosec)
            elif conn.topic == "/inf3dp/extruder/command":
                m = reader.deserialize(raw, conn.msgtype)
                ext_on.append((m.header.stamp.sec * 10**9 + m.header.stamp.nanosec, bool(m.extruding)))
    msgs.sort(key=lambda m: m[0])
    msgs = [m for m in msgs if m[1] in ours]
    assert msgs
    logs = np.array([m[0] for m in msgs])
    start = msgs[0][1] + int(msgs[0][2][0] * 1e9)
    errs, tips, on_t = [], [], {t for t, on in ext_on if on}
    frames = RobotFrames()
    end = max(m[1] + int(m[2][-1] * 1e9) for m in msgs)
    for log_ns, t_ns, q in js:
        k = int(np.searchsorted(logs, log_ns, side="right")) - 1
        if k < 0 or t_ns < start or t_ns > end:
            continue
        # the message in force: the latest one sent before this state was; a state inside a message's first
        # moments (the controller may not have it yet, or moves to its first point) is not compared
        _, stamp, tt, qq, vv = msgs[k]
        rel = (t_ns - stamp) * 1e-9
        i = int(np.clip(np.searchsorted(tt, rel, side="right") - 1, 0, len(tt) - 2))
        if not tt[i] <= rel <= tt[i + 1]:
            continue
        errs.append(np.max(np.abs(_hermite(tt[i], qq[i], vv[i], tt[i + 1], qq[i + 1], vv[i + 1], rel) - q)))
        if t_ns in on_t:
            tips.append(frames.pose("nozzle_tip", dict(zip(JOINT_NAMES, q)))[:3, 3])
    assert len(errs) > 1000 and max(errs) < 1e-3, (len(errs), max(errs) if errs else None)
    print(f"controller model replay: {len(errs)} joint states, max error {max(errs):.2e} rad")
    d = load_trajectory(plan)
    s = sample(d["t"], d["q"], d.get("flow"))
    planned = np.array([frames.pose("nozzle_tip", dict(zip(JOINT_NAMES, q)))[:3, 3] for q in s.q])
    tips = np.array(tips)
    _, idx = cKDTree(planned).query(tips)
    dist = np.full(len(tips), np.inf)  # distance to the planned polyline (the two segments at the nearest sample)
    for a, b in ((idx - 1, idx), (idx, idx + 1)):
        a, b = np.clip(a, 0, len(planned) - 1), np.clip(b, 0, len(planned) - 1)
        seg = planned[b] - planned[a]
        u = np.clip(np.einsum("ij,ij->i", tips - planned[a], seg) / np.maximum(np.einsum("ij,ij->i", seg, seg),
                                                                                  1e-30), 0, 1)
        dist = np.minimum(dist, np.linalg.norm(tips - planned[a] - u[:, None] * seg, axis=1))
    assert len(tips) > 50 and dist.max() < 1e-4, (len(tips), dist.max())
    print(f"nozzle tip while extruding: {len(tips)} samples, max {dist.max() * 1e3:.4f} mm from the planned path")


def test_bad_requests_are_refused(suite):
    from inf3dp_msgs.srv import ComputeTrajectory, GenerateWaypoints, GetStatus, PlanMotion, TrainFields

    c: Client = suite["client"]
    models, root = suite["models"], suite["root"]
    P = "/inf3dp/planner/"
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "missing.obj"), plan_dir="p1")
    assert not r.success and "does not exist" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(REPO / "examples/models/cow.obj"), plan_dir="p1")
    assert not r.success and "outside the allowed root" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "../../../etc/passwd"), plan_dir="p1")
    assert not r.success and "outside" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="/tmp/elsewhere")
    assert not r.success and "outside the allowed root" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="p1",
               height=float("nan"))
    assert not r.success and "height" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="p1", height=-0.05)
    assert not r.success and "height" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="p1",
               options_json='{"seed": -3}')
    assert not r.success and "negative" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="p1",
               options_json='{"no_such_option": 1}')
    assert not r.success and "unknown option" in r.message
    r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="p1",
               options_json='not json')
    assert not r.success and "JSON" in r.message
    # numbers a client may send that no YAML front end would: refused by the service itself
    for kw, word in (({"height": 1e9}, "height"), ({"height": float("inf")}, "height"),
                     ({"options_json": '{"sdf": {"steps": 0}}'}, "sdf.steps = 0"),
                     ({"options_json": '{"guidance": {"lr": NaN}}'}, "not a finite number"),
                     ({"options_json": '{"device": "banana"}'}, "not a device"),
                     ({"up": "sideways"}, "up = 'sideways'")):
        r = c.call(TrainFields, P + "train_fields", model_path=str(models / "broken.obj"), plan_dir="p1", **kw)
        assert not r.success and word in r.message, (kw, r.message)
    r = c.call(PlanMotion, P + "plan_motion", plan_dir=str(suite["plan"]), options_json='{"epochs": 0}')
    assert not r.success and "epochs = 0" in r.message, r.message
    # out of order: waypoints before fields
    empty = root / "empty_plan"
    empty.mkdir(exist_ok=True)
    r = c.call(GenerateWaypoints, P + "generate_waypoints", plan_dir=str(empty))
    assert not r.success and ("fields" in r.message or "plan" in r.message), r.message
    r = c.call(PlanMotion, P + "plan_motion", plan_dir="no_such_plan")
    assert not r.success and "does not exist" in r.message
    r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(empty),
               options_json='{"reuse_existing": true}')
    assert not r.success and "plan" in r.message
    r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir="/etc")
    assert not r.success and "outside" in r.message
    # the node is still healthy and idle
    st = c.call(GetStatus, P + "get_status")
    assert not st.busy
    assert all(p.alive() for k, p in suite["procs"].items() if k != "recorder")


def test_mock_hardware_refuses_invalid_commands(suite):
    from builtin_interfaces.msg import Duration
    from inf3dp_msgs.msg import ExecutionState
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from inf3dp_ros.ros_io.topics import JOINT_NAMES

    c: Client = suite["client"]
    execs, js = [], []
    c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
    c.node.create_subscription(JointState, "/joint_states", js.append, 100)
    pub = c.node.create_publisher(JointTrajectory, "/scaled_joint_trajectory_controller/joint_trajectory", 10)
    assert c.spin_until(lambda: len(js) > 0 and pub.get_subscription_count() > 0, 10.0)
    q0 = np.array(js[-1].position)

    def send(points, names=JOINT_NAMES, end_velocity=None, times=None):
        jt = JointTrajectory()  # header.stamp zero: start now (on the controller's clock)
        jt.joint_names = list(names)
        for i, q in enumerate(points):
            p = JointTrajectoryPoint()
            p.positions = [float(v) for v in q]
            p.time_from_start = Duration(sec=0, nanosec=2_000_000 * (i + 1) if times is None else times[i])
            jt.points.append(p)
        if end_velocity is not None:
            for p in jt.points:
                p.velocities = [0.0] * 6
            jt.points[-1].velocities = [float(end_velocity)] + [0.0] * 5
        execs.clear()
        pub.publish(jt)

    def fault_with(word):
        return c.spin_until(lambda: any(e.state == "fault" and word in e.message for e in execs), 10.0)

    def ignored_with(word):
        return c.spin_until(lambda: any(e.state != "fault" and "ignored by the controller" in e.message
                                        and word in e.message for e in execs), 10.0)

    # refused as the JointTrajectoryController refuses them: ignored, nothing stops
    still = np.tile(q0, (5, 1))
    send(still, names=list(JOINT_NAMES[:5]) + ["gripper_joint"])
    assert ignored_with("Incoming joint gripper_joint")
    send(still, end_velocity=0.5)
    assert ignored_with("Velocity of last trajectory point of joint shoulder_pan_joint is not zero")
    send(still, times=[2_000_000, 4_000_000, 4_000_000, 6_000_000, 8_000_000])
    assert ignored_with("not strictly increasing")
    send([])
    assert ignored_with("Empty trajectory received")
    # refused as unsafe by the mock hardware: the robot stops (fault)

    bad = np.tile(q0, (5, 1))
    bad[2, 1] = math.nan
    send(bad)
    assert fault_with("NaN")
    jump = np.tile(q0, (5, 1))
    jump[3, 0] += 0.3
    send(jump)
    assert fault_with("discontinuous")
    beyond = np.tile(q0, (5, 1))
    beyond[:, 2] = q0[2]
    send(np.vstack([np.tile(q0, (1, 1)), beyond]))  # valid: clears nothing yet (still continuous)
    far = q0.copy()
    far[2] = 3.3
    send([q0 + (far - q0) * k / 400 for k in range(1, 401)])
    assert fault_with("beyond its limit")
    # the robot did not move while refusing
    c.spin_for(0.2)
    assert np.allclose(np.array(js[-1].position), q0, atol=1e-9)
    # a valid trajectory from where it stands clears the fault; pause / resume / stop
    send([q0 + np.r_[0.0005 * k, 0, 0, 0, 0, 0] for k in range(1, 1001)])
    assert c.spin_until(lambda: any(e.state == "executing" for e in execs), 10.0)
    r = c.call(Trigger, "/inf3dp/mock_hardware/pause")
    assert r.success, r.message
    c.spin_for(0.3)
    p1 = np.array(js[-1].position)
    c.spin_for(0.3)
    assert np.allclose(np.array(js[-1].position), p1)
    assert c.call(Trigger, "/inf3dp/mock_hardware/resume").success
    assert c.call(Trigger, "/inf3dp/mock_hardware/stop").success
    assert not c.call(Trigger, "/inf3dp/mock_hardware/resume").success


def test_second_call_while_running_is_refused(suite):
    import shutil

    from inf3dp_msgs.msg import Progress
    from inf3dp_msgs.srv import GenerateWaypoints, GetStatus, TrainFields
    from std_srvs.srv import Trigger

    c: Client = suite["client"]
    P = "/inf3dp/planner/"
    model = suite["models"] / "cheburashka.obj"
    shutil.copy(REPO / "examples/models/cheburashka.obj", model)
    progress = []
    c.node.create_subscription(Progress, P + "progress", progress.append, 100)
    fut = c.call_async(TrainFields, P + "train_fields", model_path=str(model), plan_dir="busy_plan", height=0.04,
                       up="y", options_json='{"preset": "cpu"}')
    assert c.spin_until(lambda: c.call(GetStatus, P + "get_status").busy or fut.done(), 30.0)
    assert not fut.done(), fut.result().message
    t0 = time.monotonic()
    st = c.call(GetStatus, P + "get_status")  # answers while the work runs
    assert time.monotonic() - t0 < 2.0
    assert st.busy and st.request == "train_fields" and st.state == "running"
    r2 = c.call(TrainFields, P + "train_fields", model_path=str(model), plan_dir="busy_plan", height=0.04, up="y")
    assert not r2.success and "busy" in r2.message
    r3 = c.call(GenerateWaypoints, P + "generate_waypoints", plan_dir="busy_plan")
    assert not r3.success
    assert c.call(Trigger, P + "cancel").success
    assert c.spin_until(fut.done, 120.0)
    r = fut.result()
    assert not r.success and "cancel" in r.message
    assert any(p.request == "train_fields" for p in progress)
    assert c.spin_until(lambda: not c.call(GetStatus, P + "get_status").busy, 10.0)


def _inf3dp(env, *argv, timeout=60):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", *argv], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def test_shell_commands(suite):
    env = suite["env"]
    r = _inf3dp(env, "call", "/inf3dp/trajectory/get_status", "inf3dp_msgs/srv/GetStatus",
                f"{{plan_dir: {suite['plan']}}}")
    assert r.returncode == 0, r.stderr
    assert "busy: false" in r.stdout and "trajectory" in r.stdout
    r = _inf3dp(env, "call", "/inf3dp/trajectory/get_status", "inf3dp_msgs/srv/GetStatus", "{no_field: 1}")
    assert r.returncode != 0 and "no field" in r.stderr
    r = _inf3dp(env, "call", "/inf3dp/planner/train_fields", "inf3dp_msgs/srv/TrainFields", '{height: "abc"}')
    assert r.returncode != 0 and "field 'height' (double) must be a number" in r.stderr and "Traceback" not in r.stderr
    r = _inf3dp(env, "call", "/nope/service", "std_srvs/srv/Trigger", "{}", "--wait", "2")
    assert r.returncode != 0 and "not available" in r.stderr
    r = _inf3dp(env, "echo", "/inf3dp/mock_hardware/execution", "--once", "--timeout", "20")
    assert r.returncode == 0, r.stderr
    assert "state:" in r.stdout and "joint_states_published" in r.stdout
    r = _inf3dp(env, "echo", "/robot_description", "--once", "--timeout", "20")
    assert r.returncode == 0 and "<robot" in r.stdout, r.stderr
    r = _inf3dp(env, "topics", "-t", "--wait", "3")  # a loaded machine discovers participants late
    assert r.returncode == 0
    assert "/joint_states [sensor_msgs/msg/JointState]" in r.stdout
    assert "/scaled_joint_trajectory_controller/joint_trajectory [trajectory_msgs/msg/JointTrajectory]" in r.stdout


def test_replay_republishes_with_timing(tmp_path):
    """Replay in a domain of its own: a recorded stream comes back with its spacing (rate 2 -> half)."""
    import os

    from rosbags.typesys import Stores, get_typestore

    from inf3dp_ros.ros_io.mcap_io import BagWriter, QosSpec

    ts = get_typestore(Stores.ROS2_JAZZY)
    f = tmp_path / "r.mcap"
    with BagWriter(f) as w:
        w.add_topic("/chatter", "std_msgs/msg/String", QosSpec(depth=100))
        w.add_topic("/latched", "std_msgs/msg/String", QosSpec(durability="transient_local", depth=1))
        w.write("/latched", ts.serialize_cdr(ts.types["std_msgs/msg/String"](data="kept"), "std_msgs/msg/String"),
                10**18)
        for i in range(20):
            w.write("/chatter", ts.serialize_cdr(ts.types["std_msgs/msg/String"](data=f"m{i}"),
                                                 "std_msgs/msg/String"), 10**18 + i * 100_000_000)
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str((int(env.get("ROS_DOMAIN_ID", "40")) + 17) % 200 + 1)
    import subprocess
    import sys

    # the subscriber runs in its own process too, on the replay's domain
    sub = subprocess.Popen([sys.executable, "-c", (
        "import rclpy,time,sys\n"
        "from rclpy.qos import QoSProfile, DurabilityPolicy\n"
        "from std_msgs.msg import String\n"
        "rclpy.init(); n=rclpy.create_node('rsub'); got=[]; lat=[]\n"
        "n.create_subscription(String,'/chatter',lambda m: got.append((time.monotonic(),m.data)),100)\n"
        "n.create_subscription(String,'/latched',lambda m: lat.append(m.data),"
        "QoSProfile(depth=1,durability=DurabilityPolicy.TRANSIENT_LOCAL))\n"
        "end=time.monotonic()+25\n"
        "while time.monotonic()<end and len(got)<20: rclpy.spin_once(n,timeout_sec=0.05)\n"
        "end=time.monotonic()+3\n"
        "while time.monotonic()<end and not lat: rclpy.spin_once(n,timeout_sec=0.05)\n"
        "print(len(got), got[-1][0]-got[0][0] if got else -1, got[0][1] if got else '', lat)\n")],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(1.0)
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "replay", str(f), "--rate", "2", "--wait", "20"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    out, err = sub.communicate(timeout=40)
    n, span, first, lat = out.split(" ", 3)
    assert int(n) == 20, err
    assert first == "m0"
    assert 0.75 < float(span) < 1.4  # 1.9 s recorded, replayed at 2x
    assert "kept" in lat
