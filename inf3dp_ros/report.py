"""The failure report: when a plan is not clean, where, why and what would help, in plain words.

Built from what the stages wrote (``motion.npz``'s ``collides``, ``trajectory.npz``'s per-waypoint IK reasons
and clearances, ``plan.json``'s metrics), never from a stage's internals:

- **regions**: the waypoints left colliding (motion stage) or in contact / unreachable (trajectory stage),
  grouped into runs of print order (a gap of up to ``gap`` waypoints joins two runs), each with its range of
  print-order indices (``motion.npz`` order), its count and the bounding box of its waypoints (mm, part frame);
- **why**, per region, as far as it is known: the head's model reaches below the platform at the planned tool
  frame (checked here with the robot stage's head samples), no collision-free tool frame was found by the
  motion stage's frame search (or the search did not run, or its time ran out), a body of the arm or the
  extruder touches the print (trajectory stage, by body), the IK found no solution / a joint limit / a
  singularity / a branch flip;
- **what would help**: another pose (``--up auto``, or another axis when the pose was searched already), the
  1.2 mm printer profile, a larger scale (``--height``), and per cause the settings that address it.

:func:`failure_report` returns it as a dict (stored under ``plan.json``'s ``failure_report``),
:func:`format_report` as text for the command line and the services, :func:`report_picture` draws it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .plan import Plan

REPORT_PICTURE = "failure_regions.png"


@dataclass(frozen=True)
class ReportConfig:
    gap: int = 50
    """Colliding waypoints at most this many print-order positions apart belong to one region."""
    max_regions: int = 12
    """Regions listed one by one (the smaller ones beyond are summed up)."""
    head_spacing_mm: float = 4.0
    """Spacing of the head samples used for the platform check (mm)."""


def _runs(pos: np.ndarray, gap: int) -> list[tuple[int, int]]:
    """Index ranges into sorted ``pos`` whose neighbours lie at most ``gap`` apart."""
    if len(pos) == 0:
        return []
    cut = np.flatnonzero(np.diff(pos) > gap)
    starts = np.concatenate([[0], cut + 1])
    ends = np.concatenate([cut + 1, [len(pos)]])
    return list(zip(starts.tolist(), ends.tolist()))


def _quat_to_matrix(q: np.ndarray) -> np.ndarray:
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], 1).reshape(-1, 3, 3)


def below_platform(position_mm: np.ndarray, quat: np.ndarray, spacing_mm: float = 4.0) -> np.ndarray:
    """(N,) bool: the head (the robot stage's model: nozzle, adapter, mounted links) reaches below the platform
    (z < 0) with its tip at ``position_mm`` and the tool frame ``quat`` (w, x, y, z; tool -> part)."""
    from .robot.head import HeadConfig, head_points

    pts = head_points(HeadConfig(spacing_mm=spacing_mm))
    out = np.zeros(len(position_mm), dtype=bool)
    for i in range(0, len(position_mm), 2048):
        R = _quat_to_matrix(quat[i:i + 2048])
        zmin = (R[:, 2, :] @ pts.T).min(1)  # lowest point of the head above the tip
        out[i:i + 2048] = position_mm[i:i + 2048, 2] + zmin < 0.0
    return out


def _region(stage, k0, k1, pos_sorted, P, reasons):
    idx = pos_sorted[k0:k1]
    box = np.stack([P[idx].min(0), P[idx].max(0)])
    return {"stage": stage, "first": int(idx[0]), "last": int(idx[-1]), "count": int(len(idx)),
            "bbox_mm": np.round(box, 1).tolist(), "_positions": idx,
            "reasons": {k: int(v[k0:k1].sum()) for k, v in reasons.items() if v[k0:k1].any()}}


def failure_report(plan: Plan, last_stage: str = "trajectory", cfg: ReportConfig | None = None) -> dict | None:
    """What is wrong with ``plan`` after the stages up to ``last_stage`` (``motion`` or ``trajectory``), or
    ``None`` when they left it clean (see the module docstring)."""
    cfg = cfg or ReportConfig()
    if not plan.has_stage("motion"):
        return None
    mm = plan.stage("motion")["metrics"]
    regions, summary, causes = [], {}, set()
    try:
        with np.load(plan.path("motion.npz")) as z:
            order, quat, collides = z["order"], z["quaternion"], z["collides"].astype(bool)
        with np.load(plan.path("waypoints.npz")) as z:
            P = np.asarray(z["position"], dtype=np.float64)[order]  # print order
        rank = np.empty(len(order), dtype=np.int64)
        rank[order] = np.arange(len(order))
    except (OSError, KeyError, ValueError, IndexError) as e:  # the counts of plan.json still say what is wrong
        summary["files_unreadable"] = f"{type(e).__name__}: {e}"
        order = None
        collides = np.zeros(0, dtype=bool)
        n = int(mm.get("colliding_after", 0) or 0)
        if n:
            summary["motion_colliding_waypoints"] = n
    n_motion = int(collides.sum())
    if n_motion:
        pos = np.flatnonzero(collides)
        plat = below_platform(P[pos], quat[pos], cfg.head_spacing_mm)
        searched = int(mm.get("repair_rounds", 0)) > 0
        timed_out = bool(mm.get("stopped_by_time_limit"))
        why_frame = ("no collision-free tool frame found by the frame search (within its budget)" if searched
                     else "the frame search did not run (repair_rounds = 0)")
        if timed_out:
            why_frame = "the motion stage's time limit ran out before the frame search finished"
        reasons = {"below the platform": plat, why_frame: ~plat}
        for k0, k1 in _runs(pos, cfg.gap):
            regions.append(_region("motion", k0, k1, pos, P, reasons))
        summary["motion_colliding_waypoints"] = n_motion
        causes |= {k for k, v in reasons.items() if v.any()}
    if last_stage == "trajectory" and plan.has_stage("trajectory"):
        tm = plan.stage("trajectory")["metrics"]
        f = plan.path("trajectory.npz")
        if not tm.get("ok", False):
            summary.update(trajectory_contacts=int(tm.get("colliding_waypoints", 0) or 0),
                           trajectory_unreachable=int(tm.get("unreachable_waypoints", 0) or 0),
                           travel_colliding_moves=int(tm.get("travel_colliding_moves", 0) or 0),
                           limits_ok=bool(tm.get("limits_ok", True)))
            if summary["travel_colliding_moves"]:
                causes.add("travel moves collide")
            if not summary["limits_ok"]:
                causes.add("joint limits broken")
        if not tm.get("ok", False) and f.is_file() and order is not None:
            from .robot.ik import REASONS

            try:
                with np.load(f) as z:
                    wp = z["wp_order"].astype(np.int64)
                    ikr = z["wp_ik_reason"].astype(np.int64)
                    clr = z["wp_clearance_mm"].astype(np.float64)
                    body = z["wp_body"].astype(np.int64)
                    names = [str(b) for b in z["body_names"]]
            except (OSError, KeyError, ValueError) as e:
                summary["files_unreadable"] = f"{type(e).__name__}: {e}"
                wp = np.zeros(0, dtype=np.int64)
                ikr = body = wp
                clr = np.zeros(0)
                names = []
            safety = float((plan.stage("trajectory").get("config", {}).get("clearance") or {}).get("safety_mm", 0.0))
            contact = np.isfinite(clr) & (clr < safety)
            bad = (ikr != 0) | contact
            pos_all = rank[wp]
            sel = np.argsort(pos_all[bad], kind="stable")
            rows = np.flatnonzero(bad)[sel]
            pos = pos_all[rows]
            reasons = {}
            for bit, name in REASONS.items():
                m = (ikr[rows] & bit) != 0
                if m.any():
                    reasons["IK: " + ("unreachable by the arm" if bit == 1 else name)] = m
            plat = below_platform(P[pos], quat[pos], cfg.head_spacing_mm)
            for b in np.unique(body[rows][contact[rows]]):
                m = contact[rows] & (body[rows] == b) & ~plat
                if m.any():
                    reasons[f"the {names[b] if 0 <= b < len(names) else 'robot'} touches the print"] = m
            if (contact[rows] & plat).any():
                reasons["below the platform"] = contact[rows] & plat
            for k0, k1 in _runs(pos, cfg.gap):
                regions.append(_region("trajectory", k0, k1, pos, P, reasons))
            summary.update(trajectory_contacts=int(contact.sum()), trajectory_unreachable=int((ikr != 0).sum()))
            causes |= set(reasons)
    if not regions and not any(summary.get(k) for k in ("motion_colliding_waypoints", "trajectory_contacts",
                                                        "trajectory_unreachable", "travel_colliding_moves")) \
            and summary.get("limits_ok", True):
        return None
    regions.sort(key=lambda r: -r["count"])
    shown, rest = regions[:cfg.max_regions], regions[cfg.max_regions:]
    for i, r in enumerate(shown):
        r["name"] = f"R{i + 1}"
    return {"summary": summary, "regions": shown,
            "more_regions": {"regions": len(rest), "waypoints": int(sum(r["count"] for r in rest))},
            "suggestions": _suggestions(plan, causes), "picture": None}


def _suggestions(plan: Plan, causes: set[str]) -> list[str]:
    from .validation import max_part_height_mm

    out = []
    up = (plan.meta.get("stages", {}).get("fields", {}).get("config") or {}).get("up")
    if up == "auto":
        out.append("another pose: the pose search chose this one (plan.json 'pose' ranks every candidate); try "
                   "the next ones with --up x/y/z/-x/-y/-z")
    else:
        out.append("another pose: --up auto searches the orientations on the platform")
    out.append("the 1.2 mm printer profile: a narrower nozzle and thinner beads let the head closer to the print")
    h = float(plan.meta.get("height_mm") or 0.0)
    robot = (plan.meta.get("stages", {}).get("trajectory", {}).get("config") or {}).get("robot") or "ur5e"
    try:
        top = max_part_height_mm(robot)
    except Exception:  # noqa: BLE001 - an unknown robot name in an old plan: the bound of any robot
        top = max_part_height_mm()
    if h > 0 and 1.3 * h <= top:
        out.append(f"a larger scale (--height {1.3 * h:.0f} or more, up to {top:.0f} mm): the head stays the same "
                   "size while the gaps it must reach into grow")
    if "below the platform" in causes:
        out.append("below the platform: the lowest layers tilt the head into the platform; a pose with a flatter "
                   "base (--up auto rewards a large footprint) or a thicker flat base (guidance.base_height_mm)")
    if any(c.startswith("no collision-free tool frame") for c in causes):
        out.append("no free tool frame: the head does not fit there in this pose and at this scale; a larger "
                   "MotionConfig.repair_budget searches longer")
    if any(c.startswith("the motion stage's time limit") for c in causes):
        out.append("more time for the motion stage (MotionConfig.time_limit_s)")
    if any(c.startswith("IK:") for c in causes):
        out.append("unreachable waypoints: a smaller part, or the part placed closer to the robot (TrajectoryConfig "
                   "placement)")
    if any("touches the print" in c and "extruder" not in c for c in causes):
        out.append("the arm touches the print: `inf3dp plan` already plans the motion once more with the colliding "
                   "links in the head model; another pose turns the part's tall side away from the arm")
    return out


def format_report(rep: dict, root: str | Path | None = None) -> str:
    """The report as lines of text (the command line's message and the services' ``message``)."""
    s = rep["summary"]
    head = []
    if s.get("motion_colliding_waypoints"):
        head.append(f"{s['motion_colliding_waypoints']} waypoints still collide after the motion stage")
    if s.get("trajectory_contacts") or s.get("trajectory_unreachable"):
        head.append(f"the robot program has {s.get('trajectory_contacts', 0)} waypoints in contact and "
                    f"{s.get('trajectory_unreachable', 0)} unreachable")
    if s.get("travel_colliding_moves"):
        head.append(f"{s['travel_colliding_moves']} travel moves collide")
    if s.get("limits_ok") is False:
        head.append("the joint limits are broken")
    lines = ["the plan cannot be printed as it is: " + "; ".join(head) + "."]
    if rep["regions"]:
        lines.append("where (print-order waypoint indices of motion.npz; bounding boxes in mm, part frame):")
    for r in rep["regions"]:
        (x0, y0, z0), (x1, y1, z1) = r["bbox_mm"]
        why = ", ".join(f"{k} ({v})" for k, v in sorted(r["reasons"].items(), key=lambda kv: -kv[1]))
        lines.append(f"  {r['name']} [{r['stage']}] waypoints {r['first']}-{r['last']} ({r['count']}): "
                     f"x {x0:g}..{x1:g}, y {y0:g}..{y1:g}, z {z0:g}..{z1:g}; why: {why or 'unknown'}")
    more = rep.get("more_regions") or {}
    if more.get("regions"):
        lines.append(f"  and {more['regions']} smaller regions ({more['waypoints']} waypoints)")
    lines.append("what would help: " + "; ".join(rep["suggestions"]) + ".")
    if rep.get("picture"):
        lines.append(f"picture: {Path(root) / rep['picture'] if root else rep['picture']}")
    return "\n".join(lines)


def stage_verdict(plan: Plan, last_stage: str, pictures: bool = True) -> str | None:
    """``None`` when the stages up to ``last_stage`` left ``plan`` clean; otherwise the failure report as text,
    stored in ``plan.json`` and drawn (what the planner's services answer with ``success: false``)."""
    rep = write_report(plan, failure_report(plan, last_stage), pictures)
    return None if rep is None else format_report(rep, plan.root)


def write_report(plan: Plan, rep: dict | None, pictures: bool = True) -> dict | None:
    """Store ``rep`` in ``plan.json`` (``failure_report``; removed when ``None``: the plan is clean) and draw it."""
    if rep is None:
        if plan.meta.pop("failure_report", None) is not None:
            plan.save()
        return None
    if pictures and rep["regions"]:
        report_picture(plan, rep, plan.path(REPORT_PICTURE))
        rep["picture"] = REPORT_PICTURE
    for r in rep["regions"]:
        r.pop("_positions", None)
    plan.meta["failure_report"] = rep
    plan.save()
    return rep


def report_picture(plan: Plan, rep: dict, path: Path) -> None:
    """Three views of the print (grey) with each region's waypoints and bounding box, labelled."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    with np.load(plan.path("motion.npz")) as z:
        order = z["order"]
    with np.load(plan.path("waypoints.npz")) as z:
        P = np.asarray(z["position"], dtype=np.float64)[order]
    step = max(1, len(P) // 40_000)
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.5))
    cmap = plt.get_cmap("tab10")
    for ax, (i, j, name) in zip(axes, ((0, 2, "x-z (front)"), (1, 2, "y-z (side)"), (0, 1, "x-y (top)"))):
        ax.scatter(P[::step, i], P[::step, j], s=0.3, c="0.8", rasterized=True)
        for k, r in enumerate(rep["regions"]):
            c = cmap(k % 10)
            seg = P[r["_positions"]] if "_positions" in r else P[r["first"]:r["last"] + 1]
            ax.scatter(seg[:, i], seg[:, j], s=1.5, color=c, rasterized=True)
            lo, hi = np.asarray(r["bbox_mm"][0]), np.asarray(r["bbox_mm"][1])
            ax.add_patch(Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fill=False, ec=c, lw=1.5))
            ax.text(hi[i], hi[j], f"{r['name']} ({r['count']})", color=c, fontsize=8)
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("xyz"[i] + " (mm)")
        ax.set_ylabel("xyz"[j] + " (mm)")
    fig.suptitle("where the plan is not clean (coloured: the regions of the failure report; grey: the print)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
