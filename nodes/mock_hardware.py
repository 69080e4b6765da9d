"""Mock hardware node ``/inf3dp/mock_hardware``: plays the UR5e controller and the extruder.

- Executes ``trajectory_msgs/JointTrajectory`` chunks streamed to
  ``/scaled_joint_trajectory_controller/joint_trajectory`` on a 500 Hz control cycle. Chunks are appended to
  the running trajectory (``time_from_start`` relative to the chunk start, continuing from the previous
  chunk's last point); ``header.stamp`` identifies a chunk and pairs it with the
  ``inf3dp_msgs/ExtrusionTrajectory`` of the same stamp on ``/inf3dp/extruder/trajectory``.
  A JointTrajectory with no points stops the motion.
- Publishes ``/joint_states`` at 500 Hz of *simulated* time (one message per control cycle, stamped on the
  simulated clock, never skipped), ``/clock`` (100 Hz), ``/inf3dp/extruder/command`` and
  ``/inf3dp/extruder/state`` (50 Hz), ``/inf3dp/tool_pose`` (tool0 in base_link, 50 Hz) and
  ``~/execution`` (50 Hz).
- ``--speed S`` (parameter ``speed``, settable at run time) runs the simulated clock S times faster than the
  wall clock (at most 10: the fastest the recorder was measured to record without loss).
- Refuses invalid chunks (NaN, beyond joint limits, jumps faster than the joint velocity limits, unknown
  joint names): it stops at once (holds position, extruder off), enters ``fault`` and says why on
  ``~/execution`` and in the log. A new trajectory that starts where the robot stands clears the fault.
- Services ``~/pause``, ``~/resume``, ``~/stop`` (``std_srvs/Trigger``).
"""

from __future__ import annotations

import argparse
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from inf3dp_ros.ros_io.stream import Limits, check_points, rot_to_quat, ur5e_fk
from inf3dp_ros.ros_io.topics import (
    CONTROL_RATE_HZ,
    EXECUTION_TOPIC,
    EXTRUSION_TRAJECTORY_TOPIC,
    JOINT_NAMES,
    JOINT_TRAJECTORY_TOPIC,
    SUITE_TOPICS,
)

HOME_Q = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)
MAX_SPEED = 10.0


@dataclass
class _Chunk:
    key: int  # header.stamp in ns
    t: np.ndarray  # execution-clock times of the points (s)
    q: np.ndarray  # (n, 6)
    i: int = 0  # next point
    ext: object = None  # ExtrusionTrajectory (attached lazily)
    t0: float = 0.0  # execution-clock time the chunk starts at


class MockController:
    """The controller's state machine, ROS-free apart from the message objects it is fed (testable)."""

    def __init__(self, q0=HOME_Q, limits: Limits | None = None, dt: float = 1.0 / CONTROL_RATE_HZ):
        self.dt = dt
        self.q = np.array(q0, float)
        self.qd = np.zeros(6)
        self.limits = limits or Limits()
        self.queue: deque[_Chunk] = deque()
        self.tau = 0.0  # execution clock (advances only while executing)
        self.state = "idle"
        self.message = ""
        self.extrusions: dict[int, object] = {}
        self.traj_id = ""
        self.chunk_count = 0
        self.chunks_received = 0
        self.chunks_done = 0
        self.total_time = 0.0
        self.done_time = 0.0
        self.underruns = 0
        self.refused = 0
        self.flow = 0.0
        self.feed = 0.0
        self.extruding = False
        self.filament_fed = 0.0
        self.volume = 0.0
        self.lock = threading.Lock()
        from collections import OrderedDict

        self.accepted: OrderedDict[int, bool] = OrderedDict()
        self.last_key = 0
        self.exec_key = 0
        self.duplicates = 0
        self.more_expected = False  # the last executed chunk says more chunks follow

    # -- commands ---------------------------------------------------------------------------------
    def add_extrusion(self, msg) -> None:
        from nodes.common import ns_from_stamp

        with self.lock:
            self.extrusions[ns_from_stamp(msg.header.stamp)] = msg
            if len(self.extrusions) > 10000:
                for k in list(self.extrusions)[:5000]:
                    del self.extrusions[k]

    def add_chunk(self, msg) -> str:
        """Accept or refuse a JointTrajectory chunk; returns "" or the reason it was refused."""
        from nodes.common import ns_from_stamp

        with self.lock:
            if len(msg.points) == 0:
                self._stop("stopped by an empty JointTrajectory")
                return ""
            if self.is_duplicate(msg):
                self.duplicates += 1
                return ""
            names = list(msg.joint_names)
            if sorted(names) != sorted(JOINT_NAMES):
                return self._refuse(f"joint_names {names} are not the UR5e joints {list(JOINT_NAMES)}")
            perm = [names.index(n) for n in JOINT_NAMES]
            try:
                q = np.array([[p.positions[k] for k in perm] for p in msg.points], float)
            except IndexError:
                return self._refuse("a point has fewer positions than joint_names")
            tfs = np.array([p.time_from_start.sec + p.time_from_start.nanosec * 1e-9 for p in msg.points])
            dts = np.diff(np.r_[0.0, tfs])
            appending = self.state in ("executing", "paused") and (bool(self.queue) or self.more_expected)
            prev = self.queue[-1].q[-1] if self.queue else self.q
            why = check_points(prev, q, dts, self.limits)
            if why:
                return self._refuse(why)
            key = ns_from_stamp(msg.header.stamp)
            ext = self.extrusions.get(key)
            start = self.queue[-1].t[-1] if self.queue else self.tau
            if not appending:
                if self.state == "fault":
                    self.message = ""
                self.state = "executing"
                self.chunks_received = self.chunks_done = 0
                self.total_time = self.done_time = 0.0
                self.traj_id, self.chunk_count = "", 0
            if ext is not None:
                self._adopt(ext)
            self.queue.append(_Chunk(key, start + tfs, q, 0, ext, start))
            self._remember(key)
            self.chunks_received += 1
            self.total_time += float(tfs[-1])
            return ""

    def is_duplicate(self, msg) -> bool:
        """A chunk already accepted (same header stamp): streams may resend chunks until acknowledged."""
        from nodes.common import ns_from_stamp

        k = ns_from_stamp(msg.header.stamp)
        return k != 0 and k in self.accepted

    def _remember(self, key: int) -> None:
        self.accepted[key] = True
        self.last_key = key
        while len(self.accepted) > 20000:
            self.accepted.popitem(last=False)

    def _adopt(self, ext) -> None:
        if ext.trajectory_id != self.traj_id:
            self.traj_id = ext.trajectory_id
        self.chunk_count = int(ext.chunk_count)

    def _refuse(self, why: str) -> str:
        self.refused += 1
        self._stop(f"refused trajectory chunk: {why}", fault=True)
        return why

    def _stop(self, why: str, fault: bool = False) -> None:
        self.queue.clear()
        self.more_expected = False
        self.qd[:] = 0.0
        self.flow = self.feed = 0.0
        self.extruding = False
        self.state = "fault" if fault else "stopped"
        self.message = why

    def pause(self) -> str:
        with self.lock:
            if self.state != "executing":
                return f"cannot pause: controller is {self.state}"
            self.state = "paused"
            self.qd[:] = 0.0
            self.flow = self.feed = 0.0
            self.extruding = False
            return ""

    def resume(self) -> str:
        with self.lock:
            if self.state != "paused":
                return f"cannot resume: controller is {self.state}"
            self.state = "executing"
            return ""

    def stop(self) -> str:
        with self.lock:
            self._stop("stopped by ~/stop")
            return ""

    # -- one control cycle -----------------------------------------------------------------------
    def step(self) -> None:
        with self.lock:
            if self.state != "executing":
                return
            if not self.queue:
                if self.more_expected:
                    self.underruns += 1
                else:
                    self.state = "idle"
                    self.message = ""
                self.qd[:] = 0.0
                self.flow = self.feed = 0.0
                self.extruding = False
                return
            self.tau += self.dt
            c = self.queue[0]
            q_prev = self.q.copy()
            while c is not None and c.i < len(c.t) and c.t[c.i] <= self.tau + 1e-9:
                self.q = c.q[c.i]
                self.exec_key = c.key
                if c.ext is None:
                    c.ext = self.extrusions.get(c.key)
                    if c.ext is not None:
                        self._adopt(c.ext)
                ext = c.ext
                if ext is not None and c.i < len(ext.flow):
                    self.flow = float(ext.flow[c.i])
                    self.feed = float(ext.feed_rate[c.i]) if c.i < len(ext.feed_rate) else 0.0
                    self.extruding = bool(ext.extruding[c.i]) if c.i < len(ext.extruding) else self.flow > 0
                else:
                    self.flow = self.feed = 0.0
                    self.extruding = False
                c.i += 1
                if c.i >= len(c.t):
                    self.queue.popleft()
                    self.chunks_done += 1
                    self.done_time += float(c.t[-1] - c.t0)
                    self.more_expected = c.ext is not None and c.ext.chunk_index + 1 < c.ext.chunk_count
                    c = self.queue[0] if self.queue else None
            self.qd = (self.q - q_prev) / self.dt
            self.filament_fed += self.feed * self.dt
            self.volume += self.flow * self.dt
            if not self.queue and not self.more_expected:
                self.state = "idle"
                self.flow = self.feed = 0.0
                self.extruding = False

    @property
    def progress(self) -> float:
        if self.total_time <= 0:
            return 0.0
        done = self.done_time
        if self.queue:
            c = self.queue[0]
            done += max(0.0, min(self.tau, c.t[-1]) - c.t0)
        return float(min(1.0, done / self.total_time))


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, default=1.0,
                   help=f"simulated seconds per wall-clock second (0 < S <= {MAX_SPEED:g}; default 1)")
    p.add_argument("--rate", type=float, default=CONTROL_RATE_HZ, help="control rate in Hz of simulated time")
    p.add_argument("--initial-q", type=float, nargs=6, default=HOME_Q, metavar="Q",
                   help="initial joint positions (rad), UR joint order")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock")


def main(argv: list[str] | None = None) -> int:
    from nodes.common import ros_args

    ours, ros = ros_args(argv)
    ap = argparse.ArgumentParser(prog="inf3dp-mock-hardware", description=__doc__.split("\n")[0])
    add_arguments(ap)
    args = ap.parse_args(ours)
    if not (0 < args.speed <= MAX_SPEED):
        ap.error(f"--speed must be in (0, {MAX_SPEED:g}]: at {args.speed:g}x the 500 Hz /joint_states stream "
                 f"would exceed what the recorder is verified to keep up with")
    return run_node(args, ros)


def run_node(args, ros: list[str]) -> int:
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from inf3dp_msgs.msg import ExecutionState, ExtruderCommand, ExtruderState, ExtrusionTrajectory
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory

    from nodes.common import check_ros_env, install_shutdown_signals, qos_profile, stamp_from_ns

    check_ros_env()
    rclpy.init(args=["--ros-args", *ros[1:]] if ros else None, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("mock_hardware", namespace="/inf3dp")
    log = node.get_logger()
    ctl = MockController(args.initial_q, dt=1.0 / args.rate)
    q = lambda topic: qos_profile(SUITE_TOPICS[topic][1])  # noqa: E731
    pub_js = node.create_publisher(JointState, "/joint_states", q("/joint_states"))
    pub_clock = None if args.no_clock else node.create_publisher(Clock, "/clock", q("/clock"))
    pub_cmd = node.create_publisher(ExtruderCommand, "/inf3dp/extruder/command", q("/inf3dp/extruder/command"))
    pub_ext = node.create_publisher(ExtruderState, "/inf3dp/extruder/state", q("/inf3dp/extruder/state"))
    pub_pose = node.create_publisher(PoseStamped, "/inf3dp/tool_pose", q("/inf3dp/tool_pose"))
    pub_exec = node.create_publisher(ExecutionState, EXECUTION_TOPIC, q(EXECUTION_TOPIC))

    def on_chunk(msg):
        why = ctl.add_chunk(msg)
        if why:
            log.error(f"stopped: refused trajectory chunk: {why}")

    node.create_subscription(JointTrajectory, JOINT_TRAJECTORY_TOPIC, on_chunk, q(JOINT_TRAJECTORY_TOPIC))
    node.create_subscription(ExtrusionTrajectory, EXTRUSION_TRAJECTORY_TOPIC, ctl.add_extrusion,
                             q(EXTRUSION_TRAJECTORY_TOPIC))

    def trigger(fn, verb):
        def cb(req, resp):
            why = fn()
            resp.success, resp.message = (not why), (why or f"{verb} (state: {ctl.state})")
            log.info(resp.message)
            return resp
        return cb

    node.create_service(Trigger, "~/pause", trigger(ctl.pause, "paused"))
    node.create_service(Trigger, "~/resume", trigger(ctl.resume, "resumed"))
    node.create_service(Trigger, "~/stop", trigger(ctl.stop, "stopped"))

    stop = threading.Event()
    install_shutdown_signals(stop.set)
    stats = {"published": 0, "max_lag": 0.0, "sim0_ns": 0}
    dt = 1.0 / args.rate
    sub_ext = max(1, int(round(args.rate / 50)))
    sub_clock = max(1, int(round(args.rate / 100)))
    js = JointState()
    js.name = list(JOINT_NAMES)
    js.header.frame_id = ""

    def publish_cycle(k: int, sim_ns: int) -> None:
        stamp = stamp_from_ns(sim_ns)
        js.header.stamp = stamp
        js.position = ctl.q.tolist()
        js.velocity = ctl.qd.tolist()
        pub_js.publish(js)
        stats["published"] += 1
        if pub_clock is not None and k % sub_clock == 0:
            pub_clock.publish(Clock(clock=stamp))
        if k % sub_ext == 0:
            c = ExtruderCommand()
            c.header.stamp = stamp
            c.extruding, c.flow, c.feed_rate = ctl.extruding, ctl.flow, ctl.feed
            pub_cmd.publish(c)
            s = ExtruderState()
            s.header.stamp = stamp
            s.extruding, s.flow, s.feed_rate = ctl.extruding, ctl.flow, ctl.feed
            s.filament_fed, s.volume_extruded = ctl.filament_fed, ctl.volume
            pub_ext.publish(s)
            T = ur5e_fk(ctl.q)
            ps = PoseStamped()
            ps.header.stamp, ps.header.frame_id = stamp, "base_link"
            ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in T[:3, 3])
            qx, qy, qz, qw = rot_to_quat(T[:3, :3])
            ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, ps.pose.orientation.w = (
                float(qx), float(qy), float(qz), float(qw))
            pub_pose.publish(ps)
            e = ExecutionState()
            e.header.stamp = stamp
            with ctl.lock:
                e.state, e.trajectory_id = ctl.state, ctl.traj_id
                e.chunks_received, e.chunks_done, e.chunk_count = ctl.chunks_received, ctl.chunks_done, ctl.chunk_count
                e.underruns, e.refused_chunks, e.message = ctl.underruns, ctl.refused, ctl.message
                e.last_chunk_stamp = stamp_from_ns(ctl.last_key)
                e.executing_chunk_stamp = stamp_from_ns(ctl.exec_key)
            e.progress = ctl.progress
            e.sim_time = (sim_ns - stats["sim0_ns"]) * 1e-9
            e.speed = float(args.speed)
            e.joint_states_published = stats["published"]
            e.max_lag = stats["max_lag"]
            pub_exec.publish(e)

    # schedule: cycle k is due at wall0 + (k - k0) * dt / speed; a new speed re-anchors it at the current cycle
    sched = {"wall0": time.monotonic(), "k0": 0, "speed": float(args.speed), "k": 0}
    sched_lock = threading.Lock()

    def set_speed(v: float) -> None:
        with sched_lock:
            sched["wall0"], sched["k0"], sched["speed"] = time.monotonic(), sched["k"], float(v)
            args.speed = float(v)

    def control_loop() -> None:
        k = 0
        sim0_ns = time.time_ns()  # the simulated clock starts at the wall time of start-up
        stats["sim0_ns"] = sim0_ns
        with sched_lock:
            sched["wall0"] = time.monotonic()
        while not stop.is_set():
            with sched_lock:
                due = sched["wall0"] + ((k - sched["k0"]) * dt) / sched["speed"]
            now = time.monotonic()
            if now < due:
                time.sleep(min(due - now, 0.05))
                continue
            lag = now - due
            if lag > stats["max_lag"]:
                stats["max_lag"] = lag
            ctl.step()
            publish_cycle(k, sim0_ns + int(round(k * dt * 1e9)))
            k += 1
            sched["k"] = k

    from rcl_interfaces.msg import SetParametersResult

    node.declare_parameter("speed", float(args.speed))

    def on_params(params):
        for prm in params:
            if prm.name == "speed":
                try:
                    v = float(prm.value)
                except (TypeError, ValueError):
                    return SetParametersResult(successful=False, reason="speed must be a number")
                if not (0 < v <= MAX_SPEED):
                    return SetParametersResult(
                        successful=False, reason=f"speed must be in (0, {MAX_SPEED:g}]: beyond that the recorder "
                                                 f"was measured to lose /joint_states messages")
                set_speed(v)
                log.info(f"speed set to {v:g}x")
        return SetParametersResult(successful=True)

    node.add_on_set_parameters_callback(on_params)

    th = threading.Thread(target=control_loop, name="control", daemon=True)
    th.start()
    log.info(f"mock UR5e + extruder ready: {args.rate:g} Hz control, speed {args.speed:g}x")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    try:
        while not stop.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    finally:
        stop.set()
        th.join(timeout=2.0)
        log.info(f"shutting down: {stats['published']} joint states published, max lag {stats['max_lag']*1e3:.1f} ms")
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
