"""Trajectory node ``/inf3dp/trajectory``: a plan's tool frames -> UR5e joint trajectory -> the controller.

- ``~/compute_trajectory`` (``inf3dp_msgs/ComputeTrajectory``): runs the robot stage
  (``inf3dp_ros.robot.pipeline.run_trajectory``) on the plan; with ``execute`` it then streams the trajectory,
  resampled at 500 Hz, in chunks (``chunk_duration`` parameter, default 0.5 s) to
  ``/scaled_joint_trajectory_controller/joint_trajectory`` (``trajectory_msgs/JointTrajectory``), each chunk
  preceded by its extrusion commands (``inf3dp_msgs/ExtrusionTrajectory`` with the same header stamp on
  ``/inf3dp/extruder/trajectory``). If the robot is not at the first point, a smooth approach move (extruder
  off) is prepended. Streaming keeps ``lookahead_chunks`` ahead of what the controller reports done on
  ``/inf3dp/mock_hardware/execution`` (without that feedback: paced on the wall clock).
  Option ``{"reuse_existing": true}`` streams an existing ``trajectory.npz`` without recomputing it.
- ``~/get_status``, ``~/cancel`` (also stops a running stream), progress on ``~/progress``.
- ``/robot_description`` (``std_msgs/String``, transient local): the UR5e URDF.
Parameters: ``plan_root`` (plans must lie under it; default: the working directory), ``chunk_duration``,
``lookahead_chunks`` (at least 1 s of wall time at the controller's speed), ``approach_speed`` (rad/s).
"""

from __future__ import annotations

import argparse
import math
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from inf3dp_ros.errors import InputError, PlanError
from inf3dp_ros.ros_io.topics import (
    EXECUTION_TOPIC,
    EXTRUSION_TRAJECTORY_TOPIC,
    JOINT_NAMES,
    JOINT_TRAJECTORY_TOPIC,
    SUITE_TOPICS,
)


def robot_description() -> str:
    try:
        from inf3dp_ros.robot.description import get_robot

        u = get_robot("ur5e").urdf
        if u:
            return u
    except Exception:
        pass
    from inf3dp_ros.ros_io.stream import ur5e_urdf

    return ur5e_urdf()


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
    from inf3dp_ros.robot import pipeline as rp

    cfg = build_config(rp.TrajectoryConfig, options)
    return rp.run_trajectory(plan, cfg, progress) or {}


def main(argv: list[str] | None = None) -> int:
    from nodes.common import ros_args

    ours, ros = ros_args(argv)
    ap = argparse.ArgumentParser(prog="inf3dp-trajectory", description=__doc__.split("\n")[0])
    ap.add_argument("--plan-root", default=None, help="plan directories must lie under this (parameter plan_root)")
    ap.add_argument("--wait-subscribers", type=int, default=1,
                    help="before streaming, wait (up to 15 s) until this many subscribers (controller, recorder...) "
                         "are matched on the trajectory topics (parameter wait_subscribers; default 1)")
    args = ap.parse_args(ours)
    return run_node(args, ros)


def run_node(args, ros) -> int:
    import rclpy
    from builtin_interfaces.msg import Duration
    from inf3dp_msgs.msg import ExecutionState, ExtrusionTrajectory
    from inf3dp_msgs.msg import Progress as ProgressMsg
    from inf3dp_msgs.srv import ComputeTrajectory, GetStatus
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import Trigger
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from inf3dp_ros.ros_io.options import parse_options
    from inf3dp_ros.ros_io.stream import approach, concat, load_trajectory, make_chunks, sample
    from nodes.common import check_ros_env, install_shutdown_signals, qos_profile, stamp_from_ns
    from nodes.jobs import JobRunner, completed_stages, metrics_json, progress_msg, resolve_under

    check_ros_env()
    rclpy.init(args=["--ros-args", *ros[1:]] if ros else None, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("trajectory", namespace="/inf3dp")
    log = node.get_logger()
    node.declare_parameter("plan_root", args.plan_root or str(Path.cwd()))
    node.declare_parameter("chunk_duration", 0.5)
    node.declare_parameter("lookahead_chunks", 4)
    node.declare_parameter("approach_speed", 0.5)
    node.declare_parameter("wait_subscribers", int(args.wait_subscribers))
    grp = ReentrantCallbackGroup()
    q = lambda t: qos_profile(SUITE_TOPICS[t][1])  # noqa: E731
    pub_prog = node.create_publisher(ProgressMsg, "~/progress", q("/inf3dp/trajectory/progress"))
    pub_desc = node.create_publisher(String, "/robot_description", q("/robot_description"))
    pub_jt = node.create_publisher(JointTrajectory, JOINT_TRAJECTORY_TOPIC, q(JOINT_TRAJECTORY_TOPIC))
    pub_ext = node.create_publisher(ExtrusionTrajectory, EXTRUSION_TRAJECTORY_TOPIC, q(EXTRUSION_TRAJECTORY_TOPIC))
    pub_desc.publish(String(data=robot_description()))

    feedback = {"exec": None, "exec_t": 0.0}

    def current_q(timeout: float = 2.0):
        """The robot's joint positions from one /joint_states message (None if none arrives in time).
        Subscribed only for this: a permanent 500 Hz (times the mock's speed) subscription cost this node
        most of a core, taken from the planner's training."""
        got = threading.Event()
        box = {}

        def on_js(msg):
            if not got.is_set() and list(msg.name) == list(JOINT_NAMES):
                box["q"] = np.array(msg.position, float)
                got.set()

        sub = node.create_subscription(JointState, "/joint_states", on_js, 10, callback_group=grp)
        try:
            got.wait(timeout)
        finally:
            node.destroy_subscription(sub)
        return box.get("q")

    def on_exec(msg):
        feedback["exec"], feedback["exec_t"] = msg, time.monotonic()

    node.create_subscription(ExecutionState, EXECUTION_TOPIC, on_exec, 10, callback_group=grp)

    started = {"t": 0.0}

    closing = {"v": False}

    def publish_progress(d: dict) -> None:
        if closing["v"]:
            return
        try:
            pub_prog.publish(progress_msg(d, node.get_clock().now().to_msg(), started["t"]))
        except Exception:  # the node is being destroyed
            pass

    jobs = JobRunner(publish_progress)
    stream = {"thread": None, "cancel": threading.Event(), "id": "", "state": "idle", "message": ""}

    def stream_trajectory(plan_dir: Path, traj_id: str, chunks, progress) -> None:
        stream["state"], stream["message"] = "streaming", ""
        look = int(node.get_parameter("lookahead_chunks").value)
        base_ns = time.time_ns()
        t_start = time.monotonic()
        sim_sent = 0.0
        n = len(chunks)
        had_feedback = False
        progress.stage("execute", n)
        want = int(node.get_parameter("wait_subscribers").value)
        end = time.monotonic() + 15.0
        while (min(pub_jt.get_subscription_count(), pub_ext.get_subscription_count()) < want
               and time.monotonic() < end and not stream["cancel"].is_set()):
            time.sleep(0.05)
        if pub_jt.get_subscription_count() < want:
            log.warning(f"streaming with {pub_jt.get_subscription_count()} subscriber(s) matched, wanted {want}")
        def idx_of(t) -> int | None:
            k = int(t.sec) * 1_000_000_000 + int(t.nanosec)
            return (k - base_ns) // 1000 if base_ns <= k < base_ns + n * 1000 else None

        def publish(c) -> None:
            stamp = stamp_from_ns(base_ns + c.index * 1000)
            e = ExtrusionTrajectory()
            e.header.stamp = stamp
            e.header.frame_id = "base_link"
            e.trajectory_id, e.chunk_index, e.chunk_count = traj_id, c.index, c.count
            e.time_from_start = [Duration(sec=int(t), nanosec=int(round((t - int(t)) * 1e9))) for t in c.tfs]
            e.flow = c.flow.tolist()
            e.feed_rate = c.feed_rate.tolist()
            e.extruding = [bool(v) for v in c.extruding]
            pub_ext.publish(e)
            jt = JointTrajectory()
            jt.header.stamp = stamp
            jt.joint_names = list(JOINT_NAMES)
            pts = []
            for i in range(len(c.tfs)):
                p = JointTrajectoryPoint()
                p.positions = c.q[i].tolist()
                p.velocities = c.qd[i].tolist()
                p.time_from_start = e.time_from_start[i]
                pts.append(p)
            jt.points = pts
            pub_jt.publish(jt)

        # At-least-once streaming: chunks the controller has not acknowledged (~/execution last_chunk_stamp)
        # within 2 s are sent again (the controller ignores chunks it already has, by header stamp).
        sent = acked = 0
        done_idx = 0
        last_ack = time.monotonic()
        resends = 0
        refused0 = None
        try:
            while not stream["cancel"].is_set():
                now = time.monotonic()
                ex = feedback["exec"]
                fresh = ex is not None and now - feedback["exec_t"] < 2.0
                had_feedback = had_feedback or fresh
                if had_feedback and not fresh:
                    raise RuntimeError("lost the controller's feedback (~/execution) for 2 s: stopped streaming")
                if fresh:
                    if refused0 is None:
                        refused0 = int(ex.refused_chunks)
                    if int(ex.refused_chunks) > refused0:
                        raise RuntimeError(f"controller fault: {ex.message}")
                    a = idx_of(ex.last_chunk_stamp)
                    if a is not None and a + 1 > acked:
                        acked, last_ack = a + 1, now
                        progress.update(0, acknowledged=acked)
                    d = idx_of(ex.executing_chunk_stamp)
                    if d is not None:
                        done_idx = d
                    if sent == n and acked == n and d == n - 1 and ex.state == "idle":
                        break
                    # keep about a second of wall time queued whatever the controller's speed: at 10x, 4 chunks
                    # of 0.5 s were 0.2 s of wall time and the queue ran dry (908 empty cycles in the demo)
                    look_now = max(look, int(math.ceil(2.0 * max(1.0, float(ex.speed)))))
                    while sent < n and sent - done_idx <= look_now:
                        publish(chunks[sent])
                        sent += 1
                        progress.update(1, chunk=sent - 1)
                    if acked < sent and now - last_ack > 2.0:
                        resends += 1
                        if resends > 15:
                            raise RuntimeError(f"the controller does not acknowledge chunk {acked} "
                                               f"(is it subscribed to {JOINT_TRAJECTORY_TOPIC}?)")
                        for c in chunks[acked:sent]:
                            publish(c)
                        last_ack = now
                elif not had_feedback:  # a controller without ~/execution: pace on the wall clock
                    while sent < n and sim_sent - (now - t_start) <= look * chunks[sent].duration:
                        publish(chunks[sent])
                        sim_sent += chunks[sent].duration
                        sent += 1
                        progress.update(1, chunk=sent - 1)
                    if sent == n and now - t_start > sim_sent + 2.0:
                        break
                time.sleep(0.01)
            if stream["cancel"].is_set():
                pub_jt.publish(JointTrajectory())  # empty trajectory: stop
                stream["state"], stream["message"] = "cancelled", "streaming cancelled; controller stopped"
                return
            stream["state"], stream["message"] = "succeeded", (
                f"trajectory {traj_id} executed ({n} chunks, {resends} resends)")
        except Exception as exc:
            stream["state"], stream["message"] = "failed", str(exc)
            log.error(f"streaming {traj_id} stopped: {exc}")

    def handle_compute(req, resp):
        t0 = time.monotonic()
        resp.success = False
        try:
            plan_dir = resolve_under(req.plan_dir, node.get_parameter("plan_root").value, "plan_dir",
                                     must_exist=True)
            options = parse_options(req.options_json)
        except InputError as e:
            resp.message = str(e)
            return resp
        if stream["thread"] is not None and stream["thread"].is_alive():
            resp.message = f"refused: still streaming trajectory {stream['id']}; call ~/cancel first"
            return resp
        why = jobs.try_start("compute_trajectory", str(plan_dir))
        if why:
            resp.message = why
            return resp
        started["t"] = time.monotonic()
        prep = {}

        def work(progress):
            metrics = compute(plan_dir, options, progress)
            d = load_trajectory(plan_dir)
            s = sample(d["t"], d["q"], d.get("flow"))
            cur = current_q()
            if cur is not None and float(np.max(np.abs(cur - s.q[0]))) > 1e-4:
                s = concat(approach(cur, s.q[0], max_vel=float(node.get_parameter("approach_speed").value)), s)
            prep["chunks"] = make_chunks(s, float(node.get_parameter("chunk_duration").value))
            prep["sampled"] = s
            return dict(metrics)

        ok, msg, metrics = jobs.run(work)
        resp.success, resp.message = ok, msg
        resp.metrics_json = metrics_json(metrics)
        resp.duration = time.monotonic() - t0
        if ok:
            s, chunks = prep["sampled"], prep["chunks"]
            resp.point_count, resp.chunk_count = len(s.t), len(chunks)
            resp.trajectory_duration = s.duration
            if req.execute:
                traj_id = uuid.uuid4().hex[:12]
                stream["id"] = traj_id
                stream["cancel"] = threading.Event()
                from inf3dp_ros.progress import Progress

                class P(Progress):
                    def on_event(self, kind, stage, done, total, info):
                        publish_progress(dict(plan_dir=str(plan_dir), request="execute", stage=stage,
                                              state="running", done=done, total=total, info=info, message=""))

                th = threading.Thread(target=stream_trajectory, args=(plan_dir, traj_id, chunks, P()), daemon=True)
                stream["thread"] = th
                th.start()
                resp.trajectory_id = traj_id
                resp.message = f"{msg}; streaming {len(chunks)} chunks as trajectory {traj_id}"
        log.info(resp.message)
        return resp

    def handle_status(req, resp):
        st = jobs.status()
        if not st["busy"] and stream["thread"] is not None:
            st["request"], st["state"], st["message"] = "execute", stream["state"], stream["message"]
            st["busy"] = stream["thread"].is_alive()
            ex = feedback["exec"]
            st["fraction"] = float(ex.progress) if ex is not None and ex.trajectory_id == stream["id"] else 0.0
            st["stage"] = "execute"
        for k in ("busy", "request", "plan_dir", "stage", "state", "fraction", "elapsed", "message"):
            setattr(resp, k, st[k])
        resp.completed_stages = completed_stages(req.plan_dir or st["plan_dir"])
        return resp

    def handle_cancel(req, resp):
        msgs = []
        if jobs.busy:
            msgs.append(jobs.cancel())
        if stream["thread"] is not None and stream["thread"].is_alive():
            stream["cancel"].set()
            msgs.append(f"stopping stream {stream['id']}")
        resp.success = bool(msgs)
        resp.message = "; ".join(msgs) or "nothing to cancel"
        return resp

    node.create_service(ComputeTrajectory, "~/compute_trajectory", handle_compute, callback_group=grp)
    node.create_service(GetStatus, "~/get_status", handle_status, callback_group=grp)
    node.create_service(Trigger, "~/cancel", handle_cancel, callback_group=grp)

    stop = threading.Event()
    install_shutdown_signals(stop.set)
    ex = MultiThreadedExecutor(num_threads=4)
    ex.add_node(node)
    log.info("trajectory node ready")
    try:
        while not stop.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    finally:
        stream["cancel"].set()
        if jobs.busy:
            jobs.cancel()
            end = time.monotonic() + 20.0  # let the stage stop at its next progress update
            while jobs.busy and time.monotonic() < end:
                time.sleep(0.05)
        closing["v"] = True
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
