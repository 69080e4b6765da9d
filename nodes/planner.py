"""Planner node ``/inf3dp/planner``: the library's planning stages as ROS 2 services.

Services (``inf3dp_msgs/srv``), each request naming its plan directory and the stage's options (JSON, the
library config's field names):

- ``~/train_fields`` (``TrainFields``): model file (must lie under the ``model_root`` parameter), part height
  (m) and up axis -> ``run_fields``;
- ``~/generate_waypoints`` (``GenerateWaypoints``) -> ``run_toolpath``;
- ``~/plan_motion`` (``PlanMotion``) -> ``run_motion``;
- ``~/get_status`` (``GetStatus``) answers at once, also while a request runs; ``~/cancel`` (``std_srvs/Trigger``).

One request runs at a time (a second one, for the same plan or another, is refused with the reason, so a plan
is never written by two requests at once). Progress is published on ``~/progress``. Results are published with
transient-local QoS: ``~/toolpath`` (``geometry_msgs/PoseArray``, metres, frame ``part``; after
``plan_motion`` in print order with the tool orientations) and ``~/toolpath_markers``
(``visualization_msgs/MarkerArray``: shell and infill polylines). Plans must lie under ``plan_root``.
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import numpy as np

from inf3dp_ros.errors import InputError, PlanError
from inf3dp_ros.rotations import quat_z_to

MAX_MARKER_POINTS = 200_000


def toolpath_arrays(plan_dir: Path) -> dict:
    """Positions (m), orientations (x, y, z, w) and kinds of a plan's waypoints, in print order when the
    motion stage ran."""
    from inf3dp_ros.planfiles import load_motion_file, load_waypoints_file

    wp = load_waypoints_file(plan_dir / "waypoints.npz")
    pos = np.asarray(wp["position"], float)
    kind = np.asarray(wp["kind"]) if "kind" in wp else np.zeros(len(pos), int)
    curve = np.asarray(wp["curve"]) if "curve" in wp else np.zeros(len(pos), int)
    travel = np.asarray(wp["travel_before"], bool) if "travel_before" in wp else np.zeros(len(pos), bool)
    mot = plan_dir / "motion.npz"
    if mot.is_file():
        m = load_motion_file(mot, len(pos))
        order = np.asarray(m["order"], int)
        qwxyz = np.asarray(m["quaternion"], float)
        quat = qwxyz[:, [1, 2, 3, 0]]
        pos, kind, curve, travel = pos[order], kind[order], curve[order], travel[order]
    else:
        d = np.asarray(wp["direction"], float) if "direction" in wp else np.tile([0, 0, 1.0], (len(pos), 1))
        quat = quat_z_to(d)
    return dict(position_m=pos * 1e-3, quat=quat, kind=kind, curve=curve, travel=travel)


def main(argv: list[str] | None = None) -> int:
    from nodes.common import ros_args

    ours, ros = ros_args(argv)
    ap = argparse.ArgumentParser(prog="inf3dp-planner", description=__doc__.split("\n")[0])
    ap.add_argument("--model-root", default=None, help="model files must lie under this (parameter model_root)")
    ap.add_argument("--plan-root", default=None, help="plan directories must lie under this (parameter plan_root)")
    args = ap.parse_args(ours)
    return run_node(args, ros)


def run_node(args, ros) -> int:
    import rclpy
    from geometry_msgs.msg import Point, Pose, PoseArray
    from inf3dp_msgs.msg import Progress as ProgressMsg
    from inf3dp_msgs.srv import GenerateWaypoints, GetStatus, PlanMotion, TrainFields
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.executors import MultiThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import ColorRGBA
    from std_srvs.srv import Trigger
    from visualization_msgs.msg import Marker, MarkerArray

    from inf3dp_ros.ros_io.requests import stage_request, train_fields_request
    from inf3dp_ros.ros_io.topics import SUITE_TOPICS
    from nodes.common import check_ros_env, install_shutdown_signals, qos_profile
    from nodes.jobs import JobRunner, completed_stages, metrics_json, progress_msg, resolve_under

    check_ros_env()
    rclpy.init(args=["--ros-args", *ros[1:]] if ros else None, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("planner", namespace="/inf3dp")
    log = node.get_logger()
    node.declare_parameter("model_root", args.model_root or str(Path.cwd()))
    node.declare_parameter("plan_root", args.plan_root or str(Path.cwd()))
    grp = ReentrantCallbackGroup()
    q = lambda t: qos_profile(SUITE_TOPICS[t][1])  # noqa: E731
    pub_prog = node.create_publisher(ProgressMsg, "~/progress", q("/inf3dp/planner/progress"))
    pub_poses = node.create_publisher(PoseArray, "~/toolpath", q("/inf3dp/planner/toolpath"))
    pub_markers = node.create_publisher(MarkerArray, "~/toolpath_markers", q("/inf3dp/planner/toolpath_markers"))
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

    def publish_toolpath(plan_dir: Path) -> None:
        a = toolpath_arrays(plan_dir)
        stamp = node.get_clock().now().to_msg()
        pa = PoseArray()
        pa.header.stamp, pa.header.frame_id = stamp, "part"
        poses = []
        for p, qq in zip(a["position_m"], a["quat"]):
            ps = Pose()
            ps.position.x, ps.position.y, ps.position.z = float(p[0]), float(p[1]), float(p[2])
            ps.orientation.x, ps.orientation.y, ps.orientation.z, ps.orientation.w = (float(v) for v in qq)
            poses.append(ps)
        pa.poses = poses
        pub_poses.publish(pa)
        ma = MarkerArray()
        colors = {0: ColorRGBA(r=0.9, g=0.4, b=0.1, a=1.0), 1: ColorRGBA(r=0.2, g=0.5, b=0.9, a=1.0)}
        # one LINE_LIST per kind (segments between consecutive printed points, travel moves left out)
        pos, kind, travel = a["position_m"], a["kind"], a["travel"]
        for k, name in ((0, "shell"), (1, "infill")):
            seg = np.nonzero((kind[1:] == k) & (kind[:-1] == k) & ~travel[1:])[0]
            seg = seg[: MAX_MARKER_POINTS // 2]
            m = Marker()
            m.header.stamp, m.header.frame_id = stamp, "part"
            m.ns, m.id, m.type, m.action = name, k, Marker.LINE_LIST, Marker.ADD
            m.pose.orientation.w = 1.0
            m.scale.x = 0.0004
            m.color = colors[k]
            pts = np.empty((2 * len(seg), 3))
            pts[0::2], pts[1::2] = pos[seg], pos[seg + 1]
            m.points = [Point(x=float(x), y=float(y), z=float(z)) for x, y, z in pts]
            ma.markers.append(m)
        pub_markers.publish(ma)

    def guarded(request: str, plan_dir_text: str, resp, work, must_exist: bool = True):
        """Common request handling: path check, one job at a time, run, fill the response."""
        t0 = time.monotonic()
        resp.success = False
        try:
            plan_dir = resolve_under(plan_dir_text, node.get_parameter("plan_root").value, "plan_dir",
                                     must_exist=must_exist)
        except InputError as e:
            resp.message = str(e)
            return None
        why = jobs.try_start(request, str(plan_dir))
        if why:
            resp.message = why
            return None
        started["t"] = time.monotonic()
        ok, msg, res = jobs.run(lambda p: work(plan_dir, p))
        resp.success, resp.message = ok, msg
        resp.metrics_json = metrics_json(res)
        resp.duration = time.monotonic() - t0
        (log.info if ok else log.warning)(f"{request} on {plan_dir}: {msg}")
        for w in (res.get("warnings", ()) if isinstance(res, dict) else ()):  # also in metrics_json
            log.warning(f"{request} on {plan_dir}: {w}")
        return res if ok else None

    def handle_train(req, resp):
        try:
            job = train_fields_request(req.model_path, req.plan_dir, req.height, req.up, req.options_json,
                                       node.get_parameter("model_root").value, node.get_parameter("plan_root").value)
        except (InputError, PlanError) as e:
            resp.success, resp.message = False, str(e)
            return resp
        resp.plan_dir = ""

        def work(plan_dir, progress):
            from inf3dp_ros.fields.pipeline import run_fields
            from inf3dp_ros.plan import Plan

            run_fields(job.model, plan_dir, job.config, progress)
            plan = Plan.load(plan_dir)
            plan.record_printer("fields", job.printer.to_dict())
            return dict(plan.stage("fields").get("metrics", {}))

        res = guarded("train_fields", req.plan_dir, resp, work, must_exist=False)
        if res is not None:
            resp.plan_dir = str(job.plan_dir)
        return resp

    def stage_handler(request: str, modname: str, fn: str, after):
        def handler(req, resp):
            try:
                stage_request(request, req.plan_dir, req.options_json, node.get_parameter("plan_root").value)
                import importlib

                mod = importlib.import_module(modname)
            except (InputError, PlanError) as e:
                resp.success, resp.message = False, str(e)
                return resp

            def work(plan_dir, progress):
                from inf3dp_ros.plan import Plan

                # checked again under the job: the plan may have changed since the request was checked
                _, cfg, printer = stage_request(request, str(plan_dir), req.options_json,
                                                node.get_parameter("plan_root").value, with_printer=True)
                plan = Plan.load(plan_dir)
                metrics = dict(getattr(mod, fn)(plan, cfg, progress) or {})
                plan.record_printer({"generate_waypoints": "toolpath", "plan_motion": "motion"}[request],
                                    printer.to_dict())
                after(plan_dir)
                if request == "plan_motion":  # colliding waypoints left: success false, with the failure report
                    from inf3dp_ros.report import stage_verdict

                    why = stage_verdict(plan, "motion", pictures=cfg.pictures)
                    if why:
                        metrics.update(_message=why, _failed=True)
                return metrics

            res = guarded(request, req.plan_dir, resp, work)
            if res is not None:
                try:
                    resp.waypoint_count = int(res.get("waypoints") or len(
                        toolpath_arrays(Path(jobs.plan_dir))["position_m"]))
                except Exception:  # noqa: BLE001 - the count is informative only
                    pass
            return resp
        return handler

    def after_toolpath(plan_dir):
        try:
            publish_toolpath(plan_dir)
        except Exception as e:
            log.warning(f"could not publish the toolpath: {e}")

    node.create_service(TrainFields, "~/train_fields", handle_train, callback_group=grp)
    node.create_service(GenerateWaypoints, "~/generate_waypoints",
                        stage_handler("generate_waypoints", "inf3dp_ros.toolpath.pipeline", "run_toolpath",
                                      after_toolpath), callback_group=grp)
    node.create_service(PlanMotion, "~/plan_motion",
                        stage_handler("plan_motion", "inf3dp_ros.motion.pipeline", "run_motion", after_toolpath),
                        callback_group=grp)

    def handle_status(req, resp):
        st = jobs.status()
        for k in ("busy", "request", "plan_dir", "stage", "state", "fraction", "elapsed", "message"):
            setattr(resp, k, st[k])
        pd = req.plan_dir or st["plan_dir"]
        if pd:
            try:
                pd = str(resolve_under(pd, node.get_parameter("plan_root").value, "plan_dir"))
            except InputError:
                pd = ""
        resp.completed_stages = completed_stages(pd) if pd else []
        return resp

    def handle_cancel(req, resp):
        resp.message = jobs.cancel()
        resp.success = resp.message != "nothing to cancel"
        return resp

    node.create_service(GetStatus, "~/get_status", handle_status, callback_group=grp)
    node.create_service(Trigger, "~/cancel", handle_cancel, callback_group=grp)

    stop = threading.Event()
    install_shutdown_signals(stop.set)
    ex = MultiThreadedExecutor(num_threads=4)
    ex.add_node(node)
    log.info(f"planner ready (model_root {node.get_parameter('model_root').value}, "
             f"plan_root {node.get_parameter('plan_root').value})")
    try:
        while not stop.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    finally:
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
