"""``inf3dp demo [MODEL] --out DIR``: the whole suite on one part, end to end, through the ROS services.

Starts the recorder, the mock hardware, the trajectory node and the planner as separate processes (localhost
discovery, a private ``ROS_DOMAIN_ID``), then calls ``~/train_fields``, ``~/generate_waypoints``,
``~/plan_motion`` and ``~/compute_trajectory`` (execute) on the bundled example (default
``examples/models/cheburashka.obj``, up = y, 70 mm tall, the CPU preset, 2 mm beads and
1 mm layers as for the paper's 2.5 mm nozzle), prints their progress, waits for the
mock hardware to execute the print, shuts everything down (SIGINT, recorder last) and writes
``DIR/print/`` (a rosbag2 bag: ``metadata.yaml`` + ``print_0.mcap``), the plan in ``DIR/plan/``,
``DIR/summary.json`` and ``DIR/summary.png``.
``--from-plan PLAN`` skips the planning stages and executes an existing plan's ``trajectory.npz``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

HELP = "run the whole suite (planner, trajectory, mock hardware, recorder) on the bundled example"
REPO = Path(__file__).resolve().parents[1]
DEFAULT_MODEL = REPO / "examples" / "models" / "cheburashka.obj"
DEMO_MOTION_OPTIONS = {"time_limit_s": 100.0}
# a smaller placement search; the whole-arm check samples the extruder as the motion stage's bead check does
# (the library's defaults), so the two find the same contacts
DEMO_TRAJECTORY_OPTIONS = {"max_placements": 16, "search_samples": 250}
DEMO_TOOLPATH_OPTIONS = {"spacing_mm": 2.0, "layer_height_mm": 1.0, "bead_width_mm": 2.0}
AUTO_EXECUTE_S = 120.0  # --speed auto: aim at about this much wall time for the print
# --speed auto goes no faster: the simulated 500 Hz controller, the recorder and the 500 Hz stream of joint
# trajectory points need about a core each at 3x; faster, a 2-core machine starves them (the mock's clock slows,
# the stream falls behind the robot, which brakes to rest in a message's tail and faults on the next one)
AUTO_MAX_SPEED = 3.0
# The CPU preset, as `inf3dp plan` uses it.
DEMO_FIELDS_OPTIONS = {"preset": "cpu"}


def _program_duration(plan_dir: Path) -> float:
    """Duration (s) of the plan's ``trajectory.npz``, 0 when it cannot be read."""
    try:
        import numpy as np

        with np.load(Path(plan_dir) / "trajectory.npz") as d:
            return float(d["t"][-1] - d["t"][0])
    except Exception:
        return 0.0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", nargs="?", default=str(DEFAULT_MODEL), help="part (default: the bundled cheburashka)")
    p.add_argument("--out", required=True, help="output directory (print/ bag, plan/, summary.json/.png)")
    p.add_argument("--up", default="y", help="model axis that points up (default y, as for the bundled OBJs)")
    p.add_argument("--height", type=float, default=70.0, help="part height in mm (default 70)")
    p.add_argument("--speed", default="auto",
                   help="simulated seconds per wall second of the mock hardware, at most 10 (the fastest the recorder "
                        "keeps up with without loss, on enough cores); default auto: aims at about 2 min of wall time "
                        f"for the print, from 1x to {AUTO_MAX_SPEED:g}x (what 2 CPU cores sustain; a longer print "
                        "takes longer)")
    p.add_argument("--fields-options", default=json.dumps(DEMO_FIELDS_OPTIONS),
                   help="JSON options for ~/train_fields (default: the CPU preset; for example "
                        "'{\"sdf\": {\"steps\": 600}}' trains the SDF for fewer steps)")
    p.add_argument("--toolpath-options", default=None,
                   help="JSON options for ~/generate_waypoints (default: 2 mm beads and spacing, 1 mm layers; "
                        "with --printer: the printer's)")
    p.add_argument("--printer", default=None, metavar="NAME|FILE",
                   help="printer profile for every stage (nozzle-2.5, nozzle-1.2 or a .toml/.yaml file), recorded "
                        "in the plan; default: the library's default profile")
    p.add_argument("--motion-options", default=json.dumps(DEMO_MOTION_OPTIONS),
                   help="JSON options for ~/plan_motion (default: the library's, with at most 100 s of "
                        "optimisation)")
    p.add_argument("--trajectory-options", default=json.dumps(DEMO_TRAJECTORY_OPTIONS),
                   help="JSON options for ~/compute_trajectory (default: a smaller placement search)")
    p.add_argument("--resume", action="store_true",
                   help="skip the planning stages already recorded in DIR/plan (after an interrupted demo)")
    p.add_argument("--from-plan", default=None, help="execute this existing plan (with trajectory.npz) instead")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: a random private one)")
    p.add_argument("--timeout", type=float, default=1800.0, help="give up after this many seconds")


class Demo:
    def __init__(self, args):
        self.args = args
        self.out = Path(args.out).resolve()
        self.procs: dict[str, subprocess.Popen] = {}
        self.timings: dict[str, float] = {}
        self.results: dict[str, dict] = {}
        self.t0 = time.monotonic()

    def env(self) -> dict:
        dom = self.args.domain_id if self.args.domain_id is not None else random.randint(101, 215)
        os.environ["ROS_DOMAIN_ID"] = str(dom)
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
        env = dict(os.environ)
        env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
        return env

    def start(self, name: str, module: str, argv: list[str], env: dict) -> None:
        with open(self.out / "logs" / f"{name}.log", "wb") as log:  # the child keeps its own descriptor
            self.procs[name] = subprocess.Popen([sys.executable, "-m", module, *argv], env=env, cwd=REPO,
                                                stdout=log, stderr=subprocess.STDOUT)

    def stop_all(self) -> None:
        for name in ("planner", "trajectory", "mock"):
            p = self.procs.get(name)
            if p is not None and p.poll() is None:
                p.send_signal(signal.SIGINT)
        for name in ("planner", "trajectory", "mock"):
            self._wait(name)
        time.sleep(0.3)
        p = self.procs.get("recorder")
        if p is not None and p.poll() is None:
            p.send_signal(signal.SIGINT)
        self._wait("recorder")

    def _wait(self, name: str) -> None:
        p = self.procs.get(name)
        if p is None:
            return
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def run(args) -> int:
    from inf3dp_ros.errors import InputError

    model = Path(args.model).resolve()
    if args.from_plan is None and not model.is_file():
        raise InputError(f"{model}: no such model file")
    if args.speed != "auto":
        try:
            args.speed = float(args.speed)
        except ValueError:
            raise InputError(f"--speed must be a number or auto, not {args.speed!r}") from None
    if args.speed != "auto" and not (0 < args.speed <= 10):
        raise InputError("--speed must be in (0, 10]: beyond that the recorder was measured to lose "
                         "/joint_states messages")
    from inf3dp_ros.validation import Range, check_number, height_range

    robot = None
    if args.printer is not None:
        from inf3dp_ros.printer import get_profile

        robot = get_profile(args.printer).robot
        if Path(args.printer).exists():
            args.printer = str(Path(args.printer).resolve())  # the nodes read it from their own directory
        try:
            o = json.loads(args.fields_options or "{}")
        except ValueError as e:
            raise InputError(f"--fields-options is not valid JSON: {e}") from None
        if not isinstance(o, dict):
            raise InputError("--fields-options must be a JSON object")
        args.fields_options = json.dumps({**o, "printer": args.printer})
    if args.toolpath_options is None:
        args.toolpath_options = "{}" if args.printer is not None else json.dumps(DEMO_TOOLPATH_OPTIONS)
    check_number("--height", args.height, height_range(robot))
    check_number("--timeout", args.timeout, Range(0.0, None, lo_open=True, unit="s"))
    if args.domain_id is not None:
        check_number("--domain-id", args.domain_id, Range(0, 232, integer=True))
    demo = Demo(args)
    out = demo.out
    out.mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    plan_dir = out / "plan"
    if args.from_plan:
        src = Path(args.from_plan).resolve()
        if not (src / "trajectory.npz").is_file():
            raise InputError(f"{src} has no trajectory.npz")
        if src != plan_dir:
            if plan_dir.exists():
                shutil.rmtree(plan_dir)
            shutil.copytree(src, plan_dir)
    mcap = out / "print"  # the recording: a rosbag2 bag directory
    if mcap.is_dir() and (mcap / "metadata.yaml").is_file():
        shutil.rmtree(mcap)  # this demo's previous recording
    if (out / "print.mcap").is_file():
        (out / "print.mcap").unlink()  # the single-file recording of earlier versions
    env = demo.env()
    print(f"demo: ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']} (localhost only); logs in {out / 'logs'}", flush=True)
    demo.start("recorder", "nodes.recorder", ["--out", str(mcap), "--stats", str(out / "recorder_stats.json")], env)
    time.sleep(0.5)
    arm = ["--robot", robot] if robot else []  # the printer's arm: its limits, kinematics and description
    demo.start("mock", "nodes.mock_hardware", ["--speed", str(1.0 if args.speed == "auto" else args.speed), *arm],
               env)
    demo.start("trajectory", "nodes.trajectory", ["--plan-root", str(out), "--wait-subscribers", "2", *arm], env)
    demo.start("planner", "nodes.planner", ["--model-root", str(model.parent), "--plan-root", str(out)], env)
    interrupted = {"v": False}
    ok = False

    def on_term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)  # SIGTERM too: shut the nodes down and finalise the recording
    signal.signal(signal.SIGINT, signal.default_int_handler)  # even where the shell started us with SIGINT ignored
    try:
        ok = _drive(demo, model, plan_dir, interrupted)
    except KeyboardInterrupt:
        print("\ndemo: interrupted; shutting down", file=sys.stderr)
        interrupted["v"] = True
    except TimeoutError as e:
        print(f"demo: {e}; shutting down", file=sys.stderr)
    finally:
        t = time.monotonic()
        demo.stop_all()
        demo.timings["shutdown"] = time.monotonic() - t
        demo.timings["total"] = time.monotonic() - demo.t0
        _summary(demo, plan_dir, mcap, ok)
    return 0 if ok else 1


def _drive(demo: Demo, model: Path, plan_dir: Path, interrupted) -> bool:
    import rclpy
    from inf3dp_msgs.msg import ExecutionState, Progress
    from inf3dp_msgs.srv import ComputeTrajectory, GenerateWaypoints, PlanMotion, TrainFields
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from nodes.common import spin_until, take_all

    args = demo.args
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)  # Ctrl-C / SIGTERM handled by run()
    node = rclpy.create_node("inf3dp_demo")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    last_print = {"t": 0.0, "key": None}

    def on_progress(m):
        now = time.monotonic()
        key = (m.request, m.stage, m.state)
        if key != last_print["key"] or now - last_print["t"] > 2.0 or m.state != "running":
            last_print.update(t=now, key=key)
            frac = f" {100 * m.fraction:5.1f}%" if m.total else ""
            print(f"  [{m.request}] {m.stage}{frac} ({m.state}) {m.message}".rstrip(), flush=True)

    execs = []
    node.create_subscription(Progress, "/inf3dp/planner/progress", on_progress, 100)
    node.create_subscription(Progress, "/inf3dp/trajectory/progress", on_progress, 100)

    # the mock's state (50 Hz of its clock), followed only while it matters, on a node that no executor spins:
    # its queue is drained when the demo looks (an executor would wake up for each message)
    poll_node = rclpy.create_node("inf3dp_demo_execution")

    def follow_execution():
        return poll_node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", lambda m: None, 100)

    def drain_execution() -> None:
        if exec_sub is None:
            return
        execs.extend(m for m, _ in take_all(exec_sub))
        if len(execs) > 2000:
            del execs[:-100]

    exec_sub = follow_execution()
    deadline = demo.t0 + args.timeout
    try:
        t = time.monotonic()
        clients = {}
        for name, srv in (("/inf3dp/planner/train_fields", TrainFields),
                          ("/inf3dp/planner/generate_waypoints", GenerateWaypoints),
                          ("/inf3dp/planner/plan_motion", PlanMotion),
                          ("/inf3dp/trajectory/compute_trajectory", ComputeTrajectory)):
            clients[name] = (node.create_client(srv, name), srv)
        if not spin_until(ex, lambda: all(c.service_is_ready() for c, _ in clients.values())
                          and (drain_execution() or execs), 60.0):
            print("demo: the nodes did not come up within 60 s (see logs/)", file=sys.stderr)
            return False

        poll_node.destroy_subscription(exec_sub)
        exec_sub = None
        mcap_path = demo.out / "print"

        def recorder_has_joint_states() -> bool:
            # Nothing executes before the recorder has written /joint_states to the file: the DDS match of the
            # recorder and the mock hardware can lag the services' readiness by seconds, and a print started at
            # once (--from-plan) then lost its first seconds in the MCAP (seen: 3 s of a 6 s print recorded).
            # The recorder closes a chunk every 0.5 s, so this costs about that much.
            from inf3dp_ros.ros_io.mcap_io import read_messages

            try:
                return next(iter(read_messages(mcap_path, ["/joint_states"])), None) is not None
            except Exception:  # not created yet
                return False

        if not spin_until(ex, recorder_has_joint_states, 30.0, 0.1):
            print("demo: the recorder wrote no /joint_states within 30 s (see logs/)", file=sys.stderr)
            return False
        demo.timings["startup"] = time.monotonic() - t

        def call(name, **fields):
            cli, srv = clients[name]
            req = srv.Request()
            for k, v in fields.items():
                setattr(req, k, v)
            print(f"demo: {name}", flush=True)
            t = time.monotonic()
            fut = cli.call_async(req)
            if not spin_until(ex, fut.done, max(1.0, deadline - time.monotonic()), 0.25):
                raise TimeoutError(f"{name} did not finish before the demo timeout")
            r = fut.result()
            stage = name.rsplit("/", 1)[1]
            demo.timings[stage] = time.monotonic() - t
            try:
                metrics = json.loads(r.metrics_json or "{}")
            except ValueError:
                metrics = {}
            demo.results[stage] = {"success": r.success, "message": r.message, "metrics": metrics}
            print(f"demo: {stage}: {'ok' if r.success else 'FAILED'} in {demo.timings[stage]:.1f} s: {r.message}",
                  flush=True)
            return r

        traj_opts = args.trajectory_options
        if args.from_plan:
            o = json.loads(traj_opts or "{}")
            o["reuse_existing"] = True
            traj_opts = json.dumps(o)
        else:
            from nodes.jobs import completed_stages

            done = set(completed_stages(str(plan_dir))) if args.resume else set()
            if "fields" in done:
                print("demo: resuming: fields already trained", flush=True)
            else:
                r = call("/inf3dp/planner/train_fields", model_path=str(model), plan_dir=str(plan_dir),
                         height=args.height * 1e-3, up=args.up, options_json=args.fields_options)
                if not r.success:
                    return False
            for name, opts, stage in (("/inf3dp/planner/generate_waypoints", args.toolpath_options, "toolpath"),
                                      ("/inf3dp/planner/plan_motion", args.motion_options, "motion")):
                if stage in done:
                    print(f"demo: resuming: {stage} already done", flush=True)
                    continue
                r = call(name, plan_dir=str(plan_dir), options_json=opts)
                if not r.success and not (stage == "motion" and demo.results["plan_motion"]["metrics"].get(
                        "colliding_after")):
                    return False  # a motion plan with colliding waypoints is still shown on the mock hardware
        r = call("/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan_dir), options_json=traj_opts,
                 execute=False)
        if not r.success and demo.results["compute_trajectory"]["metrics"].get("ok") is not False:
            return False  # a computed program that is not clean is still shown on the mock hardware
        speed = args.speed
        if speed == "auto":
            duration = float(r.trajectory_duration)
            if duration <= 0:  # a program that is not clean: the answer carries no duration, the file has it
                duration = _program_duration(plan_dir)
            speed = float(min(AUTO_MAX_SPEED, max(1.0, math.ceil(2 * duration / AUTO_EXECUTE_S) / 2)))
        if not _set_speed(node, ex, speed):
            return False
        args.speed = speed
        o = json.loads(traj_opts or "{}")
        o["reuse_existing"] = True
        t_c = demo.timings["compute_trajectory"]
        execs.clear()
        exec_sub = follow_execution()
        r = call("/inf3dp/trajectory/compute_trajectory", plan_dir=str(plan_dir), options_json=json.dumps(o),
                 execute=True)
        demo.timings["stream_start"] = demo.timings.pop("compute_trajectory")
        demo.timings["compute_trajectory"] = t_c
        if not r.success:
            return False
        tid, n = r.trajectory_id, r.chunk_count
        demo.results["execute"] = {"trajectory_id": tid, "chunks": n, "trajectory_duration_s": r.trajectory_duration,
                                   "points": r.point_count, "speed": args.speed}
        print(f"demo: executing {r.trajectory_duration:.1f} s of trajectory at {args.speed:g}x "
              f"(~{r.trajectory_duration / args.speed:.0f} s)", flush=True)
        t = time.monotonic()
        last = {"p": -1.0}

        def done():
            drain_execution()
            mine = [e for e in execs[-5:] if e.trajectory_id == tid]
            if mine and mine[-1].progress - last["p"] >= 0.1:
                last["p"] = mine[-1].progress
                print(f"  [execute] {100 * mine[-1].progress:5.1f}% (sim {mine[-1].sim_time:.1f} s)", flush=True)
            if execs and execs[-1].state == "fault":
                return True
            return bool(mine) and mine[-1].state == "idle" and mine[-1].chunks_done >= n

        spin_until(ex, done, max(1.0, deadline - time.monotonic()), 0.05)
        demo.timings["execute"] = time.monotonic() - t
        drain_execution()
        if not execs:
            print("demo: execution FAILED: no state from the mock hardware", flush=True)
            return False
        fin = execs[-1]
        demo.results["execute"].update(state=fin.state, message=fin.message, underruns=int(fin.underruns),
                                       refused_chunks=int(fin.refused_chunks),
                                       joint_states_published=int(fin.joint_states_published),
                                       max_lag_s=float(fin.max_lag))
        ok = fin.state == "idle" and fin.trajectory_id == tid and fin.chunks_done >= n
        print(f"demo: execution {'finished' if ok else 'FAILED: ' + fin.state + ' ' + fin.message}", flush=True)
        return ok
    finally:
        poll_node.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()


def _set_speed(node, ex, speed: float) -> bool:
    """Set the mock hardware's ``speed`` parameter (rcl_interfaces/SetParameters)."""
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters

    from nodes.common import call_service

    req = SetParameters.Request()
    req.parameters = [Parameter(name="speed", value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                                                   double_value=float(speed)))]
    try:
        r = call_service(node, ex, SetParameters, "/inf3dp/mock_hardware/set_parameters", req, 10.0, 10.0)
    except TimeoutError as e:
        print(f"demo: cannot set the mock hardware's speed: {e}", file=sys.stderr)
        return False
    if not r.results or not r.results[0].successful:
        print(f"demo: speed {speed:g} refused: {r.results[0].reason if r.results else '?'}", file=sys.stderr)
        return False
    print(f"demo: mock hardware speed {speed:g}x", flush=True)
    return True


def _summary(demo: Demo, plan_dir: Path, mcap: Path, ok: bool) -> None:
    from inf3dp_ros.plan import atomic_write_bytes
    from inf3dp_ros.ros_io.mcap_io import is_finalised, scan

    out = demo.out
    s = {"success": ok, "model": str(demo.args.model), "plan_dir": str(plan_dir), "mcap": str(mcap),
         "timings_s": demo.timings, "stages": demo.results}
    try:
        rec = json.loads((out / "recorder_stats.json").read_text())
        s["recorder"] = rec
    except (OSError, ValueError):
        rec = None
    if mcap.exists():
        bag = scan(mcap)
        s["mcap_finalised"] = is_finalised(mcap)
        s["mcap_messages"] = {t: v.count for t, v in bag.topics.items()}
        pub = demo.results.get("execute", {}).get("joint_states_published")
        if rec is not None and pub:
            js = rec["joint_states"]
            expected = int(round(js["stamp_span_s"] * 500)) + 1 if js["messages"] else 0
            s["joint_states_lost_in_recording"] = max(0, expected - js["messages"])
    s["plan_quality"] = q = _plan_quality(demo.results)
    atomic_write_bytes(out / "summary.json", json.dumps(s, indent=2, default=str).encode())
    for w in q.get("warnings", []):
        print(f"demo: WARNING: {w}", flush=True)
    try:
        _picture(out / "summary.png", mcap, demo.timings)
    except Exception as e:
        print(f"demo: no summary picture ({e})", file=sys.stderr)
    print(f"demo: {'done' if ok else 'FAILED'} in {demo.timings.get('total', 0):.0f} s; wrote {mcap}, {plan_dir}, "
          f"{out / 'summary.json'}, {out / 'summary.png'}", flush=True)


def _plan_quality(results: dict) -> dict:
    """What the plan's own checks say: collisions (motion stage and whole arm), reachability, limits."""
    mo = results.get("plan_motion", {}).get("metrics", {}) or {}
    tr = results.get("compute_trajectory", {}).get("metrics", {}) or {}
    q = {"motion_colliding_waypoints": mo.get("colliding_after"),
         "motion_collision_free": mo.get("collision_free"),
         "arm_colliding_waypoints": tr.get("colliding_waypoints_arm"),
         "head_colliding_waypoints": tr.get("colliding_waypoints_head"),
         "unreachable_waypoints": tr.get("unreachable_waypoints"),
         "limits_ok": tr.get("limits_ok"), "trajectory_ok": tr.get("ok")}
    w = []
    if mo and not mo.get("collision_free", True):
        w.append(f"the motion plan still has {mo.get('colliding_after')} of {mo.get('waypoints')} waypoints where the "
                 "head collides with the part printed so far or the platform (marked in plan/motion.npz "
                 "'collides'); this print ran on mock hardware only")
    if tr and not tr.get("ok", True):
        w.append(f"the robot program is not clean: {tr.get('colliding_waypoints')} colliding waypoints "
                 f"({tr.get('colliding_waypoints_arm')} by arm links), {tr.get('unreachable_waypoints')} unreachable, "
                 f"limits {'met' if tr.get('limits_ok') else 'broken'}")
    q["warnings"] = w
    return q


def _picture(path: Path, mcap: Path, timings: dict) -> None:
    import struct

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from inf3dp_msgs.msg import ExtruderState
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    from inf3dp_ros.ros_io.mcap_io import read_messages

    t, q, te, fl = [], [], [], []
    for m in read_messages(mcap, ["/joint_states", "/inf3dp/extruder/state"]):
        if m.topic == "/joint_states":
            sec, nsec = struct.unpack_from("<iI", m.data, 4)
            js = deserialize_message(m.data, JointState)
            t.append(sec + nsec * 1e-9)
            q.append(js.position)
        else:
            e = deserialize_message(m.data, ExtruderState)
            te.append(e.header.stamp.sec + e.header.stamp.nanosec * 1e-9)
            fl.append(e.flow * 1e9)
    fig, ax = plt.subplots(3, 1, figsize=(10, 9))
    if t:
        t = np.array(t)
        t0 = t[0]
        ax[0].plot(t - t0, np.array(q))
        ax[0].set_title("recorded /joint_states (simulated time)")
        ax[0].set_ylabel("rad")
        ax[0].legend(["pan", "lift", "elbow", "w1", "w2", "w3"], fontsize=7, ncol=6)
        if te:
            ax[1].plot(np.array(te) - t0, fl)
        ax[1].set_ylabel("flow (mm³/s)")
        ax[1].set_xlabel("simulated time (s)")
        ax[1].set_title("extruder flow")
    names = [k for k in timings if k not in ("total",)]
    ax[2].barh(names, [timings[k] for k in names])
    ax[2].set_xlabel("wall time (s)")
    ax[2].set_title(f"demo wall time by stage (total {timings.get('total', 0):.0f} s)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
