"""The failure report on a small synthetic plan with collisions: regions with their print-order ranges and
bounding boxes, the known causes, what would help; `inf3dp plan` exits 3 with it and plan.json holds it; the
planner's job runner answers success false with its message."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from inf3dp_ros.plan import Plan, atomic_savez
from inf3dp_ros.report import below_platform, failure_report, format_report, stage_verdict
from inf3dp_ros.robot.synthetic import layered_cylinder, write_plan

REPO = Path(__file__).resolve().parents[1]
COW = str(REPO / "examples" / "models" / "cow.obj")


def _tilted(n: int, deg: float) -> np.ndarray:
    """Quaternions (w, x, y, z) of a tool tilted ``deg`` about y."""
    a = math.radians(deg) / 2
    return np.tile([math.cos(a), 0.0, math.sin(a), 0.0], (n, 1))


def _colliding_plan(root: Path) -> tuple[Plan, np.ndarray, np.ndarray]:
    """A layered cylinder (8 layers of 0.8 mm) whose first layer's frames tilt the head into the platform and
    whose 7th layer collides upright; returns the plan and the two colliding print-order ranges."""
    wp = layered_cylinder(radius_mm=25.0, layers=8, layer_mm=0.8)
    plan = write_plan(root, wp)
    with np.load(plan.path("motion.npz")) as z:
        m = dict(z)
    layer = wp["layer"][m["order"]]
    low = np.flatnonzero(layer == 0)[:40]
    high = np.flatnonzero(layer == 6)[10:70]
    m["quaternion"][low] = _tilted(len(low), 80.0)
    m["collides"][low] = True
    m["collides"][high] = True
    atomic_savez(plan.path("motion.npz"), **m)
    plan.record_stage("motion", metrics={"waypoints": len(layer), "colliding_after": int(m["collides"].sum()),
                                         "repair_rounds": 2})
    return plan, low, high


def test_regions_causes_and_suggestions(tmp_path):
    plan, low, high = _colliding_plan(tmp_path / "p")
    with np.load(plan.path("motion.npz")) as z:
        order, quat = z["order"], z["quaternion"]
    with np.load(plan.path("waypoints.npz")) as z:
        P = z["position"][order]
    assert below_platform(P[low], quat[low]).all() and not below_platform(P[high], quat[high]).any()
    rep = failure_report(plan, "motion")
    assert rep["summary"]["motion_colliding_waypoints"] == len(low) + len(high)
    r1, r2 = rep["regions"]  # the larger first
    assert (r1["name"], r1["first"], r1["last"], r1["count"]) == ("R1", high[0], high[-1], len(high))
    assert (r2["first"], r2["last"], r2["count"]) == (low[0], low[-1], len(low))
    assert np.allclose(r1["bbox_mm"], np.round([P[high].min(0), P[high].max(0)], 1))
    assert r2["reasons"] == {"below the platform": len(low)}
    assert r1["reasons"] == {"no collision-free tool frame found by the frame search (within its budget)": len(high)}
    text = format_report(rep)
    assert "60 waypoints" not in text.splitlines()[0] and f"{len(low) + len(high)} waypoints still collide" in text
    z0, z1 = r1["bbox_mm"][0][2], r1["bbox_mm"][1][2]
    assert f"R1 [motion] waypoints {high[0]}-{high[-1]} ({len(high)})" in text and f"z {z0:g}..{z1:g}" in text
    assert "--up auto" in text and "1.2 mm printer profile" in text and "--height" in text
    assert "flatter base" in text  # the cause below the platform has its own advice


def test_trajectory_contacts_and_unreachable_waypoints(tmp_path):
    plan, low, high = _colliding_plan(tmp_path / "p")
    with np.load(plan.path("motion.npz")) as z:
        m = dict(z)
    m["collides"][:] = False
    m["quaternion"][low] = _tilted(len(low), 0.0)
    atomic_savez(plan.path("motion.npz"), **m)
    plan.record_stage("motion", metrics={"colliding_after": 0})
    n = len(m["order"])
    from inf3dp_ros.robot.clearance import BODY_NAMES

    ikr = np.zeros(n, np.uint8)
    ikr[5:9] = 1
    clr = np.full(n, 5.0)
    clr[200:230] = -0.4
    body = np.full(n, BODY_NAMES.index("extruder"))
    body[200:230] = BODY_NAMES.index("forearm_link")
    atomic_savez(plan.path("trajectory.npz"), wp_order=m["order"], wp_ik_reason=ikr, wp_clearance_mm=clr,
                 wp_body=body, body_names=np.array(BODY_NAMES))
    plan.record_stage("trajectory", config={"clearance": {"safety_mm": 0.0}},
                      metrics={"ok": False, "unreachable_waypoints": 4, "colliding_waypoints": 30, "limits_ok": True})
    assert failure_report(plan, "motion") is None  # the motion stage alone is clean
    rep = failure_report(plan, "trajectory")
    regions = {(r["first"], r["last"]): r for r in rep["regions"]}
    assert regions[(200, 229)]["reasons"] == {"the forearm_link touches the print": 30}
    assert regions[(5, 8)]["reasons"] == {"IK: unreachable by the arm": 4}
    text = format_report(rep)
    assert "30 waypoints in contact and 4 unreachable" in text and "closer to the robot" in text


def test_plan_exits_3_with_the_report_in_plan_json(tmp_path, monkeypatch, capsys):
    import inf3dp_ros.fields.pipeline as fp
    import inf3dp_ros.motion.pipeline as mp
    import inf3dp_ros.toolpath.pipeline as tp
    from inf3dp_ros.cli import main

    out = tmp_path / "o"

    def fields(model, out_dir, cfg, progress=None, overwrite=False):
        return _colliding_plan(Path(out_dir))[0]

    monkeypatch.setattr(fp, "run_fields", fields)
    monkeypatch.setattr(tp, "run_toolpath", lambda plan, cfg, progress=None: {})
    monkeypatch.setattr(mp, "run_motion", lambda plan, cfg, progress=None: plan.stage("motion")["metrics"])
    assert main(["plan", COW, "--out", str(out), "--stop-after", "motion", "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "Traceback" not in err and "the plan cannot be printed as it is" in err and "R1 [motion]" in err
    assert str(out / "failure_regions.png") in err
    meta = json.loads((out / "plan.json").read_text())
    assert [r["name"] for r in meta["failure_report"]["regions"]] == ["R1", "R2"]
    assert (out / "failure_regions.png").stat().st_size > 10_000


def test_clean_plan_has_no_report_and_services_fail_with_it(tmp_path):
    pytest.importorskip("nodes.jobs")
    from nodes.jobs import JobRunner

    wp = layered_cylinder(radius_mm=25.0, layers=3)
    plan = write_plan(tmp_path / "clean", wp)
    plan.record_stage("motion", metrics={"colliding_after": 0})
    assert stage_verdict(plan, "motion") is None and "failure_report" not in Plan.load(plan.root).meta
    bad, _, _ = _colliding_plan(tmp_path / "bad")
    jobs = JobRunner(lambda d: None)
    assert jobs.try_start("plan_motion", str(bad.root)) == ""

    def work(progress):
        why = stage_verdict(bad, "motion", pictures=False)
        return {"colliding_after": 100, "_message": why, "_failed": True}

    ok, msg, res = jobs.run(work)
    assert not ok and msg.startswith("the plan cannot be printed as it is") and res["colliding_after"] == 100
    assert jobs.state == "failed" and not jobs.busy
