"""Motion-stage benchmark: bunny, cow and cheburashka at 150 mm (issue 4).

For each model: fields (``cpu`` preset) and toolpath are made once into ``out/bench_motion/<model>``
(reused when present), then the motion stage runs and its figures are printed: time per step,
colliding waypoints before/after, support-free ratio, regions/jumps, LPD and self-rotation change.
A baseline measured in the same run: the exact check of the initial sequence with q = grad g frames
(no training), timed per waypoint, so the stage's cost is reported relative to one check.
The figures go to ``benchmarks/results/motion.json``/``.md``.

    .venv/bin/python benchmarks/motion_bench.py [--models bunny cow cheburashka] [--height 150]
        [--layer-height 1.0] [--bead-width 2.0] [--spacing 2.0] [--epochs 40] [--out out/bench_motion]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

MODELS = {
    "bunny": ("examples/models/stanford-bunny.obj", "y"),
    "cow": ("examples/models/cow.obj", "y"),
    "cheburashka": ("examples/models/cheburashka.obj", "y"),
}


def prepare(name: str, out: Path, height: float, layer: float, bead: float, spacing: float):
    from inf3dp_ros.fields.config import preset
    from inf3dp_ros.fields.pipeline import run_fields
    from inf3dp_ros.plan import Plan
    from inf3dp_ros.toolpath.config import ToolpathConfig
    from inf3dp_ros.toolpath.pipeline import run_toolpath

    d = out / name
    t = {}
    if not (d / "fields" / "guidance.pt").is_file():
        t0 = time.perf_counter()
        model, up = MODELS[name]
        run_fields(model, d, preset("cpu", height_mm=height, up=up))
        t["fields_s"] = time.perf_counter() - t0
    plan = Plan.load(d)
    if not (d / "waypoints.npz").is_file():
        t0 = time.perf_counter()
        run_toolpath(plan, ToolpathConfig(spacing_mm=spacing, layer_height_mm=layer, bead_width_mm=bead))
        t["toolpath_s"] = time.perf_counter() - t0
        plan = Plan.load(d)
    return plan, t


def baseline_check(plan, cfg):
    """One exact check of every waypoint with q = grad g frames and the initial partition (seconds)."""
    import numpy as np
    import torch

    from inf3dp_ros.motion.partition import decompose
    from inf3dp_ros.motion.pipeline import MotionProblem, load_inputs
    from inf3dp_ros.motion.qfield import exact_frames

    pb = MotionProblem(load_inputs(plan), replace(cfg, pictures=False)).setup()
    seq, lab = pb.sequence_for(decompose(pb.graph, (), pb.base), "partition")
    pb.seq = seq
    pb.trainer.set_sequence(seq, seq.T(pb.gp, lab), lab, pb.gp)
    Q = torch.as_tensor(exact_frames(pb.wp["direction"]), dtype=torch.float32)
    t0 = time.perf_counter()
    r = pb.check(Q)
    return time.perf_counter() - t0, r.n_colliding, pb.N, np.bincount(r.near_wp, minlength=pb.N).mean()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", nargs="+", default=list(MODELS), choices=list(MODELS))
    ap.add_argument("--height", type=float, default=150.0)
    ap.add_argument("--layer-height", type=float, default=1.0)
    ap.add_argument("--bead-width", type=float, default=2.0)
    ap.add_argument("--spacing", type=float, default=2.0)
    ap.add_argument("--epochs", type=int, default=None)
    ap.add_argument("--out", default="out/bench_motion")
    ap.add_argument("--plans", nargs="+", help="run on these existing plan directories (with waypoints) instead")
    ap.add_argument("--time-limit", type=float, default=None, help="motion-stage time limit (s)")
    args = ap.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from results import Recorder

    from inf3dp_ros.motion.config import MotionConfig

    rec = Recorder("motion")
    from inf3dp_ros.motion.pipeline import run_motion

    cfg = MotionConfig()
    if args.epochs:
        cfg = replace(cfg, epochs=args.epochs)
    if args.time_limit:
        cfg = replace(cfg, time_limit_s=args.time_limit)
    from inf3dp_ros.plan import Plan

    jobs = [(Path(d).name, d) for d in args.plans] if args.plans else [(n, None) for n in args.models]
    rows = []
    for name, d in jobs:
        if d is not None:
            plan, prep_t = Plan.load(d), {}
        else:
            plan, prep_t = prepare(name, Path(args.out), args.height, args.layer_height, args.bead_width,
                                   args.spacing)
        t_check, n0, N, near = baseline_check(plan, cfg)
        t0 = time.perf_counter()
        m = run_motion(plan, cfg)
        total = time.perf_counter() - t0
        tim = plan.stage("motion")["timings_s"]
        row = {"model": name, "waypoints": N, **prep_t, "baseline_check_s": round(t_check, 2),
               "near_clusters_per_waypoint": round(float(near), 1), "colliding_grad_g_frames": n0,
               "motion_s": round(total, 1), "motion_over_one_check": round(total / max(t_check, 1e-9), 1),
               **{f"t_{k}": round(v, 1) for k, v in tim.items()},
               **{k: m[k] for k in ("colliding_before", "colliding_after", "iterations", "epochs", "regions_initial",
                                    "regions", "jumps", "support_free_ratio", "support_free_ratio_grad_g",
                                    "lpd_change_deg_per_mm", "self_rotation_change_deg_per_mm",
                                    "lpd_deviation_from_grad_g_deg_mean", "repaired_waypoints", "final_order")}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    print("\nmodel        N       before after iters regions jumps SF     motion_s  (x one check)")
    for r in rows:
        print(f"{r['model']:<12} {r['waypoints']:<7} {r['colliding_before']:<6} {r['colliding_after']:<5} "
              f"{r['iterations']:<5} {r['regions']:<7} {r['jumps']:<5} {r['support_free_ratio']:.4f} "
              f"{r['motion_s']:<9} ({r['motion_over_one_check']})")
        rec.headline(f"{r['model']} ({r['waypoints']:,} waypoints): colliding before / after",
                     f"{r['colliding_before']:,} / {r['colliding_after']:,}", "", "0 after")
        rec.headline(f"{r['model']}: motion stage", r["motion_s"], "s")
    rec.write({"rows": rows, "config": {"height_mm": args.height, "layer_height_mm": args.layer_height,
                                        "bead_width_mm": args.bead_width, "spacing_mm": args.spacing}})


if __name__ == "__main__":
    main()
