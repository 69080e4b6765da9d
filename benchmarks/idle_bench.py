"""CPU cost of the suite's processes while they wait (issue 21's idle target: <= 2 % of a core each for the
planner, the trajectory node and the demo driver).

  .venv/bin/python benchmarks/idle_bench.py [--seconds 30] [--wait 45]

Starts ``inf3dp demo`` on the bundled cheburashka with the full CPU preset (so that the planner trains for
minutes), waits ``--wait`` s (start-up done, training under way), then measures over ``--seconds`` s the CPU
time of each process of the demo from ``/proc`` (utime + stime): the demo driver (waiting for the
``~/train_fields`` result), the trajectory node (waiting), the mock hardware (500 Hz ``/joint_states``), the
recorder, and the planner (training: its figure is the training, not idle). Then interrupts the demo (SIGINT).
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
    args = ap.parse_args()
    from results import Recorder

    rec = Recorder("idle")
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", OMP_NUM_THREADS="1",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as d:
        cmd = [sys.executable, "-m", "inf3dp_ros.cli", "demo", "--out", str(Path(d) / "demo"),
               "--fields-options", json.dumps({"preset": "cpu"}), "--domain-id", str(random.randint(40, 200))]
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
    for k, v in sorted(use.items()):
        print(f"{k:>14}: {v:5.1f} % of a core")
    targets = {"demo driver": "<= 2 %", "trajectory": "<= 2 %", "planner": "- (training)", "mock_hardware": "-",
               "recorder": "-"}
    for k, v in sorted(use.items()):
        rec.headline(f"while the planner trains: {k}", round(v, 1), "% of a core", targets.get(k, "-"))
    rec.write({"cpu_percent": use, "seconds": args.seconds, "after_s": args.wait})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
