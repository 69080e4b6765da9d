"""`inf3dp demo --from-plan`: the launcher end to end on a pre-made tiny plan (separate node processes,
execution on the mock hardware, MCAP + summary written, everything shut down)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from ros_fixtures import REPO, make_tiny_plan, private_ros_env, ros_available

pytestmark = [pytest.mark.ros, pytest.mark.skipif(not ros_available(), reason="rclpy / inf3dp_msgs not installed")]


def test_demo_from_plan(tmp_path):
    from inf3dp_ros.ros_io.mcap_io import is_finalised, scan

    env = private_ros_env()
    plan = make_tiny_plan(tmp_path, duration_s=6.0)
    out = tmp_path / "demo"
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "demo", "--out", str(out), "--from-plan", str(plan),
                        "--speed", "2"], cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["success"] and s["mcap_finalised"]
    assert s["stages"]["execute"]["state"] == "idle" and s["stages"]["execute"]["refused_chunks"] == 0
    assert s["joint_states_lost_in_recording"] == 0
    assert s["recorder"]["joint_states"]["gaps_over_10ms"] == 0
    assert {"startup", "compute_trajectory", "execute", "shutdown", "total"} <= set(s["timings_s"])
    assert (out / "summary.png").stat().st_size > 10_000
    assert (out / "plan" / "trajectory.npz").is_file()
    # the recording is a rosbag2 bag directory: rosbags' rosbag2 reader opens it
    from rosbags.rosbag2 import Reader

    bag_dir = out / "print"
    assert (bag_dir / "metadata.yaml").is_file() and is_finalised(bag_dir)
    bag = scan(bag_dir)
    assert bag.topics["/joint_states"].count > 0.9 * 500 * 6.0  # the 6 s plan at 500 Hz (simulated clock)
    with Reader(bag_dir) as reader:
        topics = {c.topic for c in reader.connections}
        assert reader.message_count == bag.message_count
    assert {"/tf", "/tf_static", "/robot_description"} <= topics
    # /tf_static relates the part to the robot and the nozzle tip to the flange; the description has the extruder
    from rosbags.highlevel import AnyReader

    children, urdf = set(), ""
    with AnyReader([bag_dir]) as reader:
        for conn, _, raw in reader.messages([c for c in reader.connections
                                             if c.topic in ("/tf_static", "/robot_description")]):
            m = reader.deserialize(raw, conn.msgtype)
            if conn.topic == "/tf_static":
                children |= {(t.header.frame_id, t.child_frame_id) for t in m.transforms}
            else:
                urdf = m.data
    assert {("base_link", "part"), ("tool0", "nozzle_tip")} <= children
    assert 'link name="nozzle_tip"' in urdf
    for name in ("planner", "trajectory", "mock", "recorder"):
        assert (out / "logs" / f"{name}.log").is_file()
    assert "closed" in (out / "logs" / "recorder.log").read_text()
    # bad invocations are refused before anything starts
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "demo", "--out", str(tmp_path / "x"), "--speed", "50"],
                       cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "--speed" in r.stderr
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "demo", str(tmp_path / "none.obj"), "--out",
                        str(tmp_path / "y")], cwd=REPO, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "no such model" in r.stderr
