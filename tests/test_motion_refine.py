"""The refinement loop: it terminates, and it fixes a print that needs a refined partition."""

import numpy as np

from inf3dp_ros.motion.config import MotionConfig
from inf3dp_ros.motion.pipeline import MotionInputs, plan_motion
from inf3dp_ros.motion.synthetic import TRANSFORM, box_head, two_branch_print

# q cannot move (no collision term, almost no steps, no orientation repair): only the partition can remove
# the collisions
FIXED_Q = dict(seq_width=64, seq_steps=300, warmup_steps=60, batch_waypoints=1024, epochs=2, steps_per_epoch=1,
               w_coll=0.0, w_sf=0.0, w_smooth_lpd=0.0, w_smooth_rot=0.0, patience=1, pictures=False, repair_rounds=0)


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


def test_orientation_repair_fixes_what_training_leaves():
    """Without the collision term q cannot move; the repair's frame search removes the collisions in the
    first iteration (no partition refinement), and every repaired waypoint is checked exactly."""
    cfg = MotionConfig(**{**FIXED_Q, "repair_rounds": 3, "max_refinements": 0})
    res = plan_motion(_inputs(), cfg)
    m = res.metrics
    assert m["colliding_before"] > 100
    assert m["repair_rounds"] >= 1 and m["repaired_waypoints"] > 0 and m["repair_candidates_checked"] > 0
    assert m["colliding_after"] == 0 and m["collision_free"] and not res.collides.any()
    assert m["iterations"] == 0 and m["regions"] == 2
    # the final smoothing along the print order ran under the same check and left it collision-free
    assert m["path_smooth_rounds"] >= 1 and m["path_smooth_moved"] > 0
    assert m["path_roughness_p99_deg"] <= m["path_roughness_p99_deg_before"]


def test_local_candidates_are_rotations_sorted_by_angle():
    from inf3dp_ros.motion.repair import local_candidates

    R, ang = local_candidates((10.0, 30.0), 4, (0.0, 90.0, 180.0))
    assert len(R) == 2 + 2 * 4 * 3  # spins alone (no identity), then tilt x azimuth x spin
    assert np.allclose(np.einsum("kij,kil->kjl", R, R), np.eye(3), atol=1e-12)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.all(np.diff(ang) >= -1e-12) and ang[0] > 0
    tilt = np.degrees(np.arccos(np.clip(R[:, 2, 2], -1, 1)))
    assert set(np.round(tilt).astype(int)) == {0, 10, 30}


def test_repaired_frames_stay_within_the_tilt_limit():
    """Frames the repair and the smoothing choose keep their LPD within ``max_lpd_tilt_deg`` of the vertical
    (the robot's reach); without the limit the same print gets frames beyond it."""
    def tilts(limit):
        cfg = MotionConfig(**{**FIXED_Q, "repair_rounds": 3, "max_refinements": 0, "max_lpd_tilt_deg": limit})
        res = plan_motion(_inputs(), cfg)
        q = res.quaternion
        z = 1.0 - 2.0 * (q[:, 1] ** 2 + q[:, 2] ** 2)
        return np.degrees(np.arccos(np.clip(z, -1, 1))), res.metrics

    free, _ = tilts(180.0)
    assert free.max() > 25.0
    lim, m = tilts(20.0)
    assert lim.max() <= 20.0 + 1e-3  # the field's frames here are vertical: every tilt is a chosen one
    assert m["repaired_waypoints"] > 0


def test_incremental_exact_check_equals_a_fresh_one():
    """Under an unchanged sequence the stage re-checks only the waypoints whose frames changed; the result
    (verdicts, counts, platform and foreign flags, near pairs) equals a check of every waypoint."""
    import torch

    from inf3dp_ros.motion.partition import decompose
    from inf3dp_ros.motion.pipeline import MotionProblem

    pb = MotionProblem(_inputs(), MotionConfig(**FIXED_Q)).setup()
    seq, lab = pb.sequence_for(decompose(pb.graph, set(), pb.base), "partition")
    pb.seq = seq
    pb.trainer.set_sequence(seq, seq.T(pb.gp, lab), lab, pb.gp)
    Q = pb.trainer.predict()
    first = pb.check(Q)
    assert first.n_colliding > 0
    rng = np.random.default_rng(0)
    rows = rng.choice(pb.N, max(3, pb.N // 20), replace=False)
    Q2 = Q.clone()
    Q2[rows] = torch.nn.functional.normalize(Q2[rows] + torch.as_tensor(rng.normal(0, 0.4, (len(rows), 4)),
                                                                          dtype=Q.dtype), dim=1)
    inc = pb.check(Q2)
    pb._last_check = None
    fresh = pb.check(Q2)
    assert not np.array_equal(inc.collides, first.collides)  # the changed frames were checked again
    for f in ("collides", "n_points", "platform", "foreign_above"):
        assert np.array_equal(getattr(inc, f), getattr(fresh, f)), f
    key = lambda r: sorted(zip(r.near_wp.tolist(), r.near_cluster.tolist(), r.near_colliding.tolist()))  # noqa: E731
    assert key(inc) == key(fresh)


def test_a_search_that_found_nothing_is_not_repeated(monkeypatch):
    """A waypoint's verdict depends only on its own frame and the check, so once a search level has tried
    every candidate around a frame in vain, later repair rounds do not search that level around that frame
    again (they go on to the next level, and after the dense one stop); and a print order in which the
    waypoints left colliding stay stuck is not trained."""
    import inf3dp_ros.motion.pipeline as mp

    stuck = np.arange(0, 40, 8)  # waypoints no frame clears (whatever the check would say)
    calls = []
    orig_check, orig_rows, orig_search = mp.MotionProblem.check, mp.MotionProblem.check_rows, mp.repair_orientations

    def check(self, Q):
        r = orig_check(self, Q)
        r.collides[stuck] = True
        return r

    def check_rows(self, rows, Q):
        return orig_rows(self, rows, Q) | np.isin(rows, stuck)

    seqs = []  # the checks searched under (kept alive: their ids stay distinct)

    def search(rows, Q, check_rows, *a, **kw):
        seqs.append(check_rows.__self__.seq)
        calls.extend((int(r), len(kw["tilts_deg"]), Q[r].tobytes(), id(seqs[-1])) for r in rows if r in stuck)
        return orig_search(rows, Q, check_rows, *a, **kw)

    monkeypatch.setattr(mp.MotionProblem, "check", check)
    monkeypatch.setattr(mp.MotionProblem, "check_rows", check_rows)
    monkeypatch.setattr(mp, "repair_orientations", search)
    cfg = MotionConfig(**{**FIXED_Q, "repair_rounds": 5, "max_refinements": 0, "path_smooth_mm": 0.0,
                          "verify_beads": False, "repair_dense_azimuths": 6, "repair_dense_spins_deg": (0.0, 90.0)})
    res = plan_motion(_inputs(), cfg)
    assert res.metrics["colliding_after"] >= len(stuck)
    levels = {len(cfg.repair_tilts_deg), len(cfg.repair_wide_tilts_deg), len(cfg.repair_dense_tilts_deg)}
    assert {c[1] for c in calls} == levels  # every level was tried for the stuck waypoints...
    assert len(calls) == len(set(calls))  # ...each once around a frame under one check
    # the probe of the order T = g searched them under its sequence too, found them stuck, and so that order
    # was not trained (one iteration's epochs only)
    assert res.metrics["futile_orders_skipped"] == 1 and res.metrics["tried_height_order"]
    assert {h[0] for h in res.history} == {0}
