"""Recorder node ``/inf3dp/recorder``: the suite's topics to a rosbag2 bag (MCAP storage).

``--out DIR`` writes the bag directory ``DIR/`` (``metadata.yaml`` + ``DIR_0.mcap``, as
``ros2 bag record -s mcap -o DIR`` does); ``--out FILE.mcap`` writes that one file. Subscribes to every suite
topic (``/tf``, ``/tf_static``, ``/robot_description`` included; ``--all``: also to any other topic that appears)
with raw (serialised) subscriptions and writes the CDR bytes as received, with ``ros2msg`` schemas, chunked and
compressed (``inf3dp_ros.ros_io.mcap_io.BagWriter``). Chunks are closed every ``--flush-interval`` s, and after
each the file is a complete MCAP, then ``metadata.yaml`` current: a SIGKILL loses at most that much, and the
standard readers open what is left. SIGINT/SIGTERM close the last chunk. ``--stats FILE`` writes a JSON summary on
exit: per-topic counts and, for ``/joint_states``, gaps between consecutive header stamps and messages lost
(gaps in the publisher's sequence numbers). As rosbag2 does, the log time of a message is its reception time
and the publish time its send time (both from the middleware).
"""

from __future__ import annotations

import argparse
import json
import struct
import threading
import time
from pathlib import Path

from inf3dp_ros.ros_io.mcap_io import BagWriter, QosSpec
from inf3dp_ros.ros_io.topics import SUITE_TOPICS

HELP = "record the suite's topics to a rosbag2 bag (MCAP)"


class StampGaps:
    """Tracks header-stamp gaps of one topic from raw CDR (header first: int32 sec, uint32 nanosec)."""

    def __init__(self, max_gap_s: float = 0.010):
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.last = None
        self.count = 0
        self.gaps_over = 0
        self.largest_gap_ns = 0
        self.backwards = 0
        self.first = None
        self.last_seq = None
        self.lost = 0

    def add(self, data: bytes, seq: int | None = None) -> None:
        if seq is not None:
            if self.last_seq is not None and seq > self.last_seq + 1:
                self.lost += seq - self.last_seq - 1
            self.last_seq = seq  # a smaller number: a new publisher (node restarted)
        if len(data) < 12:
            return
        sec, nsec = struct.unpack_from("<iI", data, 4)
        ns = sec * 1_000_000_000 + nsec
        if self.first is None:
            self.first = ns
        if self.last is not None:
            d = ns - self.last
            if d < 0:
                self.backwards += 1
            if d > self.largest_gap_ns:
                self.largest_gap_ns = d
            if d > self.max_gap_ns:
                self.gaps_over += 1
        self.last = ns
        self.count += 1

    def to_dict(self) -> dict:
        span = ((self.last - self.first) * 1e-9) if self.count > 1 else 0.0
        return {
            "messages": self.count,
            "stamp_span_s": span,
            "rate_hz_on_stamps": (self.count - 1) / span if span > 0 else 0.0,
            "largest_gap_ms": self.largest_gap_ns * 1e-6,
            "gaps_over_10ms": self.gaps_over,
            "stamps_backwards": self.backwards,
            "lost_by_sequence_number": self.lost,
        }


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", "-o", default="print",
                   help="bag directory to create (new or empty; default print), or a file ending in .mcap")
    p.add_argument("--topics", nargs="+", default=None, help="record only these topics (default: the suite's)")
    p.add_argument("--all", action="store_true", help="also record any other topic that appears")
    p.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd")
    p.add_argument("--chunk-size", type=int, default=256 * 1024, help="chunk size in bytes (default 256 KiB)")
    p.add_argument("--flush-interval", type=float, default=0.5,
                   help="close the open chunk after this many seconds (bounds what a crash loses; default 0.5)")
    p.add_argument("--stats", default=None, help="write a JSON summary here on exit")


def main(argv: list[str] | None = None) -> int:
    from nodes.common import ros_args

    ours, ros = ros_args(argv)
    ap = argparse.ArgumentParser(prog="inf3dp-recorder", description=__doc__.split("\n")[0])
    add_arguments(ap)
    args = ap.parse_args(ours)
    return run_node(args, ros)


def run_node(args, ros: list[str]) -> int:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy
    from rclpy.signals import SignalHandlerOptions

    from nodes.common import check_ros_env, import_type, install_shutdown_signals, qos_profile, take_all

    check_ros_env()
    rclpy.init(args=["--ros-args", *ros[1:]] if ros else None, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("recorder", namespace="/inf3dp")
    # The subscriptions live on a second node that no executor spins: a drain thread takes every queued
    # message of every subscription in turn (far less overhead per message than an executor wake-up each).
    sub_node = rclpy.create_node("recorder_subscriptions", namespace="/inf3dp")
    polled: list = []
    log = node.get_logger()
    out = Path(args.out)
    from inf3dp_ros.errors import InputError

    try:
        writer = BagWriter(out, chunk_size=args.chunk_size, compression=args.compression,
                           flush_interval_s=args.flush_interval)
    except InputError as e:
        import sys

        print(f"inf3dp-recorder: error: {e}", file=sys.stderr)
        node.destroy_node()
        sub_node.destroy_node()
        rclpy.try_shutdown()
        return 2
    gaps = {"/joint_states": StampGaps()}
    subs = {}
    lock = threading.Lock()
    stop = threading.Event()

    def subscribe(topic: str, type_name: str, qos: QosSpec) -> None:
        if topic in subs:
            return
        try:
            cls = import_type(type_name)
        except Exception as e:
            log.warning(f"not recording {topic}: {e}")
            subs[topic] = None
            return
        writer.add_topic(topic, type_name, qos)
        g = gaps.get(topic)

        def cb(data, info, topic=topic, g=g):
            # like rosbag2: log time = reception time (taken by the middleware), publish time = send time
            recv = info.get("received_timestamp") or time.time_ns()
            sent = info.get("source_timestamp") or recv
            with lock:
                writer.write(topic, data, recv, sent)
            if g is not None:
                g.add(data, info.get("publication_sequence_number"))

        # Subscribe reliable with a deep queue so that the recorder never drops what it can keep up with;
        # transient-local topics are subscribed transient-local to receive the latched sample.
        sub_qos = QosSpec(reliability=qos.reliability, durability=qos.durability, depth=max(qos.depth, 1000))
        sub = sub_node.create_subscription(cls, topic, lambda *a: None, qos_profile(sub_qos), raw=True)
        subs[topic] = sub
        polled.append((sub, cb))

    def drain_once() -> int:
        n = 0
        for sub, cb in list(polled):
            for data, info in take_all(sub, raw=True):
                cb(data, info)
                n += 1
        return n

    def drain_loop() -> None:
        # polled (raw takes): 5 ms between empty polls (the queues hold 2 s of /joint_states at 500 Hz)
        while not stop.is_set():
            try:
                if drain_once() == 0:
                    time.sleep(0.005)
            except Exception as e:  # never lose the file because of one message
                log.error(f"recorder: {type(e).__name__}: {e}")
                time.sleep(0.01)

    wanted = args.topics or list(SUITE_TOPICS)
    for t in wanted:
        if t in SUITE_TOPICS:
            subscribe(t, *SUITE_TOPICS[t])

    def discover() -> None:
        for topic, types in node.get_topic_names_and_types():
            if topic in subs or not types:
                continue
            if not args.all and topic not in wanted:
                continue
            durable = any(i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
                          for i in node.get_publishers_info_by_topic(topic))
            subscribe(topic, types[0], QosSpec(durability="transient_local" if durable else "volatile",
                                               depth=1 if durable else 100))

    ticks = [0]

    def tick() -> None:
        with lock:
            writer.maybe_flush()
        ticks[0] += 1
        if ticks[0] % 5 == 1:  # the graph every second
            discover()

    node.create_timer(0.2, tick)
    install_shutdown_signals(stop.set)
    drainer = threading.Thread(target=drain_loop, name="drain", daemon=True)
    drainer.start()
    log.info(f"recording {len([s for s in subs.values() if s])} topics to {out}")
    ex = SingleThreadedExecutor()  # rclpy 7.1.6's EventsExecutor fails with raw subscriptions here
    ex.add_node(node)
    t0 = time.monotonic()
    try:
        while not stop.is_set() and rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    finally:
        # take what is already queued, then finalise
        stop.set()
        drainer.join(timeout=2.0)
        end = time.monotonic() + 0.3
        while time.monotonic() < end:
            if drain_once() == 0:
                time.sleep(0.01)
        with lock:
            writer.close()
        wall = time.monotonic() - t0
        stats = {
            "file": str(writer.path),
            "bag": str(writer.bag_dir) if writer.bag_dir is not None else "",
            "wall_s": wall,
            "bytes_written": writer.path.stat().st_size if writer.path.exists() else 0,
            "payload_bytes": writer.bytes_in,
            "topics": {t: s.count for t, s in writer.stats.items()},
            "joint_states": gaps["/joint_states"].to_dict(),
        }
        if args.stats:
            Path(args.stats).write_text(json.dumps(stats, indent=2))
        log.info(f"closed {out}: {sum(stats['topics'].values())} messages")
        sub_node.destroy_node()
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
