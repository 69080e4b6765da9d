"""The toolpath stage on a plan directory: ``run_toolpath(plan, cfg, progress) -> metrics``."""

from __future__ import annotations

import io
import time
from dataclasses import asdict

import numpy as np

from ..errors import PlanError
from ..plan import PART_MESH_FILE, Plan, atomic_savez, atomic_write_bytes
from .config import ToolpathConfig

WAYPOINTS_FILE = "waypoints.npz"
CSV_FILE = "waypoints.csv"
CSV_HEADER = ("x_mm,y_mm,z_mm,dir_x,dir_y,dir_z,normal_x,normal_y,normal_z,kind,layer,curve,"
              "width_mm,height_mm,travel_before,g")


def load_fields(plan: Plan, infill: bool):
    """(sdf, guidance, [infill fields]) of a plan; ``PlanError`` if the fields stage is missing."""
    try:
        sdf = plan.field("sdf")
        guidance = plan.field("guidance")
    except PlanError as e:
        raise PlanError(f"{e}; run `inf3dp fields` first") from None
    infills = [plan.field(n) for n in plan.infill_names()] if infill else []
    return sdf, guidance, infills


def load_input_mesh(plan: Plan):
    """The plan's input mesh in the part frame as a :class:`~.snap.MeshSurface`, or ``(None, why)``
    when there is none to use (a point-cloud input, a moved source file, a plan whose part transform
    no longer matches the file)."""
    from ..geometry.part import PartConfig, load_part
    from .snap import MeshSurface

    meta = plan.meta
    if meta.get("input_kind") != "mesh":
        return None, "the input is not a mesh"
    f = plan.path(PART_MESH_FILE)
    if f.is_file():
        try:
            with np.load(f) as z:
                return MeshSurface(z["vertices_mm"], z["faces"]), ""
        except Exception as e:  # noqa: BLE001 - damaged file: fall back to the source model
            bad = f"{f} is unreadable ({e}); "
    else:
        bad = ""
    src = meta.get("source_model")
    try:
        fc = plan.stage("fields").get("config", {})
    except Exception:  # noqa: BLE001 - no fields stage recorded
        fc = {}
    try:
        part = load_part(src, PartConfig(height_mm=float(meta["height_mm"]), up=fc.get("up", "z"),
                                         rotation=tuple(fc["rotation"]) if fc.get("rotation") else None))
    except Exception as e:  # noqa: BLE001 - missing/changed source file: snap skipped, said in the notes
        return None, f"{bad}the input mesh {src} could not be read ({e})"
    tr, ptr = plan.transform, part.transform
    if not (abs(tr.scale_mm - ptr.scale_mm) <= 1e-6 * tr.scale_mm
            and np.allclose(tr.center_mm, ptr.center_mm, atol=1e-6 * tr.scale_mm)):
        return None, f"the input mesh {src} no longer matches the plan's part transform"
    return MeshSurface(part.vertices_mm, part.faces), ""


def write_csv(tp, path) -> None:
    """All waypoints as CSV with a header row, comma separated (atomic)."""
    cols = np.column_stack([tp.position, tp.direction, tp.normal, tp.kind, tp.layer, tp.curve, tp.width,
                            tp.height, tp.travel_before.astype(int), tp.g])
    fmt = ["%.6f"] * 9 + ["%d", "%d", "%d", "%.4f", "%.4f", "%d", "%.8g"]
    buf = io.BytesIO()
    np.savetxt(buf, cols, fmt=fmt, delimiter=",", header=CSV_HEADER, comments="")
    atomic_write_bytes(path, buf.getvalue())


def run_toolpath(plan: Plan, cfg: ToolpathConfig | None = None, progress=None) -> dict:
    """Generate ``waypoints.npz`` (rows in print order) for ``plan``; records the ``toolpath`` stage
    in ``plan.json`` and returns its metrics. Raises ``PlanError`` when the fields are missing and
    ``InputError`` for unusable options (e.g. too many waypoints)."""
    from .core import generate_toolpath

    cfg = cfg or ToolpathConfig()
    cfg.validate()
    t0 = time.perf_counter()
    sdf, guidance, infills = load_fields(plan, cfg.infill)
    notes = []
    if cfg.infill and not infills:
        notes.append("infill requested but the plan has no infill fields: shell only")
    mesh = None
    if cfg.snap_to_mesh:
        mesh, why = load_input_mesh(plan)
        if mesh is None and why != "the input is not a mesh":
            notes.append(f"shell not snapped to the input mesh: {why}")
    tp = generate_toolpath(sdf, guidance, infills, plan.transform, cfg, progress, mesh=mesh)
    files = [WAYPOINTS_FILE]
    arrays = tp.arrays()
    atomic_savez(plan.path(WAYPOINTS_FILE), **arrays)
    if cfg.csv:
        write_csv(tp, plan.path(CSV_FILE))
        files.append(CSV_FILE)
    timings = dict(tp.timings)
    if cfg.pictures:
        tpic = time.perf_counter()
        from .pictures import write_pictures

        files += write_pictures(tp, plan.root)
        timings["pictures"] = time.perf_counter() - tpic
    timings["stage_total"] = time.perf_counter() - t0
    metrics = dict(tp.metrics)
    metrics["infill_fields"] = len(infills)
    if cfg.layer_height_range_mm is not None:
        height_range_metrics(arrays["height"], arrays["layer"], cfg.layer_height_range_mm, metrics, notes,
                             position=arrays["position"])
    if notes:
        metrics["notes"] = notes
    plan.record_stage("toolpath", config=asdict(cfg), metrics=metrics, timings=timings, files=files)
    return metrics


def height_range_metrics(height: np.ndarray, layer: np.ndarray, rng: tuple[float, float], metrics: dict,
                         notes: list[str], position: np.ndarray | None = None) -> None:
    """Add to ``metrics`` the fraction of waypoints whose bead height lies in ``rng`` (mm) and, given the
    waypoints' ``position`` (mm), the regions of those outside (:func:`out_of_range_regions`); add to ``notes``
    where the others are (the layers holding most of them) when fewer than 99 % do."""
    lo, hi = float(rng[0]), float(rng[1])
    n = len(height)
    thin, thick = height < lo * (1 - 1e-9), height > hi * (1 + 1e-9)
    frac = float(1.0 - (thin | thick).mean()) if n else 1.0
    metrics.update(height_range_mm=[lo, hi], height_in_range_fraction=frac,
                   height_below_range=int(thin.sum()), height_above_range=int(thick.sum()))
    if position is not None:
        metrics["height_out_of_range_regions"] = out_of_range_regions(position, layer, thin | thick)
    if n and frac < 0.99:
        parts = []
        for what, m in (("thinner", thin), ("thicker", thick)):
            if m.any():
                ls, cnt = np.unique(layer[m], return_counts=True)
                top = ls[np.argsort(-cnt)[:5]]
                parts.append(f"{int(m.sum())} {what} (most in layers {', '.join(str(int(v)) for v in sorted(top))})")
        where = ""
        if metrics.get("height_out_of_range_regions"):
            r = metrics["height_out_of_range_regions"][0]
            where = (f"; the largest region: {r['waypoints']} waypoints within {r['bbox_mm'][0]} - "
                     f"{r['bbox_mm'][1]} mm, layers {r['layers'][0]}-{r['layers'][1]}")
        notes.append(f"{100 * (1 - frac):.1f} % of the waypoints have bead heights outside the printer's layer-height "
                     f"range [{lo:g}, {hi:g}] mm: {'; '.join(parts)}{where}; the guidance field's spacing of layers "
                     "varies more than the nozzle prints there")


def out_of_range_regions(position: np.ndarray, layer: np.ndarray, out: np.ndarray, cell_mm: float = 10.0,
                         count: int = 5) -> list[dict]:
    """The ``count`` largest clusters of the waypoints flagged in ``out``: connected groups of the ``cell_mm``
    cubes they occupy, each with its waypoint count, bounding box (mm) and range of layers."""
    from scipy.ndimage import label

    if not out.any():
        return []
    p, lay = position[out], layer[out]
    ijk = np.floor((p - p.min(0)) / cell_mm).astype(np.int64)
    occ = np.zeros(tuple(ijk.max(0) + 1), dtype=bool)
    occ[tuple(ijk.T)] = True
    lab, n = label(occ, structure=np.ones((3, 3, 3)))
    which = lab[tuple(ijk.T)] - 1
    cnt = np.bincount(which, minlength=n)
    regions = []
    for r in np.argsort(-cnt, kind="stable")[:count]:
        m = which == r
        regions.append({"waypoints": int(cnt[r]), "bbox_mm": [np.round(p[m].min(0), 1).tolist(),
                                                               np.round(p[m].max(0), 1).tolist()],
                        "layers": [int(lay[m].min()), int(lay[m].max())]})
    return regions


def load_waypoints(plan: Plan) -> dict[str, np.ndarray]:
    """The arrays of ``waypoints.npz``; ``PlanError`` if the toolpath stage has not run."""
    f = plan.path(WAYPOINTS_FILE)
    if not f.is_file():
        raise PlanError(f"the plan in {plan.root} has no {WAYPOINTS_FILE}; run `inf3dp toolpath` first")
    from ..planfiles import load_waypoints_file

    return load_waypoints_file(f)
