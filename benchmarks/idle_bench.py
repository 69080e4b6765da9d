"""CPU cost of the suite's processes while they wait (issue 21's idle target: <= 2 % of a core each for the
planner, the trajectory node and the demo driver).

  .venv/bin/python benchmarks/idle_bench.py [--seconds 30] [--wait 45]

Two measurements of each process's CPU time from ``/proc`` (utime + stime) over ``--seconds`` s:

1. The planner and the trajectory node started alone (``python -m nodes.planner`` / ``nodes.trajectory``),
   waiting for a request, measured once their start-up is over (``--settle`` s).
2. ``inf3dp demo`` on the bundled cheburashka with the full CPU preset (so that the planner trains for
   minutes), measured ``--wait`` s after its start (start-up done, training under way): the demo driver
   (waiting for the ``~/train_fields`` result), the trajectory node (waiting), the mock hardware (500 Hz
   ``/joint_states``), the recorder, and the planner (training: its figure is the training, not idle). Then
   the demo is interrupted (SIGINT).

The figures go to ``benchmarks/results/idle.json``/``.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))

TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    f = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / TICK


def children(pid: int) -> dict[str, int]:
    """Name -> pid of the demo's node processes (python -m nodes.X)."""
    out = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
            ppid = int(stat.rsplit(")", 1)[1].split()[1])
            cmd = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if ppid == pid and b"-m" in cmd:
            mod = cmd[cmd.index(b"-m") + 1].decode()
            out[mod.rsplit(".", 1)[-1]] = int(d.name)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--wait", type=float, default=45.0)
    ap.add_argument("--settle", type=float, default=15.0)
    args = ap.parse_args()
    from results import Recorder

    rec = Recorder("idle")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1",
               ROS_DOMAIN_ID=str(random.randint(40, 200)),
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    alone = measure_alone(env, args.settle, args.seconds)
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "inf3dp_ros.cli", "demo", "--out", str(Path(d) / "demo"),
               "--fields-options", json.dumps({"preset": "cpu"}), "--domain-id", env["ROS_DOMAIN_ID"]]
        p = subprocess.Popen(cmd, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            time.sleep(args.wait)
            procs = {"demo driver": p.pid, **children(p.pid)}
            c0 = {k: cpu_s(v) for k, v in procs.items()}
            t0 = time.monotonic()
            time.sleep(args.seconds)
            dt = time.monotonic() - t0
            use = {k: (cpu_s(v) - c0[k]) / dt * 100 for k, v in procs.items()}
        finally:
            p.send_signal(signal.SIGINT)
            try:
                p.wait(60)
            except subprocess.TimeoutExpired:
                p.kill()
    for k, v in sorted(alone.items()):
        print(f"{k + ' alone':>16}: {v:5.1f} % of a core")
    for k, v in sorted(use.items()):
        print(f"{k:>16}: {v:5.1f} % of a core")
    rec.headline("started alone, waiting for a request: planner / trajectory node",
                 f"{alone['planner']:.1f} / {alone['trajectory']:.1f}", "% of a core", "<= 2 % each")
    names = ("demo driver", "trajectory", "mock_hardware", "recorder", "planner")
    rec.headline("in the demo while the planner trains: demo driver / trajectory node / mock hardware / recorder / "
                 "planner (training)", " / ".join(f"{use.get(k, float('nan')):.1f}" for k in names), "% of a core",
                 "<= 2 % / <= 2 % / - / - / -")
    rec.write({"cpu_percent_alone": alone, "cpu_percent": use, "seconds": args.seconds, "after_s": args.wait,
               "settle_s": args.settle})
    return 0


def measure_alone(env: dict, settle: float, seconds: float) -> dict[str, float]:
    """CPU (% of a core) of the planner and the trajectory node started alone and left waiting."""
    with tempfile.TemporaryDirectory() as d:
        procs = {name: subprocess.Popen([sys.executable, "-m", f"nodes.{name}", "--plan-root", d, *extra], cwd=REPO,
                                        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                 for name, extra in (("planner", ["--model-root", d]), ("trajectory", []))}
        try:
            time.sleep(settle)
            for name, p in procs.items():
                if p.poll() is not None:
                    raise SystemExit(f"nodes.{name} exited with {p.returncode} before the measurement")
            c0 = {k: cpu_s(p.pid) for k, p in procs.items()}
            t0 = time.monotonic()
            time.sleep(seconds)
            dt = time.monotonic() - t0
            return {k: (cpu_s(p.pid) - c0[k]) / dt * 100 for k, p in procs.items()}
        finally:
            for p in procs.values():
                p.send_signal(signal.SIGINT)
            for p in procs.values():
                try:
                    p.wait(30)
                except subprocess.TimeoutExpired:
                    p.kill()


if __name__ == "__main__":
    raise SystemExit(main())
