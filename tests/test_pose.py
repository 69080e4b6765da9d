"""Pose search (`--up auto`): candidate rotations, the printability estimate on parts whose best pose is known,
the chosen pose applied as the part transform, recorded in plan.json with every candidate and drawn."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from inf3dp_ros.errors import InputError
from inf3dp_ros.geometry.part import PartConfig, load_part
from inf3dp_ros.geometry.pose import PoseConfig, fibonacci_sphere, rotation_for, search_pose


def test_rotations_and_the_candidate_sphere():
    rng = np.random.default_rng(0)
    for u in list(rng.normal(size=(20, 3))) + [np.array([0, 0, -1.0]), np.array([0, 0, 1.0])]:
        u = u / np.linalg.norm(u)
        for turn in (0.0, 90.0, 215.0):
            R = rotation_for(u, turn)
            assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
            assert np.allclose(R @ u, [0, 0, 1.0])
    assert np.allclose(rotation_for(np.array([0, 0, 1.0]), 90.0) @ [1.0, 0, 0], [0, 1.0, 0])
    d = fibonacci_sphere(100)
    assert np.allclose(np.linalg.norm(d, axis=1), 1.0)
    # spread over the whole sphere: every direction has a candidate within 20 degrees
    probe = rng.normal(size=(500, 3))
    probe /= np.linalg.norm(probe, axis=1, keepdims=True)
    assert np.degrees(np.arccos((probe @ d.T).max(1))).max() < 20.0


def _cone_pointing(d: np.ndarray) -> trimesh.Trimesh:
    """A flat cone (base radius 30, height 15: its side 27 degrees from the horizontal) whose apex points along
    the file direction ``d``."""
    cone = trimesh.creation.cone(radius=30.0, height=15.0, sections=48)
    T = np.eye(4)
    T[:3, :3] = rotation_for(d, 0.0).T  # +z (the apex) -> d
    cone.apply_transform(T)
    return cone


def test_a_cone_goes_on_its_base():
    d = np.array([0.3, -0.8, 0.5])
    d /= np.linalg.norm(d)
    cone = _cone_pointing(d)
    res = search_pose(cone.vertices, cone.faces, height_mm=60.0,
                      cfg=PoseConfig(directions=40, samples=3000, grid=32, rest_poses=4))
    best = res.chosen
    # the base disk is the largest face of the hull: resting on it is a candidate, and the best one
    assert np.allclose(best.up, d, atol=1e-6)
    assert best.overhang < 0.02 and best.base_area_mm2 > 1000.0
    # upside down: the whole slanted side overhangs, nothing rests on the platform but the tip
    worst = min(res.candidates, key=lambda c: np.dot(c.up, d))
    assert np.dot(worst.up, d) < -0.95
    assert worst.overhang > 0.5 and worst.score > best.score + 0.5
    assert res.ranking()[0] == res.best and len(res.candidates) == 40 + 6 + 4


def test_the_turn_puts_an_overhang_on_the_robots_side():
    # a prism leaning 45 degrees towards file +y: standing on z, its +y side overhangs outwards-and-down
    base = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    lo = np.column_stack([base, np.zeros(4)])
    hi = np.column_stack([base + [0, 30.0], np.full(4, 30.0)])
    prism = trimesh.convex.convex_hull(np.vstack([lo, hi]))
    res = search_pose(prism.vertices, prism.faces, height_mm=60.0,
                      cfg=PoseConfig(directions=20, turns=12, samples=3000, grid=32))
    upright = next(c for c in res.candidates if np.allclose(c.up, [0, 0, 1.0]))
    assert upright.overhang > 0.1
    # the overhang's outward side (file +y) faces the robot (part -x) once turned
    assert np.allclose(upright.rotation() @ [0, 1.0, 0], [-1.0, 0, 0], atol=1e-9)
    assert upright.turn_deg == 90.0 and upright.away == pytest.approx(0.0)


def test_auto_pose_becomes_the_part_transform(tmp_path):
    d = np.array([-1.0, 0.0, 0.0])
    f = tmp_path / "cone.stl"
    _cone_pointing(d).export(f)
    part = load_part(f, PartConfig(height_mm=40.0, up="auto", pose=PoseConfig(directions=40, samples=3000, grid=32)))
    assert part.pose is not None
    R = np.asarray(part.transform.source_to_part_rotation).reshape(3, 3)
    assert np.allclose(R, part.pose.rotation)
    assert np.allclose(R @ d, [0, 0, 1.0], atol=1e-9)  # on its base: -x up exactly
    lo, hi = part.bounds_mm()
    assert lo[2] == pytest.approx(0.0, abs=1e-9) and hi[2] == pytest.approx(40.0)
    # the recorded rotation loads the same part again without a search (as the later stages do)
    again = load_part(f, PartConfig(height_mm=40.0, rotation=tuple(R.reshape(-1))))
    assert again.pose is None and np.allclose(again.vertices_mm, part.vertices_mm)
    with pytest.raises(InputError, match="not a rotation matrix"):
        load_part(f, PartConfig(rotation=(1.0, 0, 0, 0, 2.0, 0, 0, 0, 1.0)))


def test_pose_recorded_with_every_candidate_and_drawn(tmp_path):
    from inf3dp_ros.fields.pipeline import record_pose
    from inf3dp_ros.plan import Plan

    f = tmp_path / "cone.obj"
    _cone_pointing(np.array([0.0, 1.0, 0.0])).export(f)
    pose = PoseConfig(directions=30, samples=3000, grid=32, rest_poses=5)
    part = load_part(f, PartConfig(height_mm=30.0, up="auto", pose=pose))
    plan = Plan.create(tmp_path / "plan", str(f), part.transform, 30.0, part.kind)
    assert record_pose(plan, part) == ["pose_ranking.png"]
    meta = json.loads((tmp_path / "plan" / "plan.json").read_text())
    pose = meta["pose"]
    assert len(pose["candidates"]) == 30 + 6 + 5
    scores = [c["score"] for c in pose["candidates"]]
    assert pose["chosen"]["score"] == min(scores) and pose["chosen"]["index"] == int(np.argmin(scores))
    assert np.allclose(np.asarray(meta["transform"]["source_to_part_rotation"]).reshape(3, 3),
                       pose["chosen"]["rotation"])
    assert (tmp_path / "plan" / "pose_ranking.png").stat().st_size > 10_000
    # a pose given by the user: nothing recorded
    fixed = load_part(f, PartConfig(height_mm=30.0, up="y"))
    assert fixed.pose is None and record_pose(plan, fixed) == []


def test_service_and_cli_accept_auto(tmp_path):
    import argparse

    from inf3dp_ros.fields.cli import add_arguments
    from inf3dp_ros.ros_io.requests import train_fields_request

    p = argparse.ArgumentParser()
    add_arguments(p)
    assert p.parse_args(["m.obj", "--out", "o", "--up", "auto"]).up == "auto"
    (tmp_path / "models").mkdir()
    model = tmp_path / "models" / "cone.obj"
    _cone_pointing(np.array([0, 0, 1.0])).export(model)
    job = train_fields_request(str(model), "p", 0.0, "auto", '{"pose": {"directions": 50}}', str(tmp_path / "models"),
                               str(tmp_path / "plans"))
    assert job.config.up == "auto" and job.config.pose.directions == 50
    with pytest.raises(InputError, match="pose.directions"):
        train_fields_request(str(model), "p", 0.0, "auto", '{"pose": {"directions": 0}}', str(tmp_path / "models"),
                             str(tmp_path / "plans"))
    with pytest.raises(InputError, match="auto"):
        train_fields_request(str(model), "p", 0.0, "sideways", "", str(tmp_path / "models"), str(tmp_path / "plans"))
