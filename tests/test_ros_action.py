"""The whole print as one control_msgs/FollowJointTrajectory goal (``execute_mode: action``) on the mock's
action server: executed to success; cancelled halfway (the controller holds position, the stream reports
cancelled)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from ros_fixtures import Client, NodeProc, make_tiny_plan, private_ros_env, ros_available

pytestmark = [pytest.mark.ros, pytest.mark.skipif(not ros_available(), reason="rclpy / inf3dp_msgs not installed")]


def test_print_as_one_goal_with_cancel(tmp_path):
    from inf3dp_msgs.msg import ExecutionState
    from inf3dp_msgs.srv import ComputeTrajectory, GetStatus
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger

    env = private_ros_env()
    plan = make_tiny_plan(tmp_path, duration_s=4.0)
    mock = NodeProc("nodes.mock_hardware", ["--speed", "2"], tmp_path, env).start()
    traj = NodeProc("nodes.trajectory", ["--plan-root", str(tmp_path), "--execute-mode", "action"], tmp_path,
                    env).start()
    c = Client()
    try:
        execs, js = [], []
        c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
        c.node.create_subscription(JointState, "/joint_states", js.append, 10)
        assert c.spin_until(lambda: len(execs) > 5 and js, 20.0)
        opts = json.dumps({"reuse_existing": True})

        def status():
            return c.call(GetStatus, "/inf3dp/trajectory/get_status")

        r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan),
                   options_json=opts, execute=True)
        assert r.success and "one goal" in r.message, r.message
        assert c.spin_until(lambda: not status().busy, 60.0)
        st = status()
        assert st.state == "succeeded", st.message
        d = np.load(plan / "trajectory.npz")
        c.spin_for(0.3)
        assert np.allclose(js[-1].position, d["q"][-1], atol=1e-6)
        # a second goal, cancelled halfway: the controller holds where it is
        r = c.call(ComputeTrajectory, "/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan),
                   options_json=opts, execute=True)
        assert r.success, r.message
        assert c.spin_until(lambda: any(e.state == "executing" for e in execs[-5:]), 20.0)
        c.spin_for(0.8)
        assert c.call(Trigger, "/inf3dp/trajectory/cancel").success
        assert c.spin_until(lambda: not status().busy, 30.0)
        st = status()
        assert st.state == "cancelled", st.message
        c.spin_for(0.3)
        p1 = np.array(js[-1].position)
        c.spin_for(0.5)
        assert np.allclose(js[-1].position, p1, atol=1e-9)
        assert not np.allclose(p1, d["q"][-1], atol=1e-3)  # stopped on the way
    finally:
        c.close()
        for p in (traj, mock):
            p.stop()
