"""Execution through the ROS suite checked against the plan and against a model of the controller.

  .venv/bin/python benchmarks/execution_bench.py [--plan DIR] [--start S] [--window S] [--speed 1]
      [--slow A:B] [--plain]

Executes a plan's ``trajectory.npz`` (default: a synthetic 30 s print; ``--plan``: a window of ``--window`` s
of a real plan from ``--start`` s, eased in and out to rest so that it is a trajectory of its own) with
``inf3dp demo --from-plan`` (recorder, mock hardware, trajectory node in their own processes) while this
process changes the mock's speed scaling 100 -> 30 -> 100 % (at 30 % from fraction A to fraction B of the
print's messages, ``--slow``, default 0.25:0.55) and pauses the print once (at fraction 0.75; ``--plain``:
neither, the print runs at full speed). Then, from the
recording alone (``DIR/print/``, a rosbag2 bag):

1. **Replay**: the recorded ``JointTrajectory`` messages through a model of Jazzy's JointTrajectoryController
   written here, independently of the mock's (each message's first sample at the controller time the
   recording's ``~/execution`` gives, its trajectory time from there on at the speed scaling the recorded
   ``controller_state`` shows in each 50 Hz window, cubic Hermite interpolation through its points): worst
   difference to the recorded ``/joint_states`` (target <= 1e-3 rad).
2. **Path**: the nozzle tip (forward kinematics of ``/joint_states`` through the URDF on ``/robot_description``)
   against the planned tip path, while extruding (target <= 0.1 mm).
3. **Volume per millimetre**: the extruded volume (``/inf3dp/extruder/state``) against the plan's volume, per
   1 mm of planned path where the plan extrudes (target within +-1 %), over the whole window and in the parts
   run at 30 %.
4. **Pause**: extruded volume from the first cycle the motion stops to the resume (target 0), and the flow in
   the cycles after the stop.
5. ``/joint_states``: rate and gaps on the stamps.

The figures go to ``benchmarks/results/execution.json``/``.md`` (``--name`` to keep several).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))

from inf3dp_ros.ros_io.recording_check import check_recording, read_bag  # noqa: E402
from inf3dp_ros.ros_io.topics import EXECUTION_TOPIC, JOINT_NAMES, MOCK_HARDWARE_NODE  # noqa: E402

SLOW = (0.25, 0.55)  # fractions of the print's messages executed between which the speed scaling is 30 %
PAUSE_AT = 0.75  # fraction at which the print is paused
PAUSE_S = 1.5


# -- the plan window -----------------------------------------------------------------------------------
def window_plan(plan: Path, start: float, window: float, out: Path, ease: float = 0.5) -> Path:
    """A plan directory whose trajectory is ``plan``'s from ``start`` for ``window`` seconds, retimed to
    start and end at rest (the plan's speed eased in and out over ``ease`` s; flow scaled with it)."""
    d = dict(np.load(plan / "trajectory.npz", allow_pickle=False))
    t = d["t"]
    s0, s1 = max(0.0, start), min(float(t[-1]), start + window)
    if s1 - s0 < 4 * ease:
        raise SystemExit(f"window [{s0:g}, {s1:g}] s is too short (the plan lasts {t[-1]:.1f} s)")
    T = s1 - s0 + ease  # retimed duration: rate 0->1 over ease, 1, 1->0 over ease
    tau = np.arange(0.0, T + 1e-9, 0.002)
    # s(tau): plan time reached; rate r(tau) a smooth ramp (raised cosine)
    r = np.ones_like(tau)
    a = tau < ease
    r[a] = 0.5 - 0.5 * np.cos(np.pi * tau[a] / ease)
    b = tau > T - ease
    r[b] = 0.5 - 0.5 * np.cos(np.pi * (T - tau[b]) / ease)
    s = s0 + np.r_[0.0, np.cumsum(0.5 * (r[1:] + r[:-1]) * np.diff(tau))]
    s = np.minimum(s, s1)
    q = np.stack([np.interp(s, t, d["q"][:, j]) for j in range(6)], axis=1)
    j = np.clip(np.searchsorted(t, s, side="right") - 1, 0, len(t) - 1)
    flow = d["flow"][j] * r
    out.mkdir(parents=True, exist_ok=True)
    for f in ("plan.json", "waypoints.npz", "motion.npz"):
        if (plan / f).exists():
            shutil.copy2(plan / f, out / f)
    qd = np.gradient(q, tau, axis=0)
    qd[0] = qd[-1] = 0.0
    np.savez(out / "trajectory.npz", t=tau, q=q, qd=qd, qdd=np.gradient(qd, tau, axis=0), flow=flow,
             waypoint=d.get("waypoint", np.zeros(len(t), int))[j], T_base_part=d.get("T_base_part", np.eye(4)),
             joint_names=np.array(JOINT_NAMES))
    return out


# -- driving the print -----------------------------------------------------------------------------------
class Driver:
    """Changes the mock's speed scaling and pauses it as the print progresses (its own rclpy node)."""

    def __init__(self, slow: tuple[float, float] = SLOW, plain: bool = False):
        import rclpy
        from inf3dp_msgs.msg import ExecutionState
        from rclpy.executors import SingleThreadedExecutor

        rclpy.init()
        self.rclpy = rclpy
        self.node = rclpy.create_node(f"execution_bench_{os.getpid()}")
        self.ex = SingleThreadedExecutor()
        self.ex.add_node(self.node)
        self.state = None
        self.node.create_subscription(ExecutionState, EXECUTION_TOPIC, self._on_exec, 100)
        self.events: list[tuple[float, str]] = []
        self.stop = threading.Event()
        self.steps = [(slow[0], 30.0), (slow[1], 100.0)]  # (fraction of the messages executed, speed scaling %)
        self.plain = plain

    def _on_exec(self, m) -> None:
        self.state = m

    def _set_scaling(self, pct: float) -> None:
        from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
        from rcl_interfaces.srv import SetParameters

        from nodes.common import call_service

        req = SetParameters.Request(parameters=[Parameter(name="speed_scaling", value=ParameterValue(
            type=ParameterType.PARAMETER_DOUBLE, double_value=float(pct)))])
        call_service(self.node, self.ex, SetParameters, MOCK_HARDWARE_NODE + "/set_parameters", req, 10.0, 10.0)

    def _trigger(self, what: str) -> None:
        from std_srvs.srv import Trigger

        from nodes.common import call_service

        call_service(self.node, self.ex, Trigger, f"{MOCK_HARDWARE_NODE}/{what}", Trigger.Request(), 10.0, 10.0)

    def run(self) -> None:
        steps = list(self.steps)
        paused = False
        while not self.stop.is_set():
            self.ex.spin_once(timeout_sec=0.05)
            if self.plain:
                continue
            m = self.state
            if m is None or m.state not in ("executing", "paused") or m.chunk_count < 4:
                continue
            if steps and m.progress >= steps[0][0]:
                _, pct = steps.pop(0)
                self._set_scaling(pct)
                self.events.append((m.sim_time, f"speed scaling {pct:g} %"))
            elif not steps and not paused and m.progress >= PAUSE_AT:
                self._trigger("pause")
                self.events.append((m.sim_time, "pause"))
                t_end = time.monotonic() + PAUSE_S
                while time.monotonic() < t_end:
                    self.ex.spin_once(timeout_sec=0.05)
                self._trigger("resume")
                self.events.append((self.state.sim_time if self.state else 0.0, "resume"))
                paused = True

    def close(self) -> None:
        self.node.destroy_node()
        self.rclpy.shutdown()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plan", default=None, help="plan directory with trajectory.npz (default: a synthetic print)")
    ap.add_argument("--start", type=float, default=0.0, help="window start in the plan's time (s)")
    ap.add_argument("--window", type=float, default=60.0, help="window length (s)")
    ap.add_argument("--speed", type=float, default=1.0, help="mock hardware speed (simulated s per wall s)")
    ap.add_argument("--name", default="execution", help="results file name")
    ap.add_argument("--keep", default=None, help="keep the run's files in this directory")
    ap.add_argument("--slow", default=f"{SLOW[0]}:{SLOW[1]}",
                    help="fractions A:B of the print's messages between which the speed scaling is 30 %%")
    ap.add_argument("--plain", action="store_true", help="no speed scaling change and no pause")
    args = ap.parse_args()
    try:
        slow = tuple(float(v) for v in args.slow.split(":"))
        if len(slow) != 2 or not 0 <= slow[0] < slow[1] < PAUSE_AT:
            raise ValueError
    except ValueError:
        raise SystemExit(f"--slow must be A:B with 0 <= A < B < {PAUSE_AT}, got {args.slow!r}") from None
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    dom = str(random.randint(40, 200))
    os.environ["ROS_DOMAIN_ID"] = dom
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    from results import Recorder

    recd = Recorder(args.name)
    tmp = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="inf3dp_exec_"))
    tmp.mkdir(parents=True, exist_ok=True)
    if args.plan:
        plan = window_plan(Path(args.plan), args.start, args.window, tmp / "plan")
        what = f"{Path(args.plan).name} [{args.start:g}, {args.start + args.window:g}] s"
    else:
        from ros_fixtures import make_tiny_plan

        plan = make_tiny_plan(tmp, duration_s=30.0, name="plan")
        what = "synthetic 30 s print"
    out = tmp / "run"
    if out.exists():
        shutil.rmtree(out)
    cmd = [sys.executable, "-m", "inf3dp_ros.cli", "demo", "--from-plan", str(plan), "--out", str(out),
           "--speed", str(args.speed), "--domain-id", dom]
    env = dict(os.environ, PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    drv = Driver(slow, args.plain)
    th = threading.Thread(target=drv.run, daemon=True)
    th.start()
    t0 = time.monotonic()
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True)
    wall = time.monotonic() - t0
    drv.stop.set()
    th.join(timeout=5)
    drv.close()
    if r.returncode != 0:
        print(f"demo failed (rc {r.returncode}):\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    print(f"[run] {what}: demo rc {r.returncode}, {wall:.1f} s wall; events: "
          + ", ".join(f"{e} at {t:.2f} s" for t, e in drv.events))
    rec = read_bag(out / "print")
    res = check_recording(rec, plan)
    res["events"] = drv.events
    res["plan"] = what
    print(json.dumps(res, indent=1, default=float))
    rp, pa, vo = res["replay"], res["path"], res["volume"]
    paused = res["pauses"][0]["volume_while_stopped_mm3"] if res["pauses"] else float("nan")
    events = "full speed" if args.plain else f"100 -> 30 -> 100 % (30 % from {slow[0]:g} to {slow[1]:g}) and a pause"
    js = res["joint_states"]
    figures = (f"{rp['max_error_rad']:.1e} rad / {pa['max_tip_deviation_mm']:.3f} mm / {vo['max_abs_dev_pct']:.3f} % / "
               f"{js['max_gap_ms']:g} ms, {js['missing']} lost")
    what_fig = ("replay through a JTC model (worst joint difference) / nozzle tip to the planned path while "
                "extruding / volume per mm of path (worst deviation) / /joint_states largest gap, messages lost")
    target = "<= 1e-3 rad / <= 0.1 mm / <= 1 % / <= 10 ms, 0"
    if not args.plain:
        what_fig += " / volume extruded while paused"
        figures += f" / {paused:g} mm^3"
        target += " / 0"
    if r.returncode != 0:
        figures = f"execution FAILED (demo rc {r.returncode}; figures up to the failure: {figures})"
    recd.headline(f"{what}, {events}: {what_fig}", figures, "", target)
    res["wall_s"] = wall
    res["demo_rc"] = r.returncode
    recd.write(res)
    if not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0 if r.returncode == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
