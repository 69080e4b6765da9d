"""Speed scaling and a pause during a streamed print, through the ROS suite (recorder, mock hardware and trajectory
node in their own processes): the recording replays through a controller model, the nozzle stays on the path and
the volume per millimetre of path is the plan's (``inf3dp_ros.ros_io.recording_check``)."""

from __future__ import annotations

import json
import time

import pytest
from ros_fixtures import Client, NodeProc, make_tiny_plan, private_ros_env, ros_available

pytestmark = pytest.mark.skipif(not ros_available(), reason="rclpy / inf3dp_msgs not installed")


def _set_scaling(c: Client, pct: float) -> None:
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    r = c.call(SetParameters, "/inf3dp/mock_hardware/set_parameters", parameters=[Parameter(
        name="speed_scaling", value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=pct))])
    assert r.results[0].successful, r.results[0].reason


def test_scaling_and_pause_keep_the_path_and_the_volume(tmp_path):
    from inf3dp_msgs.msg import ExecutionState
    from inf3dp_msgs.srv import ComputeTrajectory
    from std_srvs.srv import Trigger

    from inf3dp_ros.ros_io.recording_check import check_recording, read_bag, verdict

    env = private_ros_env()
    plan = make_tiny_plan(tmp_path, duration_s=8.0)
    mcap = tmp_path / "print.mcap"
    procs = [NodeProc("nodes.recorder", ["--out", str(mcap)], tmp_path, env).start()]
    time.sleep(1.0)
    procs += [NodeProc("nodes.mock_hardware", ["--speed", "1"], tmp_path, env).start(),
              NodeProc("nodes.trajectory", ["--plan-root", str(tmp_path), "--wait-subscribers", "2"], tmp_path,
                       env).start()]
    c = Client()
    try:
        execs = []
        c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
        assert c.spin_until(lambda: len(execs) > 5, 30.0), "no ~/execution from the mock hardware"
        r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan),
                   options_json=json.dumps({"reuse_existing": True}), execute=True)
        assert r.success, r.message
        tid = r.trajectory_id

        def at(frac):
            return lambda: any(e.trajectory_id == tid and e.progress >= frac for e in execs)

        assert c.spin_until(at(0.2), 60.0)
        _set_scaling(c, 30.0)
        assert c.spin_until(at(0.5), 60.0)
        _set_scaling(c, 100.0)
        assert c.spin_until(at(0.7), 60.0)
        assert c.call(Trigger, "/inf3dp/mock_hardware/pause").success
        c.spin_for(0.5)
        assert c.call(Trigger, "/inf3dp/mock_hardware/resume").success
        assert c.spin_until(lambda: any(e.trajectory_id == tid and e.state == "idle" and e.chunks_done == r.chunk_count
                                        for e in execs), 60.0), f"not executed: {execs[-1] if execs else None}"
        last = [e for e in execs if e.trajectory_id == tid][-1]
        assert last.refused_chunks == 0 and last.message == ""
    finally:
        c.close()
        for p in reversed(procs):
            p.stop()
    res = check_recording(read_bag(mcap), plan)
    print(json.dumps(res, default=float))
    assert res["replay"]["max_error_rad"] < 1e-3
    assert res["replay"]["cycles_compared"] > 0.9 * res["replay"]["cycles"] - 2000  # all but the wait at start
    assert res["path"]["max_tip_deviation_mm"] < 0.1
    assert res["volume"]["bins_at_30pct"] > 0
    assert res["volume"]["max_abs_dev_pct"] < 1.0
    assert abs(res["volume"]["total_dev_pct"]) < 1.0
    assert len(res["pauses"]) == 1 and res["pauses"][0]["volume_while_stopped_mm3"] == 0.0
    assert res["joint_states"]["gaps_over_10ms"] == 0
    assert res["joint_states"]["missing"] == 0
    assert verdict(res) == []
    # the same checks from the command line: exit 0, the figures printed; a doctored result fails them
    import subprocess
    import sys

    from ros_fixtures import REPO

    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "check", str(mcap), str(plan), "--json",
                        str(tmp_path / "check.json")], cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "all checks pass" in r.stderr and "replay:" in r.stdout
    assert json.loads((tmp_path / "check.json").read_text())["failed_checks"] == []
    bad = json.loads(json.dumps(res, default=float))
    bad["path"]["max_tip_deviation_mm"] = 0.5
    bad["pauses"][0]["volume_while_stopped_mm3"] = 0.2
    assert [b.split()[0] for b in verdict(bad)] == ["the", "0.2"]
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "check", str(mcap), str(tmp_path)], cwd=REPO, env=env,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "trajectory.npz" in r.stderr
