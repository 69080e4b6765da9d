"""Robot-stage benchmark: IK throughput (1M-pose synthetic path), and the trajectory stage on the bunny.

Usage::

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/robot_bench.py [--poses 1000000] [--plan DIR] [--speed 20]

``--plan DIR``: a real plan directory (waypoints.npz + motion.npz, e.g. the bunny after `inf3dp motion`); it is
copied to a temporary folder first. Without it, a *bunny proxy* is built here: the Stanford bunny
(examples/models/stanford-bunny.obj, 80 mm tall) sliced into 1 mm planar layers, contours resampled every
1 mm, the tool tilted towards the outward surface normal by up to 30 degrees (a multi-axis-like orientation
field), tool +x kept as level as possible.

Figures printed: IK solves/s for the vectorised closed form (8 branches), with the batched DLS polish, the
whole path solver (branch choice, unwrap, limits, margins), and the Pinocchio warm-started DLS baseline
measured in the same run (ratio); then the trajectory metrics against the issue's targets.
The figures go to ``benchmarks/results/robot.json``/``.md``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from inf3dp_ros.robot.description import get_robot  # noqa: E402
from inf3dp_ros.robot.ik import Placement, flange_targets, rot_to_quat, solve_path  # noqa: E402
from inf3dp_ros.robot.kinematics import dls_polish, ik_closed_form  # noqa: E402


def synthetic_poses(n: int) -> tuple[np.ndarray, np.ndarray]:
    """A tilted helix-like print path with n poses (0.1 mm spacing)."""
    t = np.linspace(0, n * 0.1 / 40.0, n)
    r = 40.0 + 10.0 * np.sin(0.05 * t)
    pos = np.stack([r * np.cos(t), r * np.sin(t), 1.0 + 80.0 * (t / t[-1])], 1)
    a = np.radians(25.0) * np.sin(0.3 * t)
    z = np.stack([np.sin(a) * np.cos(t), np.sin(a) * np.sin(t), np.cos(a)], 1)
    x = np.array([1.0, 0, 0]) - z[:, :1] * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    R = np.stack([x, np.cross(z, x), z], axis=2)
    return pos, rot_to_quat(R)


class _Clock:
    """Wall and CPU time of a block (the machine is shared: CPU time is this process's own work)."""

    def __enter__(self):
        self.w, self.c = time.perf_counter(), time.process_time()
        return self

    def __exit__(self, *a):
        self.wall, self.cpu = time.perf_counter() - self.w, time.process_time() - self.c


def bench_ik(n: int) -> dict:
    spec = get_robot("ur5e")
    pos, quat = synthetic_poses(n)
    T = flange_targets(pos, quat, Placement().matrix())
    chunk = 100_000
    with _Clock() as c_cf:
        for s in range(0, n, chunk):
            ik_closed_form(spec, T[s:s + chunk])
    # closed form + one batched DLS Newton step on every pose (forced: tolerance 0)
    m = min(n, 200_000)
    with _Clock() as c_pol:
        for s in range(0, m, chunk):
            Q, V = ik_closed_form(spec, T[s:s + chunk])
            ok = V[:, 5]
            dls_polish(spec, Q[:, 5][ok], T[s:s + chunk][ok], iters=1, tol_pos=0.0, tol_rot=0.0)
    # the whole path solver: 8 branches, choice, unwrap, limits, margins, residual check
    with _Clock() as c_path:
        res = solve_path(spec, T[:m])
    # Pinocchio warm-started DLS (the baseline), on a slice of the same path
    from inf3dp_ros.robot.model import PinocchioIK

    k = 3000
    pik = PinocchioIK("ur5e")
    with _Clock() as c_pin:
        Qp, okp, its = pik.solve_path(T[:k], res.q[0])
    agree = float(np.abs(Qp - res.q[:k]).max())
    f = n / m
    return {
        "poses": n,
        "closed_form_solves_per_s_wall": n / c_cf.wall,
        "closed_form_solves_per_cpu_s": n / c_cf.cpu,
        "closed_form_plus_dls_step_per_cpu_s": m / c_pol.cpu,
        "path_solver_per_s_wall": m / c_path.wall,
        "path_solver_per_cpu_s": m / c_path.cpu,
        "pinocchio_dls_warm_per_cpu_s": k / c_pin.cpu,
        "speedup_path_solver_vs_pinocchio_cpu": (c_pin.cpu / k) / (c_path.cpu / m),
        "extrapolated_1M_path_solver_cpu_s": c_path.cpu * f * (1e6 / n),
        "pinocchio_converged": float(okp.mean()),
        "pinocchio_mean_iters": float(its.mean()),
        "pinocchio_vs_closed_form_max_dq_rad": agree,
        "path_reachable": res.reachable_fraction,
        "path_max_joint_step_rad": float(res.step.max()),
    }


def bunny_proxy(root: Path, layer_mm: float = 1.0, spacing_mm: float = 1.0, height_mm: float = 80.0,
                max_tilt_deg: float = 30.0, smooth_mm: int = 41):
    import trimesh

    from inf3dp_ros.geometry.part import PartConfig, load_part
    from inf3dp_ros.robot.synthetic import _waypoints, write_plan

    part = load_part(ROOT / "examples/models/stanford-bunny.obj", PartConfig(height_mm=height_mm, up="y"))
    mesh = trimesh.Trimesh(part.vertices_mm, part.faces, process=True)
    zs = np.arange(layer_mm, mesh.bounds[1, 2] - 0.2, layer_mm)
    pos, dirs, tans, tb, layer, curve = [], [], [], [], [], []
    c = 0
    for k, z in enumerate(zs):
        sec = mesh.section(plane_origin=[0, 0, z], plane_normal=[0, 0, 1.0])
        if sec is None:
            continue
        for ent in sec.discrete:
            P = np.asarray(ent)[:, :3]
            if len(P) < 4:
                continue
            seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
            s = np.r_[0, np.cumsum(seg)]
            if s[-1] < 5.0:
                continue
            m = max(4, int(np.ceil(s[-1] / spacing_mm)) + 1)
            u = np.linspace(0, s[-1], m)
            Q = np.stack([np.interp(u, s, P[:, i]) for i in range(3)], 1)
            Q[:, 2] = z
            # outward horizontal normal of the contour; tilt the tool towards it (multi-axis-like)
            t = np.gradient(Q, axis=0)
            t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
            nrm = np.cross(t, [0, 0, 1.0])
            ctr = Q.mean(0)
            flip = ((Q - ctr) * nrm).sum(1) < 0
            nrm[flip] *= -1
            # a smooth orientation field: average the normal over +-smooth_mm/2 along the contour (closed curve)
            from scipy.ndimage import uniform_filter1d

            nrm = uniform_filter1d(nrm, size=min(smooth_mm, len(nrm)), axis=0, mode="wrap")
            nrm[:, 2] = 0.0
            nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-9)
            frac = min(1.0, k / max(len(zs) - 1, 1))
            tilt = np.radians(max_tilt_deg) * np.sin(np.pi * frac)  # tilted most in the middle of the part
            d = np.cos(tilt) * np.array([0, 0, 1.0]) + np.sin(tilt) * nrm
            pos.append(Q)
            dirs.append(d)
            tans.append(t)
            f = np.zeros(m, bool)
            f[0] = True
            tb.append(f)
            layer.append(np.full(m, k))
            curve.append(np.full(m, c))
            c += 1
    tbv = np.concatenate(tb)
    tbv[0] = False
    wp = _waypoints(np.concatenate(pos), np.concatenate(dirs), np.concatenate(tans), tbv, np.concatenate(layer),
                    np.concatenate(curve), 1.2, layer_mm * 0.8)
    return write_plan(root, wp, xaxis="fixed")


def bench_trajectory(plan_dir: str | None, speed: float, smooth_mm: int = 41, limit_mode: str = "zones",
                     corner_step_mm: float = 0.25) -> dict:
    from inf3dp_ros.plan import Plan
    from inf3dp_ros.robot.pipeline import TrajectoryConfig, run_trajectory

    tmp = Path(tempfile.mkdtemp(prefix="robot_bench_"))
    if plan_dir:
        shutil.copytree(plan_dir, tmp / "plan")
        plan = Plan.load(tmp / "plan")
        source = str(plan_dir)
    else:
        t0 = time.perf_counter()
        plan = bunny_proxy(tmp / "plan", smooth_mm=smooth_mm)
        source = f"bunny proxy (built in {time.perf_counter() - t0:.1f} s)"
    t0, c0 = time.perf_counter(), time.process_time()
    m = run_trajectory(plan, TrajectoryConfig(speed_mm_s=speed, limit_mode=limit_mode,
                                              corner_knot_step_mm=corner_step_mm))
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    keys = ["waypoints", "extrusion_runs", "slowed_runs_by_limit", "min_run_speed_mm_s",
            "nozzle_speed_dev_max_unslowed_runs", "nozzle_speed_dev_vs_run_max", "placement", "placement_default_ok",
            "branch", "reachable_fraction",
            "unreachable_reasons", "max_joint_step_rad", "min_wrist_margin", "peak_qd", "peak_qdd", "peak_qddd",
            "limit_qd", "limit_qdd", "limit_qddd", "limits_ok", "nozzle_speed_dev_max", "slowed_length_fraction",
            "nozzle_speed_dev_at_command_max", "nozzle_speed_dev_at_command_p99", "ramp_time_fraction",
            "below_command_length_fraction", "speed_zones", "speed_zone_length_fraction", "zone_fallback_runs",
            "inserted_knots",
            "volume_rel_err", "print_duration_s", "extruding_time_s", "travel_time_s", "min_clearance_mm",
            "colliding_waypoints", "colliding_bodies", "travel_colliding_samples", "head_extra_links",
            "pinocchio_max_tip_err_mm", "ok"]
    out = {"source": source, "limit_mode": limit_mode, "corner_step_mm": corner_step_mm, "plan_copy": str(tmp / "plan"),
           "wall_s": wall, "cpu_s": cpu,
           "timings_s": plan.stage("trajectory")["timings_s"]}
    out.update({k: m.get(k) for k in keys})
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=1_000_000)
    ap.add_argument("--plan", default=None, help="plan directory to time (default: the bunny proxy)")
    ap.add_argument("--speed", type=float, default=20.0)
    ap.add_argument("--smooth", type=int, default=41,
                    help="bunny proxy: window (samples, 1 mm each) smoothing the tool tilt along each contour")
    ap.add_argument("--limit-mode", default="zones", choices=["zones", "slow", "toppra"])
    ap.add_argument("--corner-step", type=float, default=0.25,
                    help="knot spacing (mm) next to sharp path corners (TrajectoryConfig.corner_knot_step_mm)")
    ap.add_argument("--skip-ik", action="store_true")
    ap.add_argument("--skip-trajectory", action="store_true")
    a = ap.parse_args()
    from results import Recorder

    rec = Recorder("robot")
    res = {}
    if not a.skip_ik:
        res["ik"] = bench_ik(a.poses)
        print(json.dumps({"ik": res["ik"]}, indent=2), flush=True)
    if not a.skip_trajectory:
        res["trajectory"] = bench_trajectory(a.plan, a.speed, a.smooth, a.limit_mode, a.corner_step)
        print(json.dumps({"trajectory": res["trajectory"]}, indent=2, default=str), flush=True)
    _headlines(rec, res)
    rec.write(res)
    return 0


def _headlines(rec, res: dict) -> None:
    ik = res.get("ik")
    if ik:
        m = min(ik["poses"], 200_000)
        rec.headline(f"IK path solver (first {m:,} poses of the {ik['poses']:,}-pose path)",
                     round(ik["path_solver_per_cpu_s"]), "solves/CPU-s", ">= 200,000")
        rec.headline("IK: path solver against Pinocchio's warm-started DLS (same run)",
                     round(ik["speedup_path_solver_vs_pinocchio_cpu"], 1), "x")
    tr = res.get("trajectory")
    if tr:
        src = "the bunny proxy" if str(tr["source"]).startswith("bunny proxy") else Path(str(tr["source"])).name
        rec.headline(f"trajectory stage on {src}: wall time", round(tr["wall_s"], 1), "s")
        rec.headline(f"trajectory stage on {src}: ok / reachable",
                     f"{tr['ok']} / {100 * tr['reachable_fraction']:.2f} %")
        rec.headline(f"trajectory stage on {src}: nozzle speed at the command, worst deviation",
                     round(100 * tr["nozzle_speed_dev_at_command_max"], 2), "%")


if __name__ == "__main__":
    sys.exit(main())
