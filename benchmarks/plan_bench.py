#!/usr/bin/env python3
"""End-to-end planning benchmark: ``inf3dp plan`` on a bundled model with the default profile (issues 17, 21).

Runs the command a user runs, as a child process (so its figures are the command's own: wall time, CPU time,
peak memory), then reads the plan's ``plan.json``: each stage's time, the motion stage's colliding waypoints,
the trajectory stage's verdict (contacts of any arm link or the extruder at a waypoint or a travel move), and
the share of bead heights within the printer's layer-height range. The figures go to
``benchmarks/results/<name>.json`` / ``.md``.

    .venv/bin/python benchmarks/plan_bench.py [--model examples/models/stanford-bunny.obj] [--up y]
        [--height 150] [--printer nozzle-2.5] [--out out/bench_plan] [--name plan_bunny150]

A plan that is not collision-free makes ``inf3dp plan`` exit 3 with its failure report; the benchmark records
that (``ok`` false) and still writes its figures.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from results import ROOT, Recorder  # noqa: E402  (this folder is not a package)

STAGES = ("fields", "toolpath", "motion", "trajectory")


def run_plan(a) -> tuple[int, float, float, float]:
    """Run ``inf3dp plan``; returns its exit code, wall seconds, CPU seconds and peak RSS (GB)."""
    out = Path(a.out)
    if out.exists():
        shutil.rmtree(out)
    exe = Path(sys.executable).with_name("inf3dp")
    cmd = [str(exe), "plan", a.model, "--up", a.up, "--height", str(a.height), "--out", str(out)]
    if a.printer:
        cmd += ["--printer", a.printer]
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    print("$", " ".join(cmd), flush=True)
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, cwd=ROOT, env=env).returncode
    wall = time.perf_counter() - t0
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return rc, wall, ru.ru_utime + ru.ru_stime, ru.ru_maxrss / 2**20


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="examples/models/stanford-bunny.obj")
    ap.add_argument("--up", default="y")
    ap.add_argument("--height", type=float, default=150.0)
    ap.add_argument("--printer", default=None, help="printer profile name or file (default: the default profile)")
    ap.add_argument("--out", default="out/bench_plan")
    ap.add_argument("--name", default="plan_bunny150")
    a = ap.parse_args()
    rec = Recorder(a.name)
    rc, wall, cpu, rss = run_plan(a)
    plan_json = Path(a.out) / "plan.json"
    if not plan_json.is_file():
        print(f"error: {plan_json} was not written (exit {rc})", file=sys.stderr)
        return 1
    p = json.loads(plan_json.read_text())
    st = p["stages"]
    times = {s: float(st[s]["timings_s"].get("total", float("nan"))) for s in STAGES if s in st}
    if "toolpath" in st:  # the toolpath's own total leaves out its pictures
        times["toolpath"] = float(st["toolpath"]["timings_s"].get("stage_total", times["toolpath"]))
    mm = st.get("motion", {}).get("metrics", {})
    tm = st.get("trajectory", {}).get("metrics", {})
    tp = st.get("toolpath", {}).get("metrics", {})
    prof = p.get("printer") or {}
    printer = prof.get("name") if isinstance(prof, dict) else prof
    what = f"{Path(a.model).stem} {a.height:g} mm, {printer}"
    rec.headline(f"{what}: `inf3dp plan` wall time", round(wall, 1), "s", target="<= 290 (issue 21)")
    rec.headline(f"{what}: motion stage", round(times.get("motion", float("nan")), 1), "s",
                 target="<= 150 (issue 17)")
    rec.headline(f"{what}: trajectory stage", round(times.get("trajectory", float("nan")), 1), "s",
                 target="<= 100 (issue 17)")
    rec.headline(f"{what}: colliding waypoints after the motion stage", mm.get("colliding_after"), "",
                 target="0")
    travel = tm.get("travel_colliding_moves")
    rec.headline(f"{what}: trajectory contacts at waypoints / travel moves",
                 f"{tm.get('colliding_waypoints')} / {travel}", "", target="0 / 0")
    frac = tp.get("height_in_range_fraction")
    rec.headline(f"{what}: bead heights within the printer's range", None if frac is None else round(100 * frac, 1),
                 "%", target=">= 99")
    figures = {"command_exit_code": rc, "wall_s": wall, "cpu_s": cpu, "peak_rss_gb": rss, "stage_s": times,
               "ok": bool(tm.get("ok")), "printer": printer, "waypoints": tp.get("waypoints"),
               "stage_timings_s": {s: st[s].get("timings_s") for s in STAGES if s in st},
               "motion": {k: mm.get(k) for k in ("colliding_before", "colliding_after", "epochs", "exact_checks",
                                                 "repair_candidates_checked", "smooth_candidates_checked",
                                                 "bead_contacts_before", "bead_contacts_after")},
               "trajectory": {k: tm.get(k) for k in ("ok", "colliding_waypoints", "colliding_bodies",
                                                     "travel_colliding_moves", "travel_colliding_bodies",
                                                     "print_duration_s")},
               "toolpath": {k: tp.get(k) for k in ("waypoints", "height_min_mm", "height_max_mm",
                                                   "height_p1_mm", "height_p99_mm", "height_in_range_fraction")}}
    for s, t in times.items():
        print(f"{s:>10}: {t:7.1f} s")
    print(f"      plan: {wall:7.1f} s wall, {cpu:.0f} s CPU, peak {rss:.2f} GB, exit {rc}")
    rec.write(figures)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
