"""`inf3dp plan MODEL --out DIR`: every library stage offline (fields, toolpath, motion, trajectory),
with progress bars, for use without ROS. Each stage's own subcommand offers its detailed options."""

from __future__ import annotations

import argparse
import json
import sys
import time

HELP = "run all planning stages offline: fields -> toolpath -> motion -> robot trajectory"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .fields.cli import add_arguments as add_fields

    add_fields(p)  # with --printer: every stage's defaults come from its profile
    p.add_argument("--spacing", type=float, default=None, help="waypoint spacing in mm (default: the printer's)")
    p.add_argument("--layer-height", type=float, default=None, help="layer height in mm (default: the printer's)")
    p.add_argument("--bead-width", type=float, default=None,
                   help="bead width in mm: shell bead width and infill inset (default: the printer's)")
    p.add_argument("--robot", default=None, choices=["ur5e", "ur5", "ur10"],
                   help="robot model (default: the printer's)")
    p.add_argument("--speed", type=float, default=None,
                   help="nozzle speed while printing, mm/s (default: the printer's)")
    p.add_argument("--stop-after", default="trajectory", choices=["fields", "toolpath", "motion", "trajectory"],
                   help="last stage to run")


STAGES = ["toolpath", "motion", "trajectory"]


def prepare(args):
    """Check every option of every stage to run, and ``--out``, before any work (InputError naming the option
    and its valid range): ``(fields config, out, toolpath config, motion config, trajectory config)``."""
    from dataclasses import replace

    from .fields.cli import prepare as prepare_fields
    from .motion.config import MotionConfig
    from .printer import get_profile
    from .robot.pipeline import TrajectoryConfig
    from .toolpath.config import TOOLPATH_RANGES, ToolpathConfig
    from .validation import check_number, check_options

    pictures = not args.no_pictures
    printer = get_profile(args.printer)
    tcfg = ToolpathConfig.for_printer(printer, infill=args.infill != "none", pictures=pictures, device=args.device)
    if args.spacing is not None:
        tcfg = replace(tcfg, spacing_mm=args.spacing)
    if args.layer_height is not None:
        tcfg = replace(tcfg, layer_height_mm=args.layer_height)
    if args.bead_width is not None:
        tcfg = replace(tcfg, bead_width_mm=args.bead_width)
    mcfg = MotionConfig(pictures=pictures, device=args.device)
    rcfg = TrajectoryConfig.for_printer(printer, pictures=pictures, **({"robot": args.robot} if args.robot else {}))
    if args.speed is not None:
        check_number("--speed (speed_mm_s)", args.speed, rcfg.speed_range())
        rcfg = replace(rcfg, speed_mm_s=args.speed)
    check_options({"--spacing": ("spacing_mm", args.spacing), "--layer-height": ("layer_height_mm", args.layer_height),
                   "--bead-width": ("bead_width_mm", args.bead_width)}, TOOLPATH_RANGES)
    last = STAGES.index(args.stop_after) if args.stop_after in STAGES else -1
    for i, c in enumerate((tcfg, mcfg, rcfg)):
        if i <= last:
            c.validate()
    fcfg, out = prepare_fields(args, robot=rcfg.robot if last >= 2 else None)
    return fcfg, out, tcfg, mcfg, rcfg


def run(args) -> int:
    from .fields.pipeline import run_fields
    from .printer import get_profile
    from .progress import TqdmProgress, install_sigint_cancel

    fcfg, out, tcfg, mcfg, rcfg = prepare(args)
    progress = TqdmProgress(disable=args.quiet)
    install_sigint_cancel(progress)
    timings: dict[str, float] = {}
    t = time.perf_counter()
    plan = run_fields(args.model, out, fcfg, progress, overwrite=args.overwrite)
    timings["fields"] = time.perf_counter() - t
    printer = get_profile(args.printer).to_dict()
    plan.record_printer("fields", printer)
    last = STAGES.index(args.stop_after) if args.stop_after in STAGES else -1
    if last >= 0:
        from .toolpath.pipeline import run_toolpath

        t = time.perf_counter()
        run_toolpath(plan, tcfg, progress)
        timings["toolpath"] = time.perf_counter() - t
        plan.record_printer("toolpath", printer)
    if last >= 1:
        from .motion.pipeline import run_motion

        t = time.perf_counter()
        run_motion(plan, mcfg, progress)
        timings["motion"] = time.perf_counter() - t
        plan.record_printer("motion", printer)
    if last >= 2:
        from .robot.pipeline import run_trajectory

        t = time.perf_counter()
        run_trajectory(plan, rcfg, progress)
        timings["trajectory"] = time.perf_counter() - t
        plan.record_printer("trajectory", printer)
        # links the whole-arm check found colliding go back into the motion stage's head model: plan the
        # motion again with them (run_motion reads them from the plan) and redo the trajectory, once
        new = set(plan.stage("trajectory")["metrics"].get("head_extra_links") or ())
        have = set(plan.stage("motion")["metrics"].get("head_extra_links") or ())
        if new - have:
            progress.close_stage()
            print(f"inf3dp plan: the arm's {', '.join(sorted(new - have))} collided; planning the motion again "
                  "with it in the head model")
            t = time.perf_counter()
            run_motion(plan, mcfg, progress)
            timings["motion_again"] = time.perf_counter() - t
            t = time.perf_counter()
            run_trajectory(plan, rcfg, progress)
            timings["trajectory_again"] = time.perf_counter() - t
            plan.record_printer("motion", printer)
            plan.record_printer("trajectory", printer)
    fm = plan.meta.get("stages", {}).get("fields", {}).get("metrics", {})
    for w in [*fm.get("warnings", ()), *(plan.stage("trajectory")["metrics"].get("warnings", ()) if last >= 2 else ())]:
        print(f"inf3dp plan: warning: {w}", file=sys.stderr)
    summary = {"plan": str(out), "timings_s": {k: round(v, 1) for k, v in timings.items()},
               "stages": list(plan.meta.get("stages", {}))}
    for k in ("input_repairs", "pose"):  # what the loader changed, the pose `--up auto` chose
        if fm.get(k):
            summary[k] = fm[k]
    print(json.dumps(summary, indent=2))
    return _verdict(plan, last, pictures=not args.no_pictures)


def _verdict(plan, last: int, pictures: bool = True) -> int:
    """0 when every stage run left a clean plan; 3 (with what is wrong) when the motion stage left colliding
    waypoints or the robot program is not ``ok``, as the stages' own commands exit. Then the failure report
    (:mod:`~inf3dp_ros.report`: regions, causes, what would help) is printed, stored in ``plan.json``
    (``failure_report``) and drawn (``failure_regions.png``)."""
    import sys

    problems = []
    if last >= 1:
        n = plan.stage("motion")["metrics"].get("colliding_after", 0)
        if n:
            problems.append(f"{n} waypoints still collide after the motion stage (marked in motion.npz 'collides')")
    if last >= 2:
        m = plan.stage("trajectory")["metrics"]
        if not m.get("ok", False):
            parts = [f"{m.get('unreachable_waypoints', 0)} unreachable waypoints",
                     f"{m.get('colliding_waypoints', 0)} colliding waypoints",
                     f"{m.get('travel_colliding_moves', 0)} colliding travel moves",
                     "joint limits " + ("met" if m.get("limits_ok") else "broken")]
            problems.append("the robot program is not ok: " + ", ".join(parts))
    for p in problems:
        print(f"inf3dp plan: {p}", file=sys.stderr)
    if last >= 1:
        from .report import failure_report, format_report, write_report

        rep = write_report(plan, failure_report(plan, "trajectory" if last >= 2 else "motion") if problems else None,
                           pictures=pictures)
        if rep is not None:
            print("inf3dp plan: " + format_report(rep, plan.root), file=sys.stderr)
    return 3 if problems else 0
