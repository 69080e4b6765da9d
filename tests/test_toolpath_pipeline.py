"""End-to-end toolpath stage on a small plan directory (SIRENs fitted to analytic fields)."""

import json

import numpy as np
import pytest
import torch

from inf3dp_ros.cli import main
from inf3dp_ros.fields.analytic import LinearField, SphereSDF
from inf3dp_ros.fields.io import save_field
from inf3dp_ros.fields.siren import ScalarField, Siren, SirenConfig
from inf3dp_ros.plan import PartTransform, Plan
from inf3dp_ros.toolpath.pipeline import CSV_HEADER, load_waypoints

SCALE = 20.0


def _fit(target, steps=200, seed=0):
    torch.manual_seed(seed)
    f = ScalarField(Siren(SirenConfig(width=32, depth=3, omega0=3.0, omega_hidden=30.0)))
    opt = torch.optim.Adam(f.parameters(), lr=2e-3)
    for _ in range(steps):
        x = torch.rand(1024, 3) * 2 - 1
        loss = ((f(x) - target(x)) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return f


@pytest.fixture(scope="module")
def plan_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("tp_plan")
    tr = PartTransform(scale_mm=SCALE, center_mm=(0.0, 0.0, 10.0))
    Plan.create(d, source="analytic-sphere", transform=tr, height_mm=20.0, input_kind="mesh")
    (d / "fields").mkdir()
    save_field(d / "fields" / "sdf.pt", _fit(SphereSDF(0.5)), kind="sdf")
    save_field(d / "fields" / "guidance.pt", _fit(LinearField((0, 0, 1))), kind="guidance")
    save_field(d / "fields" / "infill_0.pt", _fit(LinearField((1, 0, 0))), kind="infill")
    return d


def test_cli_toolpath_end_to_end(plan_dir, capsys):
    rc = main(["toolpath", str(plan_dir), "--spacing", "0.8", "--layer-height", "1.0", "--csv", "--grid", "48",
               "--quiet"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    assert out["waypoints"] > 200 and out["infill_waypoints"] > 0
    wp = load_waypoints(Plan.load(plan_dir))
    N = len(wp["position"])
    for k, shape in (("position", (N, 3)), ("direction", (N, 3)), ("normal", (N, 3)), ("kind", (N,)),
                     ("layer", (N,)), ("curve", (N,)), ("width", (N,)), ("height", (N,)),
                     ("travel_before", (N,))):
        assert wp[k].shape == shape, k
    assert np.allclose(np.linalg.norm(wp["direction"], axis=1), 1.0)
    assert set(np.unique(wp["kind"])) == {0, 1}
    # shell waypoints on the plan's (SIREN) surface and layers; the SIREN sphere itself is a rough fit
    plan = Plan.load(plan_dir)
    sh = wp["kind"] == 0
    xn = torch.as_tensor(plan.transform.to_normalized(wp["position"]), dtype=torch.float32)
    with torch.no_grad():
        phi = plan.field("sdf")(xn).double().numpy()
        g = plan.field("guidance")(xn).double().numpy()
    assert np.abs(phi[sh]).max() < 1e-5 and (phi[~sh] < 0).all()
    assert np.abs(g - wp["g"]).max() < 1e-5
    r = np.linalg.norm(wp["position"][sh] - [0, 0, 10], axis=1)
    assert np.abs(r - 10.0).max() < 2.0
    assert (wp["height"] > 0).all() and (wp["width"] > 0).all()
    st = plan.stage("toolpath")
    assert st["metrics"]["waypoints"] == N and st["config"]["spacing_mm"] == 0.8
    assert st["metrics"]["precision"] == "float32"  # auto: networks are evaluated in float32
    assert st["metrics"]["residual_max_normalised"] < 1e-5  # float32 noise floor (paper: < 1e-5)
    assert st["metrics"]["projection_iterations_mean"] < 5
    # the default printer profile: its layer-height range checked, the profile recorded
    assert st["metrics"]["height_range_mm"] == [0.625, 1.625] and st["printer"] == "nozzle-2.5"
    inside = ((wp["height"] >= 0.625) & (wp["height"] <= 1.625)).mean()
    assert st["metrics"]["height_in_range_fraction"] == pytest.approx(inside)
    assert plan.meta["printer"]["nozzle_diameter_mm"] == 2.5 and st["config"]["bead_width_mm"] == 3.0
    for f in ("toolpath_layers.png", "toolpath_height_hist.png", "toolpath_singular.png", "waypoints.csv"):
        assert (plan_dir / f).is_file() and f in st["files"]
    lines = (plan_dir / "waypoints.csv").read_text().splitlines()
    assert lines[0] == CSV_HEADER and len(lines) == N + 1
    row = lines[1].split(",")
    assert len(row) == len(CSV_HEADER.split(","))
    np.testing.assert_allclose([float(v) for v in row[:3]], wp["position"][0], atol=1e-5)


def test_cli_refusals_keep_existing_output(plan_dir, tmp_path, capsys):
    before = (plan_dir / "waypoints.npz").read_bytes() if (plan_dir / "waypoints.npz").exists() else None
    rc = main(["toolpath", str(plan_dir), "--spacing", "0.1", "--layer-height", "0.1", "--max-waypoints", "1000",
               "--quiet", "--no-pictures"])
    err = capsys.readouterr().err
    assert rc == 2 and "about" in err and "max_waypoints" in err
    if before is not None:
        assert (plan_dir / "waypoints.npz").read_bytes() == before
    rc = main(["toolpath", str(plan_dir), "--spacing", "-1", "--quiet"])
    assert rc == 2 and "spacing_mm" in capsys.readouterr().err
    # a plan without fields
    empty = tmp_path / "nofields"
    Plan.create(empty, source="x", transform=PartTransform(10.0, (0, 0, 0)), height_mm=10, input_kind="mesh")
    rc = main(["toolpath", str(empty), "--quiet"])
    assert rc == 2 and "run `inf3dp fields` first" in capsys.readouterr().err
