"""Geometry of the printing head in the tool frame, as points: what the motion stage checks for collisions.

Tool frame: origin at the nozzle tip, +z the local printing direction (from the tip into the head), +x the
self-rotation axis; millimetres. The extruder mesh (``robot/rect_nozzle.ply``) is already in this frame.

The mount (see :mod:`inf3dp_ros.robot.description`): a 10 mm adapter plate (radius 40 mm) on the head top
(z = 127 mm), the UR flange (``tool0``) on the adapter at z = 137 mm, flange axis coaxial with tool +z.
Behind the flange the robot's last links are rigid or rotationally symmetric in this frame:

* ``wrist_3_link`` -- the flange disc (radius 31.5 mm, 12 mm thick): rigid.
* ``wrist_2_link`` -- the housing around the wrist-3 axis (a capsule coaxial with tool +z, radius 45 mm for the
  UR5e, from the flange back to the wrist-2 axis at z = 137 + d6 mm): it rotates about tool +z only, so it is
  rotationally symmetric and exact in this frame whatever wrist_3's angle.

``extra_links`` adds geometry that depends on the wrist-3 angle, as the volume swept about tool +z:

* ``wrist_1_link`` -- the housing around the wrist-2 axis (radius 45 mm, from the tool axis out to d5 mm at
  z = 137 + d6 mm), swept over every wrist-3 angle: a disc of radius d5 + r (conservative).

Links further up the arm (forearm, upper arm...) cannot be expressed in the tool frame; the trajectory stage
checks them itself and moves the part placement (``T_base_part``) when they collide.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .description import (
    ADAPTER_MM,
    ADAPTER_RADIUS_MM,
    HEAD_TOP_MM,
    MOUNT_MM,
    NOZZLE_MESH,
    get_robot,
    sample_capsule_surface,
)

EXTRA_LINKS: tuple[str, ...] = ("wrist_1_link",)
"""Names accepted in :attr:`HeadConfig.extra_links`."""


@dataclass(frozen=True)
class HeadConfig:
    """What :func:`head_points` samples."""

    nozzle_mesh: str = str(NOZZLE_MESH)
    """Extruder mesh in the tool frame (mm, tip at the origin, body along +z)."""
    spacing_mm: float = 3.0
    """Approximate distance between neighbouring surface samples (mm)."""
    include_links: bool = True
    """Add the adapter plate, the flange (wrist_3_link) and the wrist-3 housing (wrist_2_link)."""
    extra_links: tuple[str, ...] = ()
    """Further link geometry (see :data:`EXTRA_LINKS`), added when the whole-arm check finds it colliding."""
    robot: str = "ur5e"
    """Robot whose link dimensions are used (``ur5e``, ``ur5``, ``ur10``)."""
    interior_below_mm: float = 25.0
    """The nozzle's *interior* is sampled too (a lattice at ``spacing_mm``) below this tool z (0 = surface
    only; inf = the whole solid). Surface samples alone miss material the nozzle engulfs: the end of a run
    (a chain of beads ~2 mm wide) can cross the surface between two samples and lie inside the solid, far
    from every one of them. Below 25 mm the nozzle is small and works among the beads."""


def head_points(cfg: HeadConfig = HeadConfig()) -> np.ndarray:
    """Samples of the head (nozzle surface and lower interior + mounted links) in the tool frame: ``(N, 3)``
    float64, mm.

    Deterministic for a given config (cached). The returned array is a fresh copy.
    """
    cfg = _normal(cfg)
    return np.array(_head_parts(cfg)[0], copy=True)


def head_parts(cfg: HeadConfig = HeadConfig()) -> dict[str, np.ndarray]:
    """The same samples split by part name (``nozzle``, ``adapter``, ``wrist_3_link``...)."""
    cfg = _normal(cfg)
    pts, labels, names = _head_parts(cfg)
    return {n: pts[labels == i].copy() for i, n in enumerate(names)}


def _normal(cfg: HeadConfig) -> HeadConfig:
    """The config with plain field types (a hashable cache key)."""
    return HeadConfig(
        nozzle_mesh=str(cfg.nozzle_mesh), spacing_mm=float(cfg.spacing_mm), include_links=bool(cfg.include_links),
        extra_links=tuple(cfg.extra_links), robot=cfg.robot, interior_below_mm=float(cfg.interior_below_mm),
    )


def interior_lattice(vertices: np.ndarray, faces: np.ndarray, spacing: float, z_below: float = np.inf) -> np.ndarray:
    """Points of a cubic lattice (``spacing`` mm) inside a closed triangle mesh, with z below ``z_below``.

    Inside-ness by ray parity: every lattice column (x, y) is intersected with every triangle (a 2D
    point-in-triangle test), and a lattice point is inside where an odd number of crossings lies above it.
    The columns sit on half-spacing offsets, perturbed by a small irrational-looking fraction of the spacing
    so that a column running exactly through an edge or a vertex (a crossing counted twice or not at all)
    is unlikely; the tests compare the result with analytic solids and with winding numbers."""
    V = np.asarray(vertices, dtype=np.float64)
    F = np.asarray(faces, dtype=np.int64)
    lo, hi = V.min(0), V.max(0)
    xs = np.arange(lo[0] + 0.5 * spacing, hi[0], spacing) + 1.234567e-4 * spacing
    ys = np.arange(lo[1] + 0.5 * spacing, hi[1], spacing) + 2.345678e-4 * spacing
    zs = np.arange(lo[2] + 0.5 * spacing, min(hi[2], z_below), spacing)
    if len(xs) == 0 or len(ys) == 0 or len(zs) == 0:
        return np.zeros((0, 3))
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    C = np.stack([X.ravel(), Y.ravel()], 1)
    T = V[F]  # (F, 3, 3)
    a, b, c = T[:, 0], T[:, 1], T[:, 2]
    out = []

    def cross(u, v, p):
        return (u[..., 0] - p[..., 0]) * (v[..., 1] - p[..., 1]) - (u[..., 1] - p[..., 1]) * (v[..., 0] - p[..., 0])

    a2, b2, c2 = a[None, :, :2], b[None, :, :2], c[None, :, :2]
    for s in range(0, len(C), 256):
        p = C[s:s + 256, None, :]  # (m, 1, 2)
        d0, d1, d2 = cross(a2, b2, p), cross(b2, c2, p), cross(c2, a2, p)
        hit = ((d0 > 0) & (d1 > 0) & (d2 > 0)) | ((d0 < 0) & (d1 < 0) & (d2 < 0))
        area = d0 + d1 + d2  # twice the signed projected area
        with np.errstate(invalid="ignore", divide="ignore"):
            # barycentric weights of the column in the projected triangle: d1 -> a, d2 -> b, d0 -> c
            zc = (d1 * a[None, :, 2] + d2 * b[None, :, 2] + d0 * c[None, :, 2]) / area
        for m in range(p.shape[0]):
            zh = np.sort(zc[m][hit[m]])
            if len(zh) == 0:
                continue
            above = len(zh) - np.searchsorted(zh, zs)  # crossings above each lattice z
            ins = zs[above % 2 == 1]
            if len(ins):
                out.append(np.stack([np.full(len(ins), C[s + m, 0]), np.full(len(ins), C[s + m, 1]), ins], 1))
    return np.concatenate(out) if out else np.zeros((0, 3))


@lru_cache(maxsize=16)
def _nozzle_interior(path: str, spacing: float, z_below: float) -> np.ndarray:
    import trimesh

    mesh = trimesh.load(Path(path), force="mesh")
    if not mesh.is_watertight:
        raise ValueError(f"nozzle mesh {path} is not closed: its interior cannot be sampled "
                         "(HeadConfig.interior_below_mm = 0 samples its surface only)")
    return interior_lattice(mesh.vertices, mesh.faces, spacing, z_below)


@lru_cache(maxsize=16)
def _nozzle_samples(path: str, spacing: float) -> np.ndarray:
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"nozzle mesh {p} not found")
    mesh = trimesh.load(p, force="mesh")
    if len(mesh.faces) == 0:
        raise ValueError(f"nozzle mesh {p} has no faces")
    import logging

    count = max(64, int(np.ceil(2.0 * mesh.area / spacing**2)))
    log = logging.getLogger("trimesh")
    level = log.level
    log.setLevel(logging.ERROR)  # sample_surface_even warns when it returns fewer points than asked
    try:
        # Poisson-disc-like samples: no two closer than 0.5 spacing, so gaps stay near `spacing`
        pts, _ = trimesh.sample.sample_surface_even(mesh, count, radius=0.5 * spacing, seed=0)
    finally:
        log.setLevel(level)
    # keep the mesh vertices too: the tip and the corners matter most
    pts = np.concatenate([np.asarray(mesh.vertices, dtype=np.float64), np.asarray(pts, dtype=np.float64)])
    return np.unique(np.round(pts, 6), axis=0)


def _to_tool(p_tool0_m: np.ndarray) -> np.ndarray:
    """Points given in tool0 (flange) coordinates, metres -> tool frame, mm."""
    p = np.asarray(p_tool0_m) * 1e3
    return p @ MOUNT_MM[:3, :3].T + MOUNT_MM[:3, 3]


@lru_cache(maxsize=16)
def _head_parts(cfg: HeadConfig) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    if cfg.spacing_mm <= 0 or not np.isfinite(cfg.spacing_mm):
        raise ValueError(f"spacing_mm must be positive, got {cfg.spacing_mm}")
    unknown = [n for n in cfg.extra_links if n not in EXTRA_LINKS]
    if unknown:
        raise ValueError(
            f"unknown extra link(s) {unknown}: the head model can add {list(EXTRA_LINKS)}; links further up the "
            "arm are handled by the part placement in the trajectory stage")
    spec = get_robot(cfg.robot)
    s = cfg.spacing_mm
    noz = _nozzle_samples(cfg.nozzle_mesh, s)
    if cfg.interior_below_mm > 0:
        noz = np.concatenate([noz, _nozzle_interior(cfg.nozzle_mesh, s, cfg.interior_below_mm)])
    parts: list[tuple[str, np.ndarray]] = [("nozzle", noz)]
    d5, d6 = spec.d[4], spec.d[5]
    if cfg.include_links:
        parts.append(("adapter", sample_capsule_surface((0, 0, HEAD_TOP_MM), (0, 0, HEAD_TOP_MM + ADAPTER_MM),
                                                        ADAPTER_RADIUS_MM, s, "cylinder")))
        for link in (6, 5):
            for c in spec.link_capsules(link):
                # capsule in DH frame `link`; frames 5 and 6 differ by Rz(q6) + Tz(d6), and each capsule is
                # coaxial with z, so in tool0 coordinates it is q6-independent.
                off = np.array([0, 0, -d6]) if link == 5 else np.zeros(3)
                p = sample_capsule_surface(np.asarray(c.p0) + off, np.asarray(c.p1) + off, c.radius, s * 1e-3,
                                           c.kind)
                parts.append(("wrist_3_link" if link == 6 else "wrist_2_link", _to_tool(p)))
    for name in cfg.extra_links:
        if name == "wrist_1_link":
            # housing around the wrist-2 axis: segment (0,0,0)-(0,d5,0) in DH frame 5 (independent of q5),
            # swept about z5 (= tool axis) over the wrist-3 angle: every point within r of the disc
            # {z5 = 0, rho <= d5}. Sample that solid's surface: two flat faces and a half-torus rim (metres).
            (c,) = spec.link_capsules(4)
            r, sm = c.radius, s * 1e-3
            pts5 = []
            for rho in np.arange(0.0, d5 + 1e-12, sm):
                k = max(1, int(np.ceil(2 * np.pi * rho / sm)))
                aa = np.linspace(0, 2 * np.pi, k, endpoint=False)
                for zz in (-r, r):
                    pts5.append(np.stack([rho * np.cos(aa), rho * np.sin(aa), np.full(k, zz)], 1))
            for phi in np.linspace(-0.5 * np.pi, 0.5 * np.pi, max(3, int(np.ceil(np.pi * r / sm)) + 1)):
                rho = d5 + r * np.cos(phi)
                k = max(8, int(np.ceil(2 * np.pi * rho / sm)))
                aa = np.linspace(0, 2 * np.pi, k, endpoint=False)
                pts5.append(np.stack([rho * np.cos(aa), rho * np.sin(aa), np.full(k, r * np.sin(phi))], 1))
            p5 = np.concatenate(pts5) + np.array([0, 0, -d6])  # frame 5 origin is d6 behind the flange (tool0)
            parts.append(("wrist_1_link", _to_tool(p5)))
    names: list[str] = []
    pts, labels = [], []
    for n, p in parts:
        if n not in names:
            names.append(n)
        pts.append(np.asarray(p, dtype=np.float64))
        labels.append(np.full(len(p), names.index(n), dtype=np.int64))
    P = np.concatenate(pts)
    L = np.concatenate(labels)
    P.setflags(write=False)
    return P, L, tuple(names)


def head_config_for_plan(plan, base: HeadConfig | None = None) -> HeadConfig:
    """The head model the motion stage should use for ``plan``: ``base`` (default :class:`HeadConfig`) plus
    the links the trajectory stage's whole-arm check found colliding (``plan.json`` -> ``robot_feedback`` ->
    ``head_extra_links``), so that re-running ``inf3dp motion`` fixes the plan instead of only flagging it."""
    base = base or HeadConfig()
    fb = plan.meta.get("robot_feedback", {}) if hasattr(plan, "meta") else {}
    extra = tuple(dict.fromkeys(tuple(base.extra_links) + tuple(fb.get("head_extra_links", ()))))
    extra = tuple(n for n in extra if n in EXTRA_LINKS)
    return HeadConfig(nozzle_mesh=base.nozzle_mesh, spacing_mm=base.spacing_mm, include_links=base.include_links,
                      extra_links=extra, robot=base.robot, interior_below_mm=base.interior_below_mm)
