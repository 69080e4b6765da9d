"""A small end-to-end fields run through the CLI: plan directory, reload API, pictures, errors."""

import json
import subprocess
import sys

import numpy as np
import pytest

from inf3dp_ros import Plan
from inf3dp_ros.cli import main


@pytest.fixture(scope="module")
def small_plan(tmp_path_factory, models_dir=None):
    import os

    models = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "examples", "models")
    out = tmp_path_factory.mktemp("plan") / "cheb"
    rc = main(["fields", f"{models}/cheburashka.obj", "--up", "y", "--height", "40", "--out", str(out),
               "--sdf-steps", "300", "--guidance-steps", "20", "--infill-steps", "20", "--quiet"])
    assert rc == 0
    return out


def test_plan_directory_contents(small_plan):
    meta = json.loads((small_plan / "plan.json").read_text())
    assert meta["units"] == "mm" and meta["height_mm"] == 40.0
    st = meta["stages"]["fields"]
    for k in ("sdf", "guidance", "infill"):
        assert k in st["metrics"]
    assert st["timings_s"]["sdf"] > 0
    for f in ("sdf.pt", "guidance.pt", "infill_0.pt", "infill_1.pt"):
        assert (small_plan / "fields" / f).is_file()
    for f in ("sdf_slices.png", "guidance_surface.png", "support_free_hist.png", "training_curves.png"):
        assert (small_plan / f).stat().st_size > 10_000
    g = st["metrics"]["guidance"]
    assert 0.0 <= g["support_free_ratio"] <= 1.0 and g["grad_norm_p99"] >= g["grad_norm_p1"] > 0


def test_plan_reload_api(small_plan):
    plan = Plan.load(small_plan)
    inside = np.array([[0.0, 0.0, 10.0]])  # in the body, 10 mm above the platform
    above = np.array([[0.0, 0.0, 42.0]])  # 2 mm above the head, inside the training cube (its top: 43.7 mm)
    far = np.array([[0.0, 0.0, 400.0]])  # far outside the cube
    assert plan.sdf(inside)[0] < 0 < plan.sdf(above)[0]
    from inf3dp_ros.fields.sdf import exact_signed_distance
    from inf3dp_ros.geometry import PartConfig, load_part

    part = load_part(plan.meta["source_model"], PartConfig(height_mm=40.0, up="y"))
    exact = exact_signed_distance(part.vertices_n(), part.faces, plan.transform.to_normalized(above))[0]
    assert plan.sdf(above)[0] == pytest.approx(exact * plan.transform.scale_mm, abs=1.0)  # a distance in mm
    assert plan.sdf(far)[0] == pytest.approx(360.0, rel=0.1)
    low, high = plan.guidance(np.array([[0.0, 0.0, 3.0], [0.0, 0.0, 25.0]]))
    assert high > low  # g grows from the platform upwards
    assert plan.infill_names() == ["infill_0", "infill_1"]
    with pytest.raises(ValueError):
        plan.sdf(np.zeros((3, 2)))


def test_cli_refuses_to_overwrite(small_plan, models_dir):
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "fields", f"{models_dir}/cow.obj",
                        "--out", str(small_plan), "--quiet"], capture_output=True, text=True)
    assert r.returncode != 0 and "already holds a plan" in r.stderr
    assert (small_plan / "fields" / "sdf.pt").is_file()  # nothing lost


@pytest.mark.parametrize("args,msg", [
    (["missing.obj"], "no such file"),
    (["{m}/cow.obj", "--height", "-3"], "height"),
    (["{m}/cow.obj", "--sdf-steps", "0"], "sdf-steps"),
])
def test_cli_bad_input_exits_nonzero(tmp_path, models_dir, args, msg):
    args = [a.format(m=models_dir) for a in args]
    r = subprocess.run([sys.executable, "-m", "inf3dp_ros.cli", "fields", *args, "--out", str(tmp_path / "x"),
                        "--quiet"], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    assert msg in r.stderr and "Traceback" not in r.stderr


def test_sdf_warnings_name_a_wrong_sign():
    from inf3dp_ros.fields.pipeline import sdf_warnings

    assert sdf_warnings({"sign_agreement": 1.0}) == [] and sdf_warnings({}) == []
    (w,) = sdf_warnings({"sign_agreement": 0.9886})
    assert "1.14 %" in w and "--sdf-steps" in w
