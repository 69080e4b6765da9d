"""Shell access to the suite where the ``ros2`` command line is not installed (same conventions):

- ``inf3dp call SERVICE TYPE 'YAML'``  like ``ros2 service call`` (prints the response as YAML);
- ``inf3dp echo TOPIC [TYPE]``         like ``ros2 topic echo`` (``-n N`` messages, ``--once``);
- ``inf3dp topics [-t]``               like ``ros2 topic list``.
"""

from __future__ import annotations

import argparse
import sys
import time

HELP_CALL = "call a ROS 2 service (like `ros2 service call SERVICE TYPE 'YAML'`)"
HELP_ECHO = "print messages of a ROS 2 topic (like `ros2 topic echo`)"
HELP_TOPICS = "list ROS 2 topics (like `ros2 topic list`)"


def set_fields(msg, values: dict, path: str = ""):
    """Fill ROS message ``msg`` from a nested dict (YAML) as ``ros2 service call`` does, refusing unknown fields
    and values that do not fit (see :mod:`inf3dp_ros.ros_io.message_values`)."""
    from inf3dp_ros.ros_io.message_values import set_message_fields

    return set_message_fields(msg, values, path)


def to_dict(msg):
    """ROS message -> plain nested dict/list values."""
    if hasattr(msg, "get_fields_and_field_types"):
        return {k: to_dict(getattr(msg, k)) for k in msg.get_fields_and_field_types()}
    if isinstance(msg, (list, tuple)):
        return [to_dict(v) for v in msg]
    if hasattr(msg, "tolist"):
        return msg.tolist()
    if isinstance(msg, bytes):
        return list(msg)
    return msg


def _dump(d) -> str:
    import yaml

    return yaml.safe_dump(d, sort_keys=False, default_flow_style=None, width=120)


def _start(name: str):
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from nodes.common import check_ros_env

    check_ros_env()
    rclpy.init()
    node = rclpy.create_node(name)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    return rclpy, node, ex


def add_call_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("service", help="service name, e.g. /inf3dp/planner/get_status")
    p.add_argument("type", help="service type, e.g. inf3dp_msgs/srv/GetStatus")
    p.add_argument("values", nargs="?", default="{}", help="request fields as YAML (default {})")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the response (default 600)")
    p.add_argument("--wait", type=float, default=10.0, help="seconds to wait for the service (default 10)")


def run_call(args) -> int:
    import yaml

    from inf3dp_ros.errors import InputError
    from inf3dp_ros.validation import Range, check_number
    from nodes.common import call_service, import_type

    for opt, v in (("--timeout", args.timeout), ("--wait", args.wait)):
        check_number(opt, v, Range(0.0, 1e6, lo_open=True, unit="s"))
    srv = import_type(args.type)
    if not hasattr(srv, "Request"):
        raise InputError(f"{args.type} is not a service type")
    try:
        values = yaml.safe_load(args.values) or {}
    except yaml.YAMLError as e:
        raise InputError(f"request is not valid YAML: {e}") from None
    req = set_fields(srv.Request(), values)
    rclpy, node, ex = _start("inf3dp_call")
    try:
        print(f"requester: making request: {args.type}.Request({_dump(to_dict(req)).strip()})", file=sys.stderr)
        try:
            resp = call_service(node, ex, srv, args.service, req, timeout=args.timeout, wait=args.wait)
        except TimeoutError as e:
            print(f"inf3dp: error: {e}", file=sys.stderr)
            return 1
        print("response:")
        print(_dump(to_dict(resp)), end="")
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def add_echo_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("topic")
    p.add_argument("type", nargs="?", default=None, help="message type (default: discovered)")
    p.add_argument("-n", "--count", type=int, default=0, help="stop after N messages (0: until Ctrl-C)")
    p.add_argument("--once", action="store_true", help="print one message and exit")
    p.add_argument("--timeout", type=float, default=0.0, help="give up after this many seconds (0: never)")
    p.add_argument("--transient-local", action="store_true",
                   help="subscribe transient-local (receive latched messages such as /robot_description)")


def run_echo(args) -> int:
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    from inf3dp_ros.validation import Range, check_number
    from nodes.common import import_type, spin_until

    check_number("--count", args.count, Range(0, None, integer=True))
    check_number("--timeout", args.timeout, Range(0.0, 1e6, unit="s"))
    rclpy, node, ex = _start("inf3dp_echo")
    try:
        type_name = args.type
        if type_name is None:
            found = {}

            def look():
                found.update(dict(node.get_topic_names_and_types()))
                return args.topic in found

            if not spin_until(ex, look, 5.0, 0.1):
                print(f"inf3dp: error: topic {args.topic} not found (give its type)", file=sys.stderr)
                return 1
            type_name = found[args.topic][0]
        # the topic may have been seen through a subscriber first: give its publishers time to be discovered,
        # so that a latched topic is subscribed transient-local
        spin_until(ex, lambda: bool(node.get_publishers_info_by_topic(args.topic)), 3.0, 0.1)
        durable = args.transient_local or any(
            i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
            for i in node.get_publishers_info_by_topic(args.topic))
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if durable else DurabilityPolicy.VOLATILE)
        want = 1 if args.once else args.count
        n = {"v": 0}

        def cb(msg):
            n["v"] += 1
            print(_dump(to_dict(msg)) + "---", flush=True)

        node.create_subscription(import_type(type_name), args.topic, cb, qos)
        end = time.monotonic() + args.timeout if args.timeout > 0 else float("inf")
        try:
            while (not want or n["v"] < want) and time.monotonic() < end:
                ex.spin_once(timeout_sec=0.1)
        except KeyboardInterrupt:
            pass
        return 0 if n["v"] or not want else 1
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def add_topics_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("-t", "--show-types", action="store_true", help="also print each topic's type")
    p.add_argument("--wait", type=float, default=1.5,
                   help="seconds of discovery at least before listing (default 1.5); discovery then goes on "
                        "while the list still changes (until it has been stable for 1 s, 5 s more at most)")


def run_topics(args) -> int:
    from inf3dp_ros.validation import Range, check_number

    check_number("--wait", args.wait, Range(0.0, 1e6, unit="s"))
    rclpy, node, ex = _start("inf3dp_topics")
    try:
        t0 = time.monotonic()
        seen, changed = None, t0
        while True:
            ex.spin_once(timeout_sec=0.1)
            now = time.monotonic()
            cur = sorted(node.get_topic_names_and_types())
            if cur != seen:
                seen, changed = cur, now
            # a loaded machine discovers participants late: list once the graph has settled
            if now - t0 >= args.wait and (now - changed >= 1.0 or now - t0 >= args.wait + 5.0):
                break
        for name, types in seen:
            print(f"{name} [{', '.join(types)}]" if args.show_types else name)
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def main(argv: list[str] | None = None) -> int:
    """``python -m nodes.shell call|echo|topics ...``"""
    ap = argparse.ArgumentParser(prog="inf3dp-shell")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, add, run, h in (("call", add_call_arguments, run_call, HELP_CALL),
                              ("echo", add_echo_arguments, run_echo, HELP_ECHO),
                              ("topics", add_topics_arguments, run_topics, HELP_TOPICS)):
        p = sub.add_parser(name, help=h)
        add(p)
        p.set_defaults(_run=run)
    args = ap.parse_args(argv)
    return int(args._run(args) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
