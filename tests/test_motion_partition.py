"""Partition graph, continuous regions, quaternion helpers, the plan-directory entry point and the CLI."""

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

from inf3dp_ros.errors import InputError, PlanError
from inf3dp_ros.motion.config import MotionConfig
from inf3dp_ros.motion.partition import band_thresholds, build_graph, chains, decompose
from inf3dp_ros.motion.pipeline import run_motion, validate_waypoints
from inf3dp_ros.motion.quat import frames_from_directions, matrix_to_quat, quat_axes, quat_to_matrix
from inf3dp_ros.motion.synthetic import TRANSFORM, cylinder_print, two_branch_print
from inf3dp_ros.plan import Plan, atomic_savez


def _graph(wp):
    g = (wp["position"][:, 2] - 50.0) / 50.0
    return build_graph(wp["position"], wp["layer"], g, wp["height"], wp["width"])


def test_two_branches_give_two_continuous_regions():
    _, _, wp = two_branch_print(height_mm=30.0)
    G = _graph(wp)
    assert G.n_layers == 30
    assert G.n_nodes == 6 + 2 * 24  # one region per base layer, two per branch layer
    node_chain, ch = chains(G)
    assert len(ch) == 2
    for c in ch:  # each chain climbs one layer at a time along graph edges
        assert all(b in G.succs[a] for a, b in zip(c[:-1], c[1:]))
    # cuts split every chain into bands; the order stays band-major and each band is complete
    dec = decompose(G, (10, 20), (node_chain, ch))
    assert dec.n_regions == 1 + 2 * 2 + 2 - 1  # band 0: base+A, B; bands 1, 2: A, B
    band = np.searchsorted([10, 20], G.node_layer, side="right")
    assert np.all(np.diff(band[np.argsort(dec.node_region, kind="stable")]) >= 0)
    assert len(band_thresholds(G, (10, 20))) == 2


def test_merge_waits_for_both_branches():
    """An arch: two legs merge into one top; the top is printed after both legs."""
    _, _, wp = two_branch_print(height_mm=20.0, base_mm=1.0)
    P = wp["position"]
    top = []
    for z in np.arange(20.5, 26.0, 1.0):  # a bridge layer joining both legs
        x = np.arange(-10.0, 10.01, 1.0)
        top.append(np.stack([x, np.zeros_like(x), np.full_like(x, z)], 1))
    top = np.vstack(top)
    n0 = wp["layer"].max() + 1
    lay = np.concatenate([wp["layer"], n0 + np.round(top[:, 2] - 20.5).astype(int)])
    P = np.vstack([P, top])
    ones = np.ones(len(P))
    G = build_graph(P, lay, (P[:, 2] - 50) / 50, ones, ones)
    node_chain, ch = chains(G)
    merge = [v for v in range(G.n_nodes) if len(G.preds[v]) >= 2]
    assert merge, "the bridge's first layer joins both legs"
    for v in merge:
        assert all(node_chain[a] <= node_chain[v] for a in G.preds[v])


def test_quaternion_round_trip():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(500, 3))
    R = frames_from_directions(d)
    q = matrix_to_quat(R)
    R2 = quat_to_matrix(torch.as_tensor(q)).numpy()
    assert np.allclose(R, R2, atol=1e-9)
    z, x = quat_axes(torch.as_tensor(q))
    assert np.allclose(z.numpy(), d / np.linalg.norm(d, axis=1, keepdims=True), atol=1e-9)
    assert np.allclose((z * x).sum(1).numpy(), 0, atol=1e-9)


def test_bad_waypoints_are_rejected():
    _, _, wp = cylinder_print(height_mm=4.0)
    with pytest.raises(InputError, match="missing"):
        validate_waypoints({k: v for k, v in wp.items() if k != "layer"})
    bad = dict(wp, direction=np.zeros_like(wp["direction"]))
    with pytest.raises(InputError, match="zero printing direction"):
        validate_waypoints(bad)
    bad = dict(wp, kind=wp["kind"][:-1])
    with pytest.raises(InputError, match="rows"):
        validate_waypoints(bad)


class _AnalyticPlan(Plan):
    def field(self, name):
        sdf, g, _ = cylinder_print(radius_mm=10.0, height_mm=12.0)
        return {"sdf": sdf, "guidance": g}[name]


def test_run_motion_writes_outputs(tmp_path):
    plan = Plan.create(tmp_path / "p", "synthetic", TRANSFORM, 12.0, "mesh")
    plan = _AnalyticPlan(plan.root, plan.meta)
    cfg = MotionConfig(seq_width=32, seq_steps=100, warmup_steps=40, batch_waypoints=1024, epochs=3,
                       steps_per_epoch=2, max_refinements=1)
    with pytest.raises(PlanError, match="inf3dp toolpath"):
        run_motion(plan, cfg)
    _, _, wp = cylinder_print(radius_mm=10.0, height_mm=12.0)
    atomic_savez(plan.path("waypoints.npz"), **wp)
    m = run_motion(plan, cfg)
    z = np.load(plan.path("motion.npz"))
    N = len(wp["position"])
    assert np.array_equal(np.sort(z["order"]), np.arange(N))
    assert z["quaternion"].shape == (N, 4) and np.allclose(np.linalg.norm(z["quaternion"], axis=1), 1)
    assert z["region"].shape == (N,) and z["collides"].dtype == bool
    # layers are printed bottom-up in a single region
    assert np.all(np.diff(wp["position"][z["order"], 2]) >= -1e-9)
    meta = json.loads(plan.path("plan.json").read_text())["stages"]["motion"]
    assert meta["metrics"]["colliding_after"] == 0 == m["colliding_after"]
    # the synthetic cylinder's first and last layer sit on its flat caps (normal along the LPD)
    assert meta["metrics"]["support_free_ratio"] >= meta["metrics"]["support_free_ratio_grad_g"] - 0.01
    for f in ("motion_collisions.png", "motion_order.png", "motion_lpd.png", "motion_keyframes.png"):
        assert plan.path(f).is_file() and f in meta["files"]


def test_cli_reports_missing_stage(tmp_path, capsys):
    from inf3dp_ros.cli import main

    Plan.create(tmp_path / "p", "synthetic", TRANSFORM, 12.0, "mesh")
    assert main(["motion", str(tmp_path / "p"), "--quiet"]) == 2
    assert "run `inf3dp toolpath` first" in capsys.readouterr().err
    assert main(["motion", str(tmp_path / "nothing"), "--quiet"]) == 2
    assert main(["motion", str(tmp_path / "p"), "--quiet", "--path-smooth-mm", "-1"]) == 2
    assert "--path-smooth-mm (path_smooth_mm) = -1 is out of range; valid: [0, inf)" in capsys.readouterr().err


def test_links_reported_by_the_trajectory_stage_join_the_head_model(tmp_path):
    """``robot_feedback.head_extra_links`` of the plan (written by `inf3dp trajectory` when a link collides)
    goes into the motion stage's head model; an explicit empty tuple turns it off; unknown names fail."""
    plan = Plan.create(tmp_path / "p", "synthetic", TRANSFORM, 12.0, "mesh")
    plan = _AnalyticPlan(plan.root, plan.meta)
    _, _, wp = cylinder_print(radius_mm=10.0, height_mm=12.0)
    atomic_savez(plan.path("waypoints.npz"), **wp)
    cfg = MotionConfig(seq_width=32, seq_steps=100, warmup_steps=40, batch_waypoints=1024, epochs=1,
                       steps_per_epoch=2, max_refinements=0, pictures=False)
    m0 = run_motion(plan, cfg)
    assert m0["head_extra_links"] == []
    plan.meta["robot_feedback"] = {"head_extra_links": ["wrist_1_link"]}
    m1 = run_motion(plan, cfg)
    assert m1["head_extra_links"] == ["wrist_1_link"] and m1["head_points"] > m0["head_points"]
    assert "wrist_1_link" in m1["head_source"]
    m2 = run_motion(plan, replace(cfg, head_extra_links=()))
    assert m2["head_extra_links"] == [] and m2["head_points"] == m0["head_points"]
    with pytest.raises(InputError, match="unknown head link"):
        run_motion(plan, replace(cfg, head_extra_links=("elbow",)))


def test_partial_layers_are_supported_by_the_layer_printed_below():
    """A layer printed only on part of the print (the toolpath's adaptive partial layers): the next layer's
    waypoints above the part where it is missing stand on the layer below it. With the support window they
    get that layer as support (one connected stack, one chain); with the next layer only they would start
    regions of their own, unsupported."""
    xs = np.arange(0.0, 40.0, 1.0)
    pos, layer = [], []
    for k in range(4):
        x = xs if k != 2 else xs[xs < 20.0]  # layer 2 only on x < 20
        pos.append(np.column_stack([x, np.zeros_like(x), np.full_like(x, float(k))]))
        layer.append(np.full(len(x), k))
    pos, layer = np.concatenate(pos), np.concatenate(layer)
    g = pos[:, 2].copy()
    h = np.ones(len(pos))
    h[(layer == 3) & (pos[:, 0] >= 20.0)] = 2.0  # two layers' height where layer 2 is missing
    narrow = build_graph(pos, layer, g, h, np.ones(len(pos)), edge_factor=1.2, connect_radius_mm=1.5)
    wide = build_graph(pos, layer, g, h, np.ones(len(pos)), edge_factor=1.2, connect_radius_mm=1.5,
                       support_window=2)
    top = int(wide.node[np.flatnonzero(layer == 3)[0]])
    assert wide.node[layer == 3].min() == wide.node[layer == 3].max() == top  # layer 3 is one region
    below = {int(wide.node[np.flatnonzero(layer == k)[0]]) for k in (1, 2)}
    assert below <= set(wide.preds[top])  # stands on layer 2 where it is printed, on layer 1 elsewhere
    assert int(narrow.node[np.flatnonzero(layer == 1)[0]]) not in narrow.preds[top]
    assert len(chains(wide)[1]) == 1


def test_adaptive_lattice_levels_join_the_regular_layer_they_subdivide():
    """With the toolpath's adaptive layers the partition's layer of a waypoint is its regular layer (lattice
    index // 2^refine) and its support may lie 2^merge of those below; without them, the toolpath's layers."""
    from inf3dp_ros.motion.pipeline import partition_layers

    class _Plan:
        def __init__(self, meta):
            self.meta = meta

        def has_stage(self, name):
            return name in self.meta

        def stage(self, name):
            return self.meta[name]

    base, step = -0.5, 0.01
    i = np.array([0, 1, 2, 3, 4, 6, 8, 16, 17])  # refined sub-levels of layers 0 and 4, merged levels 1, 2
    wp = {"g": base + i * step}
    tp = {"config": {"adaptive_max_refine": 2, "adaptive_max_merge": 1},
          "metrics": {"adaptive_layers": True, "adaptive_lattice_base_g": base, "adaptive_lattice_step_g": step}}
    window, group = partition_layers(_Plan({"toolpath": tp}), wp)
    assert window == 2
    assert group.tolist() == [0, 0, 0, 0, 1, 1, 2, 4, 4]
    assert partition_layers(_Plan({"toolpath": {"config": {}, "metrics": {"adaptive_layers": False}}}), wp) == (1, None)
