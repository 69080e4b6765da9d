"""Waypoints from field intersections (paper §5.2), on fields given directly.

Shell curves  L_u  = {g = u, φ = 0};  infill curves  L_uv = {g = u, ψ = v, φ < -inset}.

1. Grid candidates: marching cubes of φ (shell) or of g = u (infill layer), the second field at the
   mesh vertices, marching triangles per iso-value, chaining into oriented polylines.
2. Projection (augmented Lagrangian, :mod:`.project`) of every candidate onto both constraints; ends
   of clipped infill lines onto the clip surface as well (three constraints).
3. Arc-length resampling at Δl and re-projection, repeated until every curve is uniformly spaced.
4. Ordering (:mod:`.order`), per-waypoint direction ∇g/‖∇g‖, normal, bead height Δu/‖∇g‖ and width.

Everything but the ordering is vectorised; the field evaluations run in torch batches (CPU or CUDA). On the
CPU the shell and infill groups of step 2-3 are refined in parallel threads (:func:`_refine_groups`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from dataclasses import field as dc_field

import numpy as np
import torch

from ..errors import InputError
from ..plan import PartTransform
from .adaptive import (
    Lattice,
    dilate_cells,
    lattice_index_range,
    level_usage,
    make_lattice,
    waypoint_exponents,
)
from .config import ToolpathConfig
from .grid import (
    Grid,
    Polylines,
    chain_segments,
    contour_segments,
    eval_values,
    eval_values_grads,
    marching_cubes,
    prepare_field,
)
from .order import order_curves
from .project import project
from .resample import resample, spacings
from .snap import SnapResult, snap_to_mesh

COARSE_RES = 48
FLOAT32_TOL_FLOOR = 3e-6  # normalised; 0.25 µm on a 150 mm part


@dataclass
class Toolpath:
    """Ordered waypoints (part frame, mm) and what was measured while making them."""

    position: np.ndarray  # (N, 3) mm
    direction: np.ndarray  # (N, 3) unit ∇g/‖∇g‖
    normal: np.ndarray  # (N, 3) unit ∇φ/‖∇φ‖ (outward surface normal on the shell)
    tangent: np.ndarray  # (N, 3) unit curve tangent in print order
    kind: np.ndarray  # (N,) 0 shell, 1 infill
    layer: np.ndarray  # (N,) layer index (increasing g)
    curve: np.ndarray  # (N,) curve index in print order
    width: np.ndarray  # (N,) bead width mm
    height: np.ndarray  # (N,) bead height mm
    travel_before: np.ndarray  # (N,) bool: extrusion off between the previous row and this one
    g: np.ndarray  # (N,) guidance value
    residual: np.ndarray  # (N,) projection residual (normalised)
    levels: np.ndarray  # (L,) iso-value of each layer
    singular_points: np.ndarray  # (S, 3) mm: centres of singular clusters on the shell
    metrics: dict = dc_field(default_factory=dict)
    timings: dict = dc_field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.position)

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays stored in ``waypoints.npz``."""
        return {k: getattr(self, k) for k in ("position", "direction", "normal", "tangent", "kind", "layer",
                                             "curve", "width", "height", "travel_before", "g", "residual",
                                             "levels", "singular_points")}


@dataclass
class _Group:
    """Curves to refine against one set of constraints."""

    polys: Polylines
    kind: int
    fields2: list  # [g, second]
    targets: np.ndarray  # (C, 2) per curve
    field3: object | None = None  # clip field (φ) for clipped ends
    target3: float = 0.0
    level: np.ndarray | None = None  # (C,) layer index
    dv: np.ndarray | None = None  # (C,) infill line step in ψ (for the width)
    # filled by refinement
    grads: np.ndarray | None = None  # (M, 2, 3)
    residual: np.ndarray | None = None


def _progress_stage(progress, name, total):
    if progress is not None:
        progress.stage(name, total)


def _progress_update(progress, n=1, **info):
    if progress is not None:
        progress.update(n, **info)


def generate_toolpath(sdf, guidance, infills: list | None, transform: PartTransform, cfg: ToolpathConfig,
                      progress=None, levels: np.ndarray | None = None, mesh=None) -> Toolpath:
    """Shell (and infill) waypoints for the fields ``sdf`` (φ), ``guidance`` (g) and ``infills`` (ψ_k),
    all :class:`~inf3dp_ros.fields.siren.ScalarField` modules in normalised coordinates.

    ``mesh`` (a :class:`~inf3dp_ros.toolpath.snap.MeshSurface` of the input, part frame, mm): with
    ``cfg.snap_to_mesh`` the shell waypoints are moved onto it, staying on their layer.

    ``levels`` overrides the iso-values of g (otherwise chosen from ``cfg.layer_height_mm``).
    Raises :class:`InputError` for unusable fields/options or when the estimated waypoint count is
    above ``cfg.max_waypoints``.
    """
    from ..device import pick_device

    cfg.validate()
    T: dict[str, float] = {}
    t_all = time.perf_counter()
    dev = pick_device(None if cfg.device == "auto" else cfg.device)
    prec = cfg.precision
    if prec == "auto":
        nets = [f for f in [sdf, guidance, *(infills or [])] if any(True for _ in f.parameters())]
        prec = "float32" if nets else "float64"
    dtype = torch.float64 if prec == "float64" else torch.float32
    scale = float(transform.scale_mm)
    bs = int(cfg.batch_size)
    phi = prepare_field(sdf, dtype, dev)
    gf = prepare_field(guidance, dtype, dev)
    use_infill = bool(cfg.infill and infills)
    psis = [prepare_field(p, dtype, dev) for p in (infills or [])] if use_infill else []
    spacing_n = cfg.spacing_mm / scale
    inset_n = cfg.infill_inset / scale
    min_len_n = cfg.min_curve_mm / scale
    # float32 network outputs carry ~1e-6 rounding noise: a tighter tolerance only burns iterations
    tol = max(cfg.tolerance, FLOAT32_TOL_FLOOR) if dtype == torch.float32 else cfg.tolerance
    proj_kw = dict(dtype=dtype, device=dev, tol=tol, max_iter=cfg.max_projection_iters,
                   rho=cfg.penalty, batch=bs, progress=progress)

    # ---- 1. coarse grid: bounds and the up-front size estimate ------------------------------------
    t0 = time.perf_counter()
    _progress_stage(progress, "toolpath: grid", 4)
    coarse = Grid(np.full(3, -1.0), 2.0 / (COARSE_RES - 1), (COARSE_RES,) * 3)
    phc = coarse.sample(phi, dtype, dev, bs, progress)
    if not np.isfinite(phc).all():
        raise InputError("the SDF field returns NaN/inf values")
    if not (phc < 0).any():
        raise InputError("the SDF has no interior inside the normalised cube: nothing to print")
    if not (phc > 0).any():
        raise InputError("the SDF is negative everywhere in the normalised cube: no surface")
    near = phc < 2 * coarse.h * math.sqrt(3)
    ii = np.argwhere(near)
    h = 2.0 / int(cfg.grid_resolution)
    lo = np.maximum(coarse.lo + coarse.h * ii.min(0) - 2 * h, -1.0 - 2 * h)
    hi = np.minimum(coarse.lo + coarse.h * ii.max(0) + 2 * h, 1.0 + 2 * h)
    shape = tuple(int(v) for v in np.ceil((hi - lo) / h).astype(int) + 1)
    grid = Grid(lo, h, shape)
    # estimate: shell ≈ area / (layer height · Δl), infill ≈ volume / (layer · line distance · Δl)
    cv, cf = marching_cubes(phc, 0.0, coarse)
    area_mm2 = 0.5 * np.linalg.norm(np.cross(cv[cf[:, 1]] - cv[cf[:, 0]], cv[cf[:, 2]] - cv[cf[:, 0]]),
                                    axis=1).sum() * scale ** 2 if len(cf) else 0.0
    vol_mm3 = float((phc < 0).sum()) * (coarse.h * scale) ** 3
    est_shell = area_mm2 / (cfg.layer_height_mm * cfg.spacing_mm)
    est_infill = vol_mm3 / (cfg.layer_height_mm * cfg.infill_spacing * cfg.spacing_mm) if use_infill else 0.0
    if cfg.infill_alternate is False and use_infill:
        est_infill *= len(psis)
    estimate = int(est_shell + est_infill)
    if estimate > cfg.max_waypoints:
        raise InputError(
            f"the toolpath would have about {estimate:,} waypoints ({int(est_shell):,} shell, "
            f"{int(est_infill):,} infill) for spacing {cfg.spacing_mm} mm and layer height "
            f"{cfg.layer_height_mm} mm, more than max_waypoints = {cfg.max_waypoints:,}; "
            "use a larger spacing / layer height or raise the limit")
    _progress_update(progress, 1, estimate=estimate)

    # ---- 2. fine grid and the shell mesh -----------------------------------------------------------
    nlev = max(1, min(3, int(np.round(np.log2(max(1.0, cfg.grid_resolution / 20.0))))))
    phg, n_exact = grid.sample_band(phi, dtype, dev, bs, progress, levels=nlev, band_cells=1.25)
    _progress_update(progress, 1)
    verts, faces = marching_cubes(phg, 0.0, grid)
    if len(faces) == 0:
        raise InputError("marching cubes found no surface of the SDF (is the part smaller than a grid cell?)")
    gv, ggv = eval_values_grads(gf, verts, dtype, dev, bs)
    # the surface normal at the mesh vertices (for the singular test only): area-weighted face
    # normals, which point towards increasing φ (outwards)
    fnrm = np.cross(verts[faces[:, 1]] - verts[faces[:, 0]], verts[faces[:, 2]] - verts[faces[:, 0]])
    gphv = np.zeros_like(verts)
    for j in range(3):
        np.add.at(gphv, faces[:, j], fnrm)
    if not (np.isfinite(gv).all() and np.isfinite(ggv).all()):
        raise InputError("the guidance field returns NaN/inf values on the surface")
    gn = np.linalg.norm(ggv, axis=1)
    gnorm_med = float(np.median(gn))
    if not gnorm_med > 1e-9:
        raise InputError("the guidance field is constant on the surface (‖∇g‖ = 0): no layers")
    if use_infill:
        ires = int(cfg.infill_grid_resolution or max(16, int(cfg.grid_resolution) // 2))
        hi_ = grid.lo + h * (np.array(grid.shape) - 1)
        ih = 2.0 / ires
        igrid = Grid(grid.lo, ih, tuple(int(v) for v in np.ceil((hi_ - grid.lo) / ih).astype(int) + 1))
        ggrid = igrid.sample(gf, dtype, dev, bs, progress)
        iphg = grid.interpolate(phg, igrid.points()).reshape(igrid.shape)
    else:
        ggrid = igrid = iphg = None
    _progress_update(progress, 2)
    T["grid"] = time.perf_counter() - t0

    # ---- 3. iso-values -----------------------------------------------------------------------------
    t0 = time.perf_counter()
    lay = _iso_values(verts, faces, gv, ggv, gphv, gnorm_med, ggrid, iphg, scale, cfg, levels, igrid=igrid)
    du, all_levels = lay.du, lay.levels
    ins_levels, clusters = lay.inserted, lay.clusters
    T["levels"] = time.perf_counter() - t0

    # ---- 4. shell candidates -----------------------------------------------------------------------
    t0 = time.perf_counter()
    _progress_stage(progress, "toolpath: candidates", 1 + (int((~lay.inserted_mask).sum()) if use_infill else 0))
    seg = contour_segments(verts, faces, gv, all_levels, tri_keep=_shell_tri_keep(lay, faces),
                           level_clip=_level_clip(lay, lay.shell_c))
    shell = chain_segments(seg)
    n_shell_cand = shell.count
    shell = shell.select(shell.lengths() >= min_len_n) if shell.count else shell
    dropped_tiny = n_shell_cand - shell.count
    groups = []
    if shell.count:
        groups.append(_Group(shell, 0, [gf, phi], np.column_stack([all_levels[shell.level],
                                                                    np.zeros(shell.count)]),
                             level=shell.level.copy()))
    _progress_update(progress, 1, shell_curves=shell.count)

    # ---- 5. infill candidates ----------------------------------------------------------------------
    n_infill_cand = 0
    if use_infill:
        inf_groups, n_infill_cand = _infill_candidates(psis, gf, phi, grid, phg, igrid, ggrid, iphg, lay, cfg, scale,
                                                       inset_n, min_len_n, dict(dtype=dtype, device=dev, batch=bs),
                                                       progress)
        groups += inf_groups
    T["candidates"] = time.perf_counter() - t0

    # ---- 6. projection + resampling, the shell's snap onto the input mesh, ∇φ at the infill points ------
    t0 = time.perf_counter()
    total_cand = sum(g.polys.offsets[-1] for g in groups)
    _progress_stage(progress, "toolpath: projection", max(1, len(groups)))
    snap_mesh = mesh if (mesh is not None and cfg.snap_to_mesh) else None
    ev = dict(dtype=dtype, device=dev, batch=bs)
    outs = _refine_groups(groups, spacing_n, min_len_n, cfg, proj_kw, snap_mesh, gf, phi, transform, tol, ev,
                          progress)
    stats = {"rounds": max([o.stats["rounds"] for o in outs], default=0),
             "dropped_unprojectable": sum(o.stats["dropped_unprojectable"] for o in outs),
             "dropped_short": sum(o.stats["dropped_short"] for o in outs),
             "iters": [it for o in outs for it in o.stats["iters"]],
             "projected": sum(o.stats.get("projected", 0) for o in outs),
             "preprojected": sum(o.stats.get("preprojected", 0) for o in outs)}
    snap_stats = next((o.snap for o in outs if o.snap is not None), None)
    keep_g = [i for i, g in enumerate(groups) if g.polys.count]
    clip_grads = [outs[i].clip_grads for i in keep_g]
    groups = [groups[i] for i in keep_g]
    T["projection"] = time.perf_counter() - t0
    if snap_mesh is not None:
        T["snap"] = sum(o.snap_s for o in outs)  # CPU-parallel with the projection of the other groups

    # ---- 7. order and per-waypoint attributes -------------------------------------------------------
    t0 = time.perf_counter()
    _progress_stage(progress, "toolpath: order", 1)
    if not groups:
        raise InputError("the fields give no toolpath: no iso-curve of g on the part is longer than "
                         f"min_curve_mm = {cfg.min_curve_mm} mm")
    P = np.concatenate([g.polys.points for g in groups])
    offs = [np.zeros(1, np.int64)]
    base = 0
    for g in groups:
        offs.append(g.polys.offsets[1:] + base)
        base += g.polys.offsets[-1]
    offsets = np.concatenate(offs)
    closed = np.concatenate([g.polys.closed for g in groups])
    clevel = np.concatenate([g.level for g in groups])
    ckind = np.concatenate([np.full(g.polys.count, g.kind) for g in groups])
    cdv = np.concatenate([g.dv if g.dv is not None else np.zeros(g.polys.count) for g in groups])
    G = np.concatenate([g.grads for g in groups])  # (M, 2, 3)
    R = np.concatenate([g.residual for g in groups])
    if len(P) > cfg.max_waypoints:
        raise InputError(f"the toolpath has {len(P):,} waypoints, more than max_waypoints = "
                         f"{cfg.max_waypoints:,} (the estimate was {estimate:,})")
    index, coffs, csrc = order_curves(P, offsets, closed, clevel, ckind, progress)
    N = len(index)
    ccount = np.diff(coffs)
    curve = np.repeat(np.arange(len(csrc)), ccount)
    src_curve = csrc[curve]
    pos_n = P[index]
    kind = ckind[src_curve].astype(np.int8)
    layer = clevel[src_curve].astype(np.int32)
    dgrad = G[index, 0]
    gnorm = np.linalg.norm(dgrad, axis=1)
    direction = dgrad / np.maximum(gnorm, 1e-12)[:, None]
    normal = np.empty((N, 3))
    sh = kind == 0
    normal[sh] = G[index[sh], 1]
    if (~sh).any():
        GP = np.concatenate([c if c is not None else np.zeros((g.polys.offsets[-1], 3))
                             for c, g in zip(clip_grads, groups)])
        normal[~sh] = GP[index[~sh]]
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    height, step_q = _bead_heights(lay, layer, gnorm, scale)
    width = np.full(N, float(cfg.bead_width_mm))
    if (~sh).any():
        pn = np.linalg.norm(G[index[~sh], 1], axis=1)
        w = cdv[src_curve[~sh]] / np.maximum(pn, 1e-12) * scale  # local distance to the next line
        bw = cfg.bead_width_mm
        if cfg.infill_spacing <= 1.5 * bw:  # solid: fill the gap between neighbouring lines
            width[~sh] = np.clip(w, 0.5 * bw, 2.0 * bw)
        else:  # sparse: nominal width, never overlapping the neighbouring line
            width[~sh] = np.clip(w, 0.5 * bw, bw)
    travel = np.zeros(N, dtype=bool)
    travel[coffs[:-1]] = True
    tangent = _tangents(pos_n, coffs)
    gval = all_levels[layer]
    position = transform.to_mm(pos_n)
    T["order"] = time.perf_counter() - t0
    T["total"] = time.perf_counter() - t_all

    # ---- metrics --------------------------------------------------------------------------------------
    d, cid = spacings(pos_n, coffs, np.zeros(len(csrc), bool))
    d_mm = d * scale
    dev_dl = np.abs(d_mm / cfg.spacing_mm - 1.0)
    cmean = np.bincount(cid, weights=d_mm, minlength=len(csrc)) / np.maximum(np.bincount(cid, minlength=len(csrc)), 1)
    dev_own = np.abs(d_mm / np.maximum(cmean[cid], 1e-12) - 1.0)
    res = R[index]
    its = np.concatenate(stats["iters"]) if stats["iters"] else np.zeros(1)
    n_sh, n_in = int(sh.sum()), int((~sh).sum())
    metrics = {
        "waypoints": int(N), "shell_waypoints": n_sh, "infill_waypoints": n_in,
        "estimated_waypoints": int(estimate),
        "curves": int(len(csrc)), "shell_curves": int((ckind[csrc] == 0).sum()),
        "infill_curves": int((ckind[csrc] == 1).sum()),
        "layers": int(len(np.unique(layer))), "iso_values": int(len(all_levels)),
        "inserted_singular_levels": int(len(ins_levels)), "singular_clusters": int(len(clusters)),
        "layer_step_g": float(du), "grad_g_median_surface": gnorm_med,
        "candidate_points": int(total_cand),
        "shell_candidate_curves": int(n_shell_cand), "infill_candidate_curves": int(n_infill_cand),
        "dropped_tiny_curves": int(dropped_tiny), "dropped_short_after_projection": int(stats["dropped_short"]),
        "dropped_unprojectable_curves": int(stats["dropped_unprojectable"]),
        "resample_rounds": int(stats["rounds"]), "preprojected_candidates": int(stats.get("preprojected", 0)),
        "projected_points": int(stats.get("projected", 0)),
        "projection_iterations_mean": float(its.mean()), "projection_iterations_max": int(its.max()),
        "residual_max_normalised": float(res.max()) if N else 0.0,
        "residual_p99_normalised": float(np.percentile(res, 99)) if N else 0.0,
        "residual_max_mm": float(res.max() * scale) if N else 0.0,
        "spacing_mean_mm": float(d_mm.mean()) if len(d) else 0.0,
        "spacing_within_5pct_of_target": float((dev_dl <= 0.05).mean()) if len(d) else 1.0,
        "spacing_within_1pct_of_curve_uniform": float((dev_own <= 0.01).mean()) if len(d) else 1.0,
        "spacing_max_deviation_of_curve_uniform": float(dev_own.max()) if len(d) else 0.0,
        "height_min_mm": float(height.min()) if N else 0.0, "height_max_mm": float(height.max()) if N else 0.0,
        "height_p1_mm": float(np.percentile(height, 1)) if N else 0.0,
        "height_p99_mm": float(np.percentile(height, 99)) if N else 0.0,
        "height_outside_half_to_double_fraction": float(((height < 0.5 * cfg.layer_height_mm) |
                                                          (height > 2.0 * cfg.layer_height_mm)).mean()) if N else 0.0,
        "width_min_mm": float(width.min()) if N else 0.0, "width_max_mm": float(width.max()) if N else 0.0,
        "travel_moves": int(travel.sum()),
        "grid_shape": list(grid.shape), "grid_cell_mm": float(h * scale),
        "grid_exact_sdf_evaluations": int(n_exact),
        "waypoints_per_s": float(N / max(T["total"], 1e-9)), "precision": prec,
        "projection_tolerance_normalised": float(tol),
        "snapped_to_mesh": int(snap_stats.snapped.sum()) if snap_stats is not None else 0,
        "snap_resampled_curves": int(snap_stats.resampled_curves) if snap_stats is not None else 0,
        "snap_move_mean_mm": float(snap_stats.move_mm[snap_stats.snapped].mean())
        if snap_stats is not None and snap_stats.snapped.any() else 0.0,
        "snap_move_max_mm": float(snap_stats.move_mm.max())
        if snap_stats is not None and len(snap_stats.move_mm) else 0.0,
        "shell_mesh_distance_mean_mm": float(snap_stats.mesh_distance_mm.mean()) if snap_stats is not None else None,
        "shell_mesh_distance_p99_mm": float(np.percentile(snap_stats.mesh_distance_mm, 99))
        if snap_stats is not None and len(snap_stats.mesh_distance_mm) else None,
        **_adaptive_metrics(lay, layer, step_q, height, gnorm, cfg),
    }
    sing_pts = transform.to_mm(np.array([c["center"] for c in clusters])) if clusters else np.zeros((0, 3))
    return Toolpath(position, direction, normal, tangent, kind, layer, curve.astype(np.int32), width, height,
                    travel, gval, res, all_levels, sing_pts, metrics, T)


@dataclass
class Layers:
    """Iso-values of g (step 3 of :func:`generate_toolpath`), sorted, regular and inserted ones together."""

    levels: np.ndarray  # (L,) iso-value of each layer, increasing
    du_of: np.ndarray  # (L,) g step of each layer (the bead height is du / ‖∇g‖; adaptive: see _bead_heights)
    inserted_mask: np.ndarray  # (L,) bool: a local layer added in a singular cap
    cap_of: np.ndarray  # (L,) index into ``caps`` for inserted layers, -1 for regular ones
    regular: np.ndarray  # (K,) the regular iso-values
    du: float  # the regular layers' g step
    inserted: list  # iso-values of the inserted layers
    caps: list  # per inserted layer: the shell-mesh vertex mask of its cap
    clusters: list  # singular clusters of the shell mesh (see _singular_clusters)
    lattice: Lattice | None = None  # adaptive layers: the lattice of the levels (None: regular layers)
    index: np.ndarray | None = None  # (L,) adaptive: lattice index of each level (0 for inserted ones)
    rank: np.ndarray | None = None  # (L,) adaptive: printed where q(x) <= rank (inserted: the largest q)
    partial: np.ndarray | None = None  # (L,) adaptive: the level is skipped on part of the surface or volume
    shell_c: np.ndarray | None = None  # (V,) adaptive: lattice coordinate c at the shell mesh vertices
    infill_c: np.ndarray | None = None  # infill grid shape, adaptive: lattice coordinate c at the infill nodes


def _grid_gradient_norm(values: np.ndarray, h: float) -> np.ndarray:
    """‖∇‖ of grid ``values`` (node spacing ``h``) by central differences."""
    if min(values.shape) < 2:
        return np.ones(values.shape)
    return np.sqrt(sum(gd ** 2 for gd in np.gradient(values, h)))


def _cap_levels(clusters: list, edges: np.ndarray, nverts: int, gv: np.ndarray,
                levels_at) -> tuple[list, list, list]:
    """Local levels in the singular caps (see :func:`_iso_values`). ``levels_at(seed)`` gives the sorted levels
    printed at a shell vertex and their step there. Returns the inserted iso-values, their caps' g
    thickness and the caps' shell-vertex masks."""
    ins_levels, ins_du, ins_caps = [], [], []
    for cl in clusters:
        if cl["type"] not in ("max", "min"):
            continue
        gs = cl["g"]
        lv, step = levels_at(cl["seed"])
        if cl["type"] == "max":
            below = lv[lv < gs]
            if len(below) == 0:
                continue
            top = below.max() + 0.5 * step
            cap = gs - top
            if cap <= 0.25 * step:
                continue
            u_ins = top + 0.5 * cap
        else:
            above = lv[lv > gs]
            if len(above) == 0:
                continue
            bot = above.min() - 0.5 * step
            cap = bot - gs
            if cap <= 0.25 * step:
                continue
            u_ins = bot - 0.5 * cap
        ins_levels.append(u_ins)
        ins_du.append(cap)
        ins_caps.append(_cap_component(edges, nverts, gv, u_ins, cl["seed"], cl["type"] == "max"))
    return ins_levels, ins_du, ins_caps


@dataclass
class _LatticeLevels:
    """The adaptive lattice's levels that are printed somewhere (see :func:`_lattice_levels`)."""

    lattice: Lattice
    index: np.ndarray  # (n,) lattice indices, increasing
    partial: np.ndarray  # (n,) bool: skipped on some element the level crosses
    shell_c: np.ndarray  # (V,) lattice coordinate c at the shell vertices (see Lattice.coordinate)
    infill_c: np.ndarray | None  # c at the infill grid nodes


def _lattice_levels(lat: Lattice, faces: np.ndarray, gv: np.ndarray, ggv: np.ndarray, gmin: float, gmax: float,
                    ggrid: np.ndarray | None, iphg: np.ndarray | None, ih: float | None) -> _LatticeLevels:
    """The lattice coordinates c at the shell vertices (from ∇g there) and the infill grid nodes (central
    differences of g), and the lattice levels in (gmin, gmax) that some shell triangle (q: the smallest of its
    vertices') or infill node inside the part prints."""
    shell_c = lat.coordinate(np.linalg.norm(ggv, axis=1))
    fg = gv[faces]
    lo, hi, q = [fg.min(1)], [fg.max(1)], [lat.exponent_of(shell_c)[faces].min(1)]
    infill_c = None
    if ggrid is not None and ih is not None:
        gmag = _grid_gradient_norm(ggrid, ih)
        infill_c = lat.coordinate(gmag)
        infill_q = lat.exponent_of(infill_c)
        inside = iphg < 0
        reach = gmag[inside] * ih  # a node's g reaches the level surfaces of the cells around it
        lo.append(ggrid[inside] - reach)
        hi.append(ggrid[inside] + reach)
        q.append(infill_q[inside])
    idx = lattice_index_range(lat, gmin, gmax)
    used, partial = level_usage(lat, idx, np.concatenate(lo), np.concatenate(hi), np.concatenate(q))
    return _LatticeLevels(lat, idx[used], partial[used], shell_c, infill_c)


def _iso_values(verts, faces, gv, ggv, gphv, gnorm_med: float, ggrid, iphg, scale: float, cfg: ToolpathConfig,
                levels: np.ndarray | None, igrid: Grid | None = None) -> Layers:
    """The layers' iso-values of g: ``levels`` when given, else evenly spaced by ``cfg.layer_height_mm`` times
    the median ‖∇g‖ over g's range on the part (shell mesh vertices ``verts``/``faces`` with g values ``gv``
    and gradients ``ggv``; the infill grid ``igrid`` with g values ``ggrid``, inside where ``iphg`` < 0), plus a
    local layer in every singular cap the regular layers leave uncovered (``cfg.insert_singular_levels``).
    With adaptive layers (``cfg.adaptive_layers`` and ``cfg.layer_height_range_mm``, no ``levels``) the levels
    are those of the lattice (:mod:`.adaptive`) printed somewhere, and a cap's level follows the levels and
    step printed at its seed."""
    gmin, gmax = float(gv.min()), float(gv.max())
    if ggrid is not None:
        inside = iphg < 0
        if inside.any():
            gmin, gmax = min(gmin, float(ggrid[inside].min())), max(gmax, float(ggrid[inside].max()))
    du0 = cfg.layer_height_mm / scale * gnorm_med
    if levels is None:
        K = max(1, int(round((gmax - gmin) / du0)))
        du = (gmax - gmin) / K
        reg_levels = gmin + (np.arange(K) + 0.5) * du
    else:
        reg_levels = np.unique(np.asarray(levels, dtype=np.float64))
        du = float(np.median(np.diff(reg_levels))) if len(reg_levels) > 1 else du0
    ll = None
    if cfg.adaptive_layers and cfg.layer_height_range_mm is not None and levels is None:
        lat = make_lattice(reg_levels[0], du, scale, cfg.layer_height_mm, cfg.layer_height_range_mm,
                           cfg.adaptive_max_refine, cfg.adaptive_max_merge)
        ll = _lattice_levels(lat, faces, gv, ggv, gmin, gmax, ggrid, iphg, None if igrid is None else igrid.h)
        base_levels = lat.values(ll.index)
        base_rank = lat.rank(ll.index)
        layer_du = lat.delta * 2.0 ** np.minimum(base_rank, lat.refine)
    else:
        base_levels = reg_levels
        layer_du = np.full(len(reg_levels), du)
    nrm = gphv / np.maximum(np.linalg.norm(gphv, axis=1, keepdims=True), 1e-12)
    tang = ggv - (ggv * nrm).sum(1, keepdims=True) * nrm
    ratio = np.linalg.norm(tang, axis=1) / np.maximum(np.linalg.norm(ggv, axis=1), 1e-12)
    edges = _mesh_edges(faces)
    clusters = _singular_clusters(verts, edges, gv, ratio < cfg.singular_threshold)
    ins_levels, ins_du, ins_caps = [], [], []
    if cfg.insert_singular_levels and levels is None and len(reg_levels):
        if ll is None:
            def levels_at(seed):
                return reg_levels, du
        else:
            def levels_at(seed):
                qs = int(ll.lattice.exponent_of(ll.shell_c[seed]))
                return base_levels[base_rank >= qs], ll.lattice.delta * 2.0 ** qs
        ins_levels, ins_du, ins_caps = _cap_levels(clusters, edges, len(verts), gv, levels_at)
    nb, ni = len(base_levels), len(ins_levels)
    all_levels = np.concatenate([base_levels, np.array(ins_levels, dtype=np.float64)])
    all_du = np.concatenate([layer_du, np.array(ins_du, dtype=np.float64)])
    is_ins = np.concatenate([np.zeros(nb, bool), np.ones(ni, bool)])
    cap_of = np.concatenate([np.full(nb, -1), np.arange(ni)])
    srt = np.argsort(all_levels, kind="stable")
    all_levels, all_du, is_ins, cap_of = all_levels[srt], all_du[srt], is_ins[srt], cap_of[srt]
    lay = Layers(all_levels, all_du, is_ins, cap_of, reg_levels, float(du), ins_levels, ins_caps, clusters)
    if ll is not None:
        lat = ll.lattice
        lay.lattice, lay.shell_c, lay.infill_c = lat, ll.shell_c, ll.infill_c
        lay.index = np.concatenate([ll.index, np.zeros(ni, np.int64)])[srt]
        lay.rank = np.concatenate([base_rank, np.full(ni, lat.top)])[srt]
        lay.partial = np.concatenate([ll.partial, np.zeros(ni, bool)])[srt]
    return lay


def _level_clip(lay: Layers, c: np.ndarray, layers: np.ndarray | None = None,
                per_layer: int = 1) -> tuple[np.ndarray, np.ndarray] | None:
    """The ``level_clip`` of :func:`.grid.contour_segments` that keeps a lattice level where it is printed,
    c < rank + 1 (``c``: the lattice coordinate at the contoured mesh's vertices), for contour levels that are
    ``per_layer`` consecutive values per layer of ``layers`` (default: every layer of ``lay`` once); ``None``
    without adaptive layers."""
    if lay.lattice is None:
        return None
    off = lay.lattice.clip_offsets(lay.rank if layers is None else lay.rank[layers])
    return c, np.repeat(off, per_layer)


def _shell_tri_keep(lay: Layers, faces: np.ndarray):
    """The ``tri_keep`` of the shell's marching triangles: an inserted level only on the triangles touching its
    cap; with adaptive layers, a lattice level only on the triangles with a vertex that prints it (q <= its
    rank; the level clip then cuts the level at its zone's border). ``None`` when every level is printed
    everywhere."""
    if not len(lay.inserted) and lay.lattice is None:
        return None
    tri_q = lay.lattice.exponent_of(lay.shell_c)[faces].min(1) if lay.lattice is not None else None

    def keep_fn(tri, k):
        keep = np.ones(len(tri), dtype=bool)
        ci = lay.cap_of[k]
        for c in np.unique(ci[ci >= 0]):
            sel = ci == c
            keep[sel] = lay.caps[c][faces[tri[sel]]].any(axis=1)
        if tri_q is not None:
            keep &= lay.rank[k] >= tri_q[tri]
        return keep

    return keep_fn


def _bead_heights(lay: Layers, layer: np.ndarray, gnorm: np.ndarray,
                  scale: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Bead height (mm) of each waypoint from its layer index ``layer`` and ‖∇g‖ = ``gnorm``: the layer's step
    Δu / ‖∇g‖ for regular layers and inserted ones (its cap's thickness). Adaptive lattice levels: the step to
    the previous level printed at the waypoint, 2^q·δ with q from :func:`.adaptive.waypoint_exponents`.
    Returns the heights and (adaptive) the exponents q."""
    if lay.lattice is None:
        return lay.du_of[layer] / np.maximum(gnorm, 1e-12) * scale, None
    q = waypoint_exponents(lay.lattice, lay.rank[layer], gnorm)
    step = np.where(lay.inserted_mask[layer], lay.du_of[layer], lay.lattice.delta * 2.0 ** q)
    return step / np.maximum(gnorm, 1e-12) * scale, q


def _adaptive_metrics(lay: Layers, layer: np.ndarray, q: np.ndarray | None, height: np.ndarray,
                      gnorm: np.ndarray, cfg: ToolpathConfig) -> dict:
    """Metrics of the adaptive layers: the fractions of waypoints on refined / merged steps, the extra and
    partial levels, and why the waypoints outside ``cfg.layer_height_range_mm`` are outside."""
    lat = lay.lattice
    if lat is None:
        return {"adaptive_layers": False}
    N = len(layer)
    ins = lay.inserted_mask[layer]
    used = np.unique(layer)
    used_lat = used[~lay.inserted_mask[used]]
    m = {"adaptive_layers": True, "adaptive_lattice_base_g": float(lat.base),
         "adaptive_lattice_step_g": float(lat.delta),
         "adaptive_height_band_mm": [0.5 * lat.band_hi_mm, lat.band_hi_mm],
         "adaptive_refined_fraction": float((~ins & (q < lat.refine)).mean()) if N else 0.0,
         "adaptive_merged_fraction": float((~ins & (q > lat.refine)).mean()) if N else 0.0,
         "adaptive_extra_levels": int((lay.rank[used_lat] < lat.refine).sum()),
         "adaptive_partial_levels": int(lay.partial[used_lat].sum())}
    lo, hi = cfg.layer_height_range_mm
    out = (height < lo * (1 - 1e-9)) | (height > hi * (1 + 1e-9))
    qu = lat.exponent_unclamped(gnorm)
    fine = out & ~ins & (qu < 0)  # the finest lattice step is still too thick: ‖∇g‖ too small
    coarse = out & ~ins & ~fine & (qu > lat.top)  # the widest merge is still too thin: ‖∇g‖ too large
    border = out & ~ins & ~fine & ~coarse & (lay.rank[layer] < lat.exponent(gnorm))
    m["height_out_of_range_causes"] = {
        "gradient_too_small_for_finest_level": int(fine.sum()), "gradient_too_large_for_widest_merge":
        int(coarse.sum()), "zone_border": int(border.sum()), "singular_cap_level": int((out & ins).sum()),
        "other": int((out & ~ins & ~fine & ~coarse & ~border).sum())}
    return m


def _infill_candidates(psis: list, gf, phi, grid: Grid, phg: np.ndarray, igrid: Grid, ggrid: np.ndarray,
                       iphg: np.ndarray, lay: Layers, cfg: ToolpathConfig, scale: float, inset_n: float,
                       min_len_n: float, ev: dict, progress) -> tuple[list[_Group], int]:
    """Infill candidate curves (step 5 of :func:`generate_toolpath`): per regular layer, the marching-cubes
    surface of g = u on the infill grid (``ggrid``, inside ``iphg`` < -inset), contoured in ψ at every line
    value of its field and clipped at φ = -inset. Returns one group per infill field and the number of
    candidate curves before the short ones were dropped."""
    dtype, dev, bs = ev["dtype"], ev["device"], ev["batch"]
    is_ins, all_levels = lay.inserted_mask, lay.levels
    out: list[_Group] = []
    n_infill_cand = 0
    inside_nodes = igrid.points()[(iphg < -inset_n).ravel()] if (iphg < -inset_n).any() else np.zeros((0, 3))
    rng = np.random.default_rng(0)
    vinfo = []
    for p in psis:
        if len(inside_nodes) == 0:
            vinfo.append(None)
            continue
        smp = inside_nodes[rng.choice(len(inside_nodes), size=min(20000, len(inside_nodes)), replace=False)]
        pv, pg = eval_values_grads(p, smp, dtype, dev, bs)
        gm = float(np.median(np.linalg.norm(pg, axis=1)))
        if not (gm > 1e-9 and np.isfinite(pv).all()):
            raise InputError("an infill field is constant or not finite inside the part")
        dv = cfg.infill_spacing / scale * gm
        m0, m1 = int(np.floor(pv.min() / dv)) - 2, int(np.ceil(pv.max() / dv)) + 2
        vinfo.append((dv, (np.arange(m0, m1 + 1) + 0.5) * dv))
    ih = igrid.h
    gmag = _grid_gradient_norm(ggrid, ih)
    band = 1.5 * ih * max(float(gmag.max()), 1e-6)
    phi_ok = iphg < -inset_n + 2 * ih
    # per infill field: the layers' g-surfaces (marching cubes, one per layer), contoured in ψ all
    # at once below (one vertex-value offset per layer keeps the layers' levels apart)
    meshes: dict[int, list] = {j: [] for j in range(len(psis))}
    # the nodes that may carry infill, sorted by g: a layer's band is a contiguous slice of them
    ok_idx = np.argwhere(phi_ok)
    ok_g = ggrid[phi_ok]
    g_order = np.argsort(ok_g, kind="stable")
    ok_idx, ok_g = ok_idx[g_order], ok_g[g_order]
    node_q = lay.lattice.exponent_of(lay.infill_c) if lay.lattice is not None else None
    ok_q = node_q[phi_ok][g_order] if node_q is not None else None
    for k in np.nonzero(~is_ins)[0]:
        u = all_levels[k]
        i0, i1 = np.searchsorted(ok_g, u - band, side="right"), np.searchsorted(ok_g, u + band, side="left")
        idx = ok_idx[i0:i1]
        if ok_q is not None:
            idx = idx[ok_q[i0:i1] <= lay.rank[k]]  # the nodes that print the level
        if len(idx) == 0:
            _progress_update(progress, 1)
            continue
        a = np.maximum(idx.min(0) - 1, 0)
        b = np.minimum(idx.max(0) + 2, np.array(igrid.shape))
        sub = Grid(igrid.lo + ih * a, ih, tuple(int(v) for v in (b - a)))
        box = (slice(a[0], b[0]), slice(a[1], b[1]), slice(a[2], b[2]))
        for which, msk in _infill_level_masks(lay, int(k), phi_ok[box], None if node_q is None else node_q[box],
                                              len(psis), cfg.infill_alternate):
            lv, lf = marching_cubes(ggrid[box], float(u), sub, mask=msk)
            if len(lf):
                for j in which:
                    if vinfo[j] is not None:
                        meshes[j].append((int(k), lv, lf))
        _progress_update(progress, 1)
    for j, parts in meshes.items():
        if not parts:
            continue
        dv, vlev = vinfo[j]
        nv_off = np.cumsum([0] + [len(q[1]) for q in parts])
        lv = np.concatenate([q[1] for q in parts])
        lf = np.concatenate([q[2] + o for q, o in zip(parts, nv_off[:-1])])
        slot = np.repeat(np.arange(len(parts)), np.diff(nv_off))
        pv = eval_values(psis[j], lv, dtype, dev, bs)
        clipv = grid.interpolate(phg, lv) + inset_n
        span = float(vlev[-1] - vlev[0]) + float(np.ptp(pv)) + 1.0
        levels_all = (vlev[None, :] + span * np.arange(len(parts))[:, None]).ravel()
        # adaptive: each lattice level cut at its zone's border
        zone = None if lay.lattice is None else _level_clip(lay, igrid.interpolate(lay.infill_c, lv),
                                                            np.array([q[0] for q in parts]), len(vlev))
        seg = contour_segments(lv, lf, pv + span * slot, levels_all, clip=clipv, level_clip=zone)
        pl = chain_segments(seg)
        if pl.count == 0:
            continue
        n_infill_cand += pl.count
        pl = pl.select(pl.lengths() >= min_len_n)
        if pl.count == 0:
            continue
        layer_k = np.array([q[0] for q in parts])[pl.level // len(vlev)]
        vl = vlev[pl.level % len(vlev)]
        pl.level = pl.level % len(vlev)
        # one group per infill field: every layer's curves are projected together (few, big batches)
        out.append(_Group(pl, 1, [gf, psis[j]], np.column_stack([all_levels[layer_k], vl]), field3=phi,
                             target3=-inset_n, level=layer_k, dv=np.full(pl.count, dv)))
    return out, n_infill_cand


def _infill_level_masks(lay: Layers, k: int, msk: np.ndarray, node_q: np.ndarray | None, nfields: int,
                        alternate: bool) -> list[tuple[list[int], np.ndarray]]:
    """The infill fields of layer ``k`` and the marching-cubes cell mask of each (``msk``: the cells inside the
    infill region of a sub-grid). Regular layers: field k mod K (``alternate``) or all fields, on ``msk``.
    Adaptive lattice levels (``node_q``: the sub-grid nodes' exponents): only the cells with a node that
    prints the level; alternating, the field of a cell is its lowest node's count of printed levels below,
    i >> q, mod K (the crossing pattern holds in every zone)."""
    if node_q is None:
        return [([k % nfields] if alternate else list(range(nfields)), msk)]
    rk = int(lay.rank[k])
    cells = msk & dilate_cells(node_q <= rk)
    if not alternate or nfields == 1:
        return [(list(range(nfields)), cells)]
    fld = (int(lay.index[k]) >> np.minimum(node_q, rk)) % nfields
    return [([int(j)], cells & (fld == j)) for j in np.unique(fld[cells])]


@dataclass
class _GroupOut:
    stats: dict
    snap: SnapResult | None = None
    snap_s: float = 0.0
    clip_grads: np.ndarray | None = None  # (M, 3) ∇φ at an infill group's waypoints


def _refine_groups(groups: list, spacing_n: float, min_len_n: float, cfg: ToolpathConfig, proj_kw: dict, mesh,
                   gf, phi, transform, tol: float, ev: dict, progress) -> list[_GroupOut]:
    """Refine every group (:func:`_refine`), snap the shell group onto ``mesh`` (when given) and evaluate
    ∇φ at the infill groups' waypoints. On the CPU the groups run in parallel threads, the torch threads
    shared out among them (the numpy work of one group overlaps the field evaluations of another); the
    results do not depend on the scheduling."""
    from concurrent.futures import ThreadPoolExecutor

    def work(grp: _Group) -> _GroupOut:
        out = _GroupOut({"rounds": 0, "dropped_unprojectable": 0, "dropped_short": 0, "iters": []})
        _refine(grp, spacing_n, min_len_n, cfg, proj_kw, out.stats)
        if grp.polys.count == 0:
            return out
        if grp.kind == 0 and mesh is not None:
            c0 = time.perf_counter()
            out.snap = _snap_shell(grp, mesh, gf, transform, spacing_n, cfg, tol, ev)
            out.snap_s = time.perf_counter() - c0
        if grp.kind != 0:
            out.clip_grads = eval_values_grads(phi, grp.polys.points, ev["dtype"], ev["device"], ev["batch"])[1]
        return out

    nthreads = torch.get_num_threads()
    workers = min(len(groups), nthreads) if ev["device"].type == "cpu" else 1
    if workers <= 1:
        outs = []
        for i, grp in enumerate(groups):
            outs.append(work(grp))
            _progress_update(progress, 1, waypoints=int(sum(g.polys.offsets[-1] for g in groups[:i + 1])))
        return outs
    torch.set_num_threads(max(1, nthreads // workers))
    try:
        with ThreadPoolExecutor(max_workers=workers) as pool:
            # the biggest groups first: the last one to start is a small one
            order = sorted(range(len(groups)), key=lambda i: -int(groups[i].polys.offsets[-1]))
            futs = {i: pool.submit(work, groups[i]) for i in order}
            outs = []
            for i in range(len(groups)):
                outs.append(futs[i].result())
                _progress_update(progress, 1, waypoints=int(sum(g.polys.offsets[-1] for g in groups[:i + 1])))
    finally:
        torch.set_num_threads(nthreads)
    return outs


def _snap_shell(grp: _Group, mesh, gf, transform, spacing_n: float, cfg: ToolpathConfig, tol: float,
                ev: dict) -> SnapResult:
    """Snap the shell group's waypoints onto the input mesh (see :mod:`.snap`), in place. A curve whose
    length the snap changed (the fields' curve and the mesh's differ in size, e.g. near a branch tip)
    gets more spacings outside ±5 % of Δl: it is resampled along its snapped polyline and snapped again,
    and the new points replace it when every one of them snapped and its spacing got better.
    Returns the :class:`~.snap.SnapResult` of the final points (all rows of the group)."""
    scale = float(transform.scale_mm)
    kw = dict(tol_n=tol, max_move_mm=cfg.snap_max_move_mm, **ev)

    def snap(pl, targets, grad=None):
        cid = pl.curve_of_point()
        return snap_to_mesh(mesh, pl.points, targets[cid, 0], _polyline_tangents(pl), gf, transform,
                            grad_n=grad, **kw)

    def bad_count(pl):
        d, dcid = spacings(pl.points, pl.offsets, pl.closed)
        return np.bincount(dcid, weights=(np.abs(d / spacing_n - 1.0) > 0.05).astype(float), minlength=pl.count)

    pl = grp.polys
    before = bad_count(pl)
    sr = snap(pl, grp.targets, grp.grads[:, 0])
    pl.points[:] = sr.position_n
    resid = np.where(sr.snapped, np.maximum(np.nan_to_num(sr.g_residual), sr.mesh_distance_mm / scale),
                     grp.residual)
    redo = np.flatnonzero(bad_count(pl) > before)
    if len(redo):
        sel = np.isin(np.arange(pl.count), redo)
        sub = pl.select(sel)
        sub_grads = grp.grads[np.repeat(sel, pl.sizes())]
        rp, ro, _, (ia, ib, fr) = resample(sub.points, sub.offsets, sub.closed, spacing_n, return_interp=True)
        cand = Polylines(rp, ro, sub.closed, sub.level, sub.start_clip, sub.end_clip)
        # gradients at the new points: interpolated from their neighbours on the curve (within Δl/2,
        # as close as the projection's last linearisation point is to its waypoint)
        cand_grads = (1 - fr)[:, None, None] * sub_grads[ia] + fr[:, None, None] * sub_grads[ib]
        r2 = snap(cand, grp.targets[redo], cand_grads[:, 0])
        cand.points[:] = r2.position_n
        all_ok = np.logical_and.reduceat(r2.snapped, ro[:-1]) if len(rp) else np.zeros(0, bool)
        better = all_ok & (bad_count(cand) < bad_count(sub))
        if better.any():
            acc = np.zeros(pl.count, dtype=bool)
            acc[redo[better]] = True
            new = cand.select(better)
            pm_new = np.repeat(better, cand.sizes())
            r2res = np.maximum(np.nan_to_num(r2.g_residual), r2.mesh_distance_mm / scale)[pm_new]
            pm_old = np.repeat(~acc, pl.sizes())
            grp.polys = Polylines.concat([pl.select(~acc), new])
            grp.grads = np.concatenate([grp.grads[pm_old], cand_grads[pm_new]])
            resid = np.concatenate([resid[pm_old], r2res])
            grp.targets = np.concatenate([grp.targets[~acc], grp.targets[acc]])
            grp.level = np.concatenate([grp.level[~acc], grp.level[acc]])
            if grp.dv is not None:
                grp.dv = np.concatenate([grp.dv[~acc], grp.dv[acc]])
            sr = SnapResult(position_n=grp.polys.points,
                            snapped=np.concatenate([sr.snapped[pm_old], r2.snapped[pm_new]]),
                            move_mm=np.concatenate([sr.move_mm[pm_old], r2.move_mm[pm_new]]),
                            mesh_distance_mm=np.concatenate([sr.mesh_distance_mm[pm_old],
                                                             r2.mesh_distance_mm[pm_new]]),
                            g_residual=np.concatenate([sr.g_residual[pm_old], r2.g_residual[pm_new]]),
                            resampled_curves=int(better.sum()))
    grp.residual = resid
    return sr


def _polyline_tangents(pl: Polylines) -> np.ndarray:
    """Unit central-difference tangents of every point of ``pl`` (closed curves wrap around)."""
    M = len(pl.points)
    if M == 0:
        return np.zeros((0, 3))
    sizes = pl.sizes()
    cid = pl.curve_of_point()
    i = np.arange(M)
    first, last = pl.offsets[:-1][cid], pl.offsets[1:][cid] - 1
    cl = pl.closed[cid]
    prv = np.where(i == first, np.where(cl, last, i), i - 1)
    nxt = np.where(i == last, np.where(cl, first, i), i + 1)
    t = pl.points[nxt] - pl.points[prv]
    t[sizes[cid] < 2] = 0.0
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)


def _tangents(p: np.ndarray, coffs: np.ndarray) -> np.ndarray:
    N = len(p)
    t = np.zeros((N, 3))
    if N == 0:
        return t
    nxt = np.minimum(np.arange(N) + 1, N - 1)
    prv = np.maximum(np.arange(N) - 1, 0)
    first = np.zeros(N, bool)
    first[coffs[:-1]] = True
    last = np.zeros(N, bool)
    last[coffs[1:] - 1] = True
    nxt[last] = np.nonzero(last)[0]
    prv[first] = np.nonzero(first)[0]
    t = p[nxt] - p[prv]
    return t / np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-300)


def _refine(grp: _Group, spacing_n: float, min_len_n: float, cfg: ToolpathConfig, proj_kw: dict, stats: dict):
    """Resample the grid candidates at Δl and project them; repeat for the curves whose projected
    spacing is not uniform yet (within ``cfg.spacing_tolerance``)."""
    polys = grp.polys
    targets = grp.targets
    level = grp.level
    dv = grp.dv
    bad_tol = max(1e3 * cfg.tolerance, 1e-4)

    def proj(pl: Polylines, tg: np.ndarray, J0: np.ndarray | None = None):
        cid = pl.curve_of_point()
        x = pl.points
        tgt = tg[cid]
        end3 = np.zeros(len(x), dtype=bool)
        if grp.field3 is not None and pl.count:
            end3[pl.offsets[:-1][pl.start_clip]] = True
            end3[pl.offsets[1:][pl.end_clip] - 1] = True
        stats["projected"] = stats.get("projected", 0) + len(x)
        out = np.empty_like(x)
        grads = np.empty((len(x), 2, 3))
        resid = np.empty(len(x))
        r2 = project(grp.fields2, tgt[~end3], x[~end3], J0=None if J0 is None else J0[~end3], **proj_kw)
        out[~end3], grads[~end3], resid[~end3] = r2.x, r2.grads, r2.residual
        stats["iters"].append(r2.iterations)
        if end3.any():
            t3 = np.column_stack([tgt[end3], np.full(int(end3.sum()), grp.target3)])
            r3 = project(grp.fields2 + [grp.field3], t3, x[end3], **proj_kw)
            out[end3], grads[end3], resid[end3] = r3.x, r3.grads[:, :2], r3.residual
            stats["iters"].append(r3.iterations)
        return out, grads, resid

    def drop_bad(pl, grads, resid, tg, lev, dvv, ex):
        cid = pl.curve_of_point()
        bad = np.zeros(pl.count, dtype=bool)
        np.logical_or.at(bad, cid, ~(resid < bad_tol))
        stats["dropped_unprojectable"] += int(bad.sum())
        keep = ~bad
        pm = np.repeat(keep, pl.sizes())
        pl2 = pl.select(keep)
        return pl2, grads[pm], resid[pm], tg[keep], lev[keep], (dvv[keep] if dvv is not None else None), ex[keep]

    # candidates sparser than the waypoints: project them first, so that the resampling runs on an
    # on-curve polyline and one round usually suffices (cheap: fewer candidates than waypoints)
    todo_grads = None  # constraint gradients at the todo polylines' points once they are projected
    if polys.count and polys.offsets[-1] < cfg.preproject_ratio * polys.lengths().sum() / spacing_n:
        pts, todo_grads, _ = proj(polys, targets)
        polys = Polylines(pts, polys.offsets, polys.closed, polys.level, polys.start_clip, polys.end_clip)
        stats["preprojected"] = stats.get("preprojected", 0) + int(polys.offsets[-1])
    done_parts = []
    todo = polys
    for rnd in range(cfg.max_resample_rounds):
        if todo.count == 0:
            break
        stats["rounds"] = max(stats["rounds"], rnd + 1)
        rp, ro, exact, (ia, ib, fr) = resample(todo.points, todo.offsets, todo.closed, spacing_n,
                                               return_interp=True)
        cand = Polylines(rp, ro, todo.closed, todo.level, todo.start_clip, todo.end_clip)
        # the first Gauss-Newton step of points resampled from a projected polyline uses its gradients
        J0 = None if todo_grads is None else (
            (1 - fr)[:, None, None] * todo_grads[ia] + fr[:, None, None] * todo_grads[ib])
        pts, grads, resid = proj(cand, targets, J0)
        cand = Polylines(pts, ro, todo.closed, todo.level, todo.start_clip, todo.end_clip)
        cand, grads, resid, targets, level, dv, exact = drop_bad(cand, grads, resid, targets, level, dv, exact)
        if rnd == 0 and cand.count:
            keep = cand.lengths() >= min_len_n
            stats["dropped_short"] += int((~keep).sum())
            pm = np.repeat(keep, cand.sizes())
            cand, grads, resid = cand.select(keep), grads[pm], resid[pm]
            targets, level, exact = targets[keep], level[keep], exact[keep]
            dv = dv[keep] if dv is not None else None
        if cand.count == 0:
            todo = cand
            break
        d, cid = spacings(cand.points, cand.offsets, cand.closed)
        L = np.bincount(cid, weights=d, minlength=cand.count)
        n = np.maximum(np.bincount(cid, minlength=cand.count), 1)
        # uniform curves: every spacing vs L/n; exact-spacing curves: every spacing but the last vs Δl,
        # the last one no longer than Δl (+5 %)
        ref = np.where(exact[cid], spacing_n, (L / n)[cid])
        devn = np.abs(d / np.maximum(ref, 1e-300) - 1.0)
        lastseg = np.zeros(len(d), dtype=bool)
        if len(d):
            lastseg[np.r_[np.nonzero(np.diff(cid))[0], len(cid) - 1]] = True
        lx = exact[cid] & lastseg
        devn[lx] = np.where(d[lx] <= 1.05 * spacing_n, 0.0, 1.0)
        worst = np.zeros(cand.count)
        np.maximum.at(worst, cid, devn)
        # uniform, and as many segments as the projected (true) length asks for
        nseg = np.where(cand.closed, cand.sizes(), cand.sizes() - 1)
        want = np.maximum(1, np.rint(L / spacing_n)).astype(np.int64)
        want = np.where(cand.closed, np.maximum(want, 3), want)
        # a long curve whose count is off by one is still within 2 % of Δl: accept it
        cur_dev = np.abs(L / np.maximum(nseg, 1) / spacing_n - 1.0)
        best_dev = np.abs(L / want / spacing_n - 1.0)
        ok = (worst <= cfg.spacing_tolerance) & ((nseg == want) | (cur_dev <= np.maximum(best_dev, 0.02)) | exact)
        if rnd == cfg.max_resample_rounds - 1:
            ok[:] = True
        pm = np.repeat(ok, cand.sizes())
        done_parts.append((cand.select(ok), grads[pm], resid[pm], targets[ok], level[ok],
                           dv[ok] if dv is not None else None))
        todo = cand.select(~ok)
        todo_grads = grads[~pm]
        targets, level = targets[~ok], level[~ok]
        exact = exact[~ok]
        dv = dv[~ok] if dv is not None else None
    if not done_parts:
        grp.polys = Polylines.empty()
        grp.grads, grp.residual = np.zeros((0, 2, 3)), np.zeros(0)
        grp.targets, grp.level = np.zeros((0, 2)), np.zeros(0, np.int64)
        grp.dv = None if grp.dv is None else np.zeros(0)
        return
    grp.polys = Polylines.concat([p[0] for p in done_parts])
    grp.grads = np.concatenate([p[1] for p in done_parts])
    grp.residual = np.concatenate([p[2] for p in done_parts])
    grp.targets = np.concatenate([p[3] for p in done_parts])
    grp.level = np.concatenate([p[4] for p in done_parts])
    grp.dv = np.concatenate([p[5] for p in done_parts]) if grp.dv is not None else None
    # Polylines.concat drops empty parts; keep attribute arrays aligned with it
    if grp.polys.count != len(grp.level):
        raise AssertionError("internal: curve attributes out of step")


# --------------------------------------------------------------------------------------------------
# singular regions
# --------------------------------------------------------------------------------------------------
def _mesh_edges(faces: np.ndarray) -> np.ndarray:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    e = np.sort(e, axis=1)
    key = np.unique(e[:, 0] * (int(faces.max()) + 1) + e[:, 1])
    n = int(faces.max()) + 1
    return np.column_stack([key // n, key % n])


def _singular_clusters(verts, E, g, singular) -> list[dict]:
    """Connected clusters of singular vertices with their type (max / min / saddle) and centre."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    if not singular.any():
        return []
    V = len(verts)
    inner = singular[E[:, 0]] & singular[E[:, 1]]
    Ei = E[inner]
    A = coo_matrix((np.ones(len(Ei)), (Ei[:, 0], Ei[:, 1])), shape=(V, V))
    _, lab = connected_components(A, directed=False)
    sv = np.nonzero(singular)[0]
    out = []
    # ring: edges from a singular vertex to a non-singular one
    ring = singular[E[:, 0]] ^ singular[E[:, 1]]
    Er = E[ring]
    inside_v = np.where(singular[Er[:, 0]], Er[:, 0], Er[:, 1])
    outside_v = np.where(singular[Er[:, 0]], Er[:, 1], Er[:, 0])
    for c in np.unique(lab[sv]):
        members = sv[lab[sv] == c]
        if len(members) < 1:
            continue
        rmask = lab[inside_v] == c
        nb = outside_v[rmask]
        gmax, gmin = g[members].max(), g[members].min()
        if len(nb) == 0 or (g[nb] < gmax).all():
            typ = "max"
        elif (g[nb] > gmin).all():
            typ = "min"
        else:
            typ = "saddle"
        seed = members[np.argmax(g[members])] if typ == "max" else members[np.argmin(g[members])]
        out.append({"type": typ, "g": float(gmax if typ == "max" else gmin), "seed": int(seed),
                    "center": verts[members].mean(0), "size": int(len(members))})
    return out


def _cap_component(E, V, g, u, seed, upper: bool) -> np.ndarray:
    """Vertex mask of the connected region {g > u} (or {g < u}) of the mesh that contains ``seed``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    m = g > u if upper else g < u
    Ei = E[m[E[:, 0]] & m[E[:, 1]]]
    A = coo_matrix((np.ones(len(Ei)), (Ei[:, 0], Ei[:, 1])), shape=(V, V))
    _, lab = connected_components(A, directed=False)
    return m & (lab == lab[seed])
