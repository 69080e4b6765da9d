"""Toolpath stage benchmark: bunny at 150 mm and 300 mm, and time vs waypoint count up to >= 1M.

    .venv/bin/python benchmarks/toolpath_bench.py [--plan150 DIR] [--plan300 DIR] [--train] [--quick]

Each measurement runs in its own process (peak memory = that process's max RSS). Printed per run:
waypoints (shell/infill), wall time, CPU time, waypoints/s (wall and per CPU-second: the machine is
shared, so CPU time shows the cost without waiting for the cores), shell waypoints' distance to the
input mesh (mean/p99 mm, libigl; also without the waypoints that span the open mesh's holes, whose
closest mesh point lies on a hole's rim), the projection residual onto φ = 0 (mm) and the SDF's own error on
the mesh (|φ| at mesh surface samples, mm) to tell the two apart, spacing deviation, bead height range.
The figures go to ``benchmarks/results/toolpath.json``/``.md``.

Plans: ``--plan150`` defaults to ``out/bunny150`` when it holds fields, else ``out/tp_bench/bunny150``
(trained with ``run_fields`` when ``--train`` is given). The 300 mm plan is the 150 mm plan's fields
with the part transform scaled ×2 (same normalised fields, a part twice as large) unless ``--plan300``
names a trained one.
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


class MeshSDF:
    """Exact signed distance to a triangle mesh (libigl, fast winding number sign) with the
    ScalarField interface, in normalised coordinates: isolates the toolpath stage's own error from the
    SDF network's fitting error. Gradient: (x - closest point)/distance, the face normal on the surface."""

    def __new__(cls, V, F):
        import numpy as np
        import torch

        from inf3dp_ros.fields.siren import ScalarField

        class _M(ScalarField):
            def __init__(self):
                super().__init__()
                self.V, self.F = np.ascontiguousarray(V, np.float64), np.ascontiguousarray(F, np.int64)
                e1 = self.V[self.F[:, 1]] - self.V[self.F[:, 0]]
                e2 = self.V[self.F[:, 2]] - self.V[self.F[:, 0]]
                fn = np.cross(e1, e2)
                self.FN = fn / np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-300)

            def _sd(self, x):
                import igl

                P = np.ascontiguousarray(x.detach().cpu().double().numpy())
                S, face, C, _ = igl.signed_distance(P, self.V, self.F, igl.SIGNED_DISTANCE_TYPE_FAST_WINDING_NUMBER)
                return P, S, face, C

            def forward(self, x):
                _, S, _, _ = self._sd(x)
                return torch.as_tensor(S, dtype=x.dtype, device=x.device)

            def value_and_grad(self, x, create_graph=False):
                P, S, face, C = self._sd(x)
                d = P - C
                n = np.linalg.norm(d, axis=1, keepdims=True)
                g = np.where(n > 1e-9, np.sign(S)[:, None] * d / np.maximum(n, 1e-300), self.FN[face])
                return (torch.as_tensor(S, dtype=x.dtype, device=x.device),
                        torch.as_tensor(g, dtype=x.dtype, device=x.device))

        return _M()


def exact_child(spec: dict) -> dict:
    """Bunny with the exact mesh SDF, planar g = z and planar infill ψ = x, y (no trained fields)."""
    import numpy as np

    from inf3dp_ros.fields.analytic import LinearField
    from inf3dp_ros.geometry.part import PartConfig, load_part
    from inf3dp_ros.toolpath import ToolpathConfig, generate_toolpath

    part = load_part(ROOT / "examples" / "models" / "stanford-bunny.obj", PartConfig(height_mm=spec["height"], up="y"))
    tr = part.transform
    sdf = MeshSDF(part.vertices_n(), part.faces)
    g = LinearField((0, 0, 1))
    psi = [LinearField((1, 0, 0)), LinearField((0, 1, 0))]
    cfg = ToolpathConfig(pictures=False, precision="float64", **spec["cfg"])
    w0, c0 = time.perf_counter(), time.process_time()
    tp = generate_toolpath(sdf, g, psi, tr, cfg)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    import igl

    sh = tp.position[tp.kind == 0]
    d2, _, _ = igl.point_mesh_squared_distance(sh, part.vertices_mm, part.faces.astype(np.int64))
    dm = np.sqrt(d2)
    m = tp.metrics
    return {"label": spec["label"], "waypoints": len(tp), "shell": m["shell_waypoints"],
            "infill": m["infill_waypoints"],
            "wall_s": wall, "cpu_s": cpu, "wp_per_s": len(tp) / wall, "wp_per_cpu_s": len(tp) / cpu,
            "mesh_dist_mean_mm": float(dm.mean()), "mesh_dist_p99_mm": float(np.percentile(dm, 99)),
            "mesh_dist_max_mm": float(dm.max()), "spacing_5pct_all": m["spacing_within_5pct_of_target"],
            "residual_max_mm": m["residual_max_mm"], "height_mm": [m["height_min_mm"], m["height_p1_mm"], 0,
                                                                  m["height_p99_mm"], m["height_max_mm"]],
            "timings": {k: round(v, 2) for k, v in tp.timings.items()},
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def rim_distance(points, V, F, step_mm: float = 0.005):
    """Distance (mm) from points to the open boundary edges of mesh (V, F) (inf when it is closed)."""
    import numpy as np
    import trimesh
    from scipy.spatial import cKDTree
    from trimesh.grouping import group_rows

    e = trimesh.Trimesh(V, F, process=False).edges_sorted
    rim = e[group_rows(e, require_count=1)]
    if len(rim) == 0:
        return np.full(len(points), np.inf)
    segs = []
    for a, b in rim:
        k = max(2, int(np.linalg.norm(V[b] - V[a]) / step_mm) + 1)
        segs.append(V[a] + np.linspace(0, 1, k)[:, None] * (V[b] - V[a]))
    return cKDTree(np.concatenate(segs)).query(points)[0]


def child(spec: dict) -> dict:
    if spec.get("exact"):
        return exact_child(spec)
    import numpy as np
    import torch

    from inf3dp_ros.plan import Plan
    from inf3dp_ros.toolpath import ToolpathConfig, generate_toolpath
    from inf3dp_ros.toolpath.pipeline import load_fields, load_input_mesh

    plan = Plan.load(spec["plan"])
    cfg = ToolpathConfig(pictures=False, **spec["cfg"])
    sdf, g, inf = load_fields(plan, cfg.infill)
    w0, c0 = time.perf_counter(), time.process_time()
    # as `inf3dp toolpath` does: the input mesh (read and indexed inside the timed part) for the snap
    mesh = load_input_mesh(plan)[0] if cfg.snap_to_mesh else None
    tp = generate_toolpath(sdf, g, inf, plan.transform, cfg, mesh=mesh)
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    m = tp.metrics
    out = {"label": spec["label"], "waypoints": len(tp), "shell": m["shell_waypoints"], "infill": m["infill_waypoints"],
           "wall_s": wall, "cpu_s": cpu, "wp_per_s": len(tp) / wall, "wp_per_cpu_s": len(tp) / cpu,
           "timings": {k: round(v, 2) for k, v in tp.timings.items()},
           "spacing_5pct_all": m["spacing_within_5pct_of_target"],
           "height_mm": [m["height_min_mm"], m["height_p1_mm"], float(np.median(tp.height)), m["height_p99_mm"],
                         m["height_max_mm"]],
           "residual_max_mm": m["residual_max_mm"], "precision": m["precision"],
           "snapped_to_mesh": m.get("snapped_to_mesh", 0), "snap_move_mean_mm": m.get("snap_move_mean_mm"),
           "resample_rounds": m["resample_rounds"], "inserted_singular_levels": m["inserted_singular_levels"]}
    # spacing per kind (consecutive rows of one curve)
    d = np.linalg.norm(np.diff(tp.position, axis=0), axis=1)
    same = ~tp.travel_before[1:]
    dev = np.abs(d / cfg.spacing_mm - 1)
    for k, name in ((0, "shell"), (1, "infill")):
        sel = same & (tp.kind[1:] == k)
        out[f"spacing_5pct_{name}"] = float((dev[sel] <= 0.05).mean()) if sel.any() else None
    if spec.get("mesh_error"):
        import igl

        from inf3dp_ros.geometry.part import PartConfig, load_part

        fc = plan.stage("fields")["config"]
        part = load_part(plan.meta["source_model"], PartConfig(height_mm=plan.meta["height_mm"], up=fc["up"]))
        V, F = part.vertices_mm, part.faces.astype(np.int64)
        sh = tp.position[tp.kind == 0]
        d2, _, Cp = igl.point_mesh_squared_distance(sh, V, F)
        dm = np.sqrt(d2)
        out["mesh_dist_mean_mm"], out["mesh_dist_p99_mm"] = float(dm.mean()), float(np.percentile(dm, 99))
        out["mesh_dist_max_mm"] = float(dm.max())
        # an open mesh (the bunny's base has holes): a closed solid must span each hole, and shell waypoints
        # there have no input surface to be close to. They are the ones whose closest mesh point lies on a
        # hole's rim (an edge with one face); the error on the input's surface is measured without them.
        rim = rim_distance(Cp, V, F)
        hole = rim < 0.01
        dk = dm[~hole]
        out["hole_closing_fraction"] = float(hole.mean())
        out["mesh_dist_surface_mean_mm"] = float(dk.mean())
        out["mesh_dist_surface_p99_mm"] = float(np.percentile(dk, 99))
        # the SDF's own error: |φ| (mm) at points sampled on the mesh
        rng = np.random.default_rng(0)
        pts_n, _ = part.sample_surface(200_000, rng)
        with torch.no_grad():
            ph = sdf(torch.as_tensor(pts_n, dtype=torch.float32)).double().numpy() * plan.transform.scale_mm
        out["sdf_on_mesh_mean_mm"] = float(np.abs(ph).mean())
        out["sdf_on_mesh_p99_mm"] = float(np.percentile(np.abs(ph), 99))
    if spec.get("baseline"):
        # the evaluation floor measured in the same process: one value+gradient and one value of φ and
        # of g per waypoint (a one-step projection), float32, 32768-point batches
        x = torch.rand(32768, 3) * 1.6 - 0.8
        fs = [f.float().eval() for f in (sdf, g)]
        for f in fs:
            for q in f.parameters():
                q.requires_grad_(False)
        c0 = time.process_time()
        for _ in range(3):
            for f in fs:
                f.value_and_grad(x)
                with torch.no_grad():
                    f(x)
        per = (time.process_time() - c0) / (3 * len(x))
        out["floor_wp_per_cpu_s"] = 1.0 / per
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return out


def run_child(spec: dict, timeout: float) -> dict:
    env = dict(os.environ)
    env.setdefault("OMP_NUM_THREADS", "2")
    p = subprocess.run([sys.executable, __file__, "--child", json.dumps(spec)], capture_output=True, text=True,
                       env=env, timeout=timeout)
    if p.returncode != 0:
        return {"label": spec["label"], "error": p.stderr.strip().splitlines()[-1:] if p.stderr else p.returncode}
    return json.loads(p.stdout.strip().splitlines()[-1])


def has_fields(d: Path) -> bool:
    return all(p.is_file() for p in (d / "plan.json", d / "fields" / "sdf.pt", d / "fields" / "guidance.pt"))


def scaled_copy(src: Path, dst: Path, factor: float) -> Path:
    meta = json.loads((src / "plan.json").read_text())
    t = meta["transform"]
    t["scale_mm"] *= factor
    t["center_mm"] = [c * factor for c in t["center_mm"]]
    t["source_to_part_scale"] = t.get("source_to_part_scale", 1.0) * factor
    t["source_to_part_offset"] = [c * factor for c in t.get("source_to_part_offset", [0, 0, 0])]
    meta["height_mm"] *= factor
    meta["stages"] = {"fields": meta["stages"]["fields"]}
    meta["note"] = f"fields of {src} with the part scaled x{factor} (toolpath benchmark)"
    dst.mkdir(parents=True, exist_ok=True)
    if (dst / "fields").exists():
        shutil.rmtree(dst / "fields")
    shutil.copytree(src / "fields", dst / "fields")
    pm = dst / "fields" / "part_mesh.npz"
    if pm.is_file():  # the input surface scales with the part (part frame: origin on the platform)
        import numpy as np

        with np.load(pm) as z:
            V, F = z["vertices_mm"] * factor, z["faces"]
        np.savez(pm, vertices_mm=V, faces=F)
    (dst / "plan.json").write_text(json.dumps(meta, indent=2))
    return dst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--child", help=argparse.SUPPRESS)
    ap.add_argument("--plan150", default=None)
    ap.add_argument("--plan300", default=None)
    ap.add_argument("--train", action="store_true", help="train the 150 mm bunny fields if missing")
    ap.add_argument("--quick", action="store_true", help="only the two bunny runs, shell only")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--only", nargs="*", help="run only the runs whose label contains one of these strings")
    ap.add_argument("--timeout", type=float, default=1800)
    a = ap.parse_args()
    if a.child:
        print(json.dumps(child(json.loads(a.child))))
        return 0
    from results import Recorder

    rec = Recorder("toolpath")
    p150 = Path(a.plan150) if a.plan150 else (ROOT / "out" / "bunny150" if has_fields(ROOT / "out" / "bunny150")
                                               else ROOT / "out" / "tp_bench" / "bunny150")
    if not has_fields(p150) and not (a.only and all("exact" in k for k in a.only)):
        if not a.train:
            print(f"no trained bunny fields in {p150}; pass --train (minutes) or --plan150 DIR "
                  "(or --only exact for the exact-mesh-SDF runs)")
            return 2
        from inf3dp_ros.fields.config import preset
        from inf3dp_ros.fields.pipeline import run_fields

        run_fields(ROOT / "examples" / "models" / "stanford-bunny.obj", p150, preset("cpu", height_mm=150.0, up="y"))
    if a.plan300:
        p300 = Path(a.plan300)
    elif not has_fields(p150):
        p300 = p150
    else:
        p300 = scaled_copy(p150, ROOT / "out" / "tp_bench" / p150.name.replace("150", "300"), 2.0)
    dev = {"device": a.device}
    runs = [
        {"label": f"{p150.name} shell+infill (defaults)", "plan": str(p150), "cfg": {**dev}, "mesh_error": True,
         "baseline": True},
        {"label": f"{p300.name} shell+infill (defaults)", "plan": str(p300), "cfg": {**dev}, "mesh_error": True},
    ]
    # the toolpath stage alone: bunny mesh with its exact SDF (libigl) and planar g, ψ
    for h in (150.0, 300.0):
        runs.append({"label": f"bunny{int(h)} exact-mesh SDF, g = z (defaults)", "exact": True, "height": h,
                     "cfg": {**dev}})
    if a.quick:
        for r in runs:
            r["cfg"]["infill"] = False
    else:
        # time vs waypoint count: shell only, finer spacing and layers (bunny150)
        for sp, lh in ((2.0, 1.2), (1.0, 0.6), (0.5, 0.3), (0.2, 0.15)):
            runs.append({"label": f"{p150.name} shell spacing {sp} layer {lh}", "plan": str(p150),
                         "cfg": {**dev, "infill": False, "spacing_mm": sp, "layer_height_mm": lh}})
    if a.only:
        runs = [r for r in runs if any(k in r["label"] for k in a.only)]
    print(f"toolpath benchmark: {len(runs)} runs, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '2')}, "
          f"load average {os.getloadavg()[0]:.1f} at start", flush=True)
    results = []
    for spec in runs:
        r = run_child(spec, a.timeout)
        results.append(r)
        print(json.dumps(r), flush=True)
    base = next((r for r in results if "floor_wp_per_cpu_s" in r), None)
    if base is None and has_fields(p150) and any("wp_per_cpu_s" in r for r in results):
        floor_cfg = {**dev, "infill": False, "spacing_mm": 4.0, "layer_height_mm": 4.0}
        fl = run_child({"label": "floor", "plan": str(p150), "cfg": floor_cfg, "baseline": True}, a.timeout)
        base = fl if "floor_wp_per_cpu_s" in fl else None
    if base:
        print(f"\nbaseline (same run): evaluation floor of the {p150.name} fields = {base['floor_wp_per_cpu_s']:,.0f} "
              "waypoints per CPU-second (one value+gradient and one value of φ and g per waypoint)")
    print("\n| run | waypoints | wall s | CPU s | wp/s wall | wp/CPU-s | ÷ floor | peak RSS MB | mesh mean/p99 mm | "
          "SDF on mesh mean/p99 mm | spacing ±5% all/shell/infill | height min–max mm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        if "error" in r:
            print(f"| {r['label']} | error: {r['error']} |")
            continue
        mesh = (f"{r['mesh_dist_mean_mm']:.3f} / {r['mesh_dist_p99_mm']:.3f}" if "mesh_dist_mean_mm" in r else "–")
        if "mesh_dist_surface_mean_mm" in r:
            mesh += (f" (without the {100 * r['hole_closing_fraction']:.1f} % spanning holes: "
                     f"{r['mesh_dist_surface_mean_mm']:.3f} / {r['mesh_dist_surface_p99_mm']:.3f})")
        sdfm = (f"{r['sdf_on_mesh_mean_mm']:.3f} / {r['sdf_on_mesh_p99_mm']:.3f}"
                if "sdf_on_mesh_mean_mm" in r else "–")
        sp = "/".join("–" if r.get(k) is None else f"{100 * r[k]:.1f}%" for k in
                      ("spacing_5pct_all", "spacing_5pct_shell", "spacing_5pct_infill"))
        ratio = r["wp_per_cpu_s"] / base["floor_wp_per_cpu_s"] if base else float("nan")
        print(f"| {r['label']} | {r['waypoints']:,} ({r['shell']:,} shell) | {r['wall_s']:.1f} | {r['cpu_s']:.1f} | "
              f"{r['wp_per_s']:,.0f} | {r['wp_per_cpu_s']:,.0f} | {ratio:.2f} | {r['peak_rss_mb']:.0f} | "
              f"{mesh} | {sdfm} | "
              f"{sp} | {r['height_mm'][0]:.2f}–{r['height_mm'][4]:.2f} |")
    main_run = next((r for r in results if "defaults" in r["label"] and "error" not in r and "exact" not in r["label"]
                     and "mesh_dist_surface_mean_mm" in r), None)
    if main_run:
        rec.headline(f"{main_run['label']}: waypoints", main_run["waypoints"])
        rec.headline(f"{main_run['label']}: throughput", round(main_run["wp_per_s"]), "waypoints/s",
                     ">= 100,000 waypoints/s")
        rec.headline(f"{main_run['label']}: shell waypoints to the input mesh, mean / p99",
                     f"{main_run['mesh_dist_surface_mean_mm']:.4f} / {main_run['mesh_dist_surface_p99_mm']:.4f}", "mm")
    rec.write({"runs": results, "floor": base})
    return 0


if __name__ == "__main__":
    sys.exit(main())
