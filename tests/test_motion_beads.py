"""The motion stage's final check against the robot stage's bead model (``MotionConfig.verify_beads``)."""

from dataclasses import replace

import numpy as np

import inf3dp_ros.motion.pipeline as mp
from inf3dp_ros.motion.config import MotionConfig
from inf3dp_ros.motion.synthetic import TRANSFORM, box_head, two_branch_print
from inf3dp_ros.robot.clearance import ClearanceConfig, check_clearance
from inf3dp_ros.robot.description import MOUNT_MM, get_robot
from inf3dp_ros.robot.ik import quat_to_rot

FAST = dict(seq_width=64, seq_steps=200, warmup_steps=40, batch_waypoints=512, epochs=2, steps_per_epoch=1, w_coll=0.0,
            w_sf=0.0, w_smooth_lpd=0.0, w_smooth_rot=0.0, patience=1, pictures=False, repair_rounds=3,
            max_refinements=0, path_smooth_mm=0.0)


def _strict_scene(monkeypatch, margin_mm: float = 0.5):
    """Two branches and a small box head (the bead check is costly), with a margin on the bead model, so
    that frames the exact check accepts get flagged. Returns the inputs, waypoints and head."""
    sdf, g, wp = two_branch_print(gap_mm=20.0, radius_mm=5.0, base_mm=6.0, height_mm=8.0)
    head = box_head(width_mm=(12.0, 12.0), z1_mm=30.0, spacing_mm=4.0)
    inp = mp.MotionInputs(sdf, g, TRANSFORM, wp, head_points_mm=head, head_source="box")
    setup = mp.MotionProblem.bead_setup

    def stricter(self, order):
        setup(self, order)
        self._bead["cfg"] = replace(self._bead["cfg"], safety_mm=margin_mm,
                                    report_mm=max(self._bead["cfg"].report_mm, margin_mm))

    monkeypatch.setattr(mp.MotionProblem, "bead_setup", stricter)
    return inp, wp, head


def test_frames_the_bead_model_flags_are_repaired_under_both_checks(monkeypatch):
    inp, wp, head = _strict_scene(monkeypatch)
    res = mp.plan_motion(inp, MotionConfig(**FAST, verify_beads=True))
    m = res.metrics
    assert m["bead_contacts_before"] > 0
    assert m["bead_contacts_after"] == 0 and m["colliding_after"] == 0 and not res.collides.any()
    # independently: the robot stage's check of the output frames, in the output order, with the same margin
    order, q = res.order, res.quaternion
    P = wp["position"][order]
    n = wp["direction"][order] / np.linalg.norm(wp["direction"][order], axis=1, keepdims=True)
    T = np.zeros((len(P), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = quat_to_rot(q), P, 1.0
    cr = check_clearance(get_robot("ur5e"), np.zeros((len(P), 6)), np.eye(4), P, n, wp["width"][order],
                         wp["height"][order], ClearanceConfig(safety_mm=0.5), extruder_pts_mm=head,
                         k_of=np.arange(len(P)), only_bodies=("extruder",), flange_part_mm=T @ MOUNT_MM)
    assert not cr.collides.any()
    assert MotionConfig().verify_beads  # on by default: the robot stage's check then agrees


def test_the_bead_check_reports_its_contacts_when_time_has_run_out(monkeypatch):
    # the same scene with no time at all and a margin that flags the field's own frames: nothing is
    # repaired, but the bead check still runs and its contacts are reported as colliding (not skipped)
    inp, _, _ = _strict_scene(monkeypatch, margin_mm=3.0)
    res = mp.plan_motion(inp, MotionConfig(**FAST, time_limit_s=0.0))
    m = res.metrics
    assert m["stopped_by_time_limit"]
    assert m["bead_contacts_before"] > 0 and m["bead_contacts_after"] == m["bead_contacts_before"]
    assert m["colliding_after"] >= m["bead_contacts_after"] and res.collides.sum() >= m["bead_contacts_after"]
    assert not m["collision_free"]
