"""``inf3dp replay BAG``: republish a recording with its original timing (like ``ros2 bag play``);
``inf3dp recover BAG OUT``: rewrite what a cut-short recording holds into a new, complete one;
``inf3dp check BAG PLAN``: check a recorded print against its plan (``inf3dp_ros.ros_io.recording_check``).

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
HELP_CHECK = ("check a recorded print against its plan: replay through a controller model, nozzle tip on the "
              "path, volume per mm, pauses, /joint_states gaps (exit 1 if a check fails)")


def add_check_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", help="the recording: a rosbag2 bag directory or an .mcap file")
    p.add_argument("plan", help="the plan directory whose trajectory.npz was executed")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures to FILE (JSON)")


def run_check(args) -> int:
    import json
    from pathlib import Path

    from inf3dp_ros.errors import InputError
    from inf3dp_ros.ros_io.mcap_io import scan
    from inf3dp_ros.ros_io.recording_check import check_recording, read_bag, verdict

    plan = Path(args.plan)
    if not (plan / "trajectory.npz").is_file():
        raise InputError(f"{plan} holds no trajectory.npz: give the plan directory that was executed")
    summary = scan(args.file)  # a clear error for a missing path or a file that is no recording
    need = ("/joint_states", "/inf3dp/mock_hardware/execution", "/inf3dp/extruder/state", "/robot_description")
    missing = [t for t in need if t not in summary.topics]
    if missing:
        raise InputError(f"{args.file} lacks {', '.join(missing)}: the check needs a recording of the whole "
                         "suite (inf3dp demo, or the recorder with the mock hardware)")
    res = check_recording(read_bag(Path(args.file)), plan)
    bad = verdict(res)
    res["failed_checks"] = bad
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float))
    rp, pa, vo, js = res["replay"], res["path"], res["volume"], res["joint_states"]
    print(f"replay: {rp['max_error_rad']:.2e} rad worst over {rp['cycles_compared']} of {rp['cycles']} cycles "
          f"({rp['messages_activated']} messages)")
    print(f"nozzle tip to the planned path while extruding: {pa['max_tip_deviation_mm']:.4f} mm worst "
          f"(p99 {pa['p99_tip_deviation_mm']:.4f})")
    print(f"volume per mm of path: {vo['max_abs_dev_pct']:.3f} % worst over {vo['bins_1mm']} bins"
          + (f", {vo['max_abs_dev_pct_at_30pct']:.3f} % where the controller ran at 30 %"
             if vo.get("max_abs_dev_pct_at_30pct") is not None else ""))
    for p in res.get("pauses", []):
        print(f"pause at {p['stopped_at_s']:.1f} s for {p['held_s']:.1f} s: {p['volume_while_stopped_mm3']:g} mm^3 "
              "extruded while stopped")
    print(f"/joint_states: {js['rate_hz']:.1f} Hz, largest gap {js['max_gap_ms']:.1f} ms, {js['missing']} missing")
    for b in bad:
        print(f"FAILED: {b}", file=sys.stderr)
    print("all checks pass" if not bad else f"{len(bad)} check(s) failed", file=sys.stderr)
    return 1 if bad else 0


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
