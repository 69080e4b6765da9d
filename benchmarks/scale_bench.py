"""Scale benchmark: time and peak memory against the waypoint count, through the toolpath and IK stages.

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/scale_bench.py [--plan DIR] [--sizes 2:1.2 1:0.6 ...] [--quick]

Each size (``spacing_mm:layer_height_mm``; the waypoint count grows as 1 / (spacing × layer height)) runs in its
own process, so its peak memory is that process's max RSS. Per size: the toolpath stage (``generate_toolpath``
on the plan's fields, the shell snapped to the input mesh as ``inf3dp toolpath`` does), then the path IK
(``solve_path``, every branch) of the waypoints with the tool along the layer normal ∇g, the part at the
default placement. Printed: waypoints, wall and CPU seconds of each stage, CPU microseconds per waypoint, peak
RSS, and the ratio of the largest size's time per waypoint to the smallest one's (the target: at most 1.2,
i.e. time growing no faster than linearly).

Fields: ``--plan DIR`` (a plan directory with trained fields; default ``out/bunny150``); without one, an
analytic part (a sphere of 150 mm, g = z, ψ = x, y) measures the stages' own scaling without networks.
``--quick`` runs three small sizes (minutes); the default sizes reach millions of waypoints and need an idle
machine with the memory the issue names. Results go to ``benchmarks/results/scale.json``/``.md``
(``--out DIR`` elsewhere).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

DEFAULT_SIZES = ["2.0:1.2", "1.4:0.85", "1.0:0.6", "0.7:0.42", "0.5:0.3", "0.35:0.21"]
QUICK_SIZES = ["4.0:2.4", "2.8:1.7", "2.0:1.2"]


def tool_quaternions(direction):
    """Tool frames (w, x, y, z) with +z along ``direction`` (N, 3) and +x as level as possible."""
    import numpy as np

    from inf3dp_ros.robot.ik import rot_to_quat

    z = direction / np.maximum(np.linalg.norm(direction, axis=1, keepdims=True), 1e-12)
    ref = np.where(np.abs(z[:, :1]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    x = ref - (ref * z).sum(1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return rot_to_quat(np.stack([x, np.cross(z, x), z], axis=2))


def child(spec: dict) -> dict:
    from inf3dp_ros.toolpath import ToolpathConfig, generate_toolpath

    spacing, layer = spec["spacing"], spec["layer"]
    cfg = ToolpathConfig(pictures=False, spacing_mm=spacing, layer_height_mm=layer, max_waypoints=50_000_000)
    w0, c0 = time.perf_counter(), time.process_time()
    if spec.get("plan"):
        from inf3dp_ros.plan import Plan
        from inf3dp_ros.toolpath.pipeline import load_fields, load_input_mesh

        plan = Plan.load(spec["plan"])
        sdf, g, inf = load_fields(plan, cfg.infill)
        tr = plan.transform
        mesh = load_input_mesh(plan)[0] if cfg.snap_to_mesh else None
    else:
        from inf3dp_ros.fields.analytic import LinearField, SphereSDF
        from inf3dp_ros.plan import PartTransform

        sdf, g, inf = SphereSDF(0.9), LinearField((0, 0, 1)), [LinearField((1, 0, 0)), LinearField((0, 1, 0))]
        tr, mesh = PartTransform(scale_mm=75.0 / 0.9, center_mm=(0.0, 0.0, 75.0)), None
    tp = generate_toolpath(sdf, g, inf, tr, cfg, mesh=mesh)
    tp_wall, tp_cpu = time.perf_counter() - w0, time.process_time() - c0
    from inf3dp_ros.robot.description import get_robot
    from inf3dp_ros.robot.ik import Placement, flange_targets, solve_path

    w1, c1 = time.perf_counter(), time.process_time()
    T = flange_targets(tp.position, tool_quaternions(tp.direction), Placement().matrix())
    ik = solve_path(get_robot("ur5e"), T, breaks=tp.travel_before)
    ik_wall, ik_cpu = time.perf_counter() - w1, time.process_time() - c1
    n = len(tp)
    return {"size": f"{spacing}:{layer}", "waypoints": n, "toolpath_wall_s": tp_wall, "toolpath_cpu_s": tp_cpu,
            "ik_wall_s": ik_wall, "ik_cpu_s": ik_cpu, "ik_reachable": ik.reachable_fraction,
            "cpu_us_per_waypoint": 1e6 * (tp_cpu + ik_cpu) / max(n, 1),
            "toolpath_timings": {k: round(v, 2) for k, v in tp.timings.items()},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--plan", default=None, help="plan directory with trained fields (default: out/bunny150)")
    ap.add_argument("--analytic", action="store_true", help="the analytic sphere even when a plan exists")
    ap.add_argument("--sizes", nargs="*", default=None, help="spacing_mm:layer_height_mm pairs")
    ap.add_argument("--quick", action="store_true", help="three small sizes")
    ap.add_argument("--out", default=None, help="results directory (default benchmarks/results)")
    ap.add_argument("--timeout", type=float, default=7200)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(json.loads(a.child))))
        return 0
    from results import Recorder

    rec = Recorder("scale")
    plan = None
    if not a.analytic:
        p = Path(a.plan) if a.plan else ROOT / "out" / "bunny150"
        if (p / "fields" / "sdf.pt").is_file():
            plan = str(p)
        elif a.plan:
            print(f"{p} has no trained fields (run `inf3dp fields` first)")
            return 2
    sizes = a.sizes or (QUICK_SIZES if a.quick else DEFAULT_SIZES)
    try:
        specs = [{"spacing": float(s.split(":")[0]), "layer": float(s.split(":")[1]), "plan": plan} for s in sizes]
    except (ValueError, IndexError):
        print("--sizes takes spacing_mm:layer_height_mm pairs, e.g. 1.0:0.6")
        return 2
    print(f"scale benchmark: {len(specs)} sizes, fields {plan or 'analytic sphere'}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, load average {os.getloadavg()[0]:.1f}",
          flush=True)
    rows = []
    for spec in specs:
        p = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True,
                           timeout=a.timeout)
        if p.returncode != 0:
            print(f"size {spec['spacing']}:{spec['layer']}: failed: {p.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(p.stdout.strip().splitlines()[-1])
        rows.append(r)
        print(json.dumps(r), flush=True)
    if not rows:
        return 1
    rows.sort(key=lambda r: r["waypoints"])
    print("\n| spacing:layer mm | waypoints | toolpath wall / CPU s | IK wall / CPU s | CPU µs per waypoint | "
          "peak RSS MB |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['size']} | {r['waypoints']:,} | {r['toolpath_wall_s']:.1f} / {r['toolpath_cpu_s']:.1f} | "
              f"{r['ik_wall_s']:.1f} / {r['ik_cpu_s']:.1f} | {r['cpu_us_per_waypoint']:.1f} | "
              f"{r['peak_rss_mb']:,.0f} |")
    growth = rows[-1]["cpu_us_per_waypoint"] / rows[0]["cpu_us_per_waypoint"]
    print(f"\ntime per waypoint, largest / smallest size: {growth:.2f} (target <= 1.2); "
          f"peak memory at {rows[-1]['waypoints']:,} waypoints: {rows[-1]['peak_rss_mb'] / 1024:.2f} GB")
    rec.headline("scale: largest size, waypoints through toolpath + IK", rows[-1]["waypoints"], "", ">= 2,000,000")
    rec.headline("scale: peak memory at the largest size", round(rows[-1]["peak_rss_mb"] / 1024, 2), "GB", "<= 12")
    rec.headline("scale: time per waypoint, largest / smallest", round(growth, 2), "", "<= 1.2")
    rec.write({"rows": rows, "fields": plan or "analytic sphere"}, Path(a.out) if a.out else None)
    return 0


if __name__ == "__main__":
    sys.exit(main())
