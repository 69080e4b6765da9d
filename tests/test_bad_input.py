"""Hostile input, one test per case: a clear message and a non-zero exit (or a refused request), nothing of the
user's touched, no work started. None of these trains a network."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from inf3dp_ros.cli import main
from inf3dp_ros.errors import InputError, PlanError
from inf3dp_ros.fields.io import save_field
from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig
from inf3dp_ros.plan import PartTransform, Plan
from inf3dp_ros.robot.synthetic import helix_path, write_plan

REPO = Path(__file__).resolve().parents[1]
COW = str(REPO / "examples" / "models" / "cow.obj")


@pytest.fixture
def no_training(monkeypatch):
    """Any stage that starts work fails the test: every refusal must come before it."""
    import inf3dp_ros.fields.pipeline as fp

    def boom(*a, **k):
        raise AssertionError("a stage started although the input should have been refused")

    monkeypatch.setattr(fp, "run_fields", boom)
    return boom


def _err(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return err


def _field_plan(root: Path) -> Path:
    """A plan with (untrained, tiny) saved fields: enough for the loaders."""
    plan = Plan.create(root, source="synthetic", transform=PartTransform(20.0, (0.0, 0.0, 10.0)), height_mm=20.0,
                       input_kind="points")
    (root / "fields").mkdir()
    torch.manual_seed(0)
    for name in ("sdf", "guidance", "infill_0"):
        save_field(root / "fields" / f"{name}.pt", ScalarField(Siren(SirenConfig(width=8, depth=2))), kind=name)
    plan.record_stage("fields", files=["fields/sdf.pt", "fields/guidance.pt"])
    return root


# ---- --device --------------------------------------------------------------------------------------------

@pytest.mark.parametrize("device,cuda,count,msg", [
    ("cuda", False, 0, "CUDA is not available"),
    ("cuda:1", True, 1, "has 1 CUDA device(s), cuda:0"),
    ("banana", False, 0, "is not a device; use auto, cpu, cuda or cuda:N"),
])
def test_fields_device_refused_before_work(tmp_path, capsys, monkeypatch, no_training, device, cuda, count, msg):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    out = tmp_path / "out"
    assert main(["fields", COW, "--out", str(out), "--device", device, "--quiet"]) == 2
    assert msg in _err(capsys)
    assert not out.exists()


def test_device_checks_in_the_library(monkeypatch):
    from inf3dp_ros.device import pick_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(InputError, match="CUDA is not available"):
        pick_device("cuda:0")
    monkeypatch.setenv("INF3DP_DEVICE", "tpu")
    with pytest.raises(InputError, match="INF3DP_DEVICE"):
        pick_device("auto")
    monkeypatch.delenv("INF3DP_DEVICE")
    assert pick_device("auto").type == "cpu" and pick_device("CPU").type == "cpu"


# ---- --out ------------------------------------------------------------------------------------------------

def test_out_existing_file_and_unwritable_path(tmp_path, capsys, no_training):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    assert main(["fields", COW, "--out", str(f), "--quiet"]) == 2
    assert "is an existing file" in _err(capsys)
    assert f.read_text() == "mine"
    assert main(["fields", COW, "--out", "/proc/x", "--quiet"]) == 2
    assert "cannot be written" in _err(capsys)
    assert main(["fields", COW, "--out", str(f / "sub"), "--quiet"]) == 2  # a path through a file
    assert "is a file" in _err(capsys)


def test_out_directory_with_user_files_refused_unless_overwrite(tmp_path, capsys, no_training):
    d = tmp_path / "mine"
    d.mkdir()
    (d / "thesis.tex").write_text("keep")
    assert main(["plan", COW, "--out", str(d), "--quiet"]) == 2
    err = _err(capsys)
    assert "holds other files (thesis.tex)" in err and "--overwrite" in err
    assert sorted(os.listdir(d)) == ["thesis.tex"] and (d / "thesis.tex").read_text() == "keep"
    # with --overwrite it is accepted (the stage would write among them); an existing plan is fine too
    import argparse

    from inf3dp_ros.fields.cli import add_arguments, prepare

    p = argparse.ArgumentParser()
    add_arguments(p)
    _, out = prepare(p.parse_args([COW, "--out", str(d), "--overwrite"]))
    assert out == d and sorted(os.listdir(d)) == ["thesis.tex"]
    plan_dir = _field_plan(tmp_path / "plan")
    prepare(p.parse_args([COW, "--out", str(plan_dir), "--overwrite"]))
    # the library refuses it as well (the service path: no overwrite of other files)
    from inf3dp_ros.validation import check_output_dir

    with pytest.raises(InputError, match="holds other files"):
        check_output_dir(d, allow_other=False, what="plan_dir")
    assert check_output_dir(plan_dir) == plan_dir


# ---- damaged plan files -----------------------------------------------------------------------------------

def test_truncated_field_names_file_and_command(tmp_path, capsys):
    d = _field_plan(tmp_path / "p")
    f = d / "fields" / "sdf.pt"
    data = f.read_bytes()
    f.write_bytes(data[: len(data) // 2])
    assert main(["toolpath", str(d), "--quiet", "--no-pictures"]) == 2
    err = _err(capsys)
    assert f"{f} is damaged" in err and "inf3dp fields MODEL --out" in err
    assert f.read_bytes() == data[: len(data) // 2]  # nothing rewritten
    f.write_bytes(b"")
    assert main(["toolpath", str(d), "--quiet"]) == 2
    assert "empty (0 bytes)" in _err(capsys)


def test_field_with_nan_weights_refused(tmp_path):
    d = _field_plan(tmp_path / "p")
    net = Siren(SirenConfig(width=8, depth=2))
    with torch.no_grad():
        next(net.parameters())[0, 0] = float("nan")
    save_field(d / "fields" / "guidance.pt", ScalarField(net), kind="guidance")
    with pytest.raises(PlanError, match="guidance.pt is damaged: its weights .* NaN"):
        Plan.load(d).field("guidance")


@pytest.fixture
def traj_plan(tmp_path):
    plan = write_plan(tmp_path / "p", helix_path(turns=1))
    return plan.root


@pytest.mark.parametrize("change,msg", [
    (lambda z: z.update(order=np.zeros_like(z["order"])), "every waypoint once: 1 indices repeated"),
    (lambda z: z.update(order=np.r_[z["order"][:-1], z["order"][0]]), "1 indices repeated, 1 missing"),
    (lambda z: z.update(order=z["order"][:-5]), "'order' has"),
    (lambda z: z.update(quaternion=z["quaternion"][:, :3]), "'quaternion' has shape"),
    (lambda z: z["quaternion"].__setitem__((4, 2), np.nan), "NaN or infinite"),
    (lambda z: z.update(order=z["order"].astype(np.float64) + 0.5), "expected integers"),
])
def test_inconsistent_motion_npz_refused(traj_plan, capsys, change, msg):
    f = traj_plan / "motion.npz"
    z = dict(np.load(f))
    change(z)
    np.savez(f, **z)
    before = f.read_bytes()
    assert main(["trajectory", str(traj_plan), "--quiet", "--no-pictures"]) == 2
    err = _err(capsys)
    assert f"{f} is damaged" in err and msg in err and f"inf3dp motion {traj_plan}" in err
    assert f.read_bytes() == before and not (traj_plan / "trajectory.npz").exists()


def test_zero_byte_and_foreign_npz(traj_plan, capsys):
    f = traj_plan / "motion.npz"
    f.write_bytes(b"")
    assert main(["trajectory", str(traj_plan), "--quiet"]) == 2
    err = _err(capsys)
    assert "motion.npz is damaged: it is empty (0 bytes)" in err and "pickled" not in err
    w = traj_plan / "waypoints.npz"
    w.write_bytes(b"\x93NUMPY not an archive")
    assert main(["trajectory", str(traj_plan), "--quiet"]) == 2
    err = _err(capsys)
    assert "waypoints.npz is damaged: it is not a NumPy .npz archive" in err and "inf3dp toolpath" in err


def test_truncated_npz_and_waypoint_arrays(tmp_path):
    from inf3dp_ros.planfiles import load_waypoints_file

    plan = write_plan(tmp_path / "p", helix_path(turns=1))
    f = plan.path("waypoints.npz")
    good = f.read_bytes()
    f.write_bytes(good[:-100])
    with pytest.raises(PlanError, match="truncated or corrupt"):
        load_waypoints_file(f)
    f.write_bytes(good)
    w = dict(np.load(f))
    w["width"] = w["width"][:-1]
    np.savez(f, **w)
    with pytest.raises(PlanError, match=r"'width' has shape \(\d+,\), expected \(\d+,\)"):
        load_waypoints_file(f)
    w = dict(np.load(io_bytes(good)))
    w["position"][3, 0] = np.inf
    np.savez(f, **w)
    with pytest.raises(PlanError, match="'position' contains 1 NaN"):
        load_waypoints_file(f)


def io_bytes(b: bytes):
    import io

    return io.BytesIO(b)


def test_damaged_plan_json(tmp_path, capsys):
    plan = write_plan(tmp_path / "p", helix_path(turns=1))
    f = plan.path("plan.json")
    meta = json.loads(f.read_text())
    for text, msg in (("{\"units\": \"mm\", ", "not valid JSON"), ("[1, 2]", "does not hold a JSON object"),
                      (json.dumps({**meta, "transform": {"scale_mm": "x"}}), "part transform is unusable"),
                      (json.dumps({**meta, "transform": {**meta["transform"], "scale_mm": -1}}), "positive scale"),
                      (b"\xff\xfe".decode("latin-1"), "not valid JSON")):
        f.write_text(text, encoding="latin-1")
        assert main(["trajectory", str(plan.root), "--quiet"]) == 2
        err = _err(capsys)
        assert f"{f} is damaged" in err and msg in err and "inf3dp fields MODEL" in err


def test_damaged_trajectory_npz(tmp_path):
    from inf3dp_ros.ros_io.stream import load_trajectory

    plan = write_plan(tmp_path / "p", helix_path(turns=1))
    f = plan.path("trajectory.npz")
    np.savez(f, t=np.array([0.0, 1.0, 0.5]), q=np.zeros((3, 6)))
    with pytest.raises(PlanError, match="non-decreasing.*inf3dp trajectory"):
        load_trajectory(plan.root)
    np.savez(f, t=np.array([0.0, 1.0]), q=np.zeros((2, 5)))
    with pytest.raises(PlanError, match=r"'q' has shape \(2, 5\), expected \(2, 6\)"):
        load_trajectory(f)


# ---- options checked before work --------------------------------------------------------------------------

@pytest.mark.parametrize("args,msg", [
    (["--spacing", "0"], "--spacing (spacing_mm) = 0 is out of range; valid: (0, inf) mm"),
    (["--speed", "0"], "--speed (speed_mm_s) = 0 is out of range"),
    (["--layer-height", "nan"], "not a finite number"),
    (["--height", "1e6"], "--height = 1e+06 is out of range; valid: (0, 1012.5] mm (the reach of ur5e)"),
    (["--height", "1100", "--robot", "ur10"], None),  # a UR10 reaches higher: accepted (work would start)
    (["--sdf-steps", "0"], "--sdf-steps = 0 is out of range"),
])
def test_plan_options_refused_before_training(tmp_path, capsys, no_training, args, msg):
    out = tmp_path / "out"
    if msg is None:
        with pytest.raises(AssertionError, match="a stage started"):
            main(["plan", COW, "--out", str(out), "--quiet", *args])
        return
    assert main(["plan", COW, "--out", str(out), "--quiet", *args]) == 2
    assert msg in _err(capsys)
    assert not out.exists()


def test_height_bound_comes_from_the_robot_model():
    from inf3dp_ros.robot.description import ROBOTS
    from inf3dp_ros.validation import max_nozzle_speed_mm_s, max_part_height_mm

    ur5e = ROBOTS["ur5e"]
    assert max_part_height_mm("ur5e") == pytest.approx((ur5e.d[0] + ur5e.reach_m) * 1e3)
    assert max_part_height_mm() == max(max_part_height_mm(r) for r in ROBOTS)
    for r in ROBOTS:  # metres per second, the scale of an arm's tip: far below a 1e6 mm/s command
        assert 1e3 < max_nozzle_speed_mm_s(r) < 1e5
    assert max_nozzle_speed_mm_s("ur5e", 0.5) == pytest.approx(0.5 * max_nozzle_speed_mm_s("ur5e"))


def test_trajectory_speed_beyond_the_robot_refused(traj_plan, capsys):
    assert main(["trajectory", str(traj_plan), "--speed", "1e6", "--quiet"]) == 2
    err = _err(capsys)
    assert "--speed (speed_mm_s) = 1e+06 is out of range" in err and "ur5e's nozzle speed" in err
    assert not (traj_plan / "trajectory.npz").exists()
    assert main(["trajectory", str(traj_plan), "--max-flow", "-1", "--quiet"]) == 2
    assert "--max-flow (max_flow_mm3_s) = -1" in _err(capsys)


def test_speed_above_the_extruder_flow_is_clamped_with_a_warning(tmp_path):
    from inf3dp_ros.robot.pipeline import TrajectoryConfig, _run_bounds, flow_limited_speeds, load_print_path

    plan = write_plan(tmp_path / "p", helix_path(turns=1, width_mm=1.2, height_mm=0.5))
    path = load_print_path(plan)
    starts, ends = _run_bounds(path)
    v, warn = flow_limited_speeds(TrajectoryConfig(speed_mm_s=50.0, max_flow_mm3_s=12.0), path, starts, ends)
    assert v == pytest.approx(np.full(len(starts), 12.0 / 0.6)) and len(warn) == 1
    assert "lowered below speed_mm_s = 50" in warn[0] and "max_flow_mm3_s = 12" in warn[0]
    same, none = flow_limited_speeds(TrajectoryConfig(speed_mm_s=10.0, max_flow_mm3_s=12.0), path, starts, ends)
    assert same == pytest.approx(np.full(len(starts), 10.0)) and none == []


def test_plan_no_pictures_reaches_every_stage(tmp_path, monkeypatch, capsys):
    """`inf3dp plan --no-pictures` hands pictures=False to every stage it runs (each stage writes its PNGs only
    when its config's ``pictures`` is set)."""
    import inf3dp_ros.fields.pipeline as fp
    import inf3dp_ros.motion.pipeline as mp
    import inf3dp_ros.robot.pipeline as rp
    import inf3dp_ros.toolpath.pipeline as tp

    seen = {}

    def fields(model, out, cfg, progress=None, overwrite=False):
        seen["fields"] = cfg.pictures
        return Plan.create(out, source=model, transform=PartTransform(20.0, (0.0, 0.0, 10.0)), height_mm=20.0,
                           input_kind="mesh")

    def stage(name):
        def run(plan, cfg, progress=None):
            seen[name] = cfg.pictures
            plan.record_stage(name, metrics={"ok": True} if name == "trajectory" else {})
            return {}
        return run

    monkeypatch.setattr(fp, "run_fields", fields)
    for mod, name, fn in ((tp, "toolpath", "run_toolpath"), (mp, "motion", "run_motion"),
                          (rp, "trajectory", "run_trajectory")):
        monkeypatch.setattr(mod, fn, stage(name))
    assert main(["plan", COW, "--out", str(tmp_path / "o"), "--no-pictures", "--quiet"]) == 0
    assert seen == {"fields": False, "toolpath": False, "motion": False, "trajectory": False}
    assert json.loads(capsys.readouterr().out)["stages"] == ["toolpath", "motion", "trajectory"]


@pytest.mark.parametrize("motion,trajectory,rc,says", [
    ({"colliding_after": 0}, {"ok": True}, 0, None),
    ({"colliding_after": 4}, {"ok": True}, 3, "4 waypoints still collide"),
    ({"colliding_after": 0}, {"ok": False, "travel_colliding_moves": 2, "limits_ok": True}, 3,
     "2 colliding travel moves"),
])
def test_plan_exits_3_when_the_plan_is_not_clean(tmp_path, monkeypatch, capsys, motion, trajectory, rc, says):
    """`inf3dp plan` exits as the stages' own commands do: 3, saying what is wrong, when the motion stage left
    colliding waypoints or the robot program is not ok (never a plan silently reported clean)."""
    import inf3dp_ros.fields.pipeline as fp
    import inf3dp_ros.motion.pipeline as mp
    import inf3dp_ros.robot.pipeline as rp
    import inf3dp_ros.toolpath.pipeline as tp

    def fields(model, out, cfg, progress=None, overwrite=False):
        return Plan.create(out, source=model, transform=PartTransform(20.0, (0.0, 0.0, 10.0)), height_mm=20.0,
                           input_kind="mesh")

    def stage(name, metrics):
        def run(plan, cfg, progress=None):
            plan.record_stage(name, metrics=metrics)
            return metrics
        return run

    monkeypatch.setattr(fp, "run_fields", fields)
    monkeypatch.setattr(tp, "run_toolpath", stage("toolpath", {}))
    monkeypatch.setattr(mp, "run_motion", stage("motion", motion))
    monkeypatch.setattr(rp, "run_trajectory", stage("trajectory", trajectory))
    assert main(["plan", COW, "--out", str(tmp_path / "o"), "--quiet"]) == rc
    err = capsys.readouterr().err
    if says:
        assert says in err
    else:
        assert "inf3dp plan:" not in err


# ---- model files ------------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix,msg", [(".stl", "not an STL file"), (".obj", "not a valid OBJ mesh"),
                                        (".off", "not a valid OFF mesh"), (".ply", "cannot read the mesh")])
def test_random_bytes_as_a_mesh(tmp_path, capsys, suffix, msg):
    f = tmp_path / f"random{suffix}"
    f.write_bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8).tobytes())
    assert main(["fields", str(f), "--out", str(tmp_path / "o"), "--quiet"]) == 2
    err = _err(capsys)
    assert msg in err and "ModuleNotFoundError" not in err
    assert not (tmp_path / "o").exists()


def test_real_meshes_still_load(tmp_path):
    import trimesh

    from inf3dp_ros.geometry.part import load_part

    mesh = trimesh.load(COW, force="mesh")
    mesh.export(tmp_path / "cow.stl")
    mesh.export(tmp_path / "cow_ascii.stl", file_type="stl_ascii")
    (tmp_path / "cow_latin1.obj").write_bytes("# caf\xe9\n".encode("latin-1") + Path(COW).read_bytes())
    n = len(load_part(COW).faces)
    for name in ("cow.stl", "cow_ascii.stl", "cow_latin1.obj"):
        assert len(load_part(tmp_path / name).faces) == n


# ---- inf3dp call and the planner's requests ---------------------------------------------------------------

def _ros():
    pytest.importorskip("inf3dp_msgs.srv")
    pytest.importorskip("rclpy")


def test_call_converts_yaml_as_ros2_does():
    _ros()
    import yaml
    from inf3dp_msgs.srv import TrainFields

    from nodes.shell import set_fields

    r = set_fields(TrainFields.Request(), yaml.safe_load("{height: 1e9, model_path: 5, up: y}"))
    assert r.height == 1e9 and r.model_path == "5" and r.up == "y"  # "1e9" is a string to PyYAML
    for text, msg in (('{height: "abc"}', "field 'height' (double) must be a number, got 'abc'"),
                      ("{height: true}", "field 'height' (double) must be a number"),
                      ("{model_path: [1, 2]}", "field 'model_path' (string) must be text"),
                      ("{model_path: }", "field 'model_path' (string) has no value"),
                      ("{heigth: 1}", "has no field 'heigth'")):
        with pytest.raises(InputError, match=msg.replace("(", r"\(").replace(")", r"\)")):
            set_fields(TrainFields.Request(), yaml.safe_load(text))


def test_call_refuses_before_contacting_ros(capsys):
    _ros()
    assert main(["call", "/inf3dp/planner/train_fields", "inf3dp_msgs/srv/TrainFields", '{height: "abc"}']) == 2
    assert "field 'height' (double) must be a number" in _err(capsys)


def test_planner_requests_refuse_bad_values(tmp_path):
    from inf3dp_ros.ros_io.requests import stage_request, train_fields_request

    models, plans = tmp_path / "models", tmp_path / "plans"
    models.mkdir()
    plans.mkdir()
    (models / "cow.obj").write_bytes(Path(COW).read_bytes())

    def train(height=0.05, up="z", options="", plan="p"):
        return train_fields_request("cow.obj", plan, height, up, options, str(models), str(plans))

    assert train().config.height_mm == pytest.approx(50.0)
    for kw, msg in (({"height": float("nan")}, "not a finite number"), ({"height": 1e9}, "out of range"),
                    ({"height": float("inf")}, "not a finite number"), ({"height": -1.0}, "out of range"),
                    ({"up": "w"}, "up = 'w'"), ({"options": '{"sdf": {"steps": 0}}'}, "sdf.steps = 0"),
                    ({"options": '{"device": "banana"}'}, "not a device"),
                    ({"options": '{"guidance": {"lr": NaN}}'}, "not a finite number"),
                    ({"options": '{"height_mm": 1e9}'}, "height_mm"),
                    ({"options": '{"seed": 1.5}'}, "integer")):
        with pytest.raises(InputError, match=msg):
            train(**kw)
    (plans / "user").mkdir()
    (plans / "user" / "data.csv").write_text("1")
    with pytest.raises(InputError, match="holds other files"):
        train(plan="user")
    d = _field_plan(plans / "fp")
    assert stage_request("generate_waypoints", "fp", '{"spacing_mm": 0.5}', str(plans))[1].spacing_mm == 0.5
    for opts, msg in (('{"spacing_mm": 0}', "spacing_mm = 0"), ('{"grid_resolution": 1e400}', "finite"),
                      ('{"device": "cuda:7"}', "cuda")):
        with pytest.raises(InputError, match=msg):
            stage_request("generate_waypoints", "fp", opts, str(plans))
    with pytest.raises(PlanError, match="call ~/generate_waypoints first"):
        stage_request("plan_motion", str(d), "", str(plans))


def test_shell_and_demo_options_checked_before_ros(tmp_path, capsys):
    _ros()
    assert main(["call", "/x", "std_srvs/srv/Trigger", "{}", "--timeout", "nan"]) == 2
    assert "--timeout = nan is not a finite number" in _err(capsys)
    assert main(["echo", "/x", "-n", "-3"]) == 2
    assert "--count = -3 is out of range" in _err(capsys)
    assert main(["demo", "--out", str(tmp_path / "d"), "--height", "5000"]) == 2
    assert "--height = 5000 is out of range" in _err(capsys) and not (tmp_path / "d").exists()
