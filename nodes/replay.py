"""``inf3dp replay BAG``: republish a recording with its original timing (like ``ros2 bag play``);
``inf3dp recover BAG OUT``: rewrite what a cut-short recording holds into a new, complete one.

A recording is a rosbag2 bag directory (``metadata.yaml`` + MCAP files, as ``ros2 bag record -s mcap``
writes it) or one ``.mcap`` file. Messages are published in file order as their recorded CDR bytes, spaced by
their recorded (log) times divided by ``--rate``; each topic is offered with the QoS stored in the file
(transient-local topics stay latched). Files cut short (no summary) replay up to their last complete chunk.
"""

from __future__ import annotations

import argparse
import sys
import time

HELP = "republish a recording (rosbag2 bag directory or .mcap file) with its original timing"
HELP_RECOVER = "rewrite the complete messages of a cut-short recording into a new bag (or .mcap file)"


def add_recover_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the recording: a rosbag2 bag directory or an .mcap file")
    p.add_argument("out", help="new bag directory to write (or a new file ending in .mcap)")


def run_recover(args) -> int:
    from inf3dp_ros.ros_io.mcap_io import recover, scan

    before = scan(args.file)
    after = recover(args.file, args.out)
    print(f"recovered {after.message_count} messages on {len(after.topics)} topics into {args.out}"
          + (f" (the input ended in an incomplete record: {before.error})" if before.truncated else ""),
          file=sys.stderr)
    return 0


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the recording: a rosbag2 bag directory (ros2 bag record -s mcap, or inf3dp's "
                                "recorder) or an .mcap file")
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
    summary = scan(args.file)  # a clear error for a missing path, a non-MCAP file, a directory that is no bag
    if not summary.topics:
        raise InputError(f"{args.file} is a recording without messages" + (
            f" (it ends in an incomplete record: {summary.error})" if summary.truncated else ""))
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
