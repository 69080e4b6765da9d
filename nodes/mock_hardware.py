"""Mock hardware node ``/inf3dp/mock_hardware``: a UR arm (``--robot``, default UR5e) under the UR driver's
``scaled_joint_trajectory_controller`` (ros2_control JointTrajectoryController, Jazzy semantics) with an extruder.

Controller interface (as the real one; see ``inf3dp_ros.ros_io.jtc``):

- ``/scaled_joint_trajectory_controller/joint_trajectory`` (``trajectory_msgs/JointTrajectory``): each message
  replaces the running trajectory on arrival; ``header.stamp`` is its start on the controller's clock
  (zero: now); refused messages (wrong joints, non-increasing times, non-zero end velocity, ending in the
  past, wrong sizes, empty) are ignored as the controller ignores them, with the reason on ``~/execution``
  and in the log.
- ``/scaled_joint_trajectory_controller/follow_joint_trajectory`` (``control_msgs/action/FollowJointTrajectory``):
  goals validated the same way (refused goals are rejected), feedback, cancel (hold position), result.
- ``/scaled_joint_trajectory_controller/controller_state`` (``control_msgs/msg/JointTrajectoryControllerState``,
  50 Hz): ``reference.time_from_start`` is the trajectory time reached.
- Speed scaling as the UR driver's: parameter ``speed_scaling`` (percent, 0-100, settable at any time) slows
  the trajectory's time; published on ``/speed_scaling_state_broadcaster/speed_scaling`` (``std_msgs/Float64``,
  percent, 10 Hz and on each change; 0 while paused). A change, like ``~/pause``, ``~/resume`` and ``~/stop``,
  takes effect at the first control cycle after the next ``~/execution`` message (a 50 Hz window), so the
  recorded ``controller_state`` and ``~/execution`` say exactly which cycles ran at which scaling; a request is
  answered once it has been applied.

Beyond the controller (the robot's own protection): trajectories with NaN, positions beyond the joint limits or
jumps faster than the velocity limits stop the robot (hold, extruder off and retracted) in state ``fault``,
reason on ``~/execution`` and in the log; a safe trajectory clears the fault.

The extruder follows the controller's trajectory time: ``inf3dp_msgs/ExtrusionTrajectory`` on
``/inf3dp/extruder/trajectory`` with the same header stamp and times as a JointTrajectory gives the planned flow
and the plan time of each point (``progress``); each cycle the extruder lays what the plan lays over the plan
time the controller advanced (at speed scaling c: the planned flow times c), so the volume per length of path is
the plan's. While a stream runs (its latest message announced more), a JointTrajectory that comes before its
extrusion trajectory waits for it, up to 50 ms of controller time, and the two are applied together (a real
controller applies a message on arrival; the extruder here needs the pair, see ``inf3dp_ros.ros_io.mock``). A
pause, stop or fault sets the flow to 0 in the same control cycle and retracts the filament; it is primed back
before motion resumes.

Publishes ``/joint_states`` at 500 Hz of simulated time (one message per control cycle, stamped on the
simulated clock, never skipped), ``/clock`` (100 Hz), ``/tf`` (the UR5e joints, 25 Hz) and ``/tf_static`` (the
description's fixed joints: ``wrist_3_link`` -> ``tool0`` -> ``nozzle_tip``), ``/inf3dp/extruder/command`` and
``/inf3dp/extruder/state``, ``/inf3dp/tool_pose`` (tool0 in base_link) and ``~/execution`` (50 Hz). Services
``~/pause``, ``~/resume``, ``~/stop`` (``std_srvs/Trigger``).

Parameters: ``speed`` (simulated seconds per wall-clock second, 0 < S <= 10, settable at run time),
``speed_scaling`` (percent), ``rate`` (control rate, Hz), ``publish_clock``,
``allow_nonzero_velocity_at_trajectory_end`` (false, as in Jazzy). Command-line options give their defaults;
``--ros-args -p NAME:=VALUE`` overrides them.
"""

from __future__ import annotations

import argparse
import queue
import threading
import time

import numpy as np
from rclpy.node import Node

from inf3dp_ros.errors import InputError
from inf3dp_ros.ros_io.jtc import ExtrusionPlan, JtcConfig, TrajectoryCommand
from inf3dp_ros.ros_io.mock import HOME_Q, MockController
from inf3dp_ros.ros_io.stream import Limits, rot_to_quat, tool0_pose
from inf3dp_ros.ros_io.topics import (
    CONTROL_RATE_HZ,
    CONTROLLER_STATE_TOPIC,
    EXECUTION_TOPIC,
    EXTRUSION_TRAJECTORY_TOPIC,
    FOLLOW_JOINT_TRAJECTORY_ACTION,
    JOINT_NAMES,
    JOINT_TRAJECTORY_TOPIC,
    SPEED_SCALING_TOPIC,
    SUITE_TOPICS,
)

MAX_SPEED = 10.0
MAX_CATCH_UP_S = 0.05
"""Behind its schedule by more than this (wall s), the control loop re-anchors instead of catching up."""
__all__ = ["HOME_Q", "MAX_SPEED", "MockHardwareNode", "main"]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--speed", type=float, default=1.0,
                   help=f"simulated seconds per wall-clock second (0 < S <= {MAX_SPEED:g}; default 1; parameter speed)")
    p.add_argument("--speed-scaling", type=float, default=100.0,
                   help="the UR speed scaling in percent, 0-100 (default 100; parameter speed_scaling)")
    p.add_argument("--rate", type=float, default=CONTROL_RATE_HZ, help="control rate in Hz of simulated time")
    p.add_argument("--initial-q", type=float, nargs=6, default=HOME_Q, metavar="Q",
                   help="initial joint positions (rad), UR joint order")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock (parameter publish_clock)")
    p.add_argument("--robot", default="ur5e", choices=["ur5e", "ur5", "ur10"],
                   help="the arm simulated: its joint limits, kinematics and frames (default ur5e)")


def _check_speed(v) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "speed must be a number"
    if not (0 < v <= MAX_SPEED):
        return (f"speed must be in (0, {MAX_SPEED:g}]: beyond that the recorder was measured to lose "
                f"/joint_states messages")
    return ""


def _check_scaling(v) -> str:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return "speed_scaling must be a number (percent)"
    if not (np.isfinite(v) and 0.0 <= v <= 100.0):
        return f"speed_scaling must be in [0, 100] percent, got {v:g}"
    return ""


class MockHardwareNode(Node):
    """The mock UR arm + controller + extruder (see the module docstring)."""

    def __init__(self, args):
        super().__init__("mock_hardware", namespace="/inf3dp")
        from control_msgs.action import FollowJointTrajectory
        from control_msgs.msg import JointTrajectoryControllerState
        from geometry_msgs.msg import PoseStamped
        from inf3dp_msgs.msg import ExecutionState, ExtruderCommand, ExtruderState, ExtrusionTrajectory
        from rcl_interfaces.msg import SetParametersResult
        from rclpy.action import ActionServer, CancelResponse, GoalResponse
        from rclpy.callback_groups import ReentrantCallbackGroup
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64
        from std_srvs.srv import Trigger
        from tf2_msgs.msg import TFMessage
        from trajectory_msgs.msg import JointTrajectory

        from nodes.common import qos_profile

        self._SetParametersResult = SetParametersResult
        self._msgs = dict(JointState=JointState, Clock=Clock, ExtruderCommand=ExtruderCommand,
                          ExtruderState=ExtruderState, PoseStamped=PoseStamped, ExecutionState=ExecutionState,
                          Float64=Float64, TFMessage=TFMessage, State=JointTrajectoryControllerState,
                          FJT=FollowJointTrajectory)
        self.speed = float(self.declare_parameter("speed", float(args.speed)).value)
        scaling = float(self.declare_parameter("speed_scaling", float(args.speed_scaling)).value)
        self.rate = float(self.declare_parameter("rate", float(args.rate)).value)
        self.publish_clock = bool(self.declare_parameter("publish_clock", not args.no_clock).value)
        nonzero_end = bool(self.declare_parameter("allow_nonzero_velocity_at_trajectory_end", False).value)
        for why in (_check_speed(self.speed), _check_scaling(scaling)):
            if why:
                raise InputError(why)
        if not (np.isfinite(self.rate) and 10.0 <= self.rate <= 2000.0):
            raise InputError(f"rate must be in [10, 2000] Hz, got {self.rate:g}")
        self.dt_ns = int(round(1e9 / self.rate))
        self.sim0_ns = time.time_ns()  # the simulated clock starts at the wall time of start-up
        self.robot = getattr(args, "robot", "ur5e")
        self.ctl = MockController(args.initial_q, self.dt_ns, self.sim0_ns, limits=Limits.for_robot(self.robot),
                                  cfg=JtcConfig(allow_nonzero_velocity_at_trajectory_end=nonzero_end))
        self.ctl.set_scaling(scaling / 100.0)
        def q(topic):
            return qos_profile(SUITE_TOPICS[topic][1])
        self.pub_js = self.create_publisher(JointState, "/joint_states", q("/joint_states"))
        self.pub_clock = self.create_publisher(Clock, "/clock", q("/clock")) if self.publish_clock else None
        self.pub_cmd = self.create_publisher(ExtruderCommand, "/inf3dp/extruder/command", q("/inf3dp/extruder/command"))
        self.pub_ext = self.create_publisher(ExtruderState, "/inf3dp/extruder/state", q("/inf3dp/extruder/state"))
        self.pub_pose = self.create_publisher(PoseStamped, "/inf3dp/tool_pose", q("/inf3dp/tool_pose"))
        self.pub_exec = self.create_publisher(ExecutionState, EXECUTION_TOPIC, q(EXECUTION_TOPIC))
        self.pub_state = self.create_publisher(JointTrajectoryControllerState, CONTROLLER_STATE_TOPIC,
                                               q(CONTROLLER_STATE_TOPIC))
        self.pub_scaling = self.create_publisher(Float64, SPEED_SCALING_TOPIC, q(SPEED_SCALING_TOPIC))
        self.pub_tf = self.create_publisher(TFMessage, "/tf", q("/tf"))
        self.pub_tf_static = self.create_publisher(TFMessage, "/tf_static", q("/tf_static"))
        from inf3dp_ros.ros_io.tf import RobotFrames

        if self.robot == "ur5e":
            self.frames = RobotFrames()  # the project's URDF (robot/ur5e_extruder.urdf)
        else:
            from inf3dp_ros.printer.arm import get_robot
            from inf3dp_ros.robot.model import urdf_text

            self.frames = RobotFrames(urdf_text(get_robot(self.robot)))
        self.pub_tf_static.publish(TFMessage(transforms=[
            _transform(p, c, T, self._stamp(self.sim0_ns)) for p, c, T in self.frames.fixed()]))
        grp = ReentrantCallbackGroup()
        # the extrusion first: when a message's two parts are ready together, its extrusion is taken before its
        # motion (the executor serves ready subscriptions in the order they were created)
        self.create_subscription(ExtrusionTrajectory, EXTRUSION_TRAJECTORY_TOPIC, self.on_extrusion,
                                 q(EXTRUSION_TRAJECTORY_TOPIC))
        self.create_subscription(JointTrajectory, JOINT_TRAJECTORY_TOPIC, self.on_trajectory,
                                 q(JOINT_TRAJECTORY_TOPIC))
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self.window = max(1, int(round(self.rate / 50)))  # cycles between ~/execution and controller_state
        self.create_service(Trigger, "~/pause", self._trigger(self.ctl.pause, "paused"))
        self.create_service(Trigger, "~/resume", self._trigger(self.ctl.resume, "resumed"))
        self.create_service(Trigger, "~/stop", self._trigger(self.ctl.stop, "stopped"))
        self._goal_seq = 0
        self._goal_lock = threading.Lock()
        self._action = ActionServer(
            self, FollowJointTrajectory, FOLLOW_JOINT_TRAJECTORY_ACTION, execute_callback=self.execute_goal,
            goal_callback=self.on_goal, cancel_callback=lambda _g: CancelResponse.ACCEPT, callback_group=grp)
        self._GoalResponse = GoalResponse
        self.add_on_set_parameters_callback(self.on_params)
        self.stats = {"published": 0, "max_lag": 0.0, "slips": 0}
        self._last_scaling = -1.0
        self.stop_event = threading.Event()
        self.sched_lock = threading.Lock()
        self.sched = {"wall0": time.monotonic(), "k0": 0, "k": 0}
        self.js = JointState()
        self.js.name = list(JOINT_NAMES)
        self.thread = threading.Thread(target=self.control_loop, name="control", daemon=True)
        self.thread.start()
        self.get_logger().info(f"mock UR5e + extruder ready: {self.rate:g} Hz control, speed {self.speed:g}x, "
                               f"speed scaling {scaling:g} %")

    # -- ROS callbacks ---------------------------------------------------------------------------
    @staticmethod
    def _stamp(ns: int):
        from nodes.common import stamp_from_ns

        return stamp_from_ns(ns)

    def at_window(self, fn):
        """Run ``fn`` in the control loop right after the next cycle that publishes ``~/execution`` (so what
        it changes takes effect at the first cycle of a window, as the recorded states say); its result."""
        if not self.thread.is_alive():
            return fn()
        done, box = threading.Event(), {}
        self._requests.put((fn, done, box))
        if not done.wait(max(1.0, 2.0 * self.window * self.dt_ns * 1e-9 / self.speed)):
            return "the control loop did not take the command in time"
        return box.get("result")

    def _run_requests(self) -> None:
        while True:
            try:
                fn, done, box = self._requests.get_nowait()
            except queue.Empty:
                return
            try:
                box["result"] = fn()
            finally:
                done.set()

    def _trigger(self, fn, verb):
        def cb(req, resp):
            why = self.at_window(fn)
            resp.success, resp.message = (not why), (why or f"{verb} (state: {self.ctl.state})")
            self.get_logger().info(resp.message)
            return resp
        return cb

    def on_extrusion(self, msg) -> None:
        from nodes.common import ns_from_stamp

        tfs = np.array([int(d.sec) * 1_000_000_000 + int(d.nanosec) for d in msg.time_from_start], np.int64)
        n = len(tfs)
        progress = np.asarray(getattr(msg, "progress", []), float)
        if not (len(msg.flow) == n and len(msg.feed_rate) == n and len(msg.extruding) == n
                and len(progress) in (0, n)):
            self.get_logger().error("extrusion trajectory ignored: time_from_start, flow, feed_rate, extruding and "
                                    "progress differ in length")
            return
        if len(progress) and not (np.all(np.isfinite(progress)) and np.all(np.diff(progress) >= 0)):
            self.get_logger().error("extrusion trajectory ignored: progress must be finite and non-decreasing")
            return
        self.ctl.add_extrusion(ExtrusionPlan(ns_from_stamp(msg.header.stamp), tfs, np.asarray(msg.flow, float),
                                             np.asarray(msg.feed_rate, float), np.asarray(msg.extruding, bool),
                                             msg.trajectory_id, int(msg.chunk_index), int(msg.chunk_count),
                                             np.round(progress * 1e9).astype(np.int64) if len(progress) else None))

    def on_trajectory(self, msg) -> None:
        why = self.ctl.receive(TrajectoryCommand.from_msg(msg))
        if why:
            self.get_logger().error(self.ctl.message)

    def on_goal(self, goal):
        why, unsafe = self.ctl.check(TrajectoryCommand.from_msg(goal.trajectory))
        if why or unsafe:
            self.get_logger().error(f"goal rejected: {why or unsafe}")
            return self._GoalResponse.REJECT
        return self._GoalResponse.ACCEPT

    def execute_goal(self, goal_handle):
        FJT = self._msgs["FJT"]
        result = FJT.Result()
        cmd = TrajectoryCommand.from_msg(goal_handle.request.trajectory)
        with self._goal_lock:
            self._goal_seq += 1
            seq = self._goal_seq
            why = self.ctl.receive(cmd)
            mine = self.ctl.jtc.pending
        if why:  # the state changed since the goal was accepted
            result.error_code, result.error_string = FJT.Result.INVALID_GOAL, why
            goal_handle.abort()
            return result
        period = 0.05 / self.speed  # the controller's action_monitor_rate (20 Hz of controller time)
        while rclpy_ok():
            time.sleep(period)
            ctl = self.ctl
            with ctl.lock:
                active = ctl.jtc.active is mine
                finished, state, q, qd = ctl.jtc.finished, ctl.state, ctl.q.copy(), ctl.qd.copy()
            if self._goal_seq != seq or (not active and ctl.jtc.pending is not mine):
                result.error_code = FJT.Result.INVALID_GOAL
                result.error_string = "Current goal cancelled due to new incoming action."
                goal_handle.abort()
                return result
            if goal_handle.is_cancel_requested:
                ctl.cancel()
                result.error_code, result.error_string = FJT.Result.SUCCESSFUL, "Goal cancelled"
                goal_handle.canceled()
                return result
            if state in ("fault", "stopped"):
                result.error_code = FJT.Result.PATH_TOLERANCE_VIOLATED
                result.error_string = ctl.message
                goal_handle.abort()
                return result
            fb = FJT.Feedback()
            fb.header.stamp = self._stamp(ctl.time_ns)
            fb.joint_names = list(JOINT_NAMES)
            fb.desired.positions, fb.desired.velocities = q.tolist(), qd.tolist()
            fb.actual.positions, fb.actual.velocities = q.tolist(), qd.tolist()
            fb.error.positions, fb.error.velocities = [0.0] * 6, [0.0] * 6
            goal_handle.publish_feedback(fb)
            if active and finished:
                result.error_code, result.error_string = FJT.Result.SUCCESSFUL, "Goal successfully reached!"
                goal_handle.succeed()
                return result
        goal_handle.abort()
        return result

    def on_params(self, params):
        R = self._SetParametersResult
        for prm in params:
            if prm.name == "speed":
                why = _check_speed(prm.value)
                if why:
                    return R(successful=False, reason=why)
            elif prm.name == "speed_scaling":
                why = _check_scaling(prm.value)
                if why:
                    return R(successful=False, reason=why)
            elif prm.name in ("rate", "publish_clock", "allow_nonzero_velocity_at_trajectory_end"):
                return R(successful=False, reason=f"{prm.name} is read at start-up only")
        for prm in params:
            if prm.name == "speed":
                with self.sched_lock:
                    self.sched["wall0"], self.sched["k0"] = time.monotonic(), self.sched["k"]
                    self.speed = float(prm.value)
                self.get_logger().info(f"speed set to {self.speed:g}x")
            elif prm.name == "speed_scaling":
                v = float(prm.value) / 100.0
                self.at_window(lambda v=v: self.ctl.set_scaling(v))
                self.get_logger().info(f"speed scaling set to {float(prm.value):g} %")
        return R(successful=True)

    # -- the control loop ----------------------------------------------------------------------
    def control_loop(self) -> None:
        k = 0
        with self.sched_lock:
            self.sched["wall0"] = time.monotonic()
        while not self.stop_event.is_set():
            with self.sched_lock:
                due = self.sched["wall0"] + ((k - self.sched["k0"]) * self.dt_ns * 1e-9) / self.speed
            now = time.monotonic()
            if now < due:
                time.sleep(min(due - now, 0.05))
                continue
            lag = now - due
            self.stats["max_lag"] = max(self.stats["max_lag"], lag)
            if lag > MAX_CATCH_UP_S:
                # starved of CPU: do not run the missed cycles in a burst (the simulated clock would race ahead
                # of speed x wall time); the simulated clock resumes from here, no cycle skipped
                with self.sched_lock:
                    self.sched["wall0"], self.sched["k0"] = now, k
                self.stats["slips"] += 1
            self.ctl.step(boundary=self.window == 1 or k % self.window == 1)
            try:
                self.publish_cycle(k)
                if k % self.window == 0:
                    self._run_requests()
            except Exception as e:  # the context is shutting down
                if not self.stop_event.is_set():
                    self.get_logger().error(f"publishing failed: {e}")
                return
            k += 1
            self.sched["k"] = k

    def publish_cycle(self, k: int) -> None:
        M = self._msgs
        ctl = self.ctl
        with ctl.lock:
            t_ns, q, qd = ctl.time_ns, ctl.q.tolist(), ctl.qd.tolist()
        stamp = self._stamp(t_ns)
        js = self.js
        js.header.stamp, js.position, js.velocity = stamp, q, qd
        self.pub_js.publish(js)
        self.stats["published"] += 1
        sub_clock = max(1, int(round(self.rate / 100)))
        if self.pub_clock is not None and k % sub_clock == 0:
            self.pub_clock.publish(M["Clock"](clock=stamp))
        if k % max(1, int(round(self.rate / 50))) != 0:
            return
        with ctl.lock:
            ext = ctl.ext
            extruding, flow, feed, fed, vol = ext.extruding, ext.flow, ext.feed, ext.filament_fed, ext.volume
            scaling = ctl.jtc.scaling
            rel = ctl.jtc.reference_time_ns
            e = M["ExecutionState"]()
            e.state, e.trajectory_id = ctl.state, ctl.traj_id
            e.chunks_received, e.chunks_done, e.chunk_count = ctl.received, ctl.done, ctl.count
            e.underruns, e.refused_chunks, e.message = ctl.underruns, ctl.refused, ctl.message
            e.last_chunk_stamp = self._stamp(ctl.last_stamp)
            tr = ctl.jtc.active
            e.executing_chunk_stamp = self._stamp(tr.tag[0] if tr is not None and isinstance(tr.tag, tuple) else 0)
            e.executing_since = self._stamp(tr.before_t if tr is not None and tr.sampled else 0)
            end = int(tr.tag[1]) if tr is not None and isinstance(tr.tag, tuple) else 0
            e.executing_chunk_end.sec, e.executing_chunk_end.nanosec = divmod(end, 10**9)
            e.activations = ctl.jtc.activations
            e.progress = ctl.progress
        c = M["ExtruderCommand"]()
        c.header.stamp = stamp
        c.extruding, c.flow, c.feed_rate = extruding, flow, feed
        self.pub_cmd.publish(c)
        s = M["ExtruderState"]()
        s.header.stamp = stamp
        s.extruding, s.flow, s.feed_rate, s.filament_fed, s.volume_extruded = extruding, flow, feed, fed, vol
        self.pub_ext.publish(s)
        T = tool0_pose(np.array(q), self.robot)
        ps = M["PoseStamped"]()
        ps.header.stamp, ps.header.frame_id = stamp, "base_link"
        ps.pose.position.x, ps.pose.position.y, ps.pose.position.z = (float(v) for v in T[:3, 3])
        qx, qy, qz, qw = rot_to_quat(T[:3, :3])
        ps.pose.orientation.x, ps.pose.orientation.y, ps.pose.orientation.z, ps.pose.orientation.w = (
            float(qx), float(qy), float(qz), float(qw))
        self.pub_pose.publish(ps)
        st = M["State"]()
        st.header.stamp = stamp
        st.joint_names = list(JOINT_NAMES)
        st.reference.positions, st.reference.velocities = q, qd
        st.reference.time_from_start.sec, st.reference.time_from_start.nanosec = divmod(int(max(rel, 0)), 10**9)
        st.feedback.positions, st.feedback.velocities = q, qd
        st.error.positions, st.error.velocities = [0.0] * 6, [0.0] * 6
        st.output.positions = q
        self.pub_state.publish(st)
        if k % max(1, int(round(self.rate / 10))) == 0 or scaling != self._last_scaling:  # 10 Hz and on change
            self._last_scaling = scaling
            self.pub_scaling.publish(M["Float64"](data=100.0 * scaling))
        if k % max(1, int(round(self.rate / 25))) == 0:  # robot_state_publisher's rate order
            self.pub_tf.publish(M["TFMessage"](transforms=[
                _transform(p, ch, Tj, stamp) for p, ch, Tj in self.frames.moving(dict(zip(JOINT_NAMES, q)))]))
        e.header.stamp = stamp
        e.sim_time = (t_ns - self.sim0_ns) * 1e-9
        e.speed = float(self.speed)
        e.joint_states_published = self.stats["published"]
        e.max_lag = self.stats["max_lag"]
        self.pub_exec.publish(e)

    def close(self) -> None:
        self.stop_event.set()
        self.thread.join(timeout=2.0)
        self.get_logger().info(f"shutting down: {self.stats['published']} joint states published, "
                               f"max lag {self.stats['max_lag'] * 1e3:.1f} ms, {self.stats['slips']} re-anchorings")


def _transform(parent: str, child: str, T: np.ndarray, stamp):
    from geometry_msgs.msg import TransformStamped

    t = TransformStamped()
    t.header.stamp, t.header.frame_id, t.child_frame_id = stamp, parent, child
    t.transform.translation.x, t.transform.translation.y, t.transform.translation.z = (float(v) for v in T[:3, 3])
    x, y, z, w = rot_to_quat(T[:3, :3])
    t.transform.rotation.x, t.transform.rotation.y, t.transform.rotation.z, t.transform.rotation.w = (
        float(x), float(y), float(z), float(w))
    return t


def rclpy_ok() -> bool:
    import rclpy

    return rclpy.ok()


def main(argv: list[str] | None = None) -> int:
    from nodes.common import ros_args, run_node

    ours, ros = ros_args(argv)
    ap = argparse.ArgumentParser(prog="inf3dp-mock-hardware", description=__doc__.split("\n")[0])
    add_arguments(ap)
    args = ap.parse_args(ours)
    if _check_speed(args.speed):
        ap.error(f"--{_check_speed(args.speed)}")
    if _check_scaling(args.speed_scaling):
        ap.error(f"--{_check_scaling(args.speed_scaling).replace('speed_scaling', 'speed-scaling')}")
    return run_node(lambda: MockHardwareNode(args), ros, "inf3dp-mock-hardware", threads=3)


if __name__ == "__main__":
    raise SystemExit(main())
