"""Faults: the mock hardware killed mid-print (the recording so far is readable), the node restarted (the
suite recovers), the recorder killed with SIGKILL (the bag stays complete up to its last closed chunk: the
standard mcap reader and rosbags' rosbag2 reader open it; `inf3dp recover` rewrites it)."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time

import pytest
from ros_fixtures import REPO, Client, NodeProc, make_tiny_plan, private_ros_env, ros_available

pytestmark = [pytest.mark.ros, pytest.mark.skipif(not ros_available(), reason="rclpy / inf3dp_msgs not installed")]


def test_kill_restart_and_crash_recovery(tmp_path):
    from inf3dp_msgs.msg import ExecutionState
    from inf3dp_msgs.srv import ComputeTrajectory, GetStatus
    from rosbags.highlevel import AnyReader

    from inf3dp_ros.ros_io.mcap_io import is_finalised, recover, scan

    env = private_ros_env()
    plan = make_tiny_plan(tmp_path, duration_s=10.0)
    mcap = tmp_path / "print"  # a rosbag2 bag directory
    rec = NodeProc("nodes.recorder", ["--out", str(mcap), "--flush-interval", "0.25"], tmp_path, env).start()
    mock = NodeProc("nodes.mock_hardware", ["--speed", "2"], tmp_path, env, name="mock1").start()
    traj = NodeProc("nodes.trajectory", ["--plan-root", str(tmp_path), "--wait-subscribers", "2"], tmp_path,
                    env).start()
    c = Client()
    mock2 = None
    try:
        execs = []
        c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
        assert c.spin_until(lambda: len(execs) > 5, 20.0)

        def recording():
            try:
                return "/joint_states" in scan(mcap).topics
            except Exception:
                return False
        assert c.spin_until(recording, 20.0), rec.text()  # the recorder is matched and writing
        opts = json.dumps({"reuse_existing": True})
        r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan),
                   options_json=opts, execute=True)
        assert r.success, r.message
        tid = r.trajectory_id
        assert c.spin_until(lambda: any(e.trajectory_id == tid and e.progress > 0.3 for e in execs), 30.0)

        # 1. the mock hardware dies mid-print
        t_kill = time.time_ns()
        mock.kill()

        def closed_up_to_kill():
            # the recorder is still writing: no footer yet, but the chunks it closed (every 0.25 s, also
            # when nothing new arrives) hold the joint states up to the kill
            js = scan(mcap).topics["/joint_states"]
            return js.last_ns >= t_kill - 300_000_000
        assert c.spin_until(closed_up_to_kill, 10.0), scan(mcap).topics["/joint_states"]
        part = scan(mcap)
        js = part.topics["/joint_states"]
        # one message per control cycle: 500 Hz of simulated time at speed 2 -> up to 1 kHz of wall time (a mock
        # starved of CPU slows its simulated clock rather than bursting, so fewer per wall second on a busy machine)
        span_s = (js.last_ns - js.first_ns) / 1e9
        assert js.count >= 0.2 * 1000 * span_s and js.count > 50, (js.count, span_s)
        assert part.topics["/scaled_joint_trajectory_controller/joint_trajectory"].count >= 1
        assert rec.alive() and traj.alive()
        # the trajectory node notices (no controller feedback) and ends the stream; it stays responsive
        st = c.call(GetStatus, "/inf3dp/trajectory/get_status")
        assert st.request in ("execute", "compute_trajectory")

        def stream_over():
            s = c.call(GetStatus, "/inf3dp/trajectory/get_status")
            return not s.busy
        assert c.spin_until(stream_over, 30.0)
        st = c.call(GetStatus, "/inf3dp/trajectory/get_status")
        assert st.state == "failed" and "feedback" in st.message, st.message

        # 2. restart the node: the suite recovers and executes the plan again
        execs.clear()
        mock2 = NodeProc("nodes.mock_hardware", ["--speed", "4"], tmp_path, env, name="mock2").start()
        assert c.spin_until(lambda: len(execs) > 5, 20.0), mock2.text()
        r2 = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan),
                    options_json=opts, execute=True)
        assert r2.success, r2.message
        assert c.spin_until(lambda: any(e.trajectory_id == r2.trajectory_id and e.state == "idle"
                                        and e.chunks_done == r2.chunk_count for e in execs), 60.0), (
            [(e.trajectory_id, e.state, e.chunks_done) for e in execs[-3:]], r2.chunk_count,
            traj.text()[-3000:], mock2.text()[-3000:])

        # 3. the recorder is killed (SIGKILL: no chance to finalise); the bag is complete up to its last chunk
        c.spin_for(0.6)
        rec.stop(sig=signal.SIGKILL)
        crashed = scan(mcap)
        assert crashed.finalised and not crashed.truncated
        assert crashed.topics["/joint_states"].count > 2000
        assert crashed.topics["/scaled_joint_trajectory_controller/joint_trajectory"].count >= r2.chunk_count
        from mcap.reader import make_reader
        from rosbags.rosbag2 import Reader

        (f,) = sorted(mcap.glob("*.mcap"))
        with open(f, "rb") as fh:  # the standard (seeking) reader: summary, chunk indexes, footer
            assert sum(1 for _ in make_reader(fh).iter_messages()) == crashed.message_count
        with Reader(mcap) as reader:  # metadata.yaml is written after each chunk: current, or one chunk behind
            assert 0.8 * crashed.message_count <= reader.message_count <= crashed.message_count
        # a file cut inside a chunk (as a power loss could leave it): recover rewrites the complete chunks
        cut = tmp_path / "cut.mcap"
        raw = f.read_bytes()
        cut.write_bytes(raw[: len(raw) // 2])
        partial = scan(cut)
        assert partial.truncated and not partial.finalised and 0 < partial.message_count < crashed.message_count
        r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "recover", str(cut), str(tmp_path / "fixed")],
                           cwd=REPO, env=env, capture_output=True, text=True, timeout=180)
        assert r.returncode == 0, r.stderr
        fixed = scan(tmp_path / "fixed")
        assert is_finalised(tmp_path / "fixed") and fixed.message_count == partial.message_count
        with AnyReader([sorted((tmp_path / "fixed").glob("*.mcap"))[0]]) as reader:
            assert sum(1 for _ in reader.messages()) == partial.message_count
        assert recover(cut, tmp_path / "fixed2.mcap").message_count == partial.message_count
    finally:
        c.close()
        for p in (mock2, traj, mock, rec):
            if p is not None:
                p.stop()
