"""The printer profile: bundled profiles, profile files, refusals naming the field, the stages' defaults taken
from it (command line and services), plan.json's record of it, and the flow bound on the nozzle speed."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from inf3dp_ros.cli import build_parser, main
from inf3dp_ros.errors import InputError
from inf3dp_ros.plan import PartTransform, Plan
from inf3dp_ros.printer import DEFAULT_PROFILE, PROFILES, PrinterProfile, get_profile, load_profile, resolve_profile
from inf3dp_ros.printer.arm import MOUNT_MM, NOZZLE_MESH

FULL = """name = "mine"
nozzle_diameter_mm = 0.8
bead_width_mm = 0.9
layer_height_mm = 0.4
spacing_mm = 0.8
print_speed_mm_s = 15.0
travel_speed_mm_s = 60.0
max_flow_mm3_s = 12.0
filament_diameter_mm = 1.75
robot = "ur10"
"""


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_bundled_profiles_are_the_papers_nozzles():
    assert DEFAULT_PROFILE == "nozzle-2.5" and get_profile() is PROFILES["nozzle-2.5"]
    big, small = PROFILES["nozzle-2.5"], PROFILES["nozzle-1.2"]
    assert (big.nozzle_diameter_mm, small.nozzle_diameter_mm) == (2.5, 1.2)
    assert big.layer_range == pytest.approx((0.625, 1.625)) and small.layer_range == pytest.approx((0.3, 0.78))
    for p in (big, small):
        assert p.validate() is p
        lo, hi = p.layer_range
        assert lo <= p.layer_height_mm <= hi and p.bead_width_mm >= p.nozzle_diameter_mm
        assert p.filament_diameter_mm == 2.85 and p.robot == "ur5e"
        # the extruder is the bundled one, referenced (mesh and mount as the arm description defines them)
        assert p.extruder_model.mesh == NOZZLE_MESH and NOZZLE_MESH.is_file()
        assert np.array_equal(np.array(p.extruder_model.mount_mm), MOUNT_MM)
        assert p.nominal_flow_mm3_s() <= p.max_flow_mm3_s


def test_profile_from_toml_and_yaml(tmp_path):
    t = load_profile(_write(tmp_path, "mine.toml", FULL))
    assert t.name == "mine" and t.nozzle_diameter_mm == 0.8 and t.robot == "ur10"
    assert t.layer_range == pytest.approx((0.2, 0.52)) and t.infill_spacing == pytest.approx(1.8)
    yaml_text = "\n".join(line.replace(" = ", ": ") for line in FULL.splitlines()) + "\n"
    y = load_profile(_write(tmp_path, "mine.yaml", yaml_text))
    assert y == t
    assert get_profile(str(tmp_path / "mine.toml")) == t  # --printer FILE
    # a [printer] table, the name from the file, only what differs from a bundled profile
    b = load_profile(_write(tmp_path, "fast.toml", '[printer]\nbase = "nozzle-2.5"\nprint_speed_mm_s = 30.0\n'))
    assert b.name == "fast" and b.print_speed_mm_s == 30.0 and b.bead_width_mm == PROFILES["nozzle-2.5"].bead_width_mm
    # a new nozzle on a bundled base: the layer range follows it
    n = load_profile(_write(tmp_path, "n2.toml", 'base = "nozzle-2.5"\nnozzle_diameter_mm = 2.0\n'
                                                  'layer_height_mm = 0.8\nbead_width_mm = 2.2\n'))
    assert n.layer_range == pytest.approx((0.5, 1.3))
    # what plan.json records reads back as the same profile
    assert PrinterProfile.from_dict(t.to_dict()) == t.with_overrides(layer_height_range_mm=(0.2, 0.52),
                                                                      infill_spacing_mm=1.8)


@pytest.mark.parametrize("change, field", [
    ({"nozzle_diameter_mm": None}, "nozzle_diameter_mm"),  # missing
    ({"max_flow_mm3_s": -5.0}, "max_flow_mm3_s"),  # negative
    ({"spacing_mm": 0.0}, "spacing_mm"),
    ({"print_speed_mm_s": "fast"}, "print_speed_mm_s"),
    ({"layer_height_mm": 0.6}, "layer_height_mm"),  # above 0.65 D (0.52 mm)
    ({"layer_height_range_mm": [0.2, 0.7]}, "layer_height_range_mm"),  # the range above 0.65 D
    ({"bead_width_mm": 0.7}, "bead_width_mm"),  # narrower than the nozzle
    ({"infill_spacing_mm": 0.5}, "infill_spacing_mm"),
    ({"robot": "kuka"}, "robot"),
    ({"extruder": "volcano"}, "extruder"),
    ({"colour": "red"}, "colour"),  # unknown key
])
def test_bad_profiles_are_refused_naming_the_field(tmp_path, change, field):
    data = {}
    for line in FULL.splitlines():
        k, v = line.split(" = ")
        data[k] = json.loads(v)
    for k, v in change.items():
        if v is None:
            data.pop(k)
        else:
            data[k] = v
    text = "".join(f"{k} = {json.dumps(v)}\n" for k, v in data.items())
    path = _write(tmp_path, "bad.toml", text)
    with pytest.raises(InputError) as e:
        load_profile(path)
    assert f"'{field}'" in str(e.value) and str(path) in str(e.value)


def test_bad_profile_files_exit_non_zero_from_every_stage(tmp_path, capsys):
    bad = _write(tmp_path, "thick.toml", 'base = "nozzle-1.2"\nlayer_height_mm = 1.0\n')
    model = _write(tmp_path, "m.xyz", "0 0 0 0 0 1\n")
    for argv in (["fields", str(model), "--out", str(tmp_path / "o")], ["toolpath", str(tmp_path / "o")],
                 ["motion", str(tmp_path / "o")], ["trajectory", str(tmp_path / "o")],
                 ["plan", str(model), "--out", str(tmp_path / "o")]):
        assert main([*argv, "--printer", str(bad), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert "'layer_height_mm' = 1 mm is outside the layer-height range [0.3, 0.78] mm" in err, argv
    assert not (tmp_path / "o").exists()
    assert main(["toolpath", str(tmp_path / "o"), "--printer", "nozzle-9"]) == 2
    assert "not a bundled profile" in capsys.readouterr().err
    assert main(["toolpath", str(tmp_path / "o"), "--printer", str(_write(tmp_path, "x.toml", "a = [1,"))]) == 2
    assert "not valid TOML" in capsys.readouterr().err


def test_stage_defaults_come_from_the_profile_and_options_override_them():
    from inf3dp_ros import pipeline_cli
    from inf3dp_ros.robot import cli as robot_cli
    from inf3dp_ros.toolpath import cli as toolpath_cli

    parser = build_parser()
    small = PROFILES["nozzle-1.2"]
    t = toolpath_cli.build_config(parser.parse_args(["toolpath", "d", "--printer", "nozzle-1.2"]))
    assert (t.bead_width_mm, t.layer_height_mm, t.spacing_mm, t.infill_spacing_mm) == (
        small.bead_width_mm, small.layer_height_mm, small.spacing_mm, small.infill_spacing)
    t = toolpath_cli.build_config(parser.parse_args(["toolpath", "d", "--bead-width", "2"]))  # default profile
    assert t.bead_width_mm == 2.0 and t.layer_height_mm == PROFILES[DEFAULT_PROFILE].layer_height_mm
    r = robot_cli.build_config(parser.parse_args(["trajectory", "d", "--printer", "nozzle-1.2", "--speed", "12"]))
    assert (r.robot, r.speed_mm_s, r.travel_speed_mm_s, r.max_flow_mm3_s) == (
        small.robot, 12.0, small.travel_speed_mm_s, small.max_flow_mm3_s)
    a = parser.parse_args(["plan", "m.obj", "--out", "/tmp/never-created-by-this-test", "--printer", "nozzle-1.2",
                           "--robot", "ur10", "--stop-after", "toolpath"])
    _, _, tcfg, _, rcfg = pipeline_cli.prepare(a)
    assert tcfg.bead_width_mm == small.bead_width_mm and rcfg.robot == "ur10"
    assert rcfg.speed_mm_s == small.print_speed_mm_s and rcfg.max_flow_mm3_s == small.max_flow_mm3_s


def _plan_with_fields(root) -> Plan:
    plan = Plan.create(root, source="synthetic", transform=PartTransform(scale_mm=50.0, center_mm=(0.0, 0.0, 50.0)),
                       height_mm=100.0, input_kind="synthetic")
    plan.record_stage("fields")
    return plan


def test_plan_records_the_printer_and_later_stages_default_to_it(tmp_path):
    from inf3dp_ros.ros_io.requests import stage_request

    plan = _plan_with_fields(tmp_path / "p")
    assert resolve_profile(None, plan.meta) is PROFILES[DEFAULT_PROFILE]
    small = PROFILES["nozzle-1.2"]
    plan.record_printer("fields", small.to_dict())
    again = Plan.load(tmp_path / "p")
    assert again.meta["printer"]["name"] == "nozzle-1.2" and again.stage("fields")["printer"] == "nozzle-1.2"
    assert resolve_profile(None, again.meta) == small.with_overrides(layer_height_range_mm=small.layer_range)
    # the services: the plan's printer, or the options' "printer", under explicit options
    _, cfg, printer = stage_request("generate_waypoints", "p", '{"spacing_mm": 0.5}', str(tmp_path),
                                    with_printer=True)
    assert printer.name == "nozzle-1.2" and cfg.bead_width_mm == small.bead_width_mm and cfg.spacing_mm == 0.5
    _, cfg = stage_request("generate_waypoints", "p", '{"printer": "nozzle-2.5"}', str(tmp_path))
    assert cfg.bead_width_mm == PROFILES["nozzle-2.5"].bead_width_mm
    bad = _write(tmp_path, "narrow.toml", 'base = "nozzle-2.5"\nbead_width_mm = 2.0\n')
    with pytest.raises(InputError, match="'bead_width_mm' = 2 mm is narrower than the nozzle"):
        stage_request("generate_waypoints", "p", json.dumps({"printer": str(bad)}), str(tmp_path))
    with pytest.raises(InputError, match="option printer must be a string"):
        stage_request("generate_waypoints", "p", '{"printer": 3}', str(tmp_path))


def test_toolpath_reports_bead_heights_outside_the_layer_range():
    from inf3dp_ros.toolpath.pipeline import height_range_metrics

    height = np.r_[np.full(95, 1.0), np.full(3, 0.3), np.full(2, 2.0)]
    layer = np.r_[np.zeros(95, int), np.full(3, 7), np.full(2, 12)]
    metrics, notes = {}, []
    height_range_metrics(height, layer, (0.625, 1.625), metrics, notes)
    assert metrics["height_in_range_fraction"] == pytest.approx(0.95)
    assert (metrics["height_below_range"], metrics["height_above_range"]) == (3, 2)
    assert len(notes) == 1 and "5.0 % of the waypoints" in notes[0]
    assert "3 thinner (most in layers 7)" in notes[0] and "2 thicker (most in layers 12)" in notes[0]
    metrics, notes = {}, []
    height_range_metrics(np.full(100, 1.0), np.zeros(100, int), (0.625, 1.625), metrics, notes)
    assert metrics["height_in_range_fraction"] == 1.0 and notes == []


def test_flow_bound_lowers_only_the_runs_that_need_it():
    from inf3dp_ros.robot.pipeline import TrajectoryConfig, flow_limited_speeds

    width = np.full(30, 2.0)
    height = np.r_[np.full(10, 0.5), np.full(10, 1.5), np.full(10, 0.5)]  # the middle run is three times thicker
    path = SimpleNamespace(width=width, height=height, wp_index=np.arange(30))
    starts, ends = np.array([0, 10, 20]), np.array([9, 19, 29])
    v, warn = flow_limited_speeds(TrajectoryConfig(speed_mm_s=20.0, max_flow_mm3_s=30.0), path, starts, ends)
    assert v == pytest.approx([20.0, 10.0, 20.0])  # 2 x 1.5 x 10 = 30 mm^3/s
    assert len(warn) == 1 and "on 1 of 3 extrusion runs" in warn[0] and "waypoint 10" in warn[0]
    v, warn = flow_limited_speeds(TrajectoryConfig(speed_mm_s=20.0, max_flow_mm3_s=0.0), path, starts, ends)
    assert v == pytest.approx([20.0] * 3) and warn == []


def test_trajectory_keeps_the_flow_within_the_extruders(tmp_path):
    from inf3dp_ros.robot.pipeline import TrajectoryConfig, run_trajectory
    from inf3dp_ros.robot.synthetic import layered_cylinder, write_plan

    wp = layered_cylinder(radius_mm=15.0, layers=2, layer_mm=0.8, spacing_mm=1.5, width_mm=1.2)
    wp["height"][wp["layer"] == 1] = 2.0  # the second circle's beads are thick
    plan = write_plan(tmp_path / "p", wp)
    m = run_trajectory(plan, TrajectoryConfig(speed_mm_s=20.0, max_flow_mm3_s=24.0, pictures=False))
    assert m["flow_limited_runs"] == 1 and m["flow_limited_min_speed_mm_s"] == pytest.approx(10.0)
    assert any("extrusion runs" in w for w in m["warnings"])
    z = np.load(plan.path("trajectory.npz"))
    assert z["flow"].max() <= 24.0 * 1.02 and z["flow"].max() > 24.0 * 0.5
