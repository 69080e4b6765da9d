"""``inf3dp replay FILE.mcap``: republish a recording with its original timing (like ``ros2 bag play``).

Messages are published in file order as their recorded CDR bytes, spaced by their recorded (log) times
divided by ``--rate``; each topic is offered with the QoS stored in the file (transient-local topics stay
latched). Files left by a crash (no summary) replay up to their last complete chunk.
"""

from __future__ import annotations

import argparse
import sys
import time

HELP = "republish an MCAP recording with its original timing"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="MCAP file written by the recorder (or by ros2 bag record -s mcap)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--topics", nargs="+", default=None, help="replay only these topics")
    p.add_argument("--wait", type=float, default=1.0,
                   help="wait up to this many seconds for each topic to have a subscriber before playing (default 1)")
    p.add_argument("--quiet", action="store_true")


def run(args) -> int:
    from inf3dp_ros.errors import InputError
    from inf3dp_ros.ros_io.mcap_io import QosSpec, read_messages, scan

    if not args.rate > 0:
        raise InputError("--rate must be positive")
    summary = scan(args.file)
    if not summary.topics:
        raise InputError(f"{args.file} holds no messages")
    missing = [t for t in (args.topics or []) if t not in summary.topics]
    if missing:
        raise InputError(f"not in {args.file}: {', '.join(missing)}; it has {', '.join(summary.topics)}")

    import rclpy

    from nodes.common import check_ros_env, import_type, qos_profile

    check_ros_env()
    rclpy.init()
    node = rclpy.create_node("inf3dp_replay")
    pubs = {}
    try:
        for m in read_messages(args.file, args.topics):
            if m.topic not in pubs:
                qos = QosSpec.from_yaml(m.qos) if m.qos else QosSpec()
                qos = QosSpec(qos.reliability, qos.durability, qos.history, max(qos.depth, 100)
                              if qos.durability != "transient_local" else qos.depth)
                pubs[m.topic] = node.create_publisher(import_type(m.type_name), m.topic, qos_profile(qos))
        # give subscribers time to connect: until every topic has one, at most --wait seconds
        end = time.monotonic() + args.wait
        while time.monotonic() < end and not all(p.get_subscription_count() > 0 for p in pubs.values()):
            time.sleep(0.05)
        t_log0 = None
        wall0 = time.monotonic()
        n = 0
        for m in read_messages(args.file, args.topics):
            if t_log0 is None:
                t_log0 = m.log_time_ns
            due = wall0 + (m.log_time_ns - t_log0) * 1e-9 / args.rate
            d = due - time.monotonic()
            if d > 0:
                time.sleep(d)
            pubs[m.topic].publish(m.data)
            n += 1
        if not args.quiet:
            print(f"replayed {n} messages on {len(pubs)} topics in {time.monotonic() - wall0:.1f} s"
                  + (" (file was not finalised: replayed up to its last complete chunk)" if summary.truncated else ""),
                  file=sys.stderr)
        time.sleep(0.5)
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
