"""`inf3dp motion DIR`: partition, sequence and collision-free quaternion field for a plan directory."""

from __future__ import annotations

import argparse

HELP = "plan collision-free print motion (partition, sequence T, quaternion field) -> DIR/motion.npz"


def add_arguments(p) -> None:
    p.add_argument("plan_dir", metavar="DIR", help="plan directory with fields/ and waypoints.npz")
    p.add_argument("--epochs", type=int, help="epochs per refinement iteration (default 40)")
    p.add_argument("--max-refinements", type=int, help="partition refinements before T = g (default 6)")
    p.add_argument("--grid-mm", type=float, help="voxel size of the field grid (default 1.0)")
    p.add_argument("--head-spacing-mm", type=float, help="spacing of head samples (default 3.0)")
    p.add_argument("--tip-spacing-mm", type=float, metavar="MM",
                   help="finer spacing of the nozzle's samples below 25 mm, as the robot stage's clearance check "
                        "(1.5; default 0 = off: several times slower)")
    p.add_argument("--path-smooth-mm", type=float, metavar="MM",
                   help="cut-off wavelength of the final frame smoothing along the print order (default 20; "
                        "0 = off)")
    p.add_argument("--verify-beads", action=argparse.BooleanOptionalAction, default=None,
                   help="last, also check the extruder against the robot stage's bead model and repair what it "
                        "flags (default on; --no-verify-beads skips it: about twice as fast, but the robot stage "
                        "may then find the extruder touching beads)")
    p.add_argument("--no-links", action="store_true", help="nozzle only, without the robot's last links")
    p.add_argument("--extra-links", nargs="*", metavar="LINK",
                   help="further robot links in the head model (wrist_1_link); default: those the plan's last "
                        "`inf3dp trajectory` found colliding; give none to use no extra links")
    p.add_argument("--time-limit", type=float, metavar="S",
                   help="stop refining after S seconds and report the best state (default 1800)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--device", help="torch device: auto, cpu, cuda")
    p.add_argument("--no-pictures", action="store_true", help="do not write the PNG pictures")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    from ..printer.profile import add_printer_argument

    add_printer_argument(p)


def build_config(args):
    """The :class:`MotionConfig` the options give, checked (InputError naming the option and its range)."""
    from dataclasses import replace

    from ..validation import check_options
    from .config import MOTION_RANGES, MotionConfig

    opts = {"--epochs": ("epochs", args.epochs), "--max-refinements": ("max_refinements", args.max_refinements),
            "--grid-mm": ("grid_mm", args.grid_mm), "--head-spacing-mm": ("head_spacing_mm", args.head_spacing_mm),
            "--seed": ("seed", args.seed), "--time-limit": ("time_limit_s", args.time_limit),
            "--tip-spacing-mm": ("head_tip_spacing_mm", args.tip_spacing_mm),
            "--path-smooth-mm": ("path_smooth_mm", args.path_smooth_mm)}
    check_options(opts, MOTION_RANGES)
    cfg = MotionConfig()
    over = {f: v for f, v in opts.values()}
    over["device"] = args.device
    cfg = replace(cfg, **{k: v for k, v in over.items() if v is not None})
    if args.no_links:
        cfg = replace(cfg, head_include_links=False)
    if args.extra_links is not None:
        cfg = replace(cfg, head_extra_links=tuple(args.extra_links))
    if args.no_pictures:
        cfg = replace(cfg, pictures=False)
    if args.verify_beads is not None:
        cfg = replace(cfg, verify_beads=bool(args.verify_beads))
    cfg.validate()
    return cfg


def run(args) -> int:
    import json

    from ..plan import Plan
    from ..printer import resolve_profile
    from ..progress import TqdmProgress, install_sigint_cancel
    from .pipeline import run_motion

    cfg = build_config(args)
    resolve_profile(args.printer)  # checked before the plan is read
    plan = Plan.load(args.plan_dir)
    printer = resolve_profile(args.printer, plan.meta)
    progress = TqdmProgress(disable=args.quiet)
    install_sigint_cancel(progress)
    m = run_motion(plan, cfg, progress)
    plan.record_printer("motion", printer.to_dict())
    keys = ["waypoints", "head_extra_links", "colliding_before", "colliding_after", "iterations", "regions", "jumps",
            "support_free_ratio", "lpd_change_deg_per_mm", "self_rotation_change_deg_per_mm", "final_order",
            "bead_contacts_before", "bead_contacts_after"]
    print(json.dumps({k: m[k] for k in keys if k in m}, indent=1))
    if not m["collision_free"]:
        print(f"inf3dp motion: {m['colliding_after']} waypoints still collide (marked in motion.npz 'collides')")
        return 3
    return 0
