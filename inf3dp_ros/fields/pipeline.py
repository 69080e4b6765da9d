"""The fields stage end to end: load the part, train φ, g and ψ_k, measure, save, draw.

    from inf3dp_ros.fields.config import preset
    from inf3dp_ros.fields.pipeline import run_fields
    plan = run_fields("examples/models/cow.obj", "out/cow", preset("cpu", height_mm=80, up="y"))
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from ..device import pick_device
from ..errors import InputError
from ..geometry.part import Part, PartConfig, load_part
from ..plan import PART_MESH_FILE, Plan, atomic_savez
from ..progress import Progress
from ..validation import check_output_dir
from . import pictures
from .config import FieldsConfig
from .guidance import GuidanceData, guidance_metrics, train_guidance
from .infill import train_infill
from .io import save_field
from .sdf import evaluate, exact_signed_distance, train_sdf


def sample_interior(sdf_field, n: int, rng: np.random.Generator, max_rounds: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """``n`` uniform points of the cube with φ < 0, and their φ."""
    pts, phis = [], []
    have = 0
    for _ in range(max_rounds):
        q = rng.uniform(-1, 1, size=(max(4 * n, 50_000), 3))
        phi = evaluate(sdf_field, q)
        keep = phi < 0
        pts.append(q[keep])
        phis.append(phi[keep])
        have += int(keep.sum())
        if have >= n:
            break
    if have == 0:
        raise InputError("the trained SDF has no interior (φ < 0 nowhere): the input is not a solid")
    p, f = np.concatenate(pts)[:n], np.concatenate(phis)[:n]
    return p, f


def sdf_metrics(part: Part, sdf_field, rng: np.random.Generator, grid_res: int = 64) -> dict:
    """Fit error in mm: mean / p99 |φ| on the input surface, and there the cosine between ∇φ and the mesh's
    face normal and |∇φ| (1 for an exact SDF); sign agreement with the winding-number sign on a
    grid (mesh inputs, points farther than 1 mm from the surface)."""
    s = part.transform.scale_mm
    m: dict = {}
    if part.is_mesh:
        sp, sn = part.sample_surface(50_000, rng)
        phi, g = evaluate(sdf_field, sp, grad=True)
        e = np.abs(phi) * s
        gn = np.linalg.norm(g, axis=1)
        cos = np.einsum("ij,ij->i", g, sn) / np.maximum(gn, 1e-12)
        m.update(surface_error_mean_mm=float(e.mean()), surface_error_p99_mm=float(np.percentile(e, 99)),
                 surface_error_max_mm=float(e.max()), normal_cos_mean=float(cos.mean()),
                 normal_cos_p1=float(np.percentile(cos, 1)), grad_norm_p1=float(np.percentile(gn, 1)),
                 grad_norm_p99=float(np.percentile(gn, 99)))
        ax = np.linspace(-1, 1, grid_res)
        G = np.stack(np.meshgrid(ax, ax, ax, indexing="ij"), -1).reshape(-1, 3)
        d = exact_signed_distance(part.vertices_n(), part.faces, G)
        far = np.abs(d) * s > 1.0
        phi = evaluate(sdf_field, G)
        m.update(sign_agreement=float(np.mean(np.sign(phi[far]) == np.sign(d[far]))),
                 sign_grid_points=int(far.sum()), sign_grid_res=grid_res)
    else:
        e = np.abs(evaluate(sdf_field, part.transform.to_normalized(part.points_mm))) * s
        m.update(input_points_distance_mean_mm=float(e.mean()),
                 input_points_distance_p99_mm=float(np.percentile(e, 99)),
                 input_points_distance_max_mm=float(e.max()))
    return m


def sdf_warnings(m: dict) -> list[str]:
    """What a user should know about the SDF's fit (from :func:`sdf_metrics`): a sign that disagrees with the
    input away from the surface (spurious surfaces or bubbles: too few training steps for the part)."""
    out = []
    if "sign_agreement" in m and m["sign_agreement"] < 0.999:
        out.append(f"the SDF's sign disagrees with the input at {100 * (1 - m['sign_agreement']):.2f} % of the grid "
                   "points more than 1 mm from the surface (spurious surfaces or bubbles): train the SDF longer "
                   "(--sdf-steps)")
    return out


def record_pose(plan: Plan, part: Part, pictures: bool = True) -> list[str]:
    """A searched pose (``up = auto``) into ``plan.json`` (``pose``: every candidate's score, the chosen one and
    its rotation) and ``pose_ranking.png``; returns the files written."""
    if part.pose is None:
        return []
    from ..geometry.pose import pose_picture

    plan.meta["pose"] = part.pose.to_dict()
    plan.save()
    if not pictures:
        return []
    pose_picture(plan.path("pose_ranking.png"), part.pose)
    return ["pose_ranking.png"]


def run_fields(model: str | Path, out_dir: str | Path, cfg: FieldsConfig | None = None,
               progress: Progress | None = None, overwrite: bool = False) -> Plan:
    """Train every field of ``model`` into the plan directory ``out_dir``; returns the :class:`Plan`.

    ``out_dir`` must be new, empty or an existing plan (whose fields are replaced); a directory holding
    other files only with ``overwrite`` (the plan's files are then written among them). Options and the
    directory are checked before anything is written (:class:`InputError`)."""
    cfg = cfg or FieldsConfig()
    progress = progress or Progress()
    cfg.validate()
    pose = replace(cfg.pose, support_free_angle_deg=cfg.guidance.support_free_angle_deg)
    part = load_part(model, PartConfig(height_mm=cfg.height_mm, up=cfg.up, rotation=tuple(cfg.rotation) or None,
                                       pose=pose))
    check_output_dir(out_dir, allow_other=overwrite, what="plan directory")
    device = pick_device(cfg.device)
    rng = np.random.default_rng(cfg.seed)
    timings: dict[str, float] = {}
    plan = Plan.create(out_dir, source=str(Path(model).resolve()), transform=part.transform,
                       height_mm=cfg.height_mm, input_kind=part.kind)
    fdir = plan.path("fields")
    fdir.mkdir(exist_ok=True)
    tf = part.transform
    files = record_pose(plan, part, cfg.pictures)
    if part.is_mesh:  # the input surface in the part frame: later stages need no source file
        atomic_savez(plan.path(PART_MESH_FILE), vertices_mm=part.vertices_mm.astype(np.float64),
                     faces=part.faces.astype(np.int64))

    t = time.perf_counter()
    sdf_field, sdf_hist = train_sdf(part, cfg.sdf if part.is_mesh else cfg.sdf_scan, device, cfg.seed, progress)
    timings["sdf"] = time.perf_counter() - t
    save_field(fdir / "sdf.pt", sdf_field, kind="sdf")
    t = time.perf_counter()
    metrics = {"sdf": sdf_metrics(part, sdf_field, rng), "input_repairs": list(part.notes)}
    warnings = sdf_warnings(metrics["sdf"])
    if warnings:
        metrics["warnings"] = warnings
    if part.pose is not None:
        c = part.pose.chosen
        metrics["pose"] = {"up": list(c.up), "turn_deg": c.turn_deg, "score": c.score,
                           "candidates": len(part.pose.candidates), "search_cpu_s": part.pose.seconds}
    timings["sdf_metrics"] = time.perf_counter() - t

    t = time.perf_counter()
    gc = cfg.guidance
    surf, _ = part.sample_surface(gc.surface_points, rng)
    interior, phi_int = sample_interior(sdf_field, max(gc.interior_points, cfg.infill.interior_points), rng)
    base_z_n = (gc.base_height_mm - tf.center_mm[2]) / tf.scale_mm
    gdata = GuidanceData.build(sdf_field, surf, interior[: gc.interior_points], base_z_n, device,
                               grow_res=gc.grow_grid_res if gc.w_grow > 0 else 0, fd_eps=gc.fd_eps, seed=cfg.seed)
    timings["guidance_data"] = time.perf_counter() - t
    t = time.perf_counter()
    g_field, g_hist = train_guidance(sdf_field, gdata, gc, device, cfg.seed, progress)
    timings["guidance"] = time.perf_counter() - t
    metrics["guidance"] = guidance_metrics(g_field, gdata, gc)
    save_field(fdir / "guidance.pt", g_field, kind="guidance",
               extra={"g_min": metrics["guidance"]["g_min"], "g_max": metrics["guidance"]["g_max"]})

    histories = {"sdf": sdf_hist}
    for k in ("height", "warmup", "stage1", "stage2"):
        histories[f"guidance {k}"] = {n.split("/", 1)[1]: v for n, v in g_hist.items() if n.startswith(k + "/")}

    files += ["fields/sdf.pt", "fields/guidance.pt"] + ([PART_MESH_FILE] if part.is_mesh else [])
    if cfg.infill.pattern != "none":
        t = time.perf_counter()
        it = torch.as_tensor(interior, dtype=torch.float32, device=device)
        pt = torch.as_tensor(phi_int, dtype=torch.float32, device=device)
        psis, i_hist, i_metrics = train_infill(
            g_field, it, pt, cfg.infill, device, cfg.seed, progress,
            sin_alpha=math.sin(math.radians(gc.support_free_angle_deg)), k_sf=gc.k_sf)
        timings["infill"] = time.perf_counter() - t
        for k, (psi, h) in enumerate(zip(psis, i_hist)):
            save_field(fdir / f"infill_{k}.pt", psi, kind="infill",
                       extra={"beta_deg": cfg.infill.betas()[k], "rho": cfg.infill.rho, "density": cfg.infill.density})
            files.append(f"fields/infill_{k}.pt")
            histories[f"infill {k}"] = h
        metrics["infill"] = i_metrics

    if cfg.pictures:
        t = time.perf_counter()
        ev = lambda p: evaluate(sdf_field, tf.to_normalized(p)) * tf.scale_mm  # noqa: E731
        pictures.sdf_slices(plan.path("sdf_slices.png"), ev, tf, part.bounds_mm())
        gvals = evaluate(g_field, gdata.surf.cpu().numpy())
        pictures.guidance_surface(plan.path("guidance_surface.png"), tf.to_mm(gdata.surf.cpu().numpy()), gvals)
        _, gr = g_field.value_and_grad(gdata.surf)
        cosn = (torch.nn.functional.normalize(gr, dim=-1) * gdata.n).sum(-1).abs().clamp(0, 1)
        ang = np.degrees(np.arccos(cosn.cpu().numpy()))
        pictures.support_free_histogram(plan.path("support_free_hist.png"), ang, gc.support_free_angle_deg)
        pictures.training_curves(plan.path("training_curves.png"), histories)
        files += ["sdf_slices.png", "guidance_surface.png", "support_free_hist.png", "training_curves.png"]
        timings["pictures"] = time.perf_counter() - t

    metrics["loss_final"] = {name: {k: v[-1] for k, v in h.items() if v and not k.startswith("_")}
                             for name, h in histories.items()}
    timings["total"] = sum(v for k, v in timings.items())
    rotation = list(tf.source_to_part_rotation)  # the pose used, so that the part can be loaded again alike
    plan.record_stage("fields", config={**asdict(cfg), "device": str(device), "rotation": rotation},
                      metrics=metrics, timings=timings,
                      files=files)
    return plan
