"""Helpers of the ROS tests: a private domain, node processes, a pre-made tiny plan, an in-process client."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
HOME_Q = np.array([0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0])


def ros_available() -> bool:
    try:
        import inf3dp_msgs.srv  # noqa: F401
        import rclpy  # noqa: F401
        return True
    except Exception:
        return False


def private_ros_env() -> dict:
    """Localhost discovery and a random domain id for this test run (also applied to this process)."""
    dom = os.environ.get("INF3DP_TEST_DOMAIN") or str(random.randint(30, 200))
    os.environ["INF3DP_TEST_DOMAIN"] = dom
    os.environ["ROS_DOMAIN_ID"] = dom
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    env.setdefault("OMP_NUM_THREADS", "1")
    return env


class NodeProc:
    """A node in its own process (``python -m MODULE ARGS``), output to a log file."""

    def __init__(self, module: str, args: list[str], log_dir: Path, env: dict, name: str | None = None):
        self.module, self.args, self.env = module, list(args), env
        self.name = name or module.split(".")[-1]
        self.log = Path(log_dir) / f"{self.name}.log"
        self.proc: subprocess.Popen | None = None

    def start(self) -> NodeProc:
        with open(self.log, "ab") as f:  # the child keeps its own descriptor
            self.proc = subprocess.Popen([sys.executable, "-m", self.module, *self.args], cwd=REPO, env=self.env,
                                         stdout=f, stderr=subprocess.STDOUT)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, sig=signal.SIGINT, timeout: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5)

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


def make_tiny_plan(root: Path, duration_s: float = 4.0, name: str = "tiny") -> Path:
    """A plan directory with synthetic waypoints, motion and a UR5e trajectory (no training): a small circle
    printed around the home pose, with flow on except for a travel gap in the middle."""
    from inf3dp_ros.plan import PartTransform, Plan, atomic_savez

    d = Path(root) / name
    plan = Plan.create(d, source="synthetic", transform=PartTransform(scale_mm=20.0, center_mm=(0.0, 0.0, 20.0)),
                       height_mm=40.0, input_kind="mesh")
    n = 200
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    pos = np.column_stack([10 * np.cos(a), 10 * np.sin(a), np.full(n, 0.2)])
    tang = np.column_stack([-np.sin(a), np.cos(a), np.zeros(n)])
    travel = np.zeros(n, bool)
    travel[n // 2] = True
    atomic_savez(d / "waypoints.npz", position=pos, direction=np.tile([0, 0, 1.0], (n, 1)), normal=tang,
                 kind=(np.arange(n) >= n // 2).astype(np.int32), layer=np.zeros(n, np.int32),
                 curve=(np.arange(n) >= n // 2).astype(np.int32), width=np.full(n, 0.6), height=np.full(n, 0.3),
                 travel_before=travel)
    plan.record_stage("toolpath", metrics={"waypoints": n})
    atomic_savez(d / "motion.npz", order=np.arange(n), quaternion=np.tile([1.0, 0, 0, 0], (n, 1)),
                 region=np.zeros(n, np.int32), collides=np.zeros(n, bool))
    plan.record_stage("motion", metrics={"collisions": 0})
    m = int(duration_s * 100) + 1
    t = np.linspace(0.0, duration_s, m)
    q = HOME_Q + np.outer(np.sin(2 * np.pi * t / duration_s), [0.2, 0.1, -0.1, 0.05, 0.1, 0.3])
    flow = np.full(m, 2.0)
    flow[(t > 0.45 * duration_s) & (t < 0.55 * duration_s)] = 0.0
    atomic_savez(d / "trajectory.npz", t=t, q=q, qd=np.gradient(q, t, axis=0), qdd=np.zeros_like(q),
                 flow=flow, waypoint=np.arange(m) % n, T_base_part=np.eye(4),
                 joint_names=np.array(["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
                                       "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]))
    plan.record_stage("trajectory", metrics={"duration_s": duration_s})
    return d


class Client:
    """rclpy client node in the test process (separate from the node processes)."""

    def __init__(self):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        if not rclpy.ok():
            rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node(f"test_client_{os.getpid()}")
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)

    def call(self, srv, name: str, timeout: float = 60.0, **fields):
        from nodes.common import call_service

        req = srv.Request()
        for k, v in fields.items():
            setattr(req, k, v)
        return call_service(self.node, self.ex, srv, name, req, timeout=timeout, wait=20.0)

    def call_async(self, srv, name: str, **fields):
        from nodes.common import spin_until

        cli = self.node.create_client(srv, name)
        assert spin_until(self.ex, cli.service_is_ready, 20.0), f"{name} not available"
        req = srv.Request()
        for k, v in fields.items():
            setattr(req, k, v)
        return cli.call_async(req)

    def spin_until(self, pred, timeout: float) -> bool:
        from nodes.common import spin_until

        return spin_until(self.ex, pred, timeout)

    def spin_for(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)

    def close(self) -> None:
        self.node.destroy_node()
