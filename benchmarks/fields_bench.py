#!/usr/bin/env python3
"""Fields-stage benchmark: the Stanford bunny at 150 mm (mesh) and its scan (point cloud).

Prints time per stage (the bunny is run ``--repeat`` times: the slowest run counts, and the spread of the
wall times shows whether the figure is stable), SDF surface error (mean / p99 |φ| in mm at points sampled on
the input mesh), sign agreement with the winding-number sign on a 64^3 grid (points > 1 mm from the
surface), support-free ratio, singularity count, and for the scan the input points' distance to φ = 0. Each
figure is printed next to its target; the baseline measured in the same run is the cost of one SDF training
step of the default (cpu) network, values only and with an eikonal term (its gradient analytic, as the stages
compute it, and by autograd's double backward), against the paper's 5x256 network.
The figures go to ``benchmarks/results/fields.json``/``.md``.

    .venv/bin/python benchmarks/fields_bench.py [--out out/bench_fields] [--skip-scan] [--repeat 2]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from results import Recorder  # noqa: E402


def step_time(width: int, depth: int, gradient: str = "", n: int = 12_000, reps: int = 5) -> float:
    """Median time of one Adam step on ``n`` points: values only (``gradient`` "", the supervised mesh recipe) or
    with an eikonal term (as the unsupervised terms and the paper's recipe need), its gradient ``"analytic"``
    (``ScalarField.value_and_grad``, what the stages use) or ``"autograd"`` (a double backward)."""
    import torch

    from inf3dp_ros.fields import diffops
    from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig

    f = ScalarField(Siren(SirenConfig(width=width, depth=depth)))
    opt = torch.optim.Adam(f.parameters(), 1e-4)
    x = (torch.rand(n, 3) * 2 - 1)
    ts = []
    for _ in range(reps + 1):
        t = time.perf_counter()
        if gradient == "analytic":
            y, g = f.value_and_grad(x, create_graph=True)
        elif gradient == "autograd":
            xg = x.clone().requires_grad_(True)
            y = f(xg)
            g = diffops.gradient(y, xg)
        else:
            y, g = f(x), None
        loss = y.abs().mean()
        if g is not None:
            loss = loss + (g.norm(dim=-1) - 1).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        ts.append(time.perf_counter() - t)
    return sorted(ts[1:])[len(ts[1:]) // 2]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default=str(ROOT / "out" / "bench_fields"))
    ap.add_argument("--skip-scan", action="store_true")
    ap.add_argument("--repeat", type=int, default=2,
                    help="run the bunny this many times and report the spread of its wall time (default 2)")
    args = ap.parse_args()
    from inf3dp_ros.fields.config import preset
    from inf3dp_ros.fields.pipeline import run_fields
    from inf3dp_ros.progress import TqdmProgress

    rec = Recorder("fields")
    t_cpu, t_eik, t_eik_ag = step_time(128, 4), step_time(128, 4, "analytic"), step_time(128, 4, "autograd")
    t_paper, t_paper_ag = step_time(256, 5, "analytic"), step_time(256, 5, "autograd")
    print(f"baseline: one SDF step on 12k points: cpu preset 4x128 values only {t_cpu*1e3:.0f} ms; with an eikonal "
          f"term, analytic gradient {t_eik*1e3:.0f} ms vs autograd's double backward {t_eik_ag*1e3:.0f} ms (ratio "
          f"{t_eik_ag/t_eik:.2f}x); paper 5x256 with an eikonal term, analytic {t_paper*1e3:.0f} ms vs double "
          f"backward {t_paper_ag*1e3:.0f} ms (ratio {t_paper_ag/t_paper:.2f}x)")
    models = ROOT / "examples" / "models"
    rows = {}
    walls = []
    for r in range(max(1, args.repeat)):
        t = time.perf_counter()
        out = Path(args.out) / ("bunny150" if r == 0 else f"bunny150_{r}")
        plan = run_fields(models / "stanford-bunny.obj", out, preset("cpu", height_mm=150.0, up="y"), TqdmProgress())
        walls.append(time.perf_counter() - t)
    wall = max(walls)
    spread = (max(walls) - min(walls)) / min(walls)
    st = plan.stage("fields")
    m, tm = st["metrics"], st["timings_s"]
    print("\n== stanford-bunny.obj, 150 mm, preset cpu ==")
    print("time per stage (s): " + ", ".join(f"{k} {v:.1f}" for k, v in tm.items()))
    print(f"wall time all fields (SDF + guidance + cross infill), slowest of {len(walls)} runs: {wall:.1f} s   "
          f"target <= 90 s   ratio {wall/90:.2f}")
    print("runs: " + ", ".join(f"{w:.1f} s" for w in walls) + f"; spread {100*spread:.1f} %  target <= 10 %")
    s = m["sdf"]
    print(f"SDF surface error mean {s['surface_error_mean_mm']:.4f} mm  target <= 0.05  ratio "
          f"{s['surface_error_mean_mm']/0.05:.2f}")
    print(f"SDF surface error p99  {s['surface_error_p99_mm']:.4f} mm  target <= 0.2   ratio "
          f"{s['surface_error_p99_mm']/0.2:.2f}")
    print(f"sign agreement {100*s['sign_agreement']:.4f} % of {s['sign_grid_points']} grid points  target >= 99.9 %")
    g = m["guidance"]
    print(f"guidance: support-free ratio {100*g['support_free_ratio']:.2f} %, singular points {g['singular_points']}"
          f" of {g['surface_points']}, |grad g| p1..p99 {g['grad_norm_p1']:.3f}..{g['grad_norm_p99']:.3f}")
    for k, im in enumerate(m.get("infill", [])):
        print(f"infill {k}: beta {im['beta_deg']:g} deg, support-free {100*im['support_free_ratio']:.2f} %, "
              f"density rel. error {im['density_rel_error_mean']:.3f}")
    rows["bunny"] = {"wall_s": wall, "walls_s": walls, "spread": spread, **st}
    rec.headline(f"bunny mesh 150 mm: fields (SDF + guidance + infill), slowest of {len(walls)} runs",
                 round(wall, 1), "s", "<= 90 s")
    if len(walls) > 1:
        rec.headline("bunny mesh: spread of the runs' wall times ((max - min) / min)", round(100 * spread, 1), "%",
                     "<= 10 %")
    rec.headline("bunny mesh: SDF error on the input surface, mean / p99",
                 f"{s['surface_error_mean_mm']:.3f} / {s['surface_error_p99_mm']:.3f}", "mm", "<= 0.05 / 0.2 mm")
    rec.headline("bunny mesh: SDF sign right (grid points > 1 mm away)", round(100 * s["sign_agreement"], 4), "%",
                 ">= 99.9 %")
    rec.headline("bunny mesh: guidance support-free ratio on the surface", round(100 * g["support_free_ratio"], 2),
                 "%")
    if not args.skip_scan:
        t = time.perf_counter()
        plan = run_fields(models / "bunny_scan.xyz", Path(args.out) / "bunny_scan150",
                          preset("cpu", height_mm=150.0, up="z"), TqdmProgress())
        wall = time.perf_counter() - t
        st = plan.stage("fields")
        s = st["metrics"]["sdf"]
        print("\n== bunny_scan.xyz (point cloud, supervised by its tangent discs), 150 mm ==")
        print("time per stage (s): " + ", ".join(f"{k} {v:.1f}" for k, v in st["timings_s"].items()))
        print(f"input points' distance to phi=0: mean {s['input_points_distance_mean_mm']:.4f} mm, p99 "
              f"{s['input_points_distance_p99_mm']:.4f} mm, max {s['input_points_distance_max_mm']:.3f} mm  "
              "target <= 0.05 / 0.2 (the mesh's)")
        g = st["metrics"]["guidance"]
        print(f"guidance: support-free ratio {100*g['support_free_ratio']:.2f} %, "
              f"singular points {g['singular_points']}")
        rows["scan"] = {"wall_s": wall, **st}
        rec.headline("bunny scan 150 mm: fields", round(wall, 1), "s", "<= 60 s")
        rec.headline("bunny scan: input points' distance to the SDF's zero set, mean / p99",
                     f"{s['input_points_distance_mean_mm']:.3f} / {s['input_points_distance_p99_mm']:.3f}", "mm",
                     "<= 0.05 / 0.2 mm (the mesh's)")
    (Path(args.out) / "fields_bench.json").write_text(json.dumps(rows, indent=2, default=str))
    rec.write({"step_time_s": {"cpu_4x128_values": t_cpu, "cpu_4x128_eikonal_analytic": t_eik,
                               "cpu_4x128_eikonal_double_backward": t_eik_ag, "paper_5x256_eikonal_analytic": t_paper,
                               "paper_5x256_eikonal_double_backward": t_paper_ag}, **rows})
    return 0


if __name__ == "__main__":
    sys.exit(main())
