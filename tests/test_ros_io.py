"""ROS-free helpers of the node suite: message definitions, MCAP writing/reading/recovery, 500 Hz sampling and
chunking, command checks, UR5e FK, request options; the mock controller's state machine."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Literal

import numpy as np
import pytest

from inf3dp_ros.errors import InputError
from inf3dp_ros.ros_io import mcap_io, msgdefs, options, stream


def _ts():
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def _cdr_joint_states(n: int):
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_JAZZY)
    JS, H, T = (ts.types[k]
                for k in ("sensor_msgs/msg/JointState", "std_msgs/msg/Header", "builtin_interfaces/msg/Time"))
    out = []
    for i in range(n):
        m = JS(header=H(stamp=T(sec=i // 500, nanosec=(i % 500) * 2_000_000), frame_id=""), name=["a"] * 6,
               position=np.full(6, 0.001 * i), velocity=np.zeros(0), effort=np.zeros(0))
        out.append(ts.serialize_cdr(m, "sensor_msgs/msg/JointState"))
    return out


def test_message_definition_is_rosbag2_style():
    d = msgdefs.message_definition("sensor_msgs/msg/JointState")
    parts = d.split("=" * 80 + "\n")
    assert "float64[] position" in parts[0]
    heads = [p.split("\n", 1)[0] for p in parts[1:]]
    assert heads == ["MSG: std_msgs/Header", "MSG: builtin_interfaces/Time"]
    ma = msgdefs.message_definition("visualization_msgs/msg/MarkerArray")
    assert "MSG: geometry_msgs/Pose" in ma and ma.count("MSG: std_msgs/Header") == 1
    assert msgdefs.type_hash("sensor_msgs/msg/JointState").startswith("RIHS01_")
    with pytest.raises(InputError):
        msgdefs.message_definition("no_pkg/msg/Nothing")


def test_mcap_roundtrip_rosbags_and_mcap_ros2(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    from rosbags.highlevel import AnyReader

    f = tmp_path / "a.mcap"
    datas = _cdr_joint_states(3000)
    with mcap_io.BagWriter(f, chunk_size=16 * 1024) as w:
        w.add_topic("/joint_states", "sensor_msgs/msg/JointState", mcap_io.QosSpec(depth=1000))
        w.add_topic("/robot_description", "std_msgs/msg/String", mcap_io.QosSpec(durability="transient_local", depth=1))
        for i, d in enumerate(datas):
            w.write("/joint_states", d, 10**18 + i * 2_000_000)
    assert mcap_io.is_finalised(f)
    with AnyReader([f]) as r:
        conn = [c for c in r.connections if c.topic == "/joint_states"][0]
        msgs = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages()]
        qos = [c for c in r.connections if c.topic == "/robot_description"][0].ext.offered_qos_profiles[0]
    assert len(msgs) == 3000 and conn.msgtype == "sensor_msgs/msg/JointState"
    assert msgs[-1].position[0] == pytest.approx(2.999)
    assert qos.durability.name == "TRANSIENT_LOCAL"
    with open(f, "rb") as fh:
        dec = [m for _, _, _, m in make_reader(fh, decoder_factories=[DecoderFactory()]).iter_decoded_messages()]
    assert len(dec) == 3000 and dec[10].header.stamp.nanosec == 20_000_000
    s = mcap_io.scan(f)
    assert s.finalised and not s.truncated and s.topics["/joint_states"].count == 3000


def test_mcap_truncated_file_is_readable_and_recoverable(tmp_path):
    from rosbags.highlevel import AnyReader, AnyReaderError

    f = tmp_path / "crash.mcap"
    w = mcap_io.BagWriter(f, chunk_size=8 * 1024)
    w.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    for i, d in enumerate(_cdr_joint_states(2000)):
        w.write("/joint_states", d, 10**18 + i * 2_000_000)
    w.flush()
    # after each closed chunk the file is complete, so a kill leaves a readable file; a file cut short otherwise
    # (here: inside its summary, plus a half-written record) is still read up to the last complete chunk
    assert mcap_io.is_finalised(f)
    raw = f.read_bytes()
    f.write_bytes(raw[:-100] + b"\x06\xff\xff\x00\x00")
    s = mcap_io.scan(f)
    assert not s.finalised and s.truncated and s.topics["/joint_states"].count == 2000
    with pytest.raises(AnyReaderError, match="magic"), AnyReader([f]):
        pass
    fixed = mcap_io.recover(f, tmp_path / "fixed.mcap")
    assert fixed.finalised and fixed.message_count == 2000
    with AnyReader([tmp_path / "fixed.mcap"]) as r:
        assert sum(1 for _ in r.messages()) == 2000
    # a cut in the middle of a chunk keeps every complete chunk before it
    data = f.read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    cut = mcap_io.scan(tmp_path / "cut.mcap")
    assert cut.truncated and 0 < cut.message_count < 2000


def test_qos_yaml_roundtrip():
    q = mcap_io.QosSpec(reliability="best_effort", durability="transient_local", depth=5)
    assert mcap_io.QosSpec.from_yaml(q.to_yaml()) == q
    humble = "- history: 3\n  depth: 0\n  reliability: 1\n  durability: 1\n"
    assert mcap_io.QosSpec.from_yaml(humble).durability == "transient_local"


def test_sampling_and_chunks_are_seamless():
    t = np.array([0.0, 0.5, 1.0, 1.5, 2.013])
    q = np.outer(t, np.ones(6)) * 0.1
    flow = np.array([1.0, 1.0, 0.0, 2.0, 2.0])
    s = stream.sample(t, q, flow)
    assert s.dt == pytest.approx(0.002)
    assert np.allclose(np.diff(s.t), 0.002) and s.t[-1] <= 2.013
    assert np.allclose(s.q[:, 0], 0.1 * s.t)
    assert np.all(s.flow[(s.t >= 1.0) & (s.t < 1.5)] == 0.0) and s.flow[0] == pytest.approx(1e-9)
    assert np.array_equal(s.extruding, s.flow > 0)
    chunks = stream.make_chunks(s, 0.5)
    assert sum(len(c.tfs) for c in chunks) == len(s.t)
    assert all(c.count == len(chunks) for c in chunks)
    assert np.allclose(chunks[0].tfs[:2], [0.002, 0.004])
    joined = np.vstack([c.q for c in chunks])
    assert np.array_equal(joined, s.q)
    area = np.pi * (stream.FILAMENT_DIAMETER_M / 2) ** 2
    assert chunks[0].feed_rate[0] == pytest.approx(1e-9 / area)
    a = stream.approach(np.zeros(6), np.full(6, 0.5), max_vel=0.5)
    assert np.allclose(a.q[0], 0) and np.allclose(a.q[-1], 0.5)
    assert np.max(np.abs(np.diff(a.q, axis=0))) / a.dt <= 0.5 + 1e-6
    assert stream.check_points(np.zeros(6), a.q[1:], np.full(len(a.q) - 1, a.dt)) == ""


def test_command_checks():
    q = np.zeros((4, 6))
    dt = np.full(4, 0.002)
    assert stream.check_points(np.zeros(6), q, dt) == ""
    bad = q.copy()
    bad[1, 3] = math.nan
    assert "NaN" in stream.check_points(np.zeros(6), bad, dt)
    bad = q.copy()
    bad[2, 2] = 3.2
    assert "beyond its limit" in stream.check_points(np.zeros(6), bad, dt)
    bad = q.copy()
    bad[0, 0] = 0.05  # 25 rad/s from the current position
    assert "discontinuous" in stream.check_points(np.zeros(6), bad, dt)
    assert "strictly increasing" in stream.check_points(np.zeros(6), q, np.array([0.002, 0.0, 0.002, 0.002]))


def test_ur5e_fk_matches_dh_table():
    T = stream.tool0_pose(np.zeros(6))
    # at q = 0: x = a2 + a3, y = -(d4 + d6), z = d1 - d5
    assert np.allclose(T[:3, 3], [-0.425 - 0.3922, -(0.1333 + 0.0996), 0.1625 - 0.0997], atol=1e-12)
    q = np.array([0.3, -1.2, 1.1, -0.4, 0.7, 0.2])
    T = stream.tool0_pose(q)
    assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    quat = stream.rot_to_quat(T[:3, :3])
    x, y, z, w = quat
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    assert np.allclose(R, T[:3, :3], atol=1e-12)


def test_the_controller_helpers_use_the_selected_robot():
    """Limits and flange poses come from the robot's description (one DH table), not a UR5e copy."""
    from inf3dp_ros.robot.description import get_robot
    from inf3dp_ros.robot.kinematics import fk

    q = np.array([[0.3, -1.2, 1.1, -0.4, 0.7, 0.2], [0.0, -1.0, 0.5, 0.1, 0.2, 0.3]])
    for robot in ("ur5e", "ur5", "ur10"):
        assert np.allclose(stream.tool0_pose(q, robot), fk(get_robot(robot), q), atol=1e-12)
    assert not np.allclose(stream.tool0_pose(q[0], "ur10"), stream.tool0_pose(q[0], "ur5e"))
    ur10 = stream.Limits.for_robot("ur10")
    assert np.allclose(ur10.velocity, get_robot("ur10").v_max) and ur10.velocity[0] < np.pi
    step = np.zeros((1, 6))
    step[0, 0] = 2.5 * 0.002  # 2.5 rad/s on the shoulder: within a UR5e's limit, beyond a UR10's
    assert stream.check_points(np.zeros(6), step, np.array([0.002])) == ""
    assert "discontinuous" in stream.check_points(np.zeros(6), step, np.array([0.002]), ur10)


@dataclasses.dataclass
class _Inner:
    steps: int = 10
    lr: float = 1e-3


@dataclasses.dataclass
class _Cfg:
    speed_mm_s: float = 20.0
    mode: Literal["a", "b"] = "a"
    flag: bool = False
    offset: float = -1.0
    inner: _Inner = dataclasses.field(default_factory=_Inner)


def test_options_are_checked():
    c = options.build_config(_Cfg, options.parse_options('{"speed_mm_s": 10, "inner": {"steps": 5}, "offset": -3}'))
    assert c.speed_mm_s == 10.0 and c.inner.steps == 5 and c.inner.lr == 1e-3 and c.offset == -3
    for text, word in (('{"speed_mm_s": -1}', "negative"), ('{"speed_mm_s": NaN}', "finite"),
                       ('{"nope": 1}', "unknown option"), ('{"mode": "c"}', "not one of"),
                       ('{"inner": {"steps": 1.5}}', "integer"), ('{"flag": 1}', "true or false"),
                       ('[1]', "JSON object"), ("{", "JSON"), ('{"inner": 3}', "object")):
        with pytest.raises(InputError, match=word):
            options.build_config(_Cfg, options.parse_options(text))
    assert options.parse_options("") == {}


def test_mock_controller_state_machine():
    """The mock hardware's state machine: JTC refusals ignored, unsafe commands fault, a safe trajectory clears
    the fault, pause (speed scaling 0, extruder retracted) / resume (primed first) / stop, message counters."""
    from inf3dp_ros.ros_io.jtc import ExtrusionPlan, TrajectoryCommand
    from inf3dp_ros.ros_io.mock import HOME_Q, MockController
    from inf3dp_ros.ros_io.topics import JOINT_NAMES

    t0 = 1_000 * 10**9
    ctl = MockController(HOME_Q, time_ns=t0)
    q0 = np.array(HOME_Q)
    path = np.array([q0 + np.r_[0.001 * k, 0, 0, 0, 0, 0] for k in range(1, 201)])
    tfs = np.arange(1, 201) * 0.002
    stamp = t0 + 10 * 2_000_000
    ctl.add_extrusion(ExtrusionPlan(stamp, np.round(tfs * 1e9).astype(np.int64), np.full(200, 1e-9),
                                    np.full(200, 1e-4), np.ones(200, bool), "t1", 0, 1))
    assert ctl.receive(TrajectoryCommand.from_arrays(stamp, tfs, path)) == ""
    assert ctl.state == "executing" and ctl.traj_id == "t1" and ctl.received == 1
    for _ in range(40):
        ctl.step()
    assert ctl.ext.extruding and ctl.ext.flow == pytest.approx(1e-9)
    q_mid = ctl.q.copy()
    assert ctl.pause() == "" and ctl.state == "paused"
    ctl.step()
    assert ctl.ext.flow == 0.0 and ctl.ext.feed < 0  # flow 0 in the cycle of the pause, retracting
    for _ in range(30):
        ctl.step()
    assert np.allclose(ctl.q, q_mid) and ctl.ext.priming
    assert ctl.resume() == ""
    for _ in range(13):  # priming: the motion waits
        ctl.step()
        assert np.allclose(ctl.q, q_mid)
    for _ in range(400):
        ctl.step()
    assert ctl.state == "idle" and np.allclose(ctl.q, path[-1]) and ctl.progress == pytest.approx(1.0)
    # refused as the controller refuses: ignored, state kept
    bad = TrajectoryCommand.from_arrays(0, [0.1], [path[-1]], joint_names=list(JOINT_NAMES[:5]) + ["x"])
    assert "doesn't match" in ctl.receive(bad) and ctl.state == "idle" and ctl.refused == 1
    # unsafe: fault, the robot holds; a safe trajectory from where it stands clears it
    jump = np.tile(path[-1], (3, 1))
    jump[1, 0] += 0.3
    assert "discontinuous" in ctl.receive(TrajectoryCommand.from_arrays(0, [0.002, 0.004, 0.006], jump))
    assert ctl.state == "fault"
    ctl.step()
    assert np.allclose(ctl.q, path[-1]) and ctl.ext.flow == 0.0
    assert ctl.receive(TrajectoryCommand.from_arrays(0, [0.1], [path[-1]])) == "" and ctl.state == "executing"
    # permuted joint names are reordered
    perm = list(reversed(JOINT_NAMES))
    assert ctl.receive(TrajectoryCommand.from_arrays(0, [0.1], [path[-1][::-1]], joint_names=perm)) == ""
    for _ in range(60):
        ctl.step()
    assert np.allclose(ctl.q, path[-1]) and ctl.state == "idle"
    assert ctl.stop() == "" and ctl.state == "stopped"
    assert "cannot resume" in ctl.resume()


def test_toolpath_arrays_in_metres_and_print_order(tmp_path):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from ros_fixtures import make_tiny_plan

    from inf3dp_ros.plan import atomic_savez
    from inf3dp_ros.rotations import quat_z_to as _quat_z_to
    from nodes.planner import toolpath_arrays

    d = make_tiny_plan(tmp_path)
    wp = np.load(d / "waypoints.npz")
    n = len(wp["position"])
    order = np.r_[np.arange(n // 2, n), np.arange(n // 2)]
    quat = np.tile([np.cos(0.25), 0.0, np.sin(0.25), 0.0], (n, 1))  # w, x, y, z
    atomic_savez(d / "motion.npz", order=order, quaternion=quat, region=np.zeros(n, np.int32),
                 collides=np.zeros(n, bool))
    a = toolpath_arrays(d)
    assert np.allclose(a["position_m"], wp["position"][order] * 1e-3)
    assert np.allclose(a["quat"][0], [0.0, np.sin(0.25), 0.0, np.cos(0.25)])  # x, y, z, w (ROS order)
    assert np.array_equal(a["kind"], wp["kind"][order])
    q = _quat_z_to(np.array([[0, 0, 1.0], [1.0, 0, 0], [0, 0, -1.0]]))
    assert np.allclose(np.linalg.norm(q, axis=1), 1.0)
    assert np.allclose(q[0], [0, 0, 0, 1])


def test_bag_directory_and_serialized_metadata_as_rosbag2_reads_them(tmp_path):
    """A bag directory opens with rosbags' rosbag2 Reader; the MCAP's ``serialized_metadata`` has rosbag2's
    fields at its root (version 9, QoS as a list) and, wrapped as rosbag2 wraps it in metadata.yaml, is a bag
    that reader opens; the file is a complete MCAP after each closed chunk (the standard reader reads it while
    it is still being written)."""
    import shutil

    import yaml
    from mcap.reader import make_reader
    from rosbags.highlevel import AnyReader
    from rosbags.rosbag2 import Reader

    ts = _ts()
    String = ts.types["std_msgs/msg/String"]
    w = mcap_io.BagWriter(tmp_path / "bag", flush_interval_s=3600.0)
    w.add_topic("/chatter", "std_msgs/msg/String", mcap_io.QosSpec(depth=100))
    w.add_topic("/latched", "std_msgs/msg/String", mcap_io.QosSpec(durability="transient_local", depth=1))
    w.add_topic("/other", "std_msgs/msg/String", mcap_io.QosSpec(depth=100))  # the same QoS as /chatter
    for i in range(30):
        w.write("/chatter", ts.serialize_cdr(String(data=f"m{i}"), "std_msgs/msg/String"), 10**18 + i * 10**7)
    w.flush()
    with open(w.path, "rb") as f:  # mid-recording: a complete MCAP already
        assert sum(1 for _ in make_reader(f).iter_messages()) == 30
    w.write("/latched", ts.serialize_cdr(String(data="kept"), "std_msgs/msg/String"), 10**18 + 10**9)
    w.close()
    assert w.path == tmp_path / "bag" / "bag_0.mcap"
    with Reader(tmp_path / "bag") as r:
        assert r.message_count == 31 and {c.topic for c in r.connections} == {"/chatter", "/latched", "/other"}
        assert r.duration == 10**9 + 1
    with AnyReader([w.path]) as r:
        assert sum(1 for _ in r.messages()) == 31
    with open(w.path, "rb") as f:
        (md,) = [m for m in make_reader(f).iter_metadata() if m.name == "rosbag2"]
    d = yaml.safe_load(md.metadata["serialized_metadata"])
    # plain YAML as rosbag2 writes it: topics with the same QoS share no anchor/alias
    assert "&id" not in md.metadata["serialized_metadata"] and "*id" not in md.metadata["serialized_metadata"]
    assert "*id" not in (tmp_path / "bag" / "metadata.yaml").read_text()
    # the fields rosbag2's YAML decoder reads (version 9), at the root
    assert d["version"] == 9 and d["storage_identifier"] == "mcap" and d["relative_file_paths"] == ["bag_0.mcap"]
    assert d["duration"]["nanoseconds"] == 10**9 and d["starting_time"]["nanoseconds_since_epoch"] == 10**18
    assert d["message_count"] == 31 and d["compression_format"] == "" and d["compression_mode"] == ""
    tm = {t["topic_metadata"]["name"]: t for t in d["topics_with_message_count"]}
    chatter = tm["/chatter"]["topic_metadata"]
    assert chatter["type"] == "std_msgs/msg/String" and chatter["serialization_format"] == "cdr"
    assert chatter["type_description_hash"].startswith("RIHS01_")
    assert isinstance(chatter["offered_qos_profiles"], list)  # version 9: a sequence, not a string
    assert tm["/latched"]["topic_metadata"]["offered_qos_profiles"][0]["durability"] == "transient_local"
    assert d["files"][0]["path"] == "bag_0.mcap" and d["files"][0]["message_count"] == 31
    assert "custom_data" in d and d["ros_distro"] == "jazzy"
    # rosbag2 writes metadata.yaml as that same mapping under rosbag2_bagfile_information
    other = tmp_path / "reindexed"
    other.mkdir()
    shutil.copy(w.path, other / "bag_0.mcap")
    (other / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": d}))
    with Reader(other) as r:
        assert r.message_count == 31
    # a new bag needs a new or empty directory
    with pytest.raises(InputError, match="exists"):
        mcap_io.BagWriter(tmp_path / "bag")


def test_recordings_that_are_not_bags_are_named(tmp_path):
    (tmp_path / "notes.mcap").write_text("not a recording\n")
    (tmp_path / "empty.mcap").write_bytes(b"")
    (tmp_path / "dir").mkdir()
    (tmp_path / "sqlite_bag").mkdir()
    (tmp_path / "sqlite_bag" / "metadata.yaml").write_text(
        "rosbag2_bagfile_information:\n  storage_identifier: sqlite3\n  relative_file_paths: [a.db3]\n")
    for path, word in ((tmp_path / "notes.mcap", "not an MCAP file"), (tmp_path / "empty.mcap", "is empty"),
                       (tmp_path / "dir", "not a rosbag2 bag"), (tmp_path / "none", "no such file"),
                       (tmp_path / "sqlite_bag", "sqlite3")):
        with pytest.raises(InputError, match=word):
            mcap_io.scan(path)


def test_robot_description_builds_in_pinocchio_with_the_nozzle_tip():
    """/robot_description (the project's URDF) builds in Pinocchio; its tool0 is the DH flange and its nozzle_tip
    the mount's; the frames published on /tf and /tf_static chain to the same poses."""
    pin = pytest.importorskip("pinocchio")
    from inf3dp_ros.robot.description import MOUNT_MM
    from inf3dp_ros.ros_io.tf import RobotFrames
    from inf3dp_ros.ros_io.topics import JOINT_NAMES
    from nodes.trajectory import robot_description

    urdf = robot_description()
    model = pin.buildModelFromXML(urdf)
    assert model.existFrame("nozzle_tip") and model.existFrame("tool0")
    data = model.createData()
    q = np.array([0.3, -1.2, 1.4, -1.6, -1.5, 0.7])
    qp = np.zeros(model.nq)
    for i, name in enumerate(JOINT_NAMES):
        qp[model.joints[model.getJointId(name)].idx_q] = q[i]
    pin.framesForwardKinematics(model, data, qp)
    tip = data.oMf[model.getFrameId("nozzle_tip")].homogeneous
    T_tip = stream.tool0_pose(q) @ np.diag([1.0, 1.0, 1.0, 1.0])
    M = MOUNT_MM.copy()
    M[:3, 3] *= 1e-3
    assert np.allclose(tip, T_tip @ M, atol=1e-9)  # nozzle tip = Tz(137 mm) Rx(pi) in tool0
    frames = RobotFrames(urdf)
    assert np.allclose(frames.pose("nozzle_tip", dict(zip(JOINT_NAMES, q))), tip, atol=1e-9)
    assert ("tool0", "nozzle_tip") in [(p, c) for p, c, _ in frames.fixed()]


def test_messages_are_counted_in_their_trajectory_whichever_topic_arrives_first():
    # the JointTrajectory and its ExtrusionTrajectory come on two topics; ~/execution's chunks_received counts
    # the accepted messages of the trajectory in either order, and a message without extrusion counts in none
    from inf3dp_ros.ros_io.jtc import ExtrusionPlan, TrajectoryCommand
    from inf3dp_ros.ros_io.mock import HOME_Q, MockController

    t0 = 1_000 * 10**9
    ctl = MockController(HOME_Q, time_ns=t0)
    q0 = np.array(HOME_Q)
    stamp = t0 + 10 * 2_000_000
    hold = TrajectoryCommand.from_arrays(stamp - 5_000_000, np.array([60.0]), q0[None])
    assert ctl.receive(hold) == "" and ctl.received == 0 and ctl.traj_id == ""

    def msg(k):
        tfs = np.arange(1, 101) * 0.002 + 0.1 * k
        path = np.array([q0 + np.r_[1e-4 * (j + 50 * k), 0, 0, 0, 0, 0] for j in range(100)])
        plan = ExtrusionPlan(stamp, np.round(tfs * 1e9).astype(np.int64), np.full(100, 1e-9), np.full(100, 1e-4),
                             np.ones(100, bool), "t1", k, 4)
        return TrajectoryCommand.from_arrays(stamp, tfs, path), plan

    for k, jt_first in enumerate([False, True, True, False]):
        jt, plan = msg(k)
        if jt_first:
            assert ctl.receive(jt) == ""
            ctl.add_extrusion(plan)
        else:
            ctl.add_extrusion(plan)
            assert ctl.receive(jt) == ""
        assert ctl.traj_id == "t1" and ctl.received == k + 1 and ctl.count == 4
        ctl.step()


def test_controller_clock_starts_afresh_when_the_controller_restarts():
    """A restarted (simulated) controller's clock starts again at the wall time of its start, behind the old
    one's: the rate learnt from the old controller's states must not be mixed with the new one's."""
    from nodes.trajectory import ControllerClock

    clk = ControllerClock()
    clk.nominal = 2.0
    wall0, sim0 = 10**18, 10**18 + 30 * 10**9  # the old controller ran 2x for a while: ahead of the wall clock
    for k in range(40):  # 50 Hz states of a 2x controller
        clk.on_state(sim0 + k * 40_000_000, 0.0, wall0 + k * 20_000_000)
    assert clk.rate == pytest.approx(2.0)
    # killed; restarted 2 s later at 4x, its clock starting at the wall time of its start
    wall1 = wall0 + 40 * 20_000_000 + 2 * 10**9
    clk.nominal = 4.0
    for k in range(5):
        clk.on_state(wall1 + k * 80_000_000, 0.0, wall1 + k * 20_000_000)
    assert clk.measured is None or clk.measured == pytest.approx(4.0)  # nothing of the old controller left
    assert len(clk.hist) == 5 and clk.rate == pytest.approx(4.0)
    for k in range(5, 20):
        clk.on_state(wall1 + k * 80_000_000, 0.0, wall1 + k * 20_000_000)
    assert clk.measured == pytest.approx(4.0)
