"""Property-based tests: random and boundary values for the command-line options, the planner's service requests,
the ROS field conversion of `inf3dp call` and the plan file loaders give a clear error (an ``Inf3dpError``, or
argparse's usage error) or a valid result, never another exception. Derandomized (a fixed seed), no training:
the validators and loaders only."""

from __future__ import annotations

import contextlib
import functools
import io
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from inf3dp_ros.errors import Inf3dpError

REPO = Path(__file__).resolve().parents[1]
COW = REPO / "examples" / "models" / "cow.obj"
SETTINGS = {"derandomize": True, "deadline": None, "database": None,
            "suppress_health_check": [HealthCheck.too_slow, HealthCheck.function_scoped_fixture,
                                      HealthCheck.filter_too_much, HealthCheck.data_too_large]}

CASES = {"n": 0, "tests": set()}


def _count():
    """One generated case of the calling property test."""
    CASES["n"] += 1
    CASES["tests"].add(sys._getframe(1).f_code.co_name)


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory(prefix="inf3dp-props-") as d:
        root = Path(d)
        (root / "file.txt").write_text("user file")
        (root / "userdir").mkdir()
        (root / "userdir" / "keep.txt").write_text("keep")
        (root / "empty").mkdir()
        from inf3dp_ros.plan import PartTransform, Plan

        Plan.create(root / "plan", source="x", transform=PartTransform(10.0, (0, 0, 5.0)), height_mm=10.0,
                    input_kind="mesh")
        yield root


# ------------------------------------------------------------------------------------------------
# command-line options

NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**12, max_value=10**12).map(str),
    st.sampled_from(["0", "-0", "1e6", "1e-300", "1e309", "nan", "inf", "-inf", "0x10", "", " ", "abc", "1,5", "--1"]),
)
DEVICE_TEXT = st.one_of(st.sampled_from(["auto", "cpu", "cuda", "cuda:0", "cuda:1", "cuda:", "CUDA", "mps", "banana",
                                         "cuda:-1", ":0", "cpu:0", ""]), st.text(max_size=8))


@functools.lru_cache(maxsize=1)
def _parsers():
    from inf3dp_ros.cli import build_parser

    return build_parser()._subparsers._group_actions[0].choices


def _parser(name):
    return _parsers()[name]


@functools.cache
def _option_values(name, with_out):
    """A strategy of argv lists for subcommand ``name``: each option maybe given, with random or boundary values
    (with ``with_out``: ``(argv, index into _outs)`` for ``--out``)."""
    parser = _parser(name)
    parts = []
    for a in parser._actions:
        if not a.option_strings or a.option_strings[0] in ("-h", "--help"):
            continue
        opt = a.option_strings[0]
        if a.nargs == 0:
            parts.append(st.sampled_from([[], [opt]]))
        elif opt == "--out":
            continue
        elif opt == "--device":
            parts.append(st.one_of(st.just([]), DEVICE_TEXT.map(lambda v, o=opt: [o, v])))
        elif a.choices:
            parts.append(st.one_of(st.just([]), st.sampled_from(list(a.choices)).map(lambda v, o=opt: [o, v]),
                                   st.text(max_size=5).map(lambda v, o=opt: [o, v])))
        elif isinstance(a.nargs, int):
            parts.append(st.one_of(st.just([]), st.lists(NUMBER_TEXT, min_size=a.nargs, max_size=a.nargs).map(
                lambda vs, o=opt: [o, *vs])))
        elif a.nargs == "*":
            parts.append(st.one_of(st.just([]), st.lists(st.sampled_from(["wrist_1_link", "nope", ""]),
                                                         max_size=2).map(lambda vs, o=opt: [o, *vs])))
        else:
            parts.append(st.one_of(st.just([]), NUMBER_TEXT.map(lambda v, o=opt: [o, v])))
    argv = st.tuples(*parts).map(lambda ps: [x for p in ps for x in p])
    return st.tuples(argv, st.integers(0, 7)) if with_out else argv


def _parse_and_check(name, argv, check):
    """argparse refuses with SystemExit(2); the library's checks with an Inf3dpError; or a valid result."""
    parser = _parser(name)
    try:
        with contextlib.redirect_stderr(io.StringIO()):
            args = parser.parse_args(argv)
    except SystemExit as e:
        assert e.code == 2
        return None
    try:
        return check(args)
    except Inf3dpError as e:
        assert str(e)
        return None


def _outs(root: Path):
    return [str(root / "new" / "plan"), str(root / "file.txt"), str(root / "userdir"), str(root / "empty"),
            str(root / "plan"), "/proc/x", "", str(root / "file.txt" / "sub")]


@settings(max_examples=400, **SETTINGS)
@given(data=st.data())
def test_fields_and_plan_options(scratch, data):
    from inf3dp_ros.fields.cli import prepare as prepare_fields
    from inf3dp_ros.pipeline_cli import prepare as prepare_plan

    _count()
    name = data.draw(st.sampled_from(["fields", "plan"]))
    opts, out_index = data.draw(_option_values(name, True))
    argv = [str(COW), *opts, "--out", _outs(scratch)[out_index]]
    res = _parse_and_check(name, argv, prepare_fields if name == "fields" else prepare_plan)
    if res is not None:
        cfg, out = res[0], res[1]
        cfg.validate()
        assert 0 < cfg.height_mm < 2000 and math.isfinite(cfg.height_mm)
        assert out.exists() is (str(out) in (str(scratch / "userdir"), str(scratch / "empty"), str(scratch / "plan")))
    assert (scratch / "userdir" / "keep.txt").read_text() == "keep" and not (scratch / "userdir" / "plan.json").exists()
    assert (scratch / "file.txt").read_text() == "user file" and not (scratch / "new").exists()


@settings(max_examples=300, **SETTINGS)
@given(data=st.data())
def test_stage_options(data):
    from inf3dp_ros.motion.cli import build_config as motion_cfg
    from inf3dp_ros.robot.cli import build_config as trajectory_cfg
    from inf3dp_ros.toolpath.cli import build_config as toolpath_cfg

    _count()
    name = data.draw(st.sampled_from(["toolpath", "motion", "trajectory"]))
    check = {"toolpath": toolpath_cfg, "motion": motion_cfg, "trajectory": trajectory_cfg}[name]
    argv = ["DIR", *data.draw(_option_values(name, False))]
    cfg = _parse_and_check(name, argv, check)
    if cfg is not None:
        cfg.validate()
        if name == "trajectory":
            assert 0 < cfg.speed_mm_s <= cfg.speed_range().hi


# ------------------------------------------------------------------------------------------------
# service requests

JSON_SCALARS = st.one_of(st.none(), st.booleans(), st.integers(min_value=-2**70, max_value=2**70),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6))


@functools.cache
def _options(cls, depth=1):
    import dataclasses

    names = [f.name for f in dataclasses.fields(cls)]
    nested = {f.name: f.type for f in dataclasses.fields(cls)}
    keys = st.one_of(st.sampled_from(names), st.text(max_size=6))
    values = st.one_of(JSON_SCALARS, st.lists(JSON_SCALARS, max_size=4))
    if depth > 0:
        values = st.one_of(values, st.dictionaries(st.text(max_size=8), JSON_SCALARS, max_size=3))
    del nested
    return st.dictionaries(keys, values, max_size=4)


def _dump(d) -> str:
    return json.dumps(d, allow_nan=True)


@pytest.fixture(scope="module")
def roots():
    with tempfile.TemporaryDirectory(prefix="inf3dp-req-") as d:
        root = Path(d)
        (root / "models").mkdir()
        (root / "models" / "cow.obj").write_bytes(COW.read_bytes())
        (root / "plans").mkdir()
        (root / "plans" / "junk").mkdir()
        (root / "plans" / "junk" / "x.txt").write_text("x")
        from inf3dp_ros.fields.io import save_field
        from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig
        from inf3dp_ros.plan import PartTransform, Plan

        p = Plan.create(root / "plans" / "p", source="x", transform=PartTransform(10.0, (0, 0, 5.0)),
                        height_mm=10.0, input_kind="mesh")
        (p.root / "fields").mkdir()
        save_field(p.root / "fields" / "sdf.pt", ScalarField(Siren(SirenConfig(width=4, depth=2))))
        p.record_stage("fields")
        yield root


@settings(max_examples=350, **SETTINGS)
@given(model=st.sampled_from(["cow.obj", "missing.obj", "", "../../etc/passwd", "/etc/passwd", "a\x00b"]),
       plan=st.sampled_from(["new", "p", "junk", "", "/tmp/x", "../p", "new/deeper"]),
       height=st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                        st.sampled_from([0.0, 1e-9, 0.05, 1.0, 1.4273, 1.43, 1e9, -0.0, -1.0])),
       up=st.one_of(st.sampled_from(["", "z", "-y", "x"]), st.text(max_size=3)),
       options=st.one_of(st.just(""), st.text(max_size=10),
                         _options(__import__("inf3dp_ros.fields.config", fromlist=["FieldsConfig"]).FieldsConfig)
                         .map(_dump)))
def test_train_fields_requests(roots, model, plan, height, up, options):
    from inf3dp_ros.ros_io.requests import train_fields_request

    _count()
    try:
        job = train_fields_request(model, plan, height, up, options, str(roots / "models"), str(roots / "plans"))
    except Inf3dpError as e:
        assert str(e)
        return
    job.config.validate()
    assert job.model.is_file() and math.isfinite(job.config.height_mm) and 0 < job.config.height_mm <= 1427.3
    assert job.plan_dir.name in ("new", "p", "deeper")


@settings(max_examples=300, **SETTINGS)
@given(data=st.data())
def test_stage_requests(roots, data):
    from inf3dp_ros.motion.config import MotionConfig
    from inf3dp_ros.robot.pipeline import TrajectoryConfig
    from inf3dp_ros.ros_io.options import build_config
    from inf3dp_ros.ros_io.requests import stage_request
    from inf3dp_ros.toolpath.config import ToolpathConfig

    _count()
    kind = data.draw(st.sampled_from(["generate_waypoints", "plan_motion", "trajectory"]))
    cls = {"generate_waypoints": ToolpathConfig, "plan_motion": MotionConfig, "trajectory": TrajectoryConfig}[kind]
    opts = data.draw(st.one_of(_options(cls).map(_dump), st.sampled_from(["", "[]", "{", "null", "NaN"])))
    try:
        if kind == "trajectory":  # the trajectory node's options: the same library config check
            from inf3dp_ros.ros_io.options import parse_options

            cfg = build_config(cls, parse_options(opts))
        else:
            plan = data.draw(st.sampled_from(["p", "junk", "none", ""]))
            cfg = stage_request(kind, plan, opts, str(roots / "plans"))[1]
    except Inf3dpError as e:
        assert str(e)
        return
    cfg.validate()


# ------------------------------------------------------------------------------------------------
# `inf3dp call`: YAML values -> ROS field types

YAML_VALUES = st.recursive(
    st.one_of(st.none(), st.booleans(), st.integers(min_value=-2**70, max_value=2**70),
              st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=6),
              st.sampled_from(["1e9", "abc", "0x10", " 7 ", "-3", "2.5", "true"])),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=6)


@settings(max_examples=300, **SETTINGS)
@given(data=st.data())
def test_call_field_conversion(data):
    pytest.importorskip("inf3dp_msgs.srv")
    from inf3dp_msgs.msg import ExtrusionTrajectory
    from inf3dp_msgs.srv import ComputeTrajectory, TrainFields
    from trajectory_msgs.msg import JointTrajectory

    from nodes.shell import set_fields

    _count()
    cls = data.draw(st.sampled_from([TrainFields.Request, ComputeTrajectory.Request, ExtrusionTrajectory,
                                     JointTrajectory]))
    fields = list(cls.get_fields_and_field_types())
    values = data.draw(st.one_of(YAML_VALUES, st.dictionaries(st.one_of(st.sampled_from(fields), st.text(max_size=4)),
                                                              YAML_VALUES, max_size=4)))
    try:
        msg = set_fields(cls(), values)
    except Inf3dpError as e:
        assert str(e)
        return
    for k, t in msg.get_fields_and_field_types().items():
        v = getattr(msg, k)
        if t == "double":
            assert isinstance(v, float)
        elif t == "string":
            assert isinstance(v, str)
        elif t.startswith("uint"):
            assert isinstance(v, int) and v >= 0
        elif t == "boolean":
            assert isinstance(v, bool)


# ------------------------------------------------------------------------------------------------
# file loaders

@pytest.fixture(scope="module")
def files():
    with tempfile.TemporaryDirectory(prefix="inf3dp-files-") as d:
        root = Path(d)
        from inf3dp_ros.fields.io import save_field
        from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig
        from inf3dp_ros.robot.synthetic import helix_path, write_plan

        plan = write_plan(root / "plan", helix_path(turns=0.3))
        (root / "plan" / "fields").mkdir()
        torch.manual_seed(0)
        save_field(root / "plan" / "fields" / "sdf.pt", ScalarField(Siren(SirenConfig(width=4, depth=2))))
        yield {"root": root, "plan": plan.root, "field": (root / "plan" / "fields" / "sdf.pt").read_bytes(),
               "waypoints": (plan.root / "waypoints.npz").read_bytes(),
               "motion": (plan.root / "motion.npz").read_bytes(), "plan_json": (plan.root / "plan.json").read_bytes()}


def _mutate(data: bytes, cut: int, flips: list[tuple[int, int]]) -> bytes:
    b = bytearray(data[: cut % (len(data) + 1)])
    for i, v in flips:
        if b:
            b[i % len(b)] = v
    return bytes(b)


MUTATION = st.tuples(st.integers(min_value=0, max_value=10**6),
                     st.lists(st.tuples(st.integers(min_value=0, max_value=10**6), st.integers(0, 255)), max_size=3))


@settings(max_examples=300, **SETTINGS)
@given(which=st.sampled_from(["waypoints", "motion", "field", "plan_json", "random"]), mutation=MUTATION,
       noise=st.binary(max_size=300))
def test_damaged_files(files, which, mutation, noise):
    from inf3dp_ros.fields.io import load_field
    from inf3dp_ros.plan import Plan
    from inf3dp_ros.planfiles import load_motion_file, load_waypoints_file

    _count()
    d = files["root"] / "work"
    (d / "fields").mkdir(parents=True, exist_ok=True)
    src = noise if which == "random" else files[which]
    data = _mutate(src, *mutation) if which != "random" else src
    target = {"waypoints": d / "waypoints.npz", "motion": d / "motion.npz", "field": d / "fields" / "sdf.pt",
              "plan_json": d / "plan.json", "random": d / "motion.npz"}[which]
    target.write_bytes(data)
    try:
        if which == "waypoints":
            w = load_waypoints_file(target)
            assert np.isfinite(w["position"]).all() and len(w["position"]) > 0
        elif which in ("motion", "random"):
            m = load_motion_file(target, 95)
            assert sorted(m["order"].tolist()) == list(range(95))
        elif which == "field":
            f = load_field(target)
            with torch.no_grad():
                assert torch.isfinite(f(torch.zeros(4, 3))).all()
        else:
            p = Plan.load(d)
            assert p.transform.scale_mm > 0
    except Inf3dpError as e:
        assert str(e) and (str(target) in str(e) or "cannot read" in str(e))


def _arrays(n_max=6):
    dtypes = st.sampled_from([np.float64, np.float32, np.int64, np.int32, np.bool_, np.uint8])
    return hnp.arrays(dtypes, hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=n_max),
                      elements=None)


@settings(max_examples=300, **SETTINGS)
@given(n=st.integers(0, 12), data=st.data())
def test_npz_contents(files, n, data):
    """Arrays of any dtype and shape, with NaN/inf, under the names the loaders read: refused or consistent."""
    from inf3dp_ros.planfiles import load_motion_file, load_waypoints_file
    from inf3dp_ros.ros_io.stream import load_trajectory

    _count()
    d = files["root"] / "npz"
    d.mkdir(exist_ok=True)
    which = data.draw(st.sampled_from(["waypoints", "motion", "trajectory"]))
    names = {"waypoints": ["position", "direction", "width", "height", "travel_before", "kind"],
             "motion": ["order", "quaternion", "region", "collides"], "trajectory": ["t", "q", "flow"]}[which]
    arrays = {}
    for k in names:
        if data.draw(st.booleans()):
            arrays[k] = data.draw(_arrays())
        elif data.draw(st.booleans()):  # a well-shaped array, maybe with bad values
            shape = {"position": (n, 3), "direction": (n, 3), "quaternion": (n, 4), "q": (n, 6)}.get(k, (n,))
            arrays[k] = data.draw(hnp.arrays(np.float64, shape, elements=st.floats(allow_nan=True,
                                                                                   allow_infinity=True)))
        if k == "order" and data.draw(st.booleans()):
            arrays[k] = np.asarray(data.draw(st.permutations(list(range(n)))), dtype=np.int64)
    f = d / f"{which}.npz"
    np.savez(f, **arrays)
    try:
        if which == "waypoints":
            w = load_waypoints_file(f)
            N = len(w["position"])
            assert N > 0 and w["position"].shape == (N, 3) and np.isfinite(w["position"]).all()
            for k in ("width", "height"):
                if k in w:
                    assert w[k].shape == (N,) and (w[k] > 0).all()
        elif which == "motion":
            m = load_motion_file(f, n)
            assert np.array_equal(np.sort(m["order"]), np.arange(n)) and m["quaternion"].shape == (n, 4)
            assert np.isfinite(m["quaternion"]).all()
        else:
            t = load_trajectory(f)
            assert t["q"].shape == (len(t["t"]), 6) and np.all(np.diff(t["t"]) >= 0)
    except Inf3dpError as e:
        assert str(f) in str(e)


@settings(max_examples=150, **SETTINGS)
@given(meta=st.recursive(st.one_of(st.none(), st.booleans(), st.integers(), st.floats(), st.text(max_size=5)),
                         lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                 st.dictionaries(st.sampled_from(
                                                     ["transform", "scale_mm", "center_mm", "stages", "height_mm",
                                                      "x"]), inner, max_size=4)),
                         max_leaves=10))
def test_plan_json_contents(files, meta):
    from inf3dp_ros.plan import Plan

    _count()
    d = files["root"] / "pj"
    d.mkdir(exist_ok=True)
    (d / "plan.json").write_text(json.dumps(meta, allow_nan=True))
    try:
        p = Plan.load(d)
    except Inf3dpError as e:
        assert "plan.json" in str(e)
        return
    tf = p.transform
    assert tf.scale_mm > 0 and len(tf.center_mm) == 3 and isinstance(p.meta.get("stages", {}), dict)


@settings(max_examples=100, **SETTINGS)
@given(suffix=st.sampled_from([".stl", ".obj", ".off", ".ply", ".xyz", ".glb"]), data=st.binary(max_size=400),
       text=st.text(max_size=80))
def test_model_files(files, suffix, data, text):
    from inf3dp_ros.geometry.part import load_part

    _count()
    f = files["root"] / f"model{suffix}"
    f.write_bytes(data if len(data) % 2 else text.encode("utf-8", "replace"))
    try:
        part = load_part(f)
    except Inf3dpError as e:
        assert str(f) in str(e) and "ModuleNotFoundError" not in str(e)
        return
    assert part.bounds_mm().shape == (2, 3)


def test_enough_cases_ran():
    """The suite above generated at least 2,000 cases (this test runs last in the file)."""
    ran = CASES["tests"]
    everything = {n for n in globals() if n.startswith("test_") and n != "test_enough_cases_ran"}
    if ran != everything:
        pytest.skip(f"only {len(ran)} of the {len(everything)} property tests ran")
    print(f"property cases: {CASES['n']}")
    assert CASES["n"] >= 2000, CASES["n"]
