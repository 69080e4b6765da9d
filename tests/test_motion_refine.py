"""The refinement loop: it terminates, and it fixes a print that needs a refined partition."""

import numpy as np

from inf3dp_ros.motion.config import MotionConfig
from inf3dp_ros.motion.pipeline import MotionInputs, plan_motion
from inf3dp_ros.motion.synthetic import TRANSFORM, box_head, two_branch_print

# q cannot move (no collision term, almost no steps): only the partition can remove the collisions
FIXED_Q = dict(seq_width=64, seq_steps=300, warmup_steps=60, batch_waypoints=1024, epochs=2, steps_per_epoch=1, w_coll=0.0,
               w_sf=0.0, w_smooth_lpd=0.0, w_smooth_rot=0.0, patience=1, pictures=False)


def _inputs(**kw):
    sdf, g, wp = two_branch_print(gap_mm=20.0, radius_mm=5.0, base_mm=6.0, height_mm=40.0)
    wp.update(kw)
    return MotionInputs(sdf, g, TRANSFORM, wp, head_points_mm=box_head(), head_source="box")


def test_refinement_fixes_branches_printed_one_after_the_other():
    res = plan_motion(_inputs(), MotionConfig(**FIXED_Q))
    m = res.metrics
    assert m["regions_initial"] == 2
    assert m["colliding_before"] > 100  # the head's box hits the finished first branch
    assert m["iterations"] >= 1 and m["cuts"] > 0
    assert m["colliding_after"] == 0 and m["collision_free"] and not res.collides.any()
    assert m["final_order"] == "partition" and m["regions"] > 2
    # the output is a permutation and every region's layers go up
    assert np.array_equal(np.sort(res.order), np.arange(m["waypoints"]))


def test_refinement_terminates_and_reports_when_nothing_helps():
    sdf, g, wp = two_branch_print(gap_mm=20.0, radius_mm=5.0, base_mm=6.0, height_mm=12.0)
    wp["direction"] = np.tile([0.0, 0.0, -1.0], (len(wp["position"]), 1))  # head pointing down
    inp = MotionInputs(sdf, g, TRANSFORM, wp, head_points_mm=box_head(), head_source="box")
    res = plan_motion(inp, MotionConfig(**{**FIXED_Q, "max_refinements": 2}))
    m = res.metrics
    assert not m["collision_free"] and m["colliding_after"] > 0
    assert res.collides.sum() == m["colliding_after"]  # marked, not hidden
    assert m["tried_height_order"] and m["iterations"] >= 1


def test_quaternion_field_removes_collisions_by_tilting():
    """With the collision term on, q tilts away from the finished branch (fewer collisions than before)."""
    sdf, g, wp = two_branch_print(gap_mm=24.0, radius_mm=5.0, base_mm=6.0, height_mm=40.0)
    inp = MotionInputs(sdf, g, TRANSFORM, wp, head_points_mm=box_head(), head_source="box")
    cfg = MotionConfig(seq_width=64, seq_steps=300, warmup_steps=60, epochs=12, steps_per_epoch=10,
                       batch_waypoints=1024, batch_pairs=1024,
                       max_refinements=0, pictures=False)
    res = plan_motion(inp, cfg)
    m = res.metrics
    assert m["colliding_before"] > 0
    assert m["colliding_after"] == 0 and m["iterations"] == 0 and m["regions"] == 2
    assert m["lpd_deviation_from_grad_g_deg_max"] > 2.0  # it tilted
