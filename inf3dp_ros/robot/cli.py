"""`inf3dp trajectory DIR [--robot ur5e|ur5|ur10] [--speed MM_S]`: the UR joint trajectory with extrusion."""

from __future__ import annotations

import argparse
import json

HELP = ("place the part, solve the UR inverse kinematics along the print, time it at constant nozzle speed, "
        "synchronise the extrusion and check the whole arm's clearance (adds trajectory.npz to a plan dir)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plan", metavar="DIR", help="plan directory with waypoints.npz and motion.npz")
    p.add_argument("--robot", default=None, choices=["ur5e", "ur5", "ur10"],
                   help="robot model (default: the printer's; ur5/ur10 come from example-robot-data)")
    p.add_argument("--speed", type=float, default=None, metavar="MM_S",
                   help="nozzle speed while extruding, mm/s (default: the printer's)")
    p.add_argument("--travel-speed", type=float, default=None, metavar="MM_S",
                   help="nozzle speed on travel moves, mm/s (default: the printer's)")
    p.add_argument("--limit-mode", default="zones", choices=["zones", "slow", "toppra"],
                   help="where joint limits bind: zones = slow down only around the limiting spots, with "
                        "jerk-limited ramps (default); slow = highest feasible constant speed on the whole run; "
                        "toppra = time-optimal varying speed (jerk not bounded)")
    p.add_argument("--place", type=float, nargs=3, metavar=("X_M", "Y_M", "YAW_DEG"), default=None,
                   help="part placement in the robot base frame (default 0.45 0 0)")
    p.add_argument("--max-flow", type=float, default=None, metavar="MM3_S",
                   help="largest volumetric flow of the extruder, mm^3/s: on an extrusion run whose largest bead needs "
                        "more at --speed, the speed is lowered to what it allows, with a warning (default: the "
                        "printer's; 0 = not checked)")
    p.add_argument("--no-search", action="store_true", help="keep the given placement even if it fails")
    p.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    from ..printer.profile import add_printer_argument

    add_printer_argument(p)


def build_config(args, printer=None):
    """The :class:`TrajectoryConfig` the options give on ``printer``'s defaults (None: ``--printer``, else the
    default profile), checked (InputError naming the option and its range)."""
    from ..printer import get_profile
    from ..validation import check_number, check_options
    from .ik import Placement
    from .pipeline import TRAJECTORY_RANGES, TrajectoryConfig

    check_options({"--max-flow": ("max_flow_mm3_s", args.max_flow)}, TRAJECTORY_RANGES)
    printer = printer or get_profile(getattr(args, "printer", None))
    given = {k: v for k, v in (("robot", args.robot), ("speed_mm_s", args.speed),
                               ("travel_speed_mm_s", args.travel_speed)) if v is not None}
    cfg = TrajectoryConfig.for_printer(printer, limit_mode=args.limit_mode, search_placement=not args.no_search,
                                       pictures=not args.no_pictures, **given)
    if args.place is not None:
        cfg.placement = Placement(x_m=args.place[0], y_m=args.place[1], yaw_deg=args.place[2])
    if args.max_flow is not None:
        cfg.max_flow_mm3_s = args.max_flow
    check_number("--speed (speed_mm_s)", cfg.speed_mm_s, cfg.speed_range())
    check_number("--travel-speed (travel_speed_mm_s)", cfg.travel_speed_mm_s, cfg.speed_range())
    cfg.validate()
    return cfg


def run(args) -> int:
    import sys

    from ..plan import Plan
    from ..printer import resolve_profile
    from ..progress import TqdmProgress, install_sigint_cancel
    from .pipeline import run_trajectory

    build_config(args)  # the options, checked before the plan is read
    plan = Plan.load(args.plan)
    printer = resolve_profile(args.printer, plan.meta)
    cfg = build_config(args, printer)
    progress = TqdmProgress(disable=args.quiet)
    install_sigint_cancel(progress)
    m = run_trajectory(plan, cfg, progress)
    plan.record_printer("trajectory", printer.to_dict())
    keys = ("ok", "robot", "waypoints", "reachable_fraction", "unreachable_reasons", "placement", "branch",
            "max_joint_step_rad", "min_clearance_mm", "colliding_waypoints", "colliding_bodies", "head_extra_links",
            "limits_ok", "nozzle_speed_dev_max", "ramp_time_fraction", "volume_rel_err", "print_duration_s")
    print(json.dumps({k: m.get(k) for k in keys}, indent=2))
    for w in m.get("warnings", ()):
        print(f"inf3dp trajectory: warning: {w}", file=sys.stderr)
    return 0 if m["ok"] else 3
