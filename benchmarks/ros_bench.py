"""Benchmark of the ROS 2 node suite (prints figures; targets from issue 6).

  .venv/bin/python benchmarks/ros_bench.py [--duration 60] [--speed 1] [--demo] [--demo-full]

1. /joint_states from the mock hardware (own process) for --duration s of wall time, recorded by the recorder
   (own process) and received by this process: rate and jitter (wall clock at the receiver), rate and gaps on
   the header stamps (simulated clock), gaps in the recorded MCAP (stamps and log times), messages lost between
   publisher and recorder (published count from ~/execution vs recorded, over the recorded span).
2. Service round trip (GetStatus on the trajectory node, spin_once loop), p50/p99 over 200 calls.
3. MCAP write throughput of the recorder's BagWriter (zstd, chunked, write-through) vs a baseline: the plain
   mcap Writer into memory without compression, same messages.
4. --demo: `inf3dp demo --from-plan` on a synthetic 20 s plan; --demo-full: the full demo on the bundled
   example; wall time split by stage (from summary.json).
Targets: /joint_states >= 495 Hz, no gap > 10 ms in the MCAP over 60 s, zero lost, demo <= 300 s.
The figures go to ``benchmarks/results/ros.json``/``.md``.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))
sys.path.insert(0, str(REPO / "benchmarks"))


def pct(a, q):
    return float(np.percentile(a, q)) if len(a) else float("nan")


def bench_stream(tmp: Path, duration: float, speed: float) -> dict:
    from inf3dp_msgs.msg import ExecutionState
    from inf3dp_msgs.srv import GetStatus
    from ros_fixtures import Client, NodeProc, private_ros_env
    from sensor_msgs.msg import JointState

    from inf3dp_ros.ros_io.mcap_io import read_messages

    env = private_ros_env()
    mcap = tmp / "bench.mcap"
    rec = NodeProc("nodes.recorder", ["--out", str(mcap), "--stats", str(tmp / "rec.json")], tmp, env).start()
    time.sleep(1.5)
    mock = NodeProc("nodes.mock_hardware", ["--speed", str(speed)], tmp, env).start()
    traj = NodeProc("nodes.trajectory", ["--plan-root", str(tmp)], tmp, env).start()
    c = Client()
    wall, stamps, execs = [], [], []
    c.node.create_subscription(JointState, "/joint_states",
                               lambda m: (wall.append(time.perf_counter()),
                                          stamps.append(m.header.stamp.sec + m.header.stamp.nanosec * 1e-9)), 1000)
    c.node.create_subscription(ExecutionState, "/inf3dp/mock_hardware/execution", execs.append, 100)
    c.spin_until(lambda: len(wall) > 100, 30.0)
    wall.clear(), stamps.clear()
    t_end = time.monotonic() + duration
    while time.monotonic() < t_end:
        c.ex.spin_once(timeout_sec=0.01)
    w, s = np.array(wall), np.array(stamps)
    dw = np.diff(w) * 1e3
    print(f"[stream] receiver (this process), {duration:.0f} s at speed {speed:g}:")
    print(f"  wall rate {(len(w) - 1) / (w[-1] - w[0]):.1f} Hz (target {500 * speed:.0f}); inter-arrival "
          f"p50 {pct(dw, 50):.2f} ms, p99 {pct(dw, 99):.2f} ms, max {dw.max():.1f} ms, std {dw.std():.2f} ms")
    ds = np.diff(s) * 1e3
    print(f"  stamp rate {(len(s) - 1) / (s[-1] - s[0]):.2f} Hz; stamp gaps max {ds.max():.2f} ms; "
          f"missing at receiver {int(round((s[-1] - s[0]) * 500)) + 1 - len(s)}")
    # service round trip while streaming
    from nodes.common import call_service

    rtts = []
    for _ in range(200):
        t = time.perf_counter()
        call_service(c.node, c.ex, GetStatus, "/inf3dp/trajectory/get_status", GetStatus.Request(), 10.0, 10.0)
        rtts.append((time.perf_counter() - t) * 1e3)
    print(f"[service] GetStatus round trip (client created per call): p50 {pct(rtts, 50):.2f} ms, "
          f"p99 {pct(rtts, 99):.2f} ms")
    cli = c.node.create_client(GetStatus, "/inf3dp/trajectory/get_status")
    rtts = []
    for _ in range(200):
        t = time.perf_counter()
        fut = cli.call_async(GetStatus.Request())
        while not fut.done():
            c.ex.spin_once(timeout_sec=0.005)
        rtts.append((time.perf_counter() - t) * 1e3)
    print(f"[service] GetStatus round trip (persistent client): p50 {pct(rtts, 50):.2f} ms, "
          f"p99 {pct(rtts, 99):.2f} ms, max {max(rtts):.1f} ms")
    published = execs[-1].joint_states_published if execs else 0
    mock.stop()
    time.sleep(0.5)
    rec.stop()
    traj.stop()
    c.close()
    st, lt = [], []
    import struct

    for m in read_messages(mcap, ["/joint_states"]):
        sec, nsec = struct.unpack_from("<iI", m.data, 4)
        st.append(sec * 1_000_000_000 + nsec)
        lt.append(m.log_time_ns)
    st, lt = np.array(st), np.array(lt)
    gap_s = np.diff(st) * 1e-6
    gap_l = np.diff(lt) * 1e-6
    span = (st[-1] - st[0]) * 1e-9
    expected = int(round(span * 500)) + 1
    print(f"[mcap] /joint_states recorded {len(st)} over {span:.1f} s simulated: rate {(len(st) - 1) / span:.2f} Hz "
          f"(target >= 495); stamp gaps max {gap_s.max():.2f} ms, >10 ms: {int((gap_s > 10).sum())} (target 0)")
    print(f"  log-time (wall, at the recorder) gaps p50 {pct(gap_l, 50):.2f} ms, p99 {pct(gap_l, 99):.2f} ms, "
          f"max {gap_l.max():.1f} ms, >10 ms: {int((gap_l > 10).sum())}")
    rec_stats = json.loads((tmp / "rec.json").read_text())["joint_states"]
    print(f"  lost between publisher and recorder over the recorded span: {expected - len(st)} by stamps, "
          f"{rec_stats['lost_by_sequence_number']} by DDS sequence numbers (target 0); published in total "
          f"{published} (the ones before the recorder matched are not counted)")
    return {"duration_s": duration, "speed": speed, "receiver_rate_hz": (len(w) - 1) / (w[-1] - w[0]),
            "service_rtt_p50_ms": pct(rtts, 50), "service_rtt_p99_ms": pct(rtts, 99),
            "recorded": len(st), "recorded_rate_hz": (len(st) - 1) / span, "stamp_gap_max_ms": float(gap_s.max()),
            "stamp_gaps_over_10ms": int((gap_s > 10).sum()), "lost_by_stamps": expected - len(st),
            "lost_by_sequence_number": rec_stats["lost_by_sequence_number"]}


def bench_mcap_write(tmp: Path, n: int = 50_000) -> dict:
    from mcap.writer import CompressionType, Writer
    from rclpy.serialization import serialize_message
    from sensor_msgs.msg import JointState

    from inf3dp_ros.ros_io.mcap_io import BagWriter
    from inf3dp_ros.ros_io.msgdefs import message_definition

    m = JointState()
    m.name = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint", "wrist_1_joint", "wrist_2_joint",
              "wrist_3_joint"]
    m.position = [0.1] * 6
    m.velocity = [0.0] * 6
    datas = []
    for i in range(n):
        m.position = [0.001 * i + k for k in range(6)]
        datas.append(serialize_message(m))
    size = sum(len(d) for d in datas)
    t = time.perf_counter()
    w = Writer(io.BytesIO(), compression=CompressionType.NONE)
    w.start("ros2")
    sid = w.register_schema("sensor_msgs/msg/JointState", "ros2msg",
                            message_definition("sensor_msgs/msg/JointState").encode())
    cid = w.register_channel("/joint_states", "cdr", sid)
    for i, d in enumerate(datas):
        w.add_message(cid, i * 2_000_000, d, i * 2_000_000)
    w.finish()
    base = time.perf_counter() - t
    t = time.perf_counter()
    bw = BagWriter(tmp / "tp.mcap")
    bw.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    for i, d in enumerate(datas):
        bw.write("/joint_states", d, i * 2_000_000)
    bw.close()
    ours = time.perf_counter() - t
    fsize = (tmp / "tp.mcap").stat().st_size
    print(f"[mcap write] {n} JointState ({size / 1e6:.1f} MB CDR): BagWriter (zstd, write-through, rosbag2 layout) "
          f"{n / ours:,.0f} msg/s = {size / ours / 1e6:.1f} MB/s, file {fsize / 1e6:.2f} MB; "
          f"baseline plain mcap Writer in memory, uncompressed {n / base:,.0f} msg/s; ratio {base / ours:.2f}; "
          f"needed at 500 Hz x the maximum speed 10: 5,000 msg/s")
    return {"messages": n, "bagwriter_msg_per_s": n / ours, "plain_writer_msg_per_s": n / base,
            "file_mb": fsize / 1e6}


def bench_demo(tmp: Path, full: bool) -> dict:
    out = tmp / ("demo_full" if full else "demo")
    cmd = [sys.executable, "-m", "inf3dp_ros.cli", "demo", "--out", str(out)]
    if not full:
        from ros_fixtures import make_tiny_plan

        plan = make_tiny_plan(tmp, duration_s=20.0, name="bench_plan")
        cmd += ["--from-plan", str(plan)]
    t = time.monotonic()
    r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - t
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        print(f"[demo] failed (rc {r.returncode}):\n{r.stdout[-2000:]}\n{r.stderr[-2000:]}")
        return {"rc": r.returncode, "wall_s": wall, "success": False}
    ti = ", ".join(f"{k} {v:.1f} s" for k, v in s["timings_s"].items())
    print(f"[demo{' full' if full else ' from-plan'}] rc {r.returncode}, success {s['success']}, wall {wall:.1f} s "
          f"(target <= 600 s): {ti}")
    js = s.get("recorder", {}).get("joint_states", {})
    print(f"  recorded /joint_states: {js.get('messages')} msgs, {js.get('rate_hz_on_stamps', 0):.2f} Hz on stamps, "
          f"largest gap {js.get('largest_gap_ms')} ms, lost {s.get('joint_states_lost_in_recording')}")
    return {"rc": r.returncode, "wall_s": wall, "success": s["success"], "timings_s": s["timings_s"],
            "joint_states": js, "lost": s.get("joint_states_lost_in_recording"),
            "plan_quality": s.get("plan_quality")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--speed", type=float, default=1.0)
    ap.add_argument("--demo", action="store_true", help="also time `inf3dp demo --from-plan` (synthetic plan)")
    ap.add_argument("--demo-full", action="store_true", help="also time the full demo on the bundled example")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from results import Recorder

    rec = Recorder("ros")
    res = {}
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        res["mcap_write"] = bench_mcap_write(tmp)
        res["stream"] = st = bench_stream(tmp, args.duration, args.speed)
        rec.headline(f"/joint_states recorded over {args.duration:g} s, rate", round(st["recorded_rate_hz"], 2),
                     "Hz", ">= 495 Hz")
        rec.headline("/joint_states: stamp gaps > 10 ms / lost", f"{st['stamp_gaps_over_10ms']} / "
                     f"{st['lost_by_sequence_number']}", "", "0 / 0")
        if args.demo:
            res["demo_from_plan"] = bench_demo(tmp, False)
        if args.demo_full:
            res["demo"] = dm = bench_demo(tmp, True)
            rec.headline("`inf3dp demo` end to end", round(dm["wall_s"], 1), "s", "<= 300 s")
            rec.headline("`inf3dp demo`: success", dm["success"])
    rec.write(res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
