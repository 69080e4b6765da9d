"""The trajectory stage: waypoints + tool orientations -> a timed UR joint trajectory with extrusion.

``run_trajectory(plan, cfg, progress)`` reads ``waypoints.npz`` (toolpath) and ``motion.npz`` (print order and
tool quaternions), places the part in front of the robot (searching a placement where every waypoint is
reachable and the whole arm clears the print and the platform), solves the IK along the print, times every
extrusion run at the commanded nozzle speed (slowing down only in speed zones around the spots where the joint
limits bind, see :mod:`inf3dp_ros.robot.timing`), adds travel moves (lift along the tool axis, transfer above the
print, lower; checked against the print and replanned where they collide, see :mod:`inf3dp_ros.robot.travel`;
runs whose arm collides in the print's IK branch run in another one, reconfigured on those moves), synchronises the
extrusion (flow = bead width x height x nozzle speed, zero on travel, with
retract/prime), checks the clearance of every link and the extruder, and writes ``trajectory.npz``,
pictures and metrics. See :mod:`inf3dp_ros.robot.description` for the frames.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field, replace
from typing import Literal

import numpy as np

from ..errors import PlanError
from ..plan import Plan, atomic_savez
from ..progress import Progress
from ..validation import Range
from .clearance import BODY_NAMES, PLACEMENT_BODIES, TOOL_RIGID_BODIES, ClearanceConfig, check_clearance
from .description import JOINT_NAMES, get_robot
from .ik import (
    WRAP_JOINTS,
    IKConfig,
    Placement,
    evaluate_branch,
    flange_targets,
    mount_m,
    placement_candidates,
    quat_to_rot,
    rot_to_quat,
    solve_path,
    summarize_reasons,
)
from .kinematics import dh_frames, fk, ik_closed_form
from .timing import JointLimits, _natural_cubic, _spline, time_segment
from .travel import TravelConfig, plan_travels, slerp

HEAD_FEEDBACK_LINKS = ("wrist_1_link",)
"""Links whose geometry can go back into the motion stage's head model (see robot/head.py)."""


@dataclass
class TrajectoryConfig:
    """Settings of the trajectory stage (robot, speeds, limits, travel, extrusion, checks)."""

    robot: Literal["ur5e", "ur5", "ur10"] = "ur5e"
    """Robot model (UR5e: generated description; UR5/UR10: example-robot-data)."""
    speed_mm_s: float = 20.0
    """Nozzle speed while extruding (mm/s)."""
    travel_speed_mm_s: float = 80.0
    """Nozzle speed on travel moves (mm/s)."""
    path_accel_mm_s2: float = 500.0
    """Largest nozzle acceleration along the path (mm/s^2) in the speed ramps."""
    path_jerk_mm_s3: float = 10000.0
    """Largest nozzle jerk along the path (mm/s^3)."""
    joint_velocity_scale: float = 1.0
    """Fraction of the robot's joint velocity limits used."""
    joint_accel_rad_s2: float = 8.0
    """Joint acceleration limit (rad/s^2, every joint)."""
    joint_jerk_rad_s3: float = 200.0
    """Joint jerk limit (rad/s^3, every joint)."""
    limit_mode: Literal["zones", "slow", "toppra"] = "zones"
    """Where the joint limits do not allow the commanded speed on a run: ``zones`` slows down only around
    the limiting spots (each spot held at its highest feasible constant speed, jerk-limited ramps down before
    and up after it, chained state to state with ruckig; commanded speed elsewhere; falls back to ``slow``
    on runs too short for that); ``slow`` runs the whole run at the highest feasible constant speed
    (constant flow, jerk bounded); ``toppra`` uses the time-optimal TOPP-RA speed (faster, speed varies,
    jerk not bounded)."""
    hop_mm: float = 2.0
    """Lift along the tool axis at the start and end of every travel move (mm)."""
    travel_clear_mm: float = 5.0
    """Long travel moves pass this high above the material printed so far (mm)."""
    travel_step_mm: float = 2.0
    """Knot spacing on travel moves (mm)."""
    travel_retreats_mm: tuple[float, ...] = (15.0, 40.0, 80.0)
    """Retreat lengths (mm, along the tool axis) of the replanned travel moves tried where the plain hop
    collides (see :mod:`inf3dp_ros.robot.travel`)."""
    verify_travel: bool = True
    """Check every travel move against the print and replan the colliding ones (else only report them)."""
    max_knot_rotation_deg: float = 1.0
    """Largest tool rotation between two joint-spline knots of an extrusion run: where the orientation turns
    faster, knots are inserted (position on the path's spline through the waypoints, or on the straight
    segment next to a corner, see ``corner_angle_deg``; orientation from a C2 spline of the quaternions; IK of
    the same branch) and become extruding rows with ``waypoint = -2``, so the joint interpolation keeps the
    tip on the path."""
    max_knot_step_mm: float = 0.0
    """Where the tool turns between two waypoints (> 0.2 degrees), also keep knots this close (mm; 0 = off)."""
    corner_angle_deg: float = 45.0
    """A path turn sharper than this at a waypoint (angle between consecutive segment directions) is a corner
    (an infill zig-zag, a seam); gentler turns are samples of a smooth curve, which the nozzle follows as a
    cubic spline through the waypoints at the commanded speed."""
    corner_knot_step_mm: float = 0.25
    """Knot spacing (mm) on the segments next to a corner (0 = off): the joint spline then follows the
    straight segments into the corner (the timing slows down around it), so the tip speed equals the path
    speed outside the corner's zone."""
    curve_knot_step_mm: float = 0.5
    """Knot spacing (mm) next to a waypoint where the path turns more than ``curve_angle_deg`` (0 = off), so
    that the timing's path parameter is the curve's arc length."""
    curve_angle_deg: float = 10.0
    """Turn at a waypoint above which ``curve_knot_step_mm`` applies."""
    knot_speed_tol: float = 0.005
    """Where the nozzle tip's speed (forward kinematics of the timed joint spline) is off the command by more
    than this fraction while the timing is at the command, the knots between the two waypoints around it are
    made twice as dense and the run is timed again, up to ``knot_speed_rounds`` times (0 = off): the joint
    spline between two knots bends the tip's path rate where the IK is not linear. Only those runs get the
    knots: denser knots everywhere (by the path rate alone) make the joint limits bind more often and the
    print much longer."""
    knot_speed_rounds: int = 4
    """Most re-timings of one run for ``knot_speed_tol``."""
    max_gap_mm: float = 3.0
    """Consecutive waypoints farther apart than this are joined by a travel move even without a flag."""
    max_run_rotation_deg: float = 30.0
    """Consecutive waypoints whose tool frames differ by more than this end the extrusion run: the head
    reorients on a travel move (retract, lift, turn, lower, prime) instead of spinning the wrist over one
    bead (0 = off)."""
    retract_mm3: float = 4.0
    """Filament volume retracted at the end of every extrusion run and primed before the next (mm^3)."""
    placement: Placement = field(default_factory=Placement)
    """Default part placement in the robot base frame."""
    search_placement: bool = True
    """Search other placements when the default one leaves waypoints unreachable or colliding."""
    ik: IKConfig = field(default_factory=IKConfig)
    clearance: ClearanceConfig = field(default_factory=ClearanceConfig)
    max_placements: int = 60
    """Placements tried at most by the search (besides the default)."""
    search_samples: int = 600
    """Waypoints (evenly spread) used to score a placement during the search."""
    switch_branches: bool = True
    """Where the print's IK branch makes an arm link collide (e.g. the forearm dipping below the platform at a
    far-side waypoint), run that extrusion run in another closed-form branch that is clean there, and
    reconfigure the arm on the travel moves before and after it (a joint-space move away from the part,
    checked like every travel knot). Never inside a run."""
    reconfigure_step_rad: float = 0.005
    """Largest joint change between two knots of a reconfiguration move (the clearance check sees each)."""
    max_full_arm_checks: int = 4
    """Whole-arm checks at every waypoint a placement that is clean on the samples gets before it is accepted
    (the default placement's included)."""
    pictures: bool = True
    """Write PNG pictures."""
    max_flow_mm3_s: float = 0.0
    """Largest volumetric flow the extruder delivers (mm^3/s; 0 = not checked). On an extrusion run whose
    largest bead cross-section (width x height) would need more at ``speed_mm_s``, that run's speed is
    lowered to what the flow allows, and a warning says where (see :func:`flow_limited_speeds`)."""

    @classmethod
    def for_printer(cls, printer, **overrides) -> TrajectoryConfig:
        """The config with the printer profile's robot, print and travel speeds and flow limit as defaults
        (``overrides``: explicit settings, which win)."""
        base = {"robot": printer.robot, "speed_mm_s": printer.print_speed_mm_s,
                "travel_speed_mm_s": printer.travel_speed_mm_s, "max_flow_mm3_s": printer.max_flow_mm3_s}
        return cls(**{**base, **overrides})

    def validate(self) -> None:
        """Refuse (InputError, naming the option and its valid range) what the stage cannot run with, among
        them a nozzle speed no joint motion of the robot reaches (see
        :func:`inf3dp_ros.validation.max_nozzle_speed_mm_s`)."""
        from ..validation import check_choice, check_dataclass, check_number
        from .description import ROBOTS

        check_choice("robot", self.robot, sorted(ROBOTS))
        check_choice("limit_mode", self.limit_mode, ("zones", "slow", "toppra"))
        check_dataclass(self, TRAJECTORY_RANGES)
        for name in ("speed_mm_s", "travel_speed_mm_s"):
            check_number(name, getattr(self, name), self.speed_range())

    def speed_range(self) -> Range:
        """Valid nozzle speeds (mm/s): up to the robot's bound, see
        :func:`inf3dp_ros.validation.max_nozzle_speed_mm_s`."""
        from ..validation import max_nozzle_speed_mm_s

        scale = self.joint_velocity_scale if 0 < self.joint_velocity_scale <= 1 else 1.0
        vmax = round(max_nozzle_speed_mm_s(self.robot, scale), 1)
        return Range(0.0, vmax, lo_open=True, unit=(
            f"mm/s (the {self.robot}'s nozzle speed with every joint at its velocity limit)"))


def _trajectory_ranges():
    from ..validation import COUNT, NON_NEGATIVE, NON_NEGATIVE_COUNT, POSITIVE

    mm = Range(0.0, None, lo_open=True, unit="mm")
    mm0 = Range(0.0, None, unit="mm")
    deg0 = Range(0.0, 180.0, unit="degrees")
    return {
        "path_accel_mm_s2": Range(0.0, None, lo_open=True, unit="mm/s^2"),
        "path_jerk_mm_s3": Range(0.0, None, lo_open=True, unit="mm/s^3"),
        "joint_velocity_scale": Range(0.0, 1.0, lo_open=True), "joint_accel_rad_s2": POSITIVE,
        "joint_jerk_rad_s3": POSITIVE, "hop_mm": mm0, "travel_clear_mm": mm0, "travel_step_mm": mm,
        "travel_retreats_mm": mm, "max_knot_rotation_deg": deg0, "max_knot_step_mm": mm0, "corner_angle_deg": deg0,
        "corner_knot_step_mm": mm0, "curve_knot_step_mm": mm0, "curve_angle_deg": deg0,
        "knot_speed_tol": NON_NEGATIVE, "knot_speed_rounds": NON_NEGATIVE_COUNT, "max_gap_mm": mm,
        "max_run_rotation_deg": Range(0.0, 180.0, unit="degrees"), "retract_mm3": NON_NEGATIVE,
        "max_placements": NON_NEGATIVE_COUNT, "search_samples": COUNT, "reconfigure_step_rad": POSITIVE,
        "max_full_arm_checks": COUNT, "max_flow_mm3_s": NON_NEGATIVE,
        "placement.x_m": Range(-10.0, 10.0, unit="m"), "placement.y_m": Range(-10.0, 10.0, unit="m"),
        "placement.z_m": Range(-10.0, 10.0, unit="m"), "placement.yaw_deg": Range(-360.0, 360.0, unit="degrees"),
    }


TRAJECTORY_RANGES = _trajectory_ranges()
"""Valid ranges of the trajectory stage's settings (the others: finite, non-negative where the default is)."""


# ------------------------------------------------------------------------------------------------
# inputs

@dataclass
class PrintPath:
    """The waypoints in print order."""

    wp_index: np.ndarray  # (N,) index into waypoints.npz
    position: np.ndarray  # (N, 3) mm
    quat: np.ndarray  # (N, 4) w, x, y, z (tool -> part)
    direction: np.ndarray
    width: np.ndarray
    height: np.ndarray
    breaks: np.ndarray  # (N,) travel before this row
    layer_normal: np.ndarray | None = None  # (N, 3) waypoints.npz direction (grad g): the bead lies below it
    reorientation_breaks: int = 0  # breaks added because the tool frame turns too much between two waypoints


def load_print_path(plan: Plan, max_gap_mm: float = 3.0, max_rotation_deg: float = 0.0) -> PrintPath:
    """``waypoints.npz`` + ``motion.npz`` -> :class:`PrintPath` (PlanError when missing or inconsistent)."""
    wf, mf = plan.path("waypoints.npz"), plan.path("motion.npz")
    if not wf.is_file():
        raise PlanError(f"{wf} missing: run `inf3dp toolpath {plan.root}` first")
    if not mf.is_file():
        raise PlanError(f"{mf} missing: run `inf3dp motion {plan.root}` first")
    from ..planfiles import check_array, damaged, load_motion_file, load_waypoints_file

    W = load_waypoints_file(wf)
    for k in ("width", "height", "travel_before"):
        if k not in W:
            raise damaged(wf, f"it has no '{k}' array")
    pos = np.asarray(W["position"], dtype=np.float64)
    n = len(pos)
    Mo = load_motion_file(mf, n)
    order = np.asarray(Mo["order"], dtype=np.int64)
    quat = np.asarray(check_array(mf, Mo, "quaternion", (n, 4)), dtype=np.float64)
    qn = np.linalg.norm(quat, axis=1)
    width = np.asarray(W["width"], dtype=np.float64)[order]
    height = np.asarray(W["height"], dtype=np.float64)[order]
    if np.any(~np.isfinite(width)) or np.any(width <= 0) or np.any(~np.isfinite(height)) or np.any(height <= 0):
        raise PlanError(f"{wf}: bead width and height must be positive")
    p = pos[order]
    R = quat_to_rot(quat)
    direction = R[:, :, 2]
    tb = np.asarray(W["travel_before"], dtype=bool)[order].copy()
    jump = np.zeros(len(order), dtype=bool)
    jump[1:] = (np.diff(order) != 1) | (np.linalg.norm(np.diff(p, axis=0), axis=1) > max_gap_mm)
    turn = np.zeros(len(order), dtype=bool)
    if max_rotation_deg > 0 and len(order) > 1:
        qu = quat / qn[:, None]
        ang = np.degrees(2 * np.arccos(np.clip(np.abs((qu[1:] * qu[:-1]).sum(1)), 0, 1)))
        turn[1:] = ang > max_rotation_deg
    breaks = tb | jump | turn
    breaks[0] = False
    ln = np.asarray(W["direction"], dtype=np.float64)[order] if "direction" in W else direction
    ln = ln / np.maximum(np.linalg.norm(ln, axis=1, keepdims=True), 1e-12)
    return PrintPath(order, p, quat / qn[:, None], direction, width, height, breaks, ln,
                     int((turn & ~(tb | jump))[1:].sum()))


def check_plan_height(plan: Plan, robot: str) -> None:
    """InputError when the plan's part is taller than ``robot`` reaches (see
    :func:`inf3dp_ros.validation.max_part_height_mm`)."""
    from ..validation import check_number, height_range

    h = plan.meta.get("height_mm")
    if h is not None:
        check_number(f"the part height in {plan.path('plan.json')}", h, replace(height_range(robot), lo=None))


def flow_limited_speeds(cfg: TrajectoryConfig, path: PrintPath, starts, ends) -> tuple[np.ndarray, list[str]]:
    """The commanded nozzle speed of every extrusion run ``starts[r]..ends[r]``: ``speed_mm_s``, lowered on the
    runs whose largest bead cross-section (width x height) would need more than ``max_flow_mm3_s`` at it
    (flow = width x height x speed); and the warning that says where it was lowered."""
    v = np.full(len(starts), float(cfg.speed_mm_s))
    if cfg.max_flow_mm3_s <= 0 or len(path.width) == 0 or len(starts) == 0:
        return v, []
    area = path.width * path.height
    a_run = np.array([float(np.max(area[a:b + 1])) for a, b in zip(starts, ends)])
    v = np.minimum(v, cfg.max_flow_mm3_s / a_run)
    low = v < cfg.speed_mm_s * (1 - 1e-12)
    if not low.any():
        return v, []
    k = int(np.argmin(v))
    why = (f"nozzle speed lowered below speed_mm_s = {cfg.speed_mm_s:g} mm/s on {int(low.sum())} of {len(v)} extrusion "
           f"runs ({int(sum(b - a + 1 for a, b, lo in zip(starts, ends, low) if lo))} waypoints; down to {v[k]:.3g} "
           f"mm/s on the run from waypoint {int(path.wp_index[starts[k]])}, whose largest bead is {a_run[k]:.3g} "
           f"mm^2): width x height x speed must stay within max_flow_mm3_s = {cfg.max_flow_mm3_s:g} mm^3/s")
    return v, [why]


# ------------------------------------------------------------------------------------------------
# placement + IK

def _subsample(n: int, k: int) -> np.ndarray:
    if n <= k:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, k).round().astype(np.int64))


def _score_placement(spec, path: PrintPath, P: Placement, cfg: TrajectoryConfig, rows: np.ndarray | None,
                     max_branches: int = 3):
    """IK (+ clearance on ``rows``) for one placement: returns a dict with the chosen branch and scores."""
    T = flange_targets(path.position, path.quat, P.matrix())
    ik = solve_path(spec, T, cfg.ik, breaks=path.breaks)
    # candidate branches: elbow up first (keeps the arm off the platform and the part), then fewest bad
    # waypoints, then singularity margin; the whole-arm check on `rows` decides among the first few
    order = sorted(ik.branch_scores, key=lambda d: (-round(d["elbow_z_m"] / 0.05), d["bad"], -d["margin"]))
    best = None
    for cand in order[:max_branches]:
        if cand["bad"] >= len(T):
            continue
        if cand["branch"] != ik.branch:
            ikb = solve_path(spec, T, IKConfig(**{**asdict(cfg.ik), "branch": cand["branch"]}), breaks=path.breaks)
        else:
            ikb = ik
        sel = rows if rows is not None else np.arange(len(T))
        # only the bodies a placement can move: the extruder, flange and wrist-2 housing are fixed in the
        # part frame by the plan's tool frames (the motion stage checks them), so they cannot rank placements
        cr = check_clearance(spec, ikb.q[sel], P.matrix(), path.position, path.layer_normal, path.width, path.height,
                             cfg.clearance, k_of=sel, only_bodies=PLACEMENT_BODIES)
        ncoll = int(cr.collides.sum())
        mc = float(np.nanmin(cr.clearance_mm)) if np.isfinite(cr.clearance_mm).any() else -1e9
        res = {"placement": P, "ik": ikb, "clear": cr, "rows": sel, "bad": int((~ikb.ok).sum()), "collisions": ncoll,
               "min_clearance": mc}
        key = (res["bad"] + ncoll, -mc)
        if best is None or key < best[0]:
            best = (key, res)
        if ncoll == 0 and res["bad"] == 0:
            break
    if best is None:  # nothing reachable at all
        return {"placement": P, "ik": ik, "clear": None, "rows": rows, "bad": int((~ik.ok).sum()),
                "collisions": 0, "min_clearance": -1e9}
    return best[1]


def _run_bounds(path: PrintPath) -> tuple[np.ndarray, np.ndarray]:
    n = len(path.position)
    starts = np.flatnonzero(np.r_[True, path.breaks[1:]])
    return starts, np.r_[starts[1:] - 1, n - 1]


def _switch_run_branches(spec, path: PrintPath, res: dict, rows: np.ndarray, cfg: TrajectoryConfig) -> np.ndarray:
    """Runs where the placement's branch collides (``rows``) try the other closed-form branches: a run whose
    every waypoint is reachable (limits, margins, joint steps) and arm-clean in another branch is switched
    (``res["ik"]`` gets that branch's joints there, ``res["run_branch"]`` the branch of every run). Returns
    the rows still colliding."""
    starts, ends = _run_bounds(path)
    run_of = np.searchsorted(starts, rows, side="right") - 1
    bad_runs = np.unique(run_of)
    ik = res["ik"]
    run_branch = res.get("run_branch")
    if run_branch is None:
        run_branch = np.full(len(starts), ik.branch, dtype=np.int64)
    sub = np.concatenate([np.arange(starts[k], ends[k] + 1) for k in bad_runs])
    T = flange_targets(path.position[sub], path.quat[sub], res["placement"].matrix())
    brk = np.zeros(len(sub), dtype=bool)
    brk[np.r_[0, np.cumsum([ends[k] - starts[k] + 1 for k in bad_runs])[:-1]]] = True  # every run starts anew
    order = sorted((d for d in ik.branch_scores if d["branch"] != ik.branch),
                   key=lambda d: (-round(d["elbow_z_m"] / 0.05), d["bad"], -d["margin"]))
    fixed = np.zeros(len(bad_runs), dtype=bool)
    q_new = ik.q.copy()
    reason_new = ik.reason.copy()
    step_new = ik.step.copy()
    marg_new = {k: np.array(v, copy=True) for k, v in ik.margins.items()}
    off = np.r_[0, np.cumsum([ends[k] - starts[k] + 1 for k in bad_runs])]
    for cand in order:
        if fixed.all():
            break
        ikb = solve_path(spec, T, IKConfig(**{**asdict(cfg.ik), "branch": cand["branch"]}), breaks=brk)
        todo = [i for i in range(len(bad_runs)) if not fixed[i] and ikb.ok[off[i]:off[i + 1]].all()]
        if not todo:
            continue
        sel = np.concatenate([np.arange(off[i], off[i + 1]) for i in todo])
        cr = check_clearance(spec, ikb.q[sel], res["placement"].matrix(), path.position, path.layer_normal,
                             path.width, path.height, cfg.clearance, k_of=sub[sel], only_bodies=PLACEMENT_BODIES)
        col = np.zeros(len(sub), dtype=bool)
        col[sel] = cr.collides
        for i in todo:
            if not col[off[i]:off[i + 1]].any():
                fixed[i] = True
                rr = sub[off[i]:off[i + 1]]
                q_new[rr] = ikb.q[off[i]:off[i + 1]]
                reason_new[rr] = ikb.reason[off[i]:off[i + 1]]
                step_new[rr] = ikb.step[off[i]:off[i + 1]]
                for key, v in marg_new.items():
                    if key in ikb.margins and len(v) == len(q_new):
                        v[rr] = ikb.margins[key][off[i]:off[i + 1]]
                run_branch[bad_runs[i]] = cand["branch"]
    if fixed.any():
        res["ik"] = replace(ik, q=q_new, reason=reason_new, ok=reason_new == 0, step=step_new, margins=marg_new)
        res["run_branch"] = run_branch
    return rows[~np.isin(run_of, bad_runs[fixed])]


def _arm_collisions(spec, path: PrintPath, res: dict, cfg: TrajectoryConfig) -> np.ndarray:
    """Rows (print order) where a link a placement can move collides, checked at every waypoint."""
    cr = check_clearance(spec, res["ik"].q, res["placement"].matrix(), path.position, path.layer_normal, path.width,
                         path.height, cfg.clearance, only_bodies=PLACEMENT_BODIES)
    return np.flatnonzero(cr.collides)


def choose_placement(spec, path: PrintPath, cfg: TrajectoryConfig, progress: Progress) -> dict:
    """The default placement if every waypoint is reachable and no arm link collides, else the best of the
    search. Placements are ranked on ``search_samples`` evenly spread waypoints plus every waypoint where an
    earlier candidate's arm was found colliding; a placement that is clean on those gets the whole-arm check
    at every waypoint (at most ``max_full_arm_checks`` times) before it is accepted, so a collision at a few
    waypoints between the samples is not missed."""
    sample = _subsample(len(path.position), cfg.search_samples)
    hard = np.zeros(0, dtype=np.int64)  # waypoints where some candidate's arm collided
    full_checks = 0

    def key(r):
        return (r["bad"] + r["collisions"], -r["min_clearance"])

    def verified(r) -> bool:
        """Clean on the samples -> the full check; updates ``hard`` and ``r`` when it finds collisions."""
        nonlocal hard, full_checks
        if r["bad"] or r["collisions"]:
            return False
        if full_checks >= cfg.max_full_arm_checks:
            return True  # the final clearance check still reports whatever remains
        full_checks += 1
        rows = _arm_collisions(spec, path, r, cfg)
        r["full_arm_checked"] = True
        if len(rows) and cfg.switch_branches:
            rows = _switch_run_branches(spec, path, r, rows, cfg)
        if len(rows) == 0:
            return True
        hard = np.union1d(hard, rows)
        r["collisions"] = len(rows)
        r["min_clearance"] = -1e9
        return False

    first = _score_placement(spec, path, cfg.placement, cfg, sample)
    tried = 1
    best = first
    default_ok = verified(first)
    if cfg.search_placement and not default_ok:
        cands = placement_candidates(cfg.placement, spec)[1:1 + cfg.max_placements]
        progress.stage("placement", len(cands))
        for P in cands:
            r = _score_placement(spec, path, P, cfg, np.union1d(sample, hard))
            tried += 1
            if r["bad"] == 0 and r["collisions"] == 0 and verified(r):
                best = r
                progress.update(1, bad=0, collisions=0)
                break
            if key(r) < key(best):
                best = r
            progress.update(1, bad=best["bad"], collisions=best["collisions"])
    best["tried"] = tried
    best["default_ok"] = default_ok
    best["full_arm_checks"] = full_checks
    return best


def _ik_branch_along(spec, T: np.ndarray, branch: int, q_ref: np.ndarray) -> np.ndarray:
    """Closed-form IK of one branch along a short path, unwrapped continuously from ``q_ref``."""
    Q, V = ik_closed_form(spec, T, [branch])
    q = Q[:, 0].copy()
    if not V[:, 0].all():
        return np.full_like(q, np.nan)
    return _unwrap_from(q_ref, q)


def _unwrap_from(q_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The joint path ``q`` (n, 6) with its revolute wrap joints unwrapped continuously from ``q_ref``."""
    seq = np.vstack([q_ref[None], q])
    for j in (0, 1, 3, 5):
        seq[:, j] = np.unwrap(seq[:, j])
    # np.unwrap keeps the first element: shift so that seq[0] equals q_ref exactly
    return seq[1:]


# ------------------------------------------------------------------------------------------------
# main entry point

def run_trajectory(plan: Plan, cfg: TrajectoryConfig | None = None, progress: Progress | None = None) -> dict:
    """Compute ``trajectory.npz`` for ``plan`` (see the module docstring); returns the metrics."""
    cfg = cfg or TrajectoryConfig()
    progress = progress or Progress()
    cfg.validate()
    check_plan_height(plan, cfg.robot)
    spec = get_robot(cfg.robot)
    t_start = time.perf_counter()
    timings: dict[str, float] = {}
    path = load_print_path(plan, cfg.max_gap_mm, cfg.max_run_rotation_deg)
    n = len(path.position)
    progress.stage("ik", 1)

    # ---- placement + IK ----------------------------------------------------------------------
    t0 = time.perf_counter()
    sel = choose_placement(spec, path, cfg, progress)
    P: Placement = sel["placement"]
    T_bp = P.matrix()
    ik = sel["ik"]
    branch = ik.branch
    run_branch = sel.get("run_branch")  # per extrusion run (switched where the print's branch collides)
    timings["ik_placement"] = time.perf_counter() - t0
    progress.stage("ik", 1)
    progress.update(1, branch=branch, reachable=ik.reachable_fraction)
    # Pinocchio check of the result (independent model): FK of the nozzle tip against the targets
    pin_err = _pinocchio_check(cfg.robot, ik.q, path, T_bp)

    # ---- segments ----------------------------------------------------------------------------
    t0 = time.perf_counter()
    lim = JointLimits(v=np.asarray(spec.v_max) * cfg.joint_velocity_scale,
                      a=np.full(6, cfg.joint_accel_rad_s2), j=np.full(6, cfg.joint_jerk_rad_s3))
    starts, ends = _run_bounds(path)
    v_runs, warnings = flow_limited_speeds(cfg, path, starts, ends)
    if run_branch is None:
        run_branch = np.full(len(starts), branch, dtype=np.int64)
    q_all = ik.q
    if not np.isfinite(q_all).all():
        # unreachable waypoints: interpolate joint values over them so a trajectory can still be shown,
        # but the metrics report them and the stage is marked as failed
        q_all = _fill_nan(q_all)
    rows = {k: [] for k in ("t", "q", "qd", "qdd", "flow", "waypoint", "sd", "retract")}
    tcur = 0.0
    peak = {"qd": np.zeros(6), "qdd": np.zeros(6), "qddd": np.zeros(6)}
    speed_dev_cmd, speed_dev_run, slow_len, print_len = [], [], 0.0, 0.0
    speed_dev_full: list[float] = []  # runs at the commanded speed only
    speed_dev_at_cmd: list[float] = []  # every sample at the commanded speed (outside ramps and zones)
    worst_at_cmd: dict = {}  # where the largest of them is
    dev_all: list[np.ndarray] = []
    ramp_time = cruise_time = below_len = zone_len = 0.0
    n_zones = zone_fallback = 0
    run_speeds: list[float] = []
    binding: dict[str, int] = {}  # runs slowed by the joint limits, by the limit that bound
    dense_speed = []  # (t, speed, extruding) for pictures
    extrude_time = travel_time = 0.0
    vol_path = 0.0
    vol_dense = 0.0
    n_inserted = 0
    n_refined = 0  # runs timed again with denser knots (knot_speed_tol)
    # ---- travel moves (checked against the print, replanned where they collide) ---------------------
    t0 = time.perf_counter()
    tcfg = TravelConfig(hop_mm=cfg.hop_mm, clear_mm=cfg.travel_clear_mm, step_mm=cfg.travel_step_mm,
                        retreats_mm=tuple(cfg.travel_retreats_mm), verify=cfg.verify_travel)
    travels = plan_travels(spec, path, starts, ends, q_all, T_bp, branch,
                           lambda legs, qs, qe, i: _travel_joints(spec, legs, T_bp, int(run_branch[i]), qs, qe,
                                                                  int(run_branch[i + 1]), cfg.reconfigure_step_rad),
                           tcfg, cfg.clearance, progress, reconfigure=np.diff(run_branch) != 0)
    timings["travel"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    progress.stage("timing", len(starts))
    Mm = mount_m()
    T_pb = np.linalg.inv(T_bp)
    for r, (a, b) in enumerate(zip(starts, ends)):
        idx = _distinct_waypoints(path.position, a, b)
        v_cmd = float(v_runs[r])  # this run's commanded speed (speed_mm_s, or lower where the flow binds)
        extra = np.ones(len(idx) - 1, dtype=np.int64)
        prev = None
        speed = None  # the tip speed of the current timing, once measured (reused by the metrics below)
        for attempt in range(cfg.knot_speed_rounds + 1):
            dens = _densify(spec, int(run_branch[r]), path.position[idx], path.quat[idx], q_all[idx],
                            path.width[idx] * path.height[idx], path.wp_index[idx], T_bp,
                            np.radians(cfg.max_knot_rotation_deg), cfg.max_knot_step_mm,
                            corner_angle=np.radians(cfg.corner_angle_deg), corner_step_mm=cfg.corner_knot_step_mm,
                            curve_step_mm=cfg.curve_knot_step_mm, curve_angle=np.radians(cfg.curve_angle_deg),
                            extra=extra)
            if prev is not None and len(dens[0]) <= len(prev[0][0]):
                # the branch's IK cannot take the finer knots (densify fell back): keep the last timing
                (pos, q_run, wh, wpi), seg_len, s, keep, st, speed = prev
                n_refined -= 1
                break
            pos, q_run, wh, wpi = dens
            seg_len = np.r_[0.0, np.linalg.norm(np.diff(pos, axis=0), axis=1)]
            s = np.cumsum(seg_len)
            keep = np.r_[True, seg_len[1:] > 1e-6]
            st = time_segment(s[keep], q_run[keep], v_cmd, cfg.path_accel_mm_s2, cfg.path_jerk_mm_s3,
                              lim, cfg.limit_mode)
            speed = None
            prev = (dens, seg_len, s, keep, st, speed)
            if cfg.knot_speed_tol <= 0 or attempt == cfg.knot_speed_rounds or st.duration <= 0 or keep.sum() < 2:
                break
            # the tip speed where the profile is at the command: the segments between two waypoints where it
            # is off by more than the tolerance get twice the knots (the joint spline then bends the path
            # rate less), and the run is timed again
            speed = _tip_speed(spec, T_pb, Mm, s[keep], q_run[keep], st)
            prev = prev[:-1] + (speed,)
            td, sdn, sdd, _, vn = speed
            at_cmd = (sdd[1:] >= 0.999 * v_cmd) & (sdd[:-1] >= 0.999 * v_cmd)
            off = at_cmd & (np.abs(vn / v_cmd - 1) > cfg.knot_speed_tol)
            if not off.any():
                break
            wp_s = s[wpi != -2]  # arc length of each waypoint
            seg = np.clip(np.searchsorted(wp_s, 0.5 * (sdn[1:] + sdn[:-1])[off], side="right") - 1, 0,
                          len(extra) - 1)
            grow = np.zeros(len(extra), dtype=bool)
            grow[seg] = True
            new_extra = np.where(grow, 2 * np.maximum(extra, _knots_per_segment(wpi)), extra)
            if np.array_equal(new_extra, extra):
                break
            extra = new_extra
            n_refined += 1
        n_inserted += int((wpi == -2).sum())
        t_k = np.interp(s, s[keep], st.t) if keep.sum() > 1 else np.zeros(len(s))
        sd_k = np.interp(s, s[keep], st.sd) if keep.sum() > 1 else np.zeros(len(s))
        qd_k = st.qd[np.cumsum(keep) - 1]
        qdd_k = st.qdd[np.cumsum(keep) - 1]
        retract = np.zeros(len(pos))
        retract[0] += cfg.retract_mm3  # prime before extruding
        retract[-1] -= cfg.retract_mm3  # retract at the end of the run
        first = 0 if (r == 0) else 1  # the first row of a run equals the last travel row: keep the run's
        if r > 0:
            _pop_last(rows)  # the travel's last row is this run's first row (same state): the run's row wins
        for k, v in (("t", tcur + t_k), ("q", q_run), ("qd", qd_k), ("qdd", qdd_k), ("flow", wh * sd_k),
                     ("waypoint", wpi), ("sd", sd_k), ("retract", retract)):
            rows[k].append(v)
        del first
        for k in peak:
            peak[k] = np.maximum(peak[k], getattr(st, f"peak_{k}"))
        if st.duration > 0:
            # actual nozzle speed from FK along the timed spline, outside the ramps
            td, sdn, sdd, tip, vn = speed if speed is not None else _tip_speed(spec, T_pb, Mm, s[keep],
                                                                                q_run[keep], st)
            mid_sd = 0.5 * (sdd[1:] + sdd[:-1])
            cruise = (sdd[1:] >= 0.999 * st.v_run) & (sdd[:-1] >= 0.999 * st.v_run)
            # ramp = every sample where the 1-DOF profile is not at the commanded cruise speed
            at_cmd = (sdd[1:] >= 0.999 * v_cmd) & (sdd[:-1] >= 0.999 * v_cmd)
            dtd = np.diff(td)
            ramp_time += float(dtd[~at_cmd].sum())
            cruise_time += float(dtd[at_cmd].sum())
            below_len += float((0.5 * (sdd[1:] + sdd[:-1]) * dtd)[~at_cmd].sum())
            if at_cmd.any():
                dv = np.abs(vn / v_cmd - 1)
                ia = int(np.flatnonzero(at_cmd)[np.argmax(dv[at_cmd])])
                speed_dev_at_cmd.append(float(dv[ia]))
                dev_all.append(dv[at_cmd])
                if dv[ia] >= worst_at_cmd.get("deviation", -1.0):
                    # where: the last waypoint of the run at or before the sample (inserted knots are -2)
                    kw = np.flatnonzero((s <= sdn[ia] + 1e-9) & (wpi >= 0))
                    worst_at_cmd.update(deviation=float(dv[ia]), run=r,
                                        waypoint=int(wpi[kw[-1]]) if len(kw) else int(path.wp_index[a]),
                                        position_mm=[round(float(v), 3) for v in 0.5 * (tip[ia] + tip[ia + 1])])
            if cfg.limit_mode == "zones" and st.mode == "ruckig" and st.v_run < v_cmd * 0.999:
                zone_fallback += 1  # no zone layout within the limits: the whole run held at one speed
            if st.zones:
                n_zones += len(st.zones)
                zone_len += float(sum(z[1] - z[0] for z in st.zones))
            if cruise.any():
                if st.v_run >= v_cmd * 0.999 and st.mode != "toppra":
                    speed_dev_full.append(float(np.abs(vn[cruise] / v_cmd - 1).max()))
                speed_dev_cmd.append(float(np.abs(vn[cruise] / v_cmd - 1).max()))
                speed_dev_run.append(float(np.abs(vn[cruise] / st.v_run - 1).max()))
            dense_speed.append(np.column_stack([tcur + 0.5 * (td[1:] + td[:-1]), vn, mid_sd, np.ones(len(vn))]))
            if st.v_run < v_cmd * 0.999 or st.mode in ("toppra", "zones"):  # speed varies along the run
                slow_len += float(s[-1])
                binding[st.binding or "other"] = binding.get(st.binding or "other", 0) + 1
            print_len += float(s[-1])
        vol_path += float(np.sum(0.5 * (wh[1:] + wh[:-1]) * seg_len[1:]))
        if st.duration > 0:
            # the commanded flow w*h*sd integrated along the time profile (dense samples)
            whd = np.interp(st.dense_s, s, wh)
            fd = whd * st.dense_sd
            vol_dense += float(np.sum(0.5 * (fd[1:] + fd[:-1]) * np.diff(st.dense_t)))
        if st.duration > 0:
            run_speeds.append(st.v_run)
        extrude_time += st.duration
        tcur += st.duration
        # ---- travel to the next run
        if r + 1 < len(starts):
            legs, leg_q = travels.legs[r], travels.leg_q[r]
            for (LP, _), ql in zip(legs, leg_q):
                # path parameter: the tip's path length, at least 1 mm per radian of the largest joint change
                # (a reconfiguration moves the joints a lot and the tip little)
                dl = np.maximum(np.linalg.norm(np.diff(LP, axis=0), axis=1), np.abs(np.diff(ql, axis=0)).max(1))
                sl = np.r_[0.0, np.cumsum(dl)]
                stt = time_segment(sl, ql, cfg.travel_speed_mm_s, cfg.path_accel_mm_s2, cfg.path_jerk_mm_s3, lim,
                                   "slow")
                for k in peak:
                    peak[k] = np.maximum(peak[k], getattr(stt, f"peak_{k}"))
                m = len(sl)
                for k, v in (("t", tcur + stt.t[1:]), ("q", ql[1:]), ("qd", stt.qd[1:]), ("qdd", stt.qdd[1:]),
                             ("flow", np.zeros(m - 1)), ("waypoint", np.full(m - 1, -1)), ("sd", stt.sd[1:]),
                             ("retract", np.zeros(m - 1))):
                    rows[k].append(v)
                if stt.duration > 0:
                    dense_speed.append(np.column_stack([tcur + stt.dense_t, stt.dense_sd, stt.dense_sd,
                                                        np.zeros(len(stt.dense_t))]))
                tcur += stt.duration
                travel_time += stt.duration
        progress.update(1)
    out = {k: np.concatenate(v) if v else np.zeros(0) for k, v in rows.items()}
    timings["timing"] = time.perf_counter() - t0

    # ---- extrusion ---------------------------------------------------------------------------
    t = out["t"]
    flow = out["flow"]
    ext = out["waypoint"] != -1
    dt = np.diff(t)
    both = ext[1:] & ext[:-1] & (dt > 0)
    # only integrate within runs (between two rows of the same run; a travel row sits between runs)
    vol_flow = float(np.sum(0.5 * (flow[1:] + flow[:-1]) * dt * both))
    e_axis = np.r_[0.0, np.cumsum(0.5 * (flow[1:] + flow[:-1]) * dt * both)] + np.cumsum(out["retract"])

    # ---- clearance (waypoints + travel knots) ---------------------------------------------------
    t0 = time.perf_counter()
    cr = check_clearance(spec, ik.q, T_bp, path.position, path.layer_normal, path.width, path.height, cfg.clearance,
                         progress=progress)
    timings["clearance"] = time.perf_counter() - t0

    # ---- metrics -----------------------------------------------------------------------------
    reasons = summarize_reasons(ik.reason)
    feedback_links = [b for b in HEAD_FEEDBACK_LINKS if cr.colliding_bodies.get(b, 0) > 0]
    vel_lim = lim.v
    metrics = {
        "robot": cfg.robot,
        "waypoints": n,
        "extrusion_runs": int(len(starts)),
        "reorientation_breaks": path.reorientation_breaks,
        "rows": int(len(t)),
        "inserted_knots": n_inserted,
        "knot_refinements": n_refined,
        "placement": asdict(P),
        "placement_default_ok": bool(sel["default_ok"]),
        "placements_tried": int(sel["tried"]),
        "placement_full_arm_checks": int(sel.get("full_arm_checks", 0)),
        "branch": int(branch),
        "runs_in_other_branch": int((run_branch != branch).sum()),
        "branch_changes": int((np.diff(run_branch) != 0).sum()) if len(run_branch) > 1 else 0,
        "reachable_fraction": ik.reachable_fraction,
        "unreachable_waypoints": int((~ik.ok).sum()),
        "unreachable_reasons": reasons,
        "unreachable_first": path.wp_index[~ik.ok][:50].tolist(),
        "max_joint_step_rad": float(ik.step.max()) if n else 0.0,
        "fast_reorientations": int(ik.margins.get("reoriented", np.zeros(0, bool)).sum()),
        "min_wrist_margin": float(np.nanmin(ik.margins["wrist"])),
        "min_elbow_margin": float(np.nanmin(ik.margins["elbow"])),
        "ik_max_pos_err_m": float(np.nanmax(np.where(np.isfinite(ik.pos_err_m), ik.pos_err_m, np.nan)))
        if np.isfinite(ik.pos_err_m).any() else None,
        "pinocchio_max_tip_err_mm": pin_err,
        "peak_qd": peak["qd"].tolist(),
        "peak_qdd": peak["qdd"].tolist(),
        "peak_qddd": peak["qddd"].tolist(),
        "limit_qd": vel_lim.tolist(),
        "limit_qdd": lim.a.tolist(),
        "limit_qddd": lim.j.tolist(),
        "limits_ok": bool(np.all(peak["qd"] <= vel_lim * 1.001) and np.all(peak["qdd"] <= lim.a * 1.001)
                          and np.all(peak["qddd"] <= lim.j * 1.001)),
        "speed_mm_s": cfg.speed_mm_s,
        "flow_limited_runs": int(np.sum(v_runs < cfg.speed_mm_s * (1 - 1e-12))),
        "flow_limited_min_speed_mm_s": float(v_runs.min()) if len(v_runs) else None,
        "nozzle_speed_dev_max": max(speed_dev_cmd) if speed_dev_cmd else None,
        "nozzle_speed_dev_vs_run_max": max(speed_dev_run) if speed_dev_run else None,
        "nozzle_speed_dev_max_unslowed_runs": max(speed_dev_full) if speed_dev_full else None,
        "nozzle_speed_dev_at_command_max": max(speed_dev_at_cmd) if speed_dev_at_cmd else None,
        "nozzle_speed_dev_at_command_p99": float(np.quantile(np.concatenate(dev_all), 0.99)) if dev_all else None,
        "nozzle_speed_dev_at_command_worst": worst_at_cmd or None,
        "ramp_time_fraction": ramp_time / (ramp_time + cruise_time) if ramp_time + cruise_time > 0 else 0.0,
        "below_command_length_fraction": below_len / print_len if print_len > 0 else 0.0,
        "speed_zones": n_zones,
        "zone_fallback_runs": zone_fallback,
        "speed_zone_length_fraction": zone_len / print_len if print_len > 0 else 0.0,
        "slowed_length_fraction": slow_len / print_len if print_len > 0 else 0.0,
        "slowed_runs_by_limit": binding,
        "min_run_speed_mm_s": float(min(run_speeds)) if run_speeds else None,
        "extruded_volume_mm3": vol_dense,
        "path_volume_mm3": vol_path,
        "volume_rel_err": (vol_dense - vol_path) / vol_path if vol_path > 0 else 0.0,
        "rows_volume_mm3": vol_flow,
        "rows_volume_rel_err": (vol_flow - vol_path) / vol_path if vol_path > 0 else 0.0,
        "print_duration_s": float(t[-1]) if len(t) else 0.0,
        "extruding_time_s": extrude_time,
        "travel_time_s": travel_time,
        **cr.summary(),
        "colliding_waypoints_arm": int(cr.collides_any(PLACEMENT_BODIES).sum()),
        "colliding_waypoints_head": int(cr.collides_any(TOOL_RIGID_BODIES).sum()),
        **travels.metrics(),
        "head_extra_links": feedback_links,
    }
    metrics["ok"] = bool(metrics["unreachable_waypoints"] == 0 and metrics["colliding_waypoints"] == 0
                         and metrics.get("travel_colliding_moves", 0) == 0 and metrics["limits_ok"])
    if print_len > 0 and below_len >= 0.999 * print_len:
        top = max((float(np.max(d[d[:, 3] > 0, 2])) for d in dense_speed if (d[:, 3] > 0).any()), default=0.0)
        warnings.append(f"the commanded nozzle speed {cfg.speed_mm_s:g} mm/s is reached on less than 0.1 % of the "
                        f"printed length: the joint and path limits keep the nozzle at {top:.3g} mm/s at most")
    if warnings:
        metrics["warnings"] = warnings

    # ---- outputs -----------------------------------------------------------------------------
    T_bp_m = T_bp.copy()
    atomic_savez(
        plan.path("trajectory.npz"),
        t=t, q=out["q"], qd=out["qd"], qdd=out["qdd"], joint_names=np.array(JOINT_NAMES),
        flow=flow, waypoint=out["waypoint"].astype(np.int64), T_base_part=T_bp_m,
        nozzle_speed=out["sd"], retract=out["retract"], e=e_axis,
        wp_order=path.wp_index, wp_q=ik.q, wp_clearance_mm=cr.clearance_mm, wp_body=cr.body,
        wp_ik_reason=ik.reason, body_names=np.array(BODY_NAMES), robot=np.array(cfg.robot),
    )
    files = ["trajectory.npz"]
    if cfg.pictures:
        t0 = time.perf_counter()
        files += _pictures(plan, out, dense_speed, cfg, lim)
        timings["pictures"] = time.perf_counter() - t0
    timings["total"] = time.perf_counter() - t_start
    plan.meta["robot_feedback"] = {
        "head_extra_links": feedback_links,
        "colliding_waypoints": path.wp_index[cr.collides][:1000].tolist(),
        "colliding_bodies": cr.colliding_bodies,
        "note": "HeadConfig(extra_links=head_extra_links) adds these links to the motion stage's head model",
    }
    cfg_d = asdict(cfg)
    plan.record_stage("trajectory", config=cfg_d, metrics=metrics, timings=timings, files=files)
    progress.close_stage()
    return metrics


def _tip_speed(spec, T_pb, Mm, ss, qq, st):
    """The nozzle tip's speed along a timed run (forward kinematics of the joint spline through the knots
    ``qq`` at arc lengths ``ss``, at the timing's dense samples, at most ~20k of them): ``(t, s, s_dot, tip
    positions mm, speed between consecutive samples mm/s)``."""
    sp = _spline(ss, qq)  # the timing's joint spline
    step = max(1, len(st.dense_t) // 20000)
    td, sdn, sdd = st.dense_t[::step], st.dense_s[::step], st.dense_sd[::step]
    tip = (T_pb @ fk(spec, sp(np.clip(sdn, 0, ss[-1]))) @ Mm)[:, :3, 3] * 1e3
    vn = np.linalg.norm(np.diff(tip, axis=0), axis=1) / np.maximum(np.diff(td), 1e-12)
    return td, sdn, sdd, tip, vn


def _knots_per_segment(wi: np.ndarray) -> np.ndarray:
    """(n - 1,) knot intervals between consecutive waypoints (rows with ``wi != -2``) of a densified run."""
    return np.diff(np.flatnonzero(wi != -2))


_DENSIFY_MIN_ANGLE = np.radians(0.2)  # rad
_DENSIFY_CURVE_ANGLE = np.radians(10.0)  # rad
_DENSIFY_MIN_GAP_MM = 0.01  # waypoints closer than this to the previous one are not spline knots
_DENSIFY_MAX_KNOT_DEV_RAD = 0.2  # an inserted knot's largest joint difference to the joint interpolation


def _densify(spec, branch, pos, quat, q, wh, wpi, T_bp, max_angle, max_step_mm=0.0,
             min_angle=_DENSIFY_MIN_ANGLE, corner_angle=0.0, corner_step_mm=0.0, curve_step_mm=0.0,
             curve_angle=_DENSIFY_CURVE_ANGLE, extra: np.ndarray | None = None):
    """Insert joint-spline knots between the waypoints of one extrusion run.

    The waypoints sample smooth curves (iso-curves resampled at a fixed spacing), so between two of them the
    nozzle follows a cubic spline of the positions through the waypoints (chord-length parameter), not the
    straight chord; only at a path corner sharper than ``corner_angle`` (rad) is the path split, and on the
    two segments next to such a corner the knots are at most ``corner_step_mm`` apart (the joint spline
    follows the straight segments into the corner, where the timing slows down). Knots are also inserted
    where the tool turns more than ``max_angle`` between consecutive waypoints; where it turns at all (more
    than ``min_angle``) they are kept at most ``max_step_mm`` apart; next to a vertex where the path turns
    more than ``curve_angle`` they are kept at most ``curve_step_mm`` apart, so that the knots' arc length
    (the timing's path parameter) is the curve's and the nozzle speed stays the commanded one. ``extra``
    (n - 1,): at least this many knot intervals per segment."""
    n = len(pos)
    if extra is None:
        extra = np.ones(max(n - 1, 0), dtype=np.int64)
    if n < 2 or (max_angle <= 0 and corner_step_mm <= 0 and curve_step_mm <= 0 and extra.max() <= 1):
        return pos, q, wh, wpi
    dots = np.abs(np.sum(quat[1:] * quat[:-1], axis=1)).clip(0.0, 1.0)
    ang = 2 * np.arccos(dots)
    nsub = np.maximum(1, np.ceil(ang / max_angle).astype(int)) if max_angle > 0 else np.ones(n - 1, int)
    dv = np.diff(pos, axis=0)
    Ls = np.linalg.norm(dv, axis=1)
    sharp = np.zeros(n, dtype=bool)  # vertices where the path is split (true corners)
    if n >= 3:
        u = dv / np.maximum(Ls, 1e-12)[:, None]
        turn = np.r_[0.0, np.arccos(np.clip(np.sum(u[1:] * u[:-1], axis=1), -1.0, 1.0)), 0.0]  # per vertex
        if corner_angle > 0:
            sharp = turn > corner_angle
        if corner_step_mm > 0 and sharp.any():
            corner = sharp[:-1] | sharp[1:]
            nsub = np.where(corner, np.maximum(nsub, np.ceil(Ls / corner_step_mm).astype(int)), nsub)
        if curve_step_mm > 0:
            curved = (turn[:-1] > curve_angle) | (turn[1:] > curve_angle)
            nsub = np.where(curved, np.maximum(nsub, np.ceil(Ls / curve_step_mm).astype(int)), nsub)
    if max_step_mm > 0:
        turning = ang > min_angle
        nsub = np.where(turning, np.maximum(nsub, np.ceil(Ls / max_step_mm).astype(int)), nsub)
    nsub = np.maximum(nsub, extra)
    if nsub.max() <= 1:
        return pos, q, wh, wpi
    s_w = np.r_[0.0, np.cumsum(np.maximum(Ls, 1e-9))]
    # the splines go through the waypoints that are apart (a repeated waypoint, or one a hair from the last,
    # would make them overshoot wildly between)
    apart = np.r_[True, Ls > _DENSIFY_MIN_GAP_MM]
    # position between waypoints: a C2 cubic spline per smooth piece (pieces end at the sharp corners)
    cuts = np.r_[0, np.flatnonzero(sharp), n - 1]
    piece_of_seg = np.searchsorted(cuts, np.arange(n - 1), side="right") - 1
    psp = {}
    for k in range(len(cuts) - 1):
        a, b = cuts[k], cuts[k + 1]
        use = np.arange(a, b + 1)[apart[a:b + 1] | (np.arange(a, b + 1) == a)]
        if len(use) >= 3 and corner_angle > 0:
            psp[k] = _natural_cubic(s_w[use], pos[use])
    # orientation between waypoints: a C2 cubic spline of the (sign-aligned) quaternions in arc length,
    # renormalised (slerp would make the angular velocity jump at every waypoint, i.e. joint jerk spikes)
    qa_ = quat.copy()
    for i in range(1, n):
        if np.dot(qa_[i], qa_[i - 1]) < 0:
            qa_[i] = -qa_[i]
    qsp = _natural_cubic(s_w[apart], qa_[apart]) if apart.sum() >= 3 else None
    # the inserted knots of every segment at once: segment i gets nsub[i] - 1 of them at u = 1/m .. (m-1)/m
    cnt = nsub - 1
    seg = np.repeat(np.arange(n - 1), cnt)
    u = (np.arange(len(seg)) - np.repeat(np.cumsum(cnt) - cnt, cnt) + 1) / nsub[seg]
    si = s_w[seg] + u * (s_w[seg + 1] - s_w[seg])
    wp_row = np.arange(n) + np.r_[0, np.cumsum(cnt)]  # the waypoints' rows in the densified run
    ins = np.ones(n + len(seg), dtype=bool)
    ins[wp_row] = False
    P = np.empty((len(ins), 3))
    Qt = np.empty((len(ins), 4))
    P[wp_row], Qt[wp_row] = pos, quat
    Pi = pos[seg] + u[:, None] * (pos[seg + 1] - pos[seg])
    pk = piece_of_seg[seg]
    for k, sp_k in psp.items():
        sel = pk == k
        if sel.any():
            Pi[sel] = sp_k(si[sel])
    P[ins] = Pi
    if qsp is not None:
        qi = qsp(si)
        Qt[ins] = qi / np.linalg.norm(qi, axis=1, keepdims=True)
    else:
        Qt[ins] = np.concatenate([slerp(quat[i], quat[i + 1], u[seg == i]) for i in np.unique(seg)])
    WH = np.empty(len(ins))
    WH[wp_row], WH[ins] = wh, wh[seg] + u * (wh[seg + 1] - wh[seg])
    WI = np.full(len(ins), -2, dtype=wpi.dtype)
    WI[wp_row] = wpi
    Tf = flange_targets(P[ins], Qt[ins], T_bp)
    Qc, V = ik_closed_form(spec, Tf, [branch])
    if not V[:, 0].all():
        return pos, q, wh, wpi  # cannot densify with this branch: keep the waypoints only
    # each inserted knot continues the waypoints' joint path: the branch's solution (its angles shifted by
    # whole turns) nearest to the joint interpolation between the waypoints around it; a knot that lies far
    # from it (the waypoints are not in this branch's solution set, or the tool turns through another
    # configuration between them) keeps the run at its waypoints only
    rows = np.arange(len(P))
    qref = np.column_stack([np.interp(rows, rows[~ins], q[:, j]) for j in range(6)])[ins]
    dq = np.angle(np.exp(1j * (Qc[:, 0] - qref)))
    wp_step = np.abs(np.diff(q, axis=0)).max() if n > 1 else 0.0
    if np.abs(dq).max() > max(_DENSIFY_MAX_KNOT_DEV_RAD, wp_step):
        return pos, q, wh, wpi
    qa = np.empty((len(P), 6))
    qa[~ins] = q
    qa[ins] = qref + dq
    return P, qa, WH, WI


def _distinct_waypoints(pos: np.ndarray, a: int, b: int, eps_mm: float = _DENSIFY_MIN_GAP_MM) -> np.ndarray:
    """The waypoints ``a..b`` of one extrusion run that are the joint spline's knots: each at least ``eps_mm``
    from the one before (a waypoint repeated, or a hair from the last, with a slightly different tool
    orientation would make the joints move by that difference over no path length: the timing would crawl
    there). The run's first and last waypoints are always knots."""
    keep = [a]
    for i in range(a + 1, b + 1):
        if np.linalg.norm(pos[i] - pos[keep[-1]]) >= eps_mm:
            keep.append(i)
        elif i == b and len(keep) > 1:
            keep[-1] = i  # the run ends at its last waypoint
    if keep[-1] != b:
        keep.append(b)
    return np.asarray(keep, dtype=np.int64)


def _pop_last(rows: dict) -> None:
    for k in rows:
        if rows[k]:
            rows[k][-1] = rows[k][-1][:-1]


def _fill_nan(q: np.ndarray) -> np.ndarray:
    q = q.copy()
    good = np.isfinite(q).all(1)
    if not good.any():
        raise PlanError("no waypoint is reachable by the robot at any placement tried")
    idx = np.arange(len(q))
    for j in range(6):
        q[:, j] = np.interp(idx, idx[good], q[good, j])
    return q


def _legs_ik(spec, legs, T_bp, branch: int, q_start: np.ndarray) -> list | None:
    """Joint knots of every leg in ``branch``, continuous from ``q_start``; None where the branch has no
    solution along them."""
    if not legs:
        return []
    # one IK call for the knots of every leg, then each leg unwrapped from where the one before ends
    Q, V = ik_closed_form(spec, flange_targets(np.concatenate([LP for LP, _ in legs]),
                                               np.concatenate([LQ for _, LQ in legs]), T_bp), [branch])
    if not V[:, 0].all():
        return None
    out, q_prev, i0 = [], q_start, 0
    for LP, _ in legs:
        ql = _unwrap_from(q_prev, Q[i0:i0 + len(LP), 0])
        i0 += len(LP)
        ql[0] = q_prev
        out.append(ql)
        q_prev = ql[-1]
    return out


def _with_reconfiguration(spec, legs, k, head, tail_q, qa, qb, T_bp, reconf_step):
    """The move's legs and knots with a joint-space line ``qa -> qb`` (knots <= ``reconf_step`` rad apart)
    inserted before leg ``k``, its positions and orientations the nozzle tip's along it."""
    m = max(2, int(np.ceil(np.abs(qb - qa).max() / max(reconf_step, 1e-4))) + 1)
    ql = _joint_line(qa, qb, m)
    F = fk(spec, ql) @ np.linalg.inv(mount_m())  # tool (nozzle tip) poses in the base frame, m
    Tp = np.linalg.inv(T_bp) @ F
    LP, LQ = Tp[:, :3, 3] * 1e3, rot_to_quat(Tp[:, :3, :3])
    return list(legs[:k]) + [(LP, LQ)] + list(legs[k:]), list(head) + [ql] + list(tail_q)


def _travel_joints(spec, legs, T_bp, branch: int, q_start: np.ndarray, q_end: np.ndarray,
                   branch_end: int | None = None, reconf_step: float = 0.005):
    """``(legs, joint knots of every leg)`` of a travel move: the IK of the run's branch, continuous from
    ``q_start`` and landing on ``q_end``. Where the next run's wrap joints sit whole turns away from where the
    legs arrive (the runs were unwound to stay within the joint limits), the turns are spread over the longest
    middle leg (the transfer at the safe height): the tool spins about its axis there, each knot a valid IK
    pose. When the next run uses another branch (``branch_end``), the arm reconfigures at the start of a
    middle leg -- the highest one (the earliest of equally high ones) where the run's branch follows the legs
    before it and the next run's branch the legs after it: a joint-space line (knots at most ``reconf_step``
    rad apart) between the two branches' solutions of that pose, inserted as a leg of its own whose positions
    are the nozzle tip's along it. Where no leg start allows that, the line goes from the highest start the
    run's branch reaches straight to the next run's configuration (the clearance check sees it)."""
    if branch_end is not None and branch_end != branch and len(legs) >= 1:
        # reconfigure at the top of the move, away from the part: the middle legs' starts from the highest
        # (the earliest of equally high ones: before the tool turns towards the next run's orientation),
        # the first where both branches' IK follow their legs (a branch cannot follow the tool through its
        # wrist singularity, e.g. while the tool turns upright)
        mids = list(range(1, len(legs) - 1)) or [0]
        order = sorted(mids, key=lambda i: (-round(float(legs[i][0][0, 2]), 0), i))
        for k in order:
            head = _legs_ik(spec, legs[:k], T_bp, branch, q_start) if k > 0 else []
            if head is None:
                continue
            P0, Q0 = legs[k][0][:1], legs[k][1][:1]
            qa = head[-1][-1] if head else q_start  # the print's branch at the start of leg k
            qb = _ik_branch_along(spec, flange_targets(P0, Q0, T_bp), branch_end, qa)[0]
            if not np.isfinite(qb).all():
                continue
            tail_q = _legs_ik(spec, legs[k:], T_bp, branch_end, qb)
            if tail_q is None:
                continue
            # whole turns of the wrap joints between the tail's arrival and the next run's start go into the
            # reconfiguration (a joint-space move anyway): the tail keeps exact IK poses and lands on q_end
            turns = np.zeros(6)
            for j in WRAP_JOINTS:
                turns[j] = 2 * np.pi * np.round((q_end[j] - tail_q[-1][-1][j]) / (2 * np.pi))
            tail_q = [x + turns[None] for x in tail_q]
            if np.abs(tail_q[-1][-1] - q_end).max() > 1e-6:  # the IK arrived elsewhere (another solution)
                continue
            tail_q[-1][-1] = q_end
            return _with_reconfiguration(spec, legs, k, head, tail_q, qa, tail_q[0][0], T_bp, reconf_step)
        # no leg start where both branches follow: a joint-space line from the highest start of a middle leg
        # (where the print's branch gets) straight to the next run's start
        k = order[0]
        head = _travel_joints(spec, legs[:k], T_bp, branch, q_start, None)[1] if k > 0 else []
        qa = head[-1][-1] if head else q_start
        tail_q = [_joint_line(q_end, q_end, len(L[0])) for L in legs[k:]]
        return _with_reconfiguration(spec, legs, k, head, tail_q, qa, q_end, T_bp, reconf_step)
    out = _legs_ik(spec, legs, T_bp, branch, q_start)
    if out and q_end is None:
        return legs, out
    if out:
        turns = np.zeros(6)
        for j in WRAP_JOINTS:
            turns[j] = 2 * np.pi * np.round((q_end[j] - out[-1][-1][j]) / (2 * np.pi))
        if np.any(turns != 0):
            mids = list(range(1, len(out) - 1)) or [0]
            k = max(mids, key=lambda i: len(out[i]))
            u = np.linspace(0.0, 1.0, len(out[k]))[:, None]
            out[k] = out[k] + u * turns[None]
            for i in range(k + 1, len(out)):
                out[i] = out[i] + turns[None]
        out[-1][-1] = q_end  # land exactly on the next run's configuration
        return legs, out
    # some leg has no IK solution of the branch: the joints hold, then a straight line in joint space
    # on the last leg (the travel knots' clearance check sees these configurations)
    res, q_prev = [], q_start
    for i, (LP, _) in enumerate(legs):
        q1 = q_end if (i == len(legs) - 1 and q_end is not None) else q_prev
        ql = _joint_line(q_prev, q1, len(LP))
        res.append(ql)
        q_prev = ql[-1]
    return legs, res


def _joint_line(q0, q1, m):
    u = np.linspace(0, 1, m)[:, None]
    return q0[None] + u * (q1 - q0)[None]


def _pinocchio_check(robot: str, q: np.ndarray, path: PrintPath, T_bp: np.ndarray, k: int = 400) -> float | None:
    """Nozzle-tip position error (mm) of Pinocchio's FK at a spread of waypoints against the targets."""
    from .model import load_model, pin_fk

    rows = _subsample(len(q), k)
    rows = rows[np.isfinite(q[rows]).all(1)]
    if len(rows) == 0:
        return None
    pm = load_model(robot)
    T = pin_fk(pm, q[rows], "nozzle_tip")
    tip_part = (np.linalg.inv(T_bp) @ T)[:, :3, 3] * 1e3
    return float(np.linalg.norm(tip_part - path.position[rows], axis=1).max())


def _pictures(plan: Plan, out: dict, dense_speed: list, cfg: TrajectoryConfig, lim: JointLimits) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, q, qd = out["t"], out["q"], out["qd"]
    step = max(1, len(t) // 20000)
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for j, name in enumerate(JOINT_NAMES):
        ax[0].plot(t[::step], q[::step, j], lw=0.8, label=name.replace("_joint", ""))
        ax[1].plot(t[::step], qd[::step, j], lw=0.8)
    ax[0].set_ylabel("q [rad]")
    ax[1].set_ylabel(f"qd [rad/s] (limit {lim.v.min():.2f})")
    ax[1].set_xlabel("t [s]")
    ax[0].legend(fontsize=7, ncol=6, loc="upper right")
    ax[0].set_title(f"{cfg.robot} joint trajectory ({len(t)} rows)")
    fig.tight_layout()
    f1 = "trajectory_joints.png"
    fig.savefig(plan.path(f1), dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    if dense_speed:
        D = np.concatenate(dense_speed)
        st = max(1, len(D) // 40000)
        D = D[::st]
        e = D[:, 3] > 0
        ax[0].plot(D[e, 0], D[e, 1], ".", ms=1, color="C0", label="nozzle speed, extruding (FK)")
        ax[0].plot(D[~e, 0], D[~e, 1], ".", ms=1, color="C1", label="travel")
    ax[0].axhline(cfg.speed_mm_s, color="k", ls="--", lw=0.6, label="command")
    ax[0].set_ylabel("speed [mm/s]")
    ax[0].legend(fontsize=7, loc="upper right")
    ax[1].plot(t[::step], out["flow"][::step], lw=0.8, color="C2")
    ax[1].set_ylabel("flow [mm$^3$/s]")
    ax[1].set_xlabel("t [s]")
    fig.tight_layout()
    f2 = "trajectory_speed_flow.png"
    fig.savefig(plan.path(f2), dpi=110)
    plt.close(fig)
    return [f1, f2]


__all__ = ["TrajectoryConfig", "run_trajectory", "load_print_path", "PrintPath", "rot_to_quat", "evaluate_branch",
           "dh_frames"]
