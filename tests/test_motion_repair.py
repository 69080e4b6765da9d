"""Orientation repair and the collision-constrained frame smoothing, on analytic collision predicates."""

import numpy as np
import torch

from inf3dp_ros.motion.quat import frames_from_directions, matrix_to_quat, quat_to_matrix
from inf3dp_ros.motion.repair import _rot_axis_angle, repair_orientations, smooth_frames


def _tilt_frames(tilt_deg: np.ndarray) -> np.ndarray:
    """Frames whose LPD is world +z tilted about world y by ``tilt_deg``."""
    return matrix_to_quat(np.stack([_rot_axis_angle((0, 1.0, 0), np.radians(t)) for t in tilt_deg]))


def _tilt_of(q: np.ndarray) -> np.ndarray:
    z = quat_to_matrix(torch.as_tensor(q)).numpy()[:, :, 2]
    return np.degrees(np.arctan2(z[:, 0], z[:, 2]))


def _wall_scene():
    """Waypoints 1 mm apart on a line; those in [20, 30] mm need an LPD tilted >= 30 degrees about y (a wall
    on the other side), the others are free at any tilt. Returns x, positions, that span, the check, the
    base frames (LPD +z) and the shell flags (none)."""
    x = np.arange(0.0, 51.0)
    P = np.stack([x, np.zeros_like(x), np.zeros_like(x)], 1)
    need = (x >= 20) & (x <= 30)

    def check_rows(rows, q):
        return need[rows] & (_tilt_of(np.asarray(q)) < 30.0 - 1e-9)

    return x, P, need, check_rows, _tilt_frames(np.zeros(len(x))), np.zeros(len(x), dtype=bool)


def test_smoothing_spreads_a_repair_and_keeps_every_frame_collision_free():
    x, P, need, check_rows, base, shell = _wall_scene()
    Q = base.copy()
    Q[need] = _tilt_frames(np.full(need.sum(), 30.0))  # the repair's result: a 30 degree jump at both ends
    res = smooth_frames(Q, P, base, np.flatnonzero(need), check_rows, shell, np.zeros((len(x), 3)), 0.64,
                        radius_mm=2.5, neighbours=4, iterations=200)
    t = _tilt_of(res.quaternion)
    assert not check_rows(np.arange(len(x)), res.quaternion).any()  # still collision-free everywhere
    assert np.abs(np.diff(t)).max() < 0.5 * 30.0  # the jump is spread over the neighbours
    assert abs(t[0]) < 1.0 and abs(t[-1]) < 1.0  # far from the wall the frames relax back to the base
    assert res.moves_accepted > 0 and res.moves_rejected > 0  # moves into the wall were refused


def test_smoothing_moves_only_the_movable_frames():
    # the same scene, every frame off its base by 10 degrees (smoothed some other way): unmasked, the
    # smoothing relaxes frames far from the wall too; with a mask around the repaired span only those move
    x, P, need, check_rows, base, shell = _wall_scene()
    Q = _tilt_frames(np.where(need, 30.0, 10.0))
    kw = dict(radius_mm=2.5, neighbours=4, iterations=200)
    free = smooth_frames(Q, P, base, np.flatnonzero(need), check_rows, shell, np.zeros((len(x), 3)), 0.64, **kw)
    assert abs(_tilt_of(free.quaternion)[0]) < 5.0  # relaxed towards the base far away
    movable = (x >= 15) & (x <= 35)
    res = smooth_frames(Q, P, base, np.flatnonzero(need), check_rows, shell, np.zeros((len(x), 3)), 0.64,
                        movable=movable, **kw)
    assert np.array_equal(res.quaternion[~movable], Q[~movable])  # untouched outside the mask
    assert not np.allclose(res.quaternion[movable & ~need], Q[movable & ~need])  # smoothed inside it
    assert not check_rows(np.arange(len(x)), res.quaternion).any()


def test_dense_search_around_the_layer_normal_finds_a_far_frame():
    # one waypoint whose only collision-free frames have their LPD within 4 degrees of a direction 150
    # degrees away from the current LPD: the local set (tilts up to 60 degrees) cannot reach it, the same
    # set around the given centre frame can
    target = np.array([np.sin(np.radians(150)), 0.0, np.cos(np.radians(150))])

    def check_rows(rows, q):
        z = quat_to_matrix(torch.as_tensor(np.asarray(q))).numpy()[:, :, 2]
        return (z @ target) < np.cos(np.radians(4.0))

    Q = _tilt_frames(np.zeros(1))
    shell, normal = np.zeros(1, dtype=bool), np.zeros((1, 3))
    kw = dict(tilts_deg=(10, 20, 30, 45, 60), azimuths=8, spins_deg=(0, 90, 180, 270), vertical=False)
    local = repair_orientations(np.array([0]), Q, check_rows, shell, normal, 0.64, **kw)
    assert not local.fixed[0]
    centred = repair_orientations(np.array([0]), Q, check_rows, shell, normal, 0.64,
                                  centres=frames_from_directions(target[None]), **kw)
    assert centred.fixed[0] and not check_rows([0], centred.quaternion)[0]
    assert abs(centred.angle_deg[0] - 150.0) < 5.0  # the rotation is measured from the current frame


def test_support_free_only_rows_accept_only_support_free_frames():
    # a collision-free shell waypoint whose LPD (world +z) is along its surface normal: not support-free; the
    # repair may replace its frame only by a support-free one (LPD within 40 degrees of the tangent plane)
    normal = np.array([[0.0, 0.0, 1.0]])
    Q = _tilt_frames(np.zeros(1))
    sin_a = np.sin(np.radians(40.0))
    free = lambda rows, q: np.zeros(len(rows), dtype=bool)  # noqa: E731 - nothing collides
    r = repair_orientations(np.array([0]), Q, free, np.array([True]), normal, sin_a, tilts_deg=(10, 30, 60),
                            azimuths=4, spins_deg=(0,), vertical=False, need_sf=np.array([True]))
    assert r.fixed[0] and r.support_free[0]
    z = quat_to_matrix(torch.as_tensor(r.quaternion)).numpy()[0, :, 2]
    assert abs(z @ normal[0]) <= sin_a + 1e-9 and r.angle_deg[0] > 45  # the 10/30 degree tilts are not enough
