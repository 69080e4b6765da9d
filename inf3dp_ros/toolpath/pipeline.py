"""The toolpath stage on a plan directory: ``run_toolpath(plan, cfg, progress) -> metrics``."""

from __future__ import annotations

import io
import time
from dataclasses import asdict

import numpy as np

from ..errors import PlanError
from ..plan import Plan, atomic_savez, atomic_write_bytes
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
    tp = generate_toolpath(sdf, guidance, infills, plan.transform, cfg, progress)
    files = [WAYPOINTS_FILE]
    atomic_savez(plan.path(WAYPOINTS_FILE), **tp.arrays())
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
    if notes:
        metrics["notes"] = notes
    plan.record_stage("toolpath", config=asdict(cfg), metrics=metrics, timings=timings, files=files)
    return metrics


def load_waypoints(plan: Plan) -> dict[str, np.ndarray]:
    """The arrays of ``waypoints.npz``; ``PlanError`` if the toolpath stage has not run."""
    f = plan.path(WAYPOINTS_FILE)
    if not f.is_file():
        raise PlanError(f"the plan in {plan.root} has no {WAYPOINTS_FILE}; run `inf3dp toolpath` first")
    with np.load(f) as z:
        return {k: z[k] for k in z.files}
