"""`inf3dp fields MODEL --height MM --out DIR`: train the SDF, guidance and infill fields of a part."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..validation import Range

HELP = "train the SDF, guidance and infill fields of a part (mesh or point cloud with normals) into a plan dir"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", help="triangle mesh (.obj/.stl/.ply/.off) or point cloud 'x y z nx ny nz' (.xyz/.pts/.txt)")
    p.add_argument("--out", required=True, help="plan directory to create")
    p.add_argument("--height", type=float, default=150.0, help="physical part height in mm (default 150)")
    p.add_argument("--up", default="z", choices=["x", "y", "z", "-x", "-y", "-z", "auto"],
                   help="axis of the model file that points up on the platform (default z); auto: search the "
                        "pose (up direction and turn) that the mesh estimates as most printable")
    p.add_argument("--preset", default="cpu", choices=["cpu", "paper"],
                   help="cpu: fast 4x128 networks for a few CPU cores (default); paper: 5x256, meant for CUDA")
    p.add_argument("--infill", default="cross", choices=["none", "cross", "diamond", "hex"], help="infill pattern")
    p.add_argument("--density", default="constant", choices=["constant", "feature"],
                   help="infill density: constant, or denser where the local feature size is small")
    p.add_argument("--sdf-steps", type=int, default=None, help="override the SDF training steps")
    p.add_argument("--guidance-steps", type=int, default=None,
                   help="override the steps of each guidance phase (warm-up, stage 1, stage 2)")
    p.add_argument("--infill-steps", type=int, default=None, help="override the steps per infill field")
    p.add_argument("--device", default="auto", help="auto (CUDA when present), cpu or cuda[:N]")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-pictures", action="store_true", help="skip the PNG pictures")
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing plan directory's fields, or write the plan into an existing directory "
                        "that holds other files (none of them is removed)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    from ..printer.profile import add_printer_argument

    add_printer_argument(p, creates_plan=True)


def build_config(args):
    from dataclasses import replace

    from .config import preset

    cfg = preset(args.preset, height_mm=args.height, up=args.up, device=args.device, seed=args.seed,
                 pictures=not args.no_pictures)
    cfg.infill = replace(cfg.infill, pattern=args.infill, density=args.density)
    if args.sdf_steps is not None:
        cfg.sdf = replace(cfg.sdf, steps=args.sdf_steps)
        cfg.sdf_scan = replace(cfg.sdf_scan, steps=args.sdf_steps)
    if args.guidance_steps is not None:
        n = args.guidance_steps
        cfg.guidance = replace(cfg.guidance, warmup_steps=n, stage1_steps=n, stage2_steps=n)
    if args.infill_steps is not None:
        cfg.infill = replace(cfg.infill, steps=args.infill_steps)
    return cfg


def prepare(args, robot: str | None = None):
    """Check every option and ``--out`` before any work (InputError naming the option and its valid range);
    returns ``(FieldsConfig, out directory)``. ``robot``: the robot the plan is for (its reach bounds
    ``--height``; ``None``: the ``--printer`` profile's robot when given, else any supported robot)."""
    from ..errors import InputError
    from ..printer import get_profile

    printer = get_profile(getattr(args, "printer", None))
    if robot is None and getattr(args, "printer", None) is not None:
        robot = printer.robot
    from ..validation import COUNT, NON_NEGATIVE_COUNT, check_number, check_output_dir, height_range, is_plan_dir

    check_number("--height", args.height, height_range(robot))
    for name, rng in (("sdf_steps", COUNT), ("guidance_steps", NON_NEGATIVE_COUNT),
                      ("infill_steps", NON_NEGATIVE_COUNT)):
        v = getattr(args, name)
        if v is not None:
            check_number(f"--{name.replace('_', '-')}", v, rng)
    check_number("--seed", args.seed, Range(0, 2**32 - 1, integer=True))
    cfg = build_config(args)
    cfg.validate()
    out = Path(args.out)
    if is_plan_dir(out) and not args.overwrite:
        raise InputError(f"{out} already holds a plan; pass --overwrite to retrain its fields, or choose another --out")
    check_output_dir(out, allow_other=args.overwrite)
    return cfg, out


def run(args) -> int:
    from ..progress import TqdmProgress, install_sigint_cancel
    from .pipeline import run_fields

    cfg, out = prepare(args)
    progress = TqdmProgress(disable=args.quiet)
    install_sigint_cancel(progress)
    plan = run_fields(args.model, out, cfg, progress, overwrite=args.overwrite)
    from ..printer import get_profile

    plan.record_printer("fields", get_profile(args.printer).to_dict())
    st = plan.stage("fields")
    m, t = st["metrics"], st["timings_s"]
    summary = {"plan": str(out), "timings_s": {k: round(v, 2) for k, v in t.items()}, "sdf": m["sdf"],
               "guidance": {k: m["guidance"][k] for k in ("support_free_ratio", "singular_points",
                                                          "grad_norm_p1", "grad_norm_p99")}}
    for k in ("input_repairs", "pose"):
        if m.get(k):
            summary[k] = m[k]
    print(json.dumps(summary, indent=2))
    for w in m.get("warnings", ()):
        print(f"inf3dp fields: warning: {w}", file=sys.stderr)
    return 0
