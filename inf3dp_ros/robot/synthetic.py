"""Synthetic print paths (helix, layered cylinder) written as ``waypoints.npz`` + ``motion.npz`` into a plan
directory, in the formats of the toolpath and motion stages. Used by tests and the benchmark."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plan import PartTransform, Plan, atomic_savez
from .ik import rot_to_quat


def _frames_tilted(direction: np.ndarray, xhint: np.ndarray) -> np.ndarray:
    z = direction / np.linalg.norm(direction, axis=1, keepdims=True)
    x = xhint - (xhint * z).sum(1, keepdims=True) * z
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    return rot_to_quat(np.stack([x, y, z], axis=2))


def helix_path(radius_mm: float = 30.0, pitch_mm: float = 0.8, turns: float = 10.0, spacing_mm: float = 0.6,
               tilt_deg: float = 0.0, width_mm: float = 1.2, height_mm: float | None = None) -> dict[str, np.ndarray]:
    """A continuous helix (one extrusion run) with the tool tilted outwards by ``tilt_deg``."""
    L = turns * np.hypot(2 * np.pi * radius_mm, pitch_mm)
    n = max(2, int(np.ceil(L / spacing_mm)) + 1)
    t = np.linspace(0.0, turns * 2 * np.pi, n)
    h = pitch_mm if height_mm is None else height_mm
    pos = np.stack([radius_mm * np.cos(t), radius_mm * np.sin(t), h + pitch_mm * t / (2 * np.pi)], 1)
    radial = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], 1)
    a = np.radians(tilt_deg)
    d = np.cos(a) * np.array([0, 0, 1.0]) + np.sin(a) * radial
    tangent = np.stack([-np.sin(t), np.cos(t), np.zeros_like(t)], 1)
    return _waypoints(pos, d, tangent, np.zeros(n, bool), np.zeros(n, int), np.zeros(n, int), width_mm, h)


def layered_cylinder(radius_mm: float = 25.0, layers: int = 8, layer_mm: float = 0.8, spacing_mm: float = 0.8,
                     width_mm: float = 1.2, rings: int = 1) -> dict[str, np.ndarray]:
    """Closed circles, one per layer (and ``rings`` concentric ones), with a travel move before each."""
    pos, d, tan, tb, layer, curve = [], [], [], [], [], []
    c = 0
    for k in range(layers):
        for r in range(rings):
            rad = radius_mm - r * width_mm
            n = max(8, int(np.ceil(2 * np.pi * rad / spacing_mm)))
            t = np.linspace(0, 2 * np.pi, n + 1) + 0.3 * k
            pos.append(np.stack([rad * np.cos(t), rad * np.sin(t), np.full(n + 1, (k + 1) * layer_mm)], 1))
            d.append(np.tile([0, 0, 1.0], (n + 1, 1)))
            tan.append(np.stack([-np.sin(t), np.cos(t), np.zeros_like(t)], 1))
            f = np.zeros(n + 1, bool)
            f[0] = True
            tb.append(f)
            layer.append(np.full(n + 1, k))
            curve.append(np.full(n + 1, c))
            c += 1
    tb = np.concatenate(tb)
    tb[0] = False
    return _waypoints(np.concatenate(pos), np.concatenate(d), np.concatenate(tan), tb, np.concatenate(layer),
                      np.concatenate(curve), width_mm, layer_mm)


def _waypoints(pos, d, tangent, travel_before, layer, curve, width, height) -> dict[str, np.ndarray]:
    n = len(pos)
    return {
        "position": pos.astype(np.float64),
        "direction": (d / np.linalg.norm(d, axis=1, keepdims=True)).astype(np.float64),
        "normal": np.cross(tangent, d).astype(np.float64),
        "kind": np.zeros(n, np.int8),
        "layer": layer.astype(np.int32),
        "curve": curve.astype(np.int32),
        "width": np.full(n, float(width)),
        "height": np.full(n, float(height)),
        "travel_before": travel_before.astype(bool),
        "_tangent": tangent,
    }


def write_plan(root: str | Path, wp: dict[str, np.ndarray], order: np.ndarray | None = None,
               xaxis: str = "tangent") -> Plan:
    """Create a plan directory with ``waypoints.npz`` and ``motion.npz`` (quaternions: tool +z = direction,
    tool +x along the path tangent)."""
    root = Path(root)
    pos = wp["position"]
    ext = np.ptp(pos, axis=0).max() if len(pos) else 1.0
    tr = PartTransform(scale_mm=float(max(ext, 1.0)) / 1.8, center_mm=tuple(float(v) for v in pos.mean(0)))
    plan = Plan.create(root, source="synthetic", transform=tr, height_mm=float(pos[:, 2].max()),
                       input_kind="synthetic")
    arrays = {k: v for k, v in wp.items() if not k.startswith("_")}
    atomic_savez(plan.path("waypoints.npz"), **arrays)
    n = len(pos)
    order = np.arange(n) if order is None else np.asarray(order)
    xh = wp["_tangent"] if xaxis == "tangent" else np.tile([1.0, 0, 0], (n, 1))
    quat = _frames_tilted(wp["direction"][order], xh[order])
    atomic_savez(plan.path("motion.npz"), order=order.astype(np.int64), quaternion=quat,
                 region=np.zeros(n, np.int32), collides=np.zeros(n, bool))
    plan.record_stage("toolpath", metrics={"waypoints": n}, files=["waypoints.npz"])
    plan.record_stage("motion", metrics={"waypoints": n}, files=["motion.npz"])
    return plan
