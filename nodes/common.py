"""Shared rclpy helpers (imported only by code that runs ROS)."""

from __future__ import annotations

import importlib
import os
import time
from collections.abc import Callable
from typing import Any

from inf3dp_ros.ros_io.mcap_io import QosSpec


def check_ros_env() -> None:
    """Default to localhost-only discovery (the project runs on loopback only)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


def import_type(name: str):
    """``pkg/msg/Type`` / ``pkg/srv/Type`` / ``pkg/Type`` (msg) -> the generated Python class."""
    from inf3dp_ros.errors import InputError

    parts = name.strip().split("/")
    if len(parts) == 2:
        parts = [parts[0], "msg", parts[1]]
    if len(parts) != 3 or parts[1] not in ("msg", "srv", "action"):
        raise InputError(f"not a ROS interface type: {name!r} (expected pkg/msg/Type or pkg/srv/Type)")
    try:
        mod = importlib.import_module(f"{parts[0]}.{parts[1]}")
        return getattr(mod, parts[2])
    except (ImportError, AttributeError):
        raise InputError(f"unknown interface type {name!r} (is its package installed?)") from None


def qos_profile(spec: QosSpec):
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    return QoSProfile(
        depth=spec.depth,
        history=HistoryPolicy.KEEP_ALL if spec.history == "keep_all" else HistoryPolicy.KEEP_LAST,
        reliability=(ReliabilityPolicy.BEST_EFFORT if spec.reliability == "best_effort"
                     else ReliabilityPolicy.RELIABLE),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if spec.durability == "transient_local"
                    else DurabilityPolicy.VOLATILE),
    )


def take_all(sub, raw: bool = False) -> list:
    """Everything waiting in subscription ``sub``'s queue, as ``(message, info)`` pairs (raw: CDR bytes), taken
    without an executor (a node polled instead of woken up for each message)."""
    out = []
    while True:
        with sub.handle:
            r = sub.handle.take_message(sub.msg_type, raw)
        if r is None:
            return out
        out.append(r)


def spin_until(executor, predicate: Callable[[], bool], timeout: float, step: float = 0.02) -> bool:
    """Spin ``executor`` with spin_once until ``predicate()`` or ``timeout`` s (faster than
    spin_until_future_complete in rclpy 7)."""
    end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > end:
            return False
        executor.spin_once(timeout_sec=step)
    return True


def call_service(node, executor, srv_type, name: str, request, timeout: float = 30.0,
                 wait: float = 10.0) -> Any:
    """Call a service from a client node; raises TimeoutError with a clear message."""
    cli = node.create_client(srv_type, name)
    try:
        if not spin_until(executor, lambda: cli.service_is_ready(), wait):
            raise TimeoutError(f"service {name} is not available (waited {wait:.0f} s)")
        fut = cli.call_async(request)
        if not spin_until(executor, fut.done, timeout):
            raise TimeoutError(f"service {name} did not answer within {timeout:.0f} s")
        return fut.result()
    finally:
        node.destroy_client(cli)


def stamp_from_ns(ns: int):
    from builtin_interfaces.msg import Time

    return Time(sec=int(ns // 1_000_000_000), nanosec=int(ns % 1_000_000_000))


def ns_from_stamp(t) -> int:
    return int(t.sec) * 1_000_000_000 + int(t.nanosec)


def install_shutdown_signals(callback: Callable[[], None]) -> None:
    """SIGINT/SIGTERM -> ``callback()`` (once)."""
    import signal

    done = {"v": False}

    def handler(signum, frame):
        if done["v"]:
            return
        done["v"] = True
        callback()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


def ros_args(argv: list[str] | None) -> tuple[list[str], list[str]]:
    """Split ``argv`` into (our args, ROS args after --ros-args)."""
    import sys

    argv = list(sys.argv[1:] if argv is None else argv)
    if "--ros-args" in argv:
        i = argv.index("--ros-args")
        return argv[:i], argv[i:]
    return argv, []


def run_node(make_node, ros: list[str], prog: str, threads: int = 1) -> int:
    """The ros2/examples ``main``: init rclpy (its SIGINT/SIGTERM handlers shut the context down), build the node
    with ``make_node()``, spin until shutdown, then ``node.close()`` (if it has one) and destroy it. A node that
    refuses its parameters raises InputError: the message and exit status 2, no traceback."""
    import sys

    import rclpy
    from rclpy.executors import ExternalShutdownException, MultiThreadedExecutor, SingleThreadedExecutor

    from inf3dp_ros.errors import InputError

    check_ros_env()
    rclpy.init(args=["--ros-args", *ros[1:]] if ros else None)
    node = None
    try:
        try:
            node = make_node()
        except InputError as e:
            print(f"{prog}: error: {e}", file=sys.stderr)
            return 2
        ex = MultiThreadedExecutor(num_threads=threads) if threads > 1 else SingleThreadedExecutor()
        ex.add_node(node)
        from rclpy._rclpy_pybind11 import InvalidHandle

        try:
            while rclpy.ok():
                try:
                    ex.spin()
                except InvalidHandle:
                    # rclpy's executor can meet a subscription that another thread is destroying (the trajectory
                    # node follows the controller only on demand) while it builds its wait set: spin on
                    continue
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return 0
    finally:
        if node is not None:
            if hasattr(node, "close"):
                node.close()
            node.destroy_node()
        rclpy.try_shutdown()
