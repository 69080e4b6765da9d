"""`inf3dp toolpath DIR`: shell and infill waypoints from the plan's fields."""

from __future__ import annotations

import argparse
import json

HELP = "shell and infill waypoints from field intersections (writes DIR/waypoints.npz)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("plan", metavar="DIR", help="plan directory made by `inf3dp fields`")
    p.add_argument("--spacing", type=float, default=None, metavar="MM",
                   help="waypoint spacing Δl along each curve in mm (default: the printer's)")
    p.add_argument("--layer-height", type=float, default=None, metavar="MM",
                   help="target layer height in mm (default: the printer's)")
    p.add_argument("--bead-width", type=float, default=None, metavar="MM",
                   help="bead width in mm: shell bead width and infill inset (default: the printer's)")
    p.add_argument("--infill-spacing", type=float, default=None, metavar="MM",
                   help="mean distance between infill lines in mm (default: the printer's; <= 1.5 x bead width: solid)")
    p.add_argument("--infill", dest="infill", action="store_true", default=True,
                   help="also make infill curves (default)")
    p.add_argument("--no-infill", dest="infill", action="store_false", help="shell curves only")
    p.add_argument("--snap", dest="snap", action="store_true", default=True,
                   help="mesh inputs: move the shell waypoints onto the input mesh, keeping their layer (default)")
    p.add_argument("--no-snap", dest="snap", action="store_false",
                   help="leave the shell waypoints on the SDF field's surface φ = 0")
    p.add_argument("--adaptive-layers", dest="adaptive", action="store_true", default=True,
                   help="partial layers (extra or merged) where the layers' bead height leaves the printer's range "
                        "(default)")
    p.add_argument("--no-adaptive-layers", dest="adaptive", action="store_false",
                   help="the regular layers everywhere")
    p.add_argument("--csv", action="store_true", help="also write DIR/waypoints.csv (header row)")
    p.add_argument("--max-waypoints", type=int, default=None, metavar="N",
                   help="refuse when the estimated waypoint count is larger (default 5,000,000)")
    p.add_argument("--grid", type=int, default=None, metavar="CELLS",
                   help="marching-cubes grid cells across the normalised cube (default 128)")
    p.add_argument("--precision", choices=["auto", "float32", "float64"], default=None,
                   help="field evaluation precision (default auto: float32 for networks, float64 for analytic fields)")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:N]")
    p.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    from ..printer.profile import add_printer_argument

    add_printer_argument(p)


def build_config(args, printer=None):
    """The :class:`ToolpathConfig` the options give on ``printer``'s defaults (None: ``--printer``, else the
    default profile), checked."""
    from ..printer import get_profile
    from ..validation import check_options
    from .config import TOOLPATH_RANGES, ToolpathConfig

    check_options({f"--{o.replace('_', '-')}": (f, getattr(args, o)) for o, f in (
        ("spacing", "spacing_mm"), ("layer_height", "layer_height_mm"), ("bead_width", "bead_width_mm"),
        ("infill_spacing", "infill_spacing_mm"), ("max_waypoints", "max_waypoints"), ("grid", "grid_resolution"))},
        TOOLPATH_RANGES)
    printer = printer or get_profile(getattr(args, "printer", None))
    cfg = ToolpathConfig.for_printer(printer, infill=args.infill, csv=args.csv, pictures=not args.no_pictures,
                                     device=args.device, snap_to_mesh=args.snap,
                                     adaptive_layers=getattr(args, "adaptive", True))
    for opt, name in (("spacing", "spacing_mm"), ("layer_height", "layer_height_mm"),
                      ("bead_width", "bead_width_mm"), ("infill_spacing", "infill_spacing_mm"),
                      ("max_waypoints", "max_waypoints"),
                      ("grid", "grid_resolution"), ("precision", "precision")):
        v = getattr(args, opt)
        if v is not None:
            setattr(cfg, name, v)
    cfg.validate()
    return cfg


def run(args) -> int:
    from ..plan import Plan
    from ..printer import resolve_profile
    from ..progress import TqdmProgress, install_sigint_cancel
    from .pipeline import run_toolpath

    build_config(args)  # the options, checked before the plan is read
    plan = Plan.load(args.plan)
    printer = resolve_profile(args.printer, plan.meta)
    cfg = build_config(args, printer)
    progress = TqdmProgress(disable=args.quiet)
    install_sigint_cancel(progress)
    m = run_toolpath(plan, cfg, progress)
    plan.record_printer("toolpath", printer.to_dict())
    progress.close_stage()
    keys = ("waypoints", "shell_waypoints", "infill_waypoints", "curves", "layers", "inserted_singular_levels",
            "residual_max_mm", "spacing_within_5pct_of_target", "snapped_to_mesh", "snap_move_mean_mm",
            "height_min_mm", "height_max_mm", "height_in_range_fraction",
            "waypoints_per_s", "notes")
    print(json.dumps({"plan": str(plan.root), **{k: m[k] for k in keys if k in m}}, indent=2))
    return 0
