"""Trajectory node ``/inf3dp/trajectory``: a plan's tool frames -> UR5e joint trajectory -> the controller.

- ``~/compute_trajectory`` (``inf3dp_msgs/ComputeTrajectory``): runs the robot stage
  (``inf3dp_ros.robot.pipeline.run_trajectory``) on the plan; with ``execute`` it then executes the trajectory,
  resampled at 500 Hz (with a smooth approach move, extruder off, from wherever the robot stands), on the UR
  driver's ``/scaled_joint_trajectory_controller``:

  * ``execute_mode`` ``stream`` (default): a receding horizon on ``~/joint_trajectory``
    (``trajectory_msgs/JointTrajectory``, see ``inf3dp_ros.ros_io.horizon``): each message holds the path from
    just behind the controller's progress to ``horizon`` ahead, then brakes to rest, and is stamped with its
    start on the controller's clock; the next one goes out every ``period`` of plan time, long before the
    horizon runs out. The progress comes from the controller's ``~/controller_state``
    (``reference.time_from_start``) and its speed scaling (``/speed_scaling_state_broadcaster/speed_scaling``),
    so a slowed-down robot gets its messages stamped for where it is.
  * ``execute_mode`` ``action``: the whole print as one ``control_msgs/FollowJointTrajectory`` goal on
    ``~/follow_joint_trajectory`` (points every ``goal_point_spacing`` s, cubic), with its feedback as progress
    and ``~/cancel`` cancelling the goal.

  The extrusion goes with every message as ``inf3dp_msgs/ExtrusionTrajectory`` on ``/inf3dp/extruder/trajectory``
  (same header stamp, same ``time_from_start``): the extruder follows the controller's trajectory time.
  A computed program that is not ``ok`` (contacts, unreachable waypoints, broken limits) is answered with
  ``success: false`` and the failure report (``inf3dp_ros.report``) as ``message``, and nothing is executed.
  Option ``{"reuse_existing": true}`` executes an existing ``trajectory.npz`` without recomputing it;
  ``{"execute_mode": "action"}`` overrides the parameter for one request.
- ``~/get_status``, ``~/cancel`` (brakes a stream to rest along the path, or cancels the goal), progress on
  ``~/progress``.
- ``/robot_description`` (``std_msgs/String``, transient local): ``robot/ur5e_extruder.urdf`` (UR5e, extruder,
  ``nozzle_tip``; ``--robot ur5``/``ur10``: the same description generated for that arm), unless
  ``publish_robot_description`` is false (a real robot's driver publishes its own).
- ``/tf_static``: ``base_frame`` -> ``part`` (the plan's part placement) when a trajectory is executed, and,
  with ``publish_nozzle_tf``, ``tool0`` -> ``nozzle_tip`` (for a driver whose description lacks the extruder).

Parameters: ``plan_root`` (plans must lie under it; default: the working directory), ``execute_mode``,
``horizon``, ``period``, ``stop_time`` (s), ``goal_point_spacing`` (s), ``approach_speed`` (rad/s),
``wait_subscribers``, ``publish_robot_description``, ``publish_nozzle_tf``, ``base_frame``.
"""

from __future__ import annotations

import argparse
import threading
import time
import uuid
from collections import deque
from pathlib import Path

import numpy as np
from rclpy.node import Node

from inf3dp_ros.errors import InputError, PlanError
from inf3dp_ros.ros_io.topics import (
    CONTROLLER_STATE_TOPIC,
    EXECUTION_TOPIC,
    EXTRUSION_TRAJECTORY_TOPIC,
    FOLLOW_JOINT_TRAJECTORY_ACTION,
    JOINT_NAMES,
    JOINT_TRAJECTORY_TOPIC,
    SPEED_SCALING_TOPIC,
    SUITE_TOPICS,
)

EXECUTE_MODES = ("stream", "action")


def robot_description(robot: str = "ur5e") -> str:
    """The project's URDF of ``robot`` (the arm in the DH frames of ``inf3dp_ros.printer.arm``, extruder,
    ``nozzle_tip``): ``robot/ur5e_extruder.urdf`` for the UR5e, generated from the same description otherwise."""
    from inf3dp_ros.ros_io.tf import URDF_PATH

    if robot == "ur5e":
        return URDF_PATH.read_text()
    from inf3dp_ros.printer.arm import get_robot
    from inf3dp_ros.robot.model import urdf_text

    return urdf_text(get_robot(robot))


def compute(plan_dir: Path, options: dict, progress) -> dict:
    """Run the robot stage on ``plan_dir`` (or reuse its trajectory.npz); returns its metrics."""
    from inf3dp_ros.plan import Plan
    from inf3dp_ros.ros_io.options import build_config

    options = dict(options)
    reuse = bool(options.pop("reuse_existing", False))
    plan = Plan.load(plan_dir)
    if reuse:
        if not (plan_dir / "trajectory.npz").is_file():
            raise PlanError(f"{plan_dir} has no trajectory.npz to reuse; compute it first")
        return dict(plan.meta.get("stages", {}).get("trajectory", {}).get("metrics", {}))
    from inf3dp_ros.printer import resolve_profile
    from inf3dp_ros.robot import pipeline as rp

    name = options.pop("printer", None)
    if name is not None and not isinstance(name, str):
        raise InputError(f"option printer must be a string (a bundled profile or a .toml/.yaml file), got {name!r}")
    printer = resolve_profile(name, plan.meta)
    cfg = build_config(rp.TrajectoryConfig, options, base=rp.TrajectoryConfig.for_printer(printer))
    metrics = rp.run_trajectory(plan, cfg, progress) or {}
    plan.record_printer("trajectory", printer.to_dict())
    return metrics


class ControllerClock:
    """The controller's clock and progress as seen from this node. Each ``controller_state`` gives the
    controller's time and ``reference.time_from_start``; its source timestamp (the sender's system clock when
    it was published, from the middleware) ties the two clocks together whatever the delivery delay, and
    successive pairs give the controller clock's rate (1 on a real robot; the simulator's speed, or less when
    it is starved of CPU)."""

    def __init__(self):
        self.lock = threading.Lock()
        self.t_ns = None  # controller time of the latest state
        self.rel = 0.0  # its reference.time_from_start (s)
        self.sent_ns = 0  # system time it was sent at
        self.nominal = 1.0  # controller seconds per system second: 1, or the simulator's speed
        self.measured: float | None = None
        self.hist: deque = deque(maxlen=50)
        self.scaling = 1.0

    RESTART_TOLERANCE_NS = 500_000_000
    """A state this far off the clock extrapolated from the previous one comes from another controller (one that
    restarted: a simulated clock starts again at the wall time of its start): the history starts afresh."""

    def on_state(self, t_ns: int, rel: float, sent_ns: int) -> None:
        with self.lock:
            sent_ns = sent_ns or time.time_ns()
            if self.t_ns is not None:
                expected = self.t_ns + (sent_ns - self.sent_ns) * self.rate
                if t_ns < self.t_ns or abs(t_ns - expected) > self.RESTART_TOLERANCE_NS * max(self.rate, 1.0):
                    self.hist.clear()
                    self.measured = None
            self.t_ns, self.rel, self.sent_ns = t_ns, rel, sent_ns
            self.hist.append((self.sent_ns, t_ns))
            s0, t0 = self.hist[0]
            if self.sent_ns - s0 > 200_000_000:
                self.measured = (t_ns - t0) / (self.sent_ns - s0)

    @property
    def rate(self) -> float:
        return self.measured if self.measured is not None else self.nominal

    def now_ns(self, early: bool = True) -> int | None:
        """The controller's time now: extrapolated at the faster of the measured and nominal rates with
        ``early`` (errs towards sending early), else at the measured rate (the best estimate)."""
        with self.lock:
            if self.t_ns is None:
                return None
            rate = max(self.rate, self.nominal) if early else self.rate
            return int(self.t_ns + (time.time_ns() - self.sent_ns) * rate)

    def age(self) -> float:
        with self.lock:
            return float("inf") if self.t_ns is None else (time.time_ns() - self.sent_ns) * 1e-9


class TrajectoryNode(Node):
    """See the module docstring."""

    def __init__(self, args):
        super().__init__("trajectory", namespace="/inf3dp")
        from control_msgs.action import FollowJointTrajectory
        from control_msgs.msg import JointTrajectoryControllerState
        from inf3dp_msgs.msg import ExecutionState, ExtrusionTrajectory
        from inf3dp_msgs.msg import Progress as ProgressMsg
        from inf3dp_msgs.srv import ComputeTrajectory, GetStatus
        from rclpy.action import ActionClient
        from rclpy.callback_groups import ReentrantCallbackGroup
        from std_msgs.msg import Float64, String
        from std_srvs.srv import Trigger
        from tf2_msgs.msg import TFMessage
        from trajectory_msgs.msg import JointTrajectory

        from nodes.common import qos_profile
        from nodes.jobs import JobRunner

        self.declare_parameter("plan_root", args.plan_root or str(Path.cwd()))
        self.declare_parameter("execute_mode", args.execute_mode)
        self.declare_parameter("horizon", 2.0)
        self.declare_parameter("period", 0.5)
        self.declare_parameter("stop_time", 0.2)
        self.declare_parameter("goal_point_spacing", 0.01)
        self.declare_parameter("approach_speed", 0.5)
        self.declare_parameter("wait_subscribers", int(args.wait_subscribers))
        self.declare_parameter("publish_robot_description", True)
        self.declare_parameter("publish_nozzle_tf", False)
        self.declare_parameter("base_frame", "base_link")
        mode = self.get_parameter("execute_mode").value
        if mode not in EXECUTE_MODES:
            raise InputError(f"execute_mode must be one of {', '.join(EXECUTE_MODES)}, got {mode!r}")
        self.grp = ReentrantCallbackGroup()
        def q(t):
            return qos_profile(SUITE_TOPICS[t][1])
        self.pub_prog = self.create_publisher(ProgressMsg, "~/progress", q("/inf3dp/trajectory/progress"))
        self.pub_jt = self.create_publisher(JointTrajectory, JOINT_TRAJECTORY_TOPIC, q(JOINT_TRAJECTORY_TOPIC))
        self.pub_ext = self.create_publisher(ExtrusionTrajectory, EXTRUSION_TRAJECTORY_TOPIC,
                                             q(EXTRUSION_TRAJECTORY_TOPIC))
        self.pub_tf_static = self.create_publisher(TFMessage, "/tf_static", q("/tf_static"))
        self.static_tf: dict[str, object] = {}
        self._last_ext = None  # the ExtrusionTrajectory built with the latest JointTrajectory
        if self.get_parameter("publish_robot_description").value:
            self.pub_desc = self.create_publisher(String, "/robot_description", q("/robot_description"))
            self.pub_desc.publish(String(data=robot_description(getattr(args, "robot", "ur5e"))))
        if self.get_parameter("publish_nozzle_tf").value:
            from inf3dp_ros.ros_io.tf import RobotFrames

            for parent, child, T in RobotFrames().fixed():
                if child == "nozzle_tip":
                    self._set_static(parent, child, T)
        self.clock_est = ControllerClock()
        self.state_q = None  # (joint positions, when) from the controller's state
        self.exec_state = {"msg": None, "t": 0.0}
        self.first_sampled: deque = deque(maxlen=64)  # (message stamp, controller time of its first sample)
        # the controller's feedback is followed only while it is needed (a trajectory being prepared or executed):
        # a waiting node costs nearly nothing
        self._feedback_types = (ExecutionState, JointTrajectoryControllerState, Float64)
        self._feedback_subs: list = []
        self._feedback_lock = threading.Lock()
        self.fjt = ActionClient(self, FollowJointTrajectory, FOLLOW_JOINT_TRAJECTORY_ACTION, callback_group=self.grp)
        self._FJT = FollowJointTrajectory
        self.started = 0.0
        self.closing = False
        self.jobs = JobRunner(self.publish_progress)
        self.stream = {"thread": None, "cancel": threading.Event(), "id": "", "state": "idle", "message": "",
                       "goal": None}
        self.create_service(ComputeTrajectory, "~/compute_trajectory", self.handle_compute, callback_group=self.grp)
        self.create_service(GetStatus, "~/get_status", self.handle_status, callback_group=self.grp)
        self.create_service(Trigger, "~/cancel", self.handle_cancel, callback_group=self.grp)
        self.get_logger().info(f"trajectory node ready (execute_mode {mode})")

    # -- feedback from the controller ----------------------------------------------------------
    def on_exec(self, msg) -> None:
        from nodes.common import ns_from_stamp

        self.exec_state["msg"], self.exec_state["t"] = msg, time.monotonic()
        if msg.speed > 0:
            self.clock_est.nominal = float(msg.speed)
        stamp, since = ns_from_stamp(msg.executing_chunk_stamp), ns_from_stamp(msg.executing_since)
        if stamp and since and (not self.first_sampled or self.first_sampled[-1] != (stamp, since)):
            self.first_sampled.append((stamp, since))  # when the controller first sampled a message

    def on_state(self, msg, info) -> None:
        from nodes.common import ns_from_stamp

        d = msg.reference.time_from_start
        if list(msg.joint_names) == list(JOINT_NAMES) and len(msg.feedback.positions) == len(JOINT_NAMES):
            self.state_q = (np.array(msg.feedback.positions, float), time.monotonic())
        self.clock_est.on_state(ns_from_stamp(msg.header.stamp), int(d.sec) + int(d.nanosec) * 1e-9,
                                int(info.get("source_timestamp", 0) if isinstance(info, dict) else
                                    getattr(info, "source_timestamp", 0)))

    def on_scaling(self, msg) -> None:
        v = float(msg.data)
        if np.isfinite(v) and 0.0 <= v <= 100.0:
            self.clock_est.scaling = v / 100.0

    def publish_progress(self, d: dict) -> None:
        from nodes.jobs import progress_msg

        if self.closing:
            return
        try:
            self.pub_prog.publish(progress_msg(d, self.get_clock().now().to_msg(), self.started))
        except Exception:  # the node is being destroyed
            pass

    def _set_static(self, parent: str, child: str, T: np.ndarray) -> None:
        from tf2_msgs.msg import TFMessage

        from nodes.mock_hardware import _transform

        self.static_tf[child] = _transform(parent, child, T, self.get_clock().now().to_msg())
        self.pub_tf_static.publish(TFMessage(transforms=list(self.static_tf.values())))

    def follow_controller(self, on: bool) -> None:
        """Subscribe to (or drop) the controller's state, the mock's ~/execution and the speed scaling."""
        with self._feedback_lock:
            if on and not self._feedback_subs:
                from rclpy.event_handler import SubscriptionEventCallbacks

                ExecutionState, State, Float64 = self._feedback_types
                self.clock_est = ControllerClock()
                self.state_q = None
                # no QoS event handlers: rclpy's executor fails on one destroyed while it builds its wait set
                kw = dict(callback_group=self.grp,
                          event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
                self._feedback_subs = [
                    self.create_subscription(ExecutionState, EXECUTION_TOPIC, self.on_exec, 10, **kw),
                    self.create_subscription(State, CONTROLLER_STATE_TOPIC, self.on_state, 10, **kw),
                    self.create_subscription(Float64, SPEED_SCALING_TOPIC, self.on_scaling, 10, **kw)]
            elif not on and self._feedback_subs:
                for sub in self._feedback_subs:
                    self.destroy_subscription(sub)
                self._feedback_subs = []

    def _streaming(self) -> bool:
        th = self.stream["thread"]
        return th is not None and th.is_alive()

    def current_q(self, timeout: float = 4.0):
        """The robot's joint positions: from the controller's state (50 Hz, followed for the request), else from
        one /joint_states message (None if none arrives in time; a permanent 500 Hz subscription would cost this
        node most of a core)."""
        self.follow_controller(True)
        try:
            return self._current_q(timeout)
        finally:
            if not self._streaming():
                self.follow_controller(False)

    def _current_q(self, timeout: float):
        from sensor_msgs.msg import JointState

        end = time.monotonic() + timeout
        while time.monotonic() < end:
            sq = self.state_q
            if sq is not None and time.monotonic() - sq[1] < 0.5:
                return sq[0].copy()
            if sq is None and self.clock_est.t_ns is None and time.monotonic() > end - timeout / 2:
                break  # no controller state at all (the subscription was just made: discovery takes a moment)
            time.sleep(0.02)

        got = threading.Event()
        box = {}

        def on_js(msg):
            if not got.is_set() and sorted(msg.name) == sorted(JOINT_NAMES):
                box["q"] = np.array([msg.position[list(msg.name).index(j)] for j in JOINT_NAMES], float)
                got.set()

        from rclpy.event_handler import SubscriptionEventCallbacks

        sub = self.create_subscription(JointState, "/joint_states", on_js, 10, callback_group=self.grp,
                                       event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False))
        try:
            got.wait(timeout)
        finally:
            self.destroy_subscription(sub)
        return box.get("q")

    # -- publishing ----------------------------------------------------------------------------
    def _publish(self, m, stamp_ns: int, traj_id: str) -> None:
        from builtin_interfaces.msg import Duration
        from inf3dp_msgs.msg import ExtrusionTrajectory
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        from nodes.common import stamp_from_ns

        stamp = stamp_from_ns(stamp_ns)

        def durations(t):
            return [Duration(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))
                    for ns in np.round(t * 1e9).astype(np.int64)]

        durs = durations(m.tfs)
        e = ExtrusionTrajectory()
        e.header.stamp, e.header.frame_id = stamp, self.get_parameter("base_frame").value
        e.trajectory_id, e.chunk_index, e.chunk_count = traj_id, m.index, m.count
        e.time_from_start = durs
        e.flow, e.feed_rate = m.flow.tolist(), m.feed_rate.tolist()
        e.progress = [] if m.progress is None else m.progress.tolist()
        e.extruding = [bool(v) for v in m.extruding]
        self._last_ext = e
        jt = JointTrajectory()
        jt.header.stamp = stamp
        jt.joint_names = list(JOINT_NAMES)
        pts = []
        for i in range(len(durs)):
            p = JointTrajectoryPoint()
            p.positions, p.velocities, p.time_from_start = m.q[i].tolist(), m.qd[i].tolist(), durs[i]
            pts.append(p)
        jt.points = pts
        return jt

    def _wait_subscribers(self) -> None:
        want = int(self.get_parameter("wait_subscribers").value)
        end = time.monotonic() + 15.0
        while (min(self.pub_jt.get_subscription_count(), self.pub_ext.get_subscription_count()) < want
               and time.monotonic() < end and not self.stream["cancel"].is_set()):
            time.sleep(0.05)
        if self.pub_jt.get_subscription_count() < want:
            self.get_logger().warning(f"executing with {self.pub_jt.get_subscription_count()} subscriber(s) "
                                      f"matched, wanted {want}")

    def _check_exec(self, refused0: int | None) -> int | None:
        """Raise on a controller fault (refusal count up, or fault state); returns the refusal count seen."""
        ex = self.exec_state["msg"]
        if ex is None or time.monotonic() - self.exec_state["t"] > 2.0:
            return refused0
        if refused0 is not None and int(ex.refused_chunks) > refused0:
            raise RuntimeError(f"controller fault: {ex.message}")
        return int(ex.refused_chunks) if refused0 is None else refused0

    def run_execution(self, target, hs, traj_id: str, progress) -> None:
        """Follow the controller while ``target`` executes the trajectory (after its first state, or 5 s)."""
        self.follow_controller(True)
        try:
            end = time.monotonic() + 5.0
            while self.clock_est.t_ns is None and time.monotonic() < end and not self.stream["cancel"].is_set():
                time.sleep(0.02)
            target(hs, traj_id, progress)
        finally:
            self.follow_controller(False)

    def _hold_until_acknowledged(self, q0: np.ndarray, hold_s: float = 60.0, timeout_s: float = 45.0) -> None:
        """Before the first message of a stream: a trajectory that holds the robot where it stands (one point,
        ``q0``, ``hold_s`` of the sender's clock ahead), sent until the controller's ``~/execution`` (the mock
        hardware's) acknowledges it. Whenever it arrives it moves nothing, so a controller that has just
        (re)started, whose subscription the middleware may match seconds later (dropping or holding back what
        was sent before), gets the stream's stamped messages only once it is reachable. A controller without
        ``~/execution`` (a real driver) is not asked."""
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

        from nodes.common import ns_from_stamp, stamp_from_ns

        def ex_now():
            ex = self.exec_state["msg"]
            return ex if ex is not None and time.monotonic() - self.exec_state["t"] < 2.0 else None

        if ex_now() is None:
            return
        clk, st, log = self.clock_est, self.stream, self.get_logger()
        stamp = clk.now_ns(early=False)
        if stamp is None:
            return
        jt = JointTrajectory()
        jt.header.stamp, jt.header.frame_id = stamp_from_ns(stamp), ""
        jt.joint_names = list(JOINT_NAMES)
        ns = int(hold_s * max(clk.rate, 1.0) * 1e9)
        jt.points = [JointTrajectoryPoint(positions=[float(v) for v in q0], velocities=[0.0] * len(JOINT_NAMES))]
        jt.points[0].time_from_start.sec, jt.points[0].time_from_start.nanosec = ns // 1_000_000_000, ns % 1_000_000_000
        end, sent, warned = time.monotonic() + timeout_s, 0.0, False
        while not st["cancel"].is_set():
            ex = ex_now()
            if ex is not None and ns_from_stamp(ex.last_chunk_stamp) == stamp:
                return
            now = time.monotonic()
            if now > end:
                raise RuntimeError(f"the controller did not acknowledge a trajectory within {timeout_s:g} s "
                                   "(its subscription is not matched): not streaming")
            if now - sent > 0.5:  # a copy (same stamp, same point): one sent before the match may be lost
                if sent and not warned:
                    log.info("waiting for the controller to receive trajectories (a restarted controller's "
                             "subscription can take seconds to be matched)")
                    warned = True
                self.pub_jt.publish(jt)
                sent = now
            time.sleep(0.02)

    def stream_trajectory(self, hs, traj_id: str, progress) -> None:
        """Receding-horizon streaming (see the module docstring)."""
        from inf3dp_ros.ros_io.horizon import ControllerProgress, StreamSchedule, arrival_window

        st, clk, log = self.stream, self.clock_est, self.get_logger()
        st["state"], st["message"] = "streaming", ""
        progress.stage("execute", hs.count)
        self._wait_subscribers()
        try:
            self._hold_until_acknowledged(hs.s.q[0])
        except RuntimeError as exc:
            st["state"], st["message"] = "failed", str(exc)
            log.error(f"streaming {traj_id} not started: {exc}")
            return
        sched = StreamSchedule(hs)
        where = ControllerProgress(sched)
        refused0 = self._check_exec(None)
        latency_ns = int(0.002 * clk.rate * 1e9)  # message delivery to its first sample, learnt as it goes
        predicted: dict[int, int] = {}  # stamp -> controller time it was sent at, until its first sample is known
        delays: list[int] = []
        late = 0
        had_state = clk.t_ns is not None
        try:
            while not st["cancel"].is_set():
                refused0 = self._check_exec(refused0)
                if had_state and clk.age() > 3.0:
                    raise RuntimeError("lost the controller's feedback (controller_state) for 3 s: stopped streaming")
                now = clk.now_ns()
                if now is None:
                    now = self.get_clock().now().nanoseconds
                with clk.lock:
                    t_fb, rel_fb = clk.t_ns, clk.rel
                had_state = had_state or t_fb is not None
                scaling = clk.scaling
                if t_fb is not None:
                    where.observe(t_fb, rel_fb, scaling)
                s_now = where.plan_time(now, scaling)
                if sched.done:
                    if where.reached is not None and where.reached >= hs.duration - 1e-6:
                        ex = self.exec_state["msg"]
                        if ex is None or time.monotonic() - self.exec_state["t"] > 1.0 or ex.state != "executing":
                            break
                elif sched.due(s_now):
                    k = sched.next
                    if k > 0 and s_now > (k - 1) * hs.cfg.period_s + hs.cfg.horizon_s:
                        late += 1
                    for st_ns, sent in list(predicted.items()):
                        since = [u for v, u in list(self.first_sampled) if v == st_ns and u >= sent]
                        if since:
                            delays.append(min(since) - sent)
                            del predicted[st_ns]
                            latency_ns = int(np.clip(np.median(delays[-8:]), 0, 0.5e9 * clk.rate))
                    t_sent = clk.now_ns(early=False) or now
                    t_arr = t_sent + latency_ns
                    # stamped for the plan time the controller will have reached when it first samples the
                    # message (exact at full speed; under speed scaling the message's warp covers arrivals
                    # later than predicted by up to the window, from the delays seen)
                    window = arrival_window(np.asarray(delays, float) * 1e-9, clk.rate)
                    stamp, m = where.take(t_arr, scaling, window, rate=clk.rate, sent_ns=t_sent)
                    predicted[stamp] = t_arr - latency_ns
                    jt = self._publish(m, stamp, traj_id)
                    e = self._last_ext
                    self.pub_ext.publish(e)
                    self.pub_jt.publish(jt)
                    log.debug(f"message {k}: plan time {s_now:.3f} s, stamp {stamp}, scaling {scaling:g}")
                    progress.update(1, chunk=k)
                time.sleep(0.01)
            if st["cancel"].is_set():
                now = clk.now_ns() or self.get_clock().now().nanoseconds
                s_now = max(0.0, where.plan_time(now, clk.scaling))
                if sched.next > 0:
                    m = hs.stop_message(max(0.0, s_now), ahead_s=0.02 * clk.rate)
                    t_arr = now + latency_ns
                    from inf3dp_ros.ros_io.horizon import anchor as anchor_stamp

                    stamp = anchor_stamp(t_arr, s_now + clk.scaling * latency_ns * 1e-9)
                    jt = self._publish(m, stamp, traj_id)
                    self.pub_ext.publish(self._last_ext)
                    self.pub_jt.publish(jt)
                st["state"], st["message"] = "cancelled", "streaming cancelled; the robot brakes to rest on the path"
                return
            st["state"], st["message"] = "succeeded", (
                f"trajectory {traj_id} executed ({hs.count} messages" + (f", {late} late" if late else "") + ")")
        except Exception as exc:
            st["state"], st["message"] = "failed", str(exc)
            log.error(f"streaming {traj_id} stopped: {exc}")

    def execute_goal(self, hs, traj_id: str, progress) -> None:
        """The whole print as one FollowJointTrajectory goal."""
        st, log = self.stream, self.get_logger()
        st["state"], st["message"] = "executing", ""
        progress.stage("execute", 1)
        try:
            if not self.fjt.wait_for_server(timeout_sec=10.0):
                raise RuntimeError(f"no action server on {FOLLOW_JOINT_TRAJECTORY_ACTION}")
            self._wait_subscribers()
            m = hs.whole(float(self.get_parameter("goal_point_spacing").value))
            goal = self._FJT.Goal()
            goal.trajectory = self._publish(m, 0, traj_id)  # stamp 0: start when the controller gets it
            self.pub_ext.publish(self._last_ext)
            fut = self.fjt.send_goal_async(goal, feedback_callback=lambda fb: None)
            end = time.monotonic() + 30.0
            while not fut.done():
                if time.monotonic() > end:
                    raise RuntimeError("the controller did not answer the goal within 30 s")
                time.sleep(0.01)
            gh = fut.result()
            if not gh.accepted:
                ex = self.exec_state["msg"]
                raise RuntimeError("the controller rejected the goal" + (f": {ex.message}" if ex is not None else ""))
            st["goal"] = gh
            res = gh.get_result_async()
            while not res.done():
                if st["cancel"].is_set():
                    gh.cancel_goal_async()
                    st["cancel"].clear()
                    st["state"] = "cancelling"
                time.sleep(0.02)
            r = res.result()
            from action_msgs.msg import GoalStatus

            if r.status == GoalStatus.STATUS_CANCELED:
                st["state"], st["message"] = "cancelled", "goal cancelled; the controller holds position"
            elif r.status == GoalStatus.STATUS_SUCCEEDED and r.result.error_code == 0:
                st["state"], st["message"] = "succeeded", f"trajectory {traj_id} executed (one goal)"
            else:
                raise RuntimeError(f"goal ended with status {r.status}: {r.result.error_string}")
        except Exception as exc:
            st["state"], st["message"] = "failed", str(exc)
            log.error(f"executing {traj_id} stopped: {exc}")
        finally:
            st["goal"] = None

    # -- services ------------------------------------------------------------------------------
    def handle_compute(self, req, resp):
        from inf3dp_ros.ros_io.horizon import HorizonConfig, HorizonStream
        from inf3dp_ros.ros_io.options import parse_options
        from inf3dp_ros.ros_io.stream import approach, concat, load_trajectory, sample
        from nodes.jobs import metrics_json, resolve_under

        t0 = time.monotonic()
        resp.success = False
        try:
            plan_dir = resolve_under(req.plan_dir, self.get_parameter("plan_root").value, "plan_dir",
                                     must_exist=True)
            options = parse_options(req.options_json)
            mode = options.pop("execute_mode", self.get_parameter("execute_mode").value)
            if mode not in EXECUTE_MODES:
                raise InputError(f"execute_mode must be one of {', '.join(EXECUTE_MODES)}, got {mode!r}")
            hcfg = HorizonConfig(period_s=float(self.get_parameter("period").value),
                                 horizon_s=float(self.get_parameter("horizon").value),
                                 stop_s=float(self.get_parameter("stop_time").value))
        except InputError as e:
            resp.message = str(e)
            return resp
        if self.stream["thread"] is not None and self.stream["thread"].is_alive():
            resp.message = f"refused: still executing trajectory {self.stream['id']}; call ~/cancel first"
            return resp
        why = self.jobs.try_start("compute_trajectory", str(plan_dir))
        if why:
            resp.message = why
            return resp
        self.started = time.monotonic()
        prep = {}

        def work(progress):
            metrics = compute(plan_dir, options, progress)
            if metrics.get("ok") is False and not options.get("reuse_existing"):
                # contacts, unreachable waypoints or broken limits: success false, with the failure report
                from inf3dp_ros.plan import Plan
                from inf3dp_ros.report import stage_verdict

                why = stage_verdict(Plan.load(plan_dir), "trajectory", pictures=bool(options.get("pictures", True)))
                if why:
                    return {**metrics, "_message": why, "_failed": True}
            d = load_trajectory(plan_dir)
            from inf3dp_ros.plan import Plan
            from inf3dp_ros.printer import resolve_profile

            printer = resolve_profile(None, Plan.load(plan_dir).meta)  # the feed rate is for its filament
            s = sample(d["t"], d["q"], d.get("flow"), filament_diameter_m=printer.filament_diameter_mm * 1e-3)
            cur = self.current_q()
            if cur is not None and float(np.max(np.abs(cur - s.q[0]))) > 1e-4:
                s = concat(approach(cur, s.q[0], max_vel=float(self.get_parameter("approach_speed").value)), s)
            prep["stream"] = HorizonStream(s, hcfg)
            prep["T_base_part"] = np.asarray(d["T_base_part"], float) if "T_base_part" in d else None
            return dict(metrics)

        ok, msg, metrics = self.jobs.run(work)
        resp.success, resp.message = ok, msg
        resp.metrics_json = metrics_json(metrics)
        resp.duration = time.monotonic() - t0
        if ok:
            hs = prep["stream"]
            resp.point_count, resp.chunk_count = len(hs.s.t), (hs.count if mode == "stream" else 1)
            resp.trajectory_duration = hs.duration
            T = prep["T_base_part"]
            if T is not None and T.shape == (4, 4) and np.all(np.isfinite(T)):
                self._set_static(self.get_parameter("base_frame").value, "part", T)
            if req.execute:
                traj_id = uuid.uuid4().hex[:12]
                self.stream["id"] = traj_id
                self.stream["cancel"] = threading.Event()
                from inf3dp_ros.progress import Progress

                node = self

                class P(Progress):
                    def on_event(self, kind, stage, done, total, info):
                        node.publish_progress(dict(plan_dir=str(plan_dir), request="execute", stage=stage,
                                                   state="running", done=done, total=total, info=info, message=""))

                target = self.stream_trajectory if mode == "stream" else self.execute_goal
                th = threading.Thread(target=self.run_execution, args=(target, hs, traj_id, P()), daemon=True)
                self.stream["thread"] = th
                th.start()
                resp.trajectory_id = traj_id
                what = f"streaming {hs.count} messages" if mode == "stream" else "sending it as one goal"
                resp.message = f"{msg}; {what} as trajectory {traj_id}"
        self.get_logger().info(resp.message)
        return resp

    def handle_status(self, req, resp):
        from nodes.jobs import completed_stages

        st = self.jobs.status()
        s = self.stream
        if not st["busy"] and s["thread"] is not None:
            st["request"], st["state"], st["message"] = "execute", s["state"], s["message"]
            st["busy"] = s["thread"].is_alive()
            ex = self.exec_state["msg"]
            st["fraction"] = float(ex.progress) if ex is not None and ex.trajectory_id == s["id"] else 0.0
            st["stage"] = "execute"
        for k in ("busy", "request", "plan_dir", "stage", "state", "fraction", "elapsed", "message"):
            setattr(resp, k, st[k])
        resp.completed_stages = completed_stages(req.plan_dir or st["plan_dir"])
        return resp

    def handle_cancel(self, req, resp):
        msgs = []
        if self.jobs.busy:
            msgs.append(self.jobs.cancel())
        if self.stream["thread"] is not None and self.stream["thread"].is_alive():
            self.stream["cancel"].set()
            msgs.append(f"stopping trajectory {self.stream['id']}")
        resp.success = bool(msgs)
        resp.message = "; ".join(msgs) or "nothing to cancel"
        return resp

    def close(self) -> None:
        self.stream["cancel"].set()
        th = self.stream["thread"]
        if th is not None:
            th.join(timeout=2.0)
        if self.jobs.busy:
            self.jobs.cancel()
            end = time.monotonic() + 20.0  # let the stage stop at its next progress update
            while self.jobs.busy and time.monotonic() < end:
                time.sleep(0.05)
        self.closing = True


def main(argv: list[str] | None = None) -> int:
    from nodes.common import ros_args, run_node

    ours, ros = ros_args(argv)
    ap = argparse.ArgumentParser(prog="inf3dp-trajectory", description=__doc__.split("\n")[0])
    ap.add_argument("--plan-root", default=None, help="plan directories must lie under this (parameter plan_root)")
    ap.add_argument("--wait-subscribers", type=int, default=1,
                    help="before executing, wait (up to 15 s) until this many subscribers (controller, recorder...) "
                         "are matched on the trajectory topics (parameter wait_subscribers; default 1)")
    ap.add_argument("--execute-mode", choices=EXECUTE_MODES, default="stream",
                    help="stream: receding-horizon JointTrajectory messages; action: one FollowJointTrajectory goal "
                         "(parameter execute_mode; default stream)")
    ap.add_argument("--robot", default="ur5e", choices=["ur5e", "ur5", "ur10"],
                    help="the arm whose description goes on /robot_description (default ur5e)")
    args = ap.parse_args(ours)
    return run_node(lambda: TrajectoryNode(args), ros, "inf3dp-trajectory", threads=4)


if __name__ == "__main__":
    raise SystemExit(main())
