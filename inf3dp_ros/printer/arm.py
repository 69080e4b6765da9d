"""The arm and the extruder mount: UR5e / UR5 / UR10 DH kinematics, joint names and limits, link collision
capsules, the bundled extruder's mesh and its mount on the flange.

This is the printer layer below every stage (the motion and robot stages and the ROS helpers all read it;
``inf3dp_ros.robot.description`` re-exports it). Conventions, documented here once:

* **DH frames.** Standard Denavit-Hartenberg, ``T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``; frame 0 is the
  robot base (the frame the UR controller calls ``base``: z up, the base plane at z = 0), frame 6 is the tool
  flange (``tool0``: z out of the flange). Link ``i`` of :data:`LINK_NAMES` moves with DH frame ``i``.
* **Collision geometry.** Every link has one or more capsules (segment + radius, metres) given in its DH frame
  (:attr:`RobotSpec.capsules`). The URDF in ``robot/`` carries them as ``<cylinder>`` + two ``<sphere>``
  elements (urdfdom drops ``<capsule>`` silently), the clearance check samples them as points.
  The UR joint housings follow the arm's real lateral offsets (shoulder offset, elbow offset) that the DH table
  folds into ``d4``.
* **Extruder mount** (:data:`MOUNT_MM`): the extruder ``robot/rect_nozzle.ply`` is modelled in the *tool
  frame* (origin at the nozzle tip, +z from the tip into the head, +x the self-rotation axis; head top at
  z = 127 mm). A 10 mm adapter plate (radius 40 mm) sits on the head top, and the flange (``tool0``) sits on the
  adapter at z = 137 mm, coaxial with tool +z and facing the nozzle: ``tool0`` = Tz(137 mm) Rx(pi) in the tool
  frame (tool0 x = tool x, tool0 z = -tool z). Since Rx(pi) is its own inverse, the nozzle tip is also
  Tz(137 mm) Rx(pi) in ``tool0``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

JOINT_NAMES: tuple[str, ...] = (
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
)
LINK_NAMES: tuple[str, ...] = (
    "base_link",
    "shoulder_link",
    "upper_arm_link",
    "forearm_link",
    "wrist_1_link",
    "wrist_2_link",
    "wrist_3_link",
)

REPO_ROOT = Path(__file__).resolve().parents[2]
ROBOT_DIR = REPO_ROOT / "robot"
NOZZLE_MESH = ROBOT_DIR / "rect_nozzle.ply"

HEAD_TOP_MM = 127.0
"""Height of the extruder head's top face above the nozzle tip (tool frame z, mm)."""
ADAPTER_MM = 10.0
"""Thickness of the adapter plate between head top and flange (mm)."""
ADAPTER_RADIUS_MM = 40.0
"""Radius of the adapter plate (mm)."""
FLANGE_Z_MM = HEAD_TOP_MM + ADAPTER_MM
"""tool0 (flange face) position on the tool +z axis (mm)."""


def _rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0, 0], [0, c, -s], [0, s, c]])


def mount_tool_to_tool0(unit: Literal["mm", "m"] = "mm") -> np.ndarray:
    """4x4 pose of ``tool0`` (flange) in the tool (nozzle-tip) frame."""
    T = np.eye(4)
    T[:3, :3] = _rx(np.pi)
    T[2, 3] = FLANGE_Z_MM * (1.0 if unit == "mm" else 1e-3)
    return T


MOUNT_MM = mount_tool_to_tool0("mm")
"""tool0 in the tool frame (mm); equal to its own inverse (tip in tool0)."""


@dataclass(frozen=True)
class Capsule:
    """A collision capsule of one link, in that link's DH frame (metres)."""

    link: int
    """Index into :data:`LINK_NAMES` (0 base ... 6 wrist_3/flange)."""
    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    radius: float
    kind: Literal["capsule", "cylinder", "half"] = "capsule"
    """``capsule``: hemispherical ends; ``cylinder``: flat ends (the flange disc); ``half``: hemisphere at
    ``p0`` only, flat at ``p1`` (the wrist-3 housing ends flat on the flange)."""


@dataclass(frozen=True)
class RobotSpec:
    """One UR robot: DH table, limits, collision capsules."""

    name: str
    d: tuple[float, ...]
    a: tuple[float, ...]
    alpha: tuple[float, ...]
    q_lower: tuple[float, ...]
    q_upper: tuple[float, ...]
    v_max: tuple[float, ...]
    """Joint velocity limits (rad/s) from the UR descriptions."""
    capsules: tuple[Capsule, ...] = field(default=())
    reach_m: float = 0.85
    urdf: str = ""
    """URDF path used by Pinocchio ('' = the generated one in ``robot/``)."""

    @property
    def d_arr(self) -> np.ndarray:
        return np.asarray(self.d)

    @property
    def a_arr(self) -> np.ndarray:
        return np.asarray(self.a)

    @property
    def alpha_arr(self) -> np.ndarray:
        return np.asarray(self.alpha)

    def link_capsules(self, link: int) -> list[Capsule]:
        return [c for c in self.capsules if c.link == link]


_ALPHA = (np.pi / 2, 0.0, 0.0, np.pi / 2, -np.pi / 2, 0.0)
_TWO_PI = 2 * np.pi


def _ur_capsules(d, a, shoulder_offset, elbow_offset, r_base, r_sh, r_ua, r_el, r_fa, r_w, r_fl=0.0315,
                 t_fl=0.012) -> tuple[Capsule, ...]:
    d1, _, _, d4, d5, d6 = d
    a2, a3 = a[1], a[2]
    zu = shoulder_offset  # upper-arm tube, along z1/z2 (parallel joint axes)
    zf = shoulder_offset + elbow_offset  # forearm tube
    return (
        Capsule(0, (0, 0, 0.0), (0, 0, d1), r_base, "cylinder"),
        Capsule(1, (0, 0, -0.25 * zu), (0, 0, zu), r_sh),
        Capsule(2, (-a2, 0, zu), (0, 0, zu), r_ua),
        Capsule(2, (0, 0, zf), (0, 0, zu), r_el),
        Capsule(3, (-a3, 0, zf), (0, 0, zf), r_fa),
        Capsule(3, (0, 0, zf), (0, 0, d4 - r_w), r_w),
        Capsule(4, (0, 0, 0), (0, 0, d5), r_w),
        Capsule(5, (0, 0, 0), (0, 0, d6 - t_fl), r_w, "half"),
        Capsule(6, (0, 0, -t_fl), (0, 0, 0), r_fl, "cylinder"),
    )


def _spec(name, d, a, shoulder_offset, elbow_offset, radii, reach) -> RobotSpec:
    return RobotSpec(
        name=name, d=tuple(d), a=tuple(a), alpha=_ALPHA,
        q_lower=(-_TWO_PI, -_TWO_PI, -np.pi, -_TWO_PI, -_TWO_PI, -_TWO_PI),
        q_upper=(_TWO_PI, _TWO_PI, np.pi, _TWO_PI, _TWO_PI, _TWO_PI),
        v_max=(np.pi,) * 6 if name != "ur10" else (2.0944, 2.0944, np.pi, np.pi, np.pi, np.pi),
        capsules=_ur_capsules(d, a, shoulder_offset, elbow_offset, *radii),
        reach_m=reach,
    )


ROBOTS: dict[str, RobotSpec] = {
    # published DH (m); radii: base, shoulder, upper arm, elbow, forearm, wrist housings
    "ur5e": _spec("ur5e", (0.1625, 0, 0, 0.1333, 0.0997, 0.0996), (0, -0.425, -0.3922, 0, 0, 0),
                  0.138, -0.131, (0.065, 0.064, 0.054, 0.05, 0.042, 0.045), 0.85),
    "ur5": _spec("ur5", (0.089159, 0, 0, 0.10915, 0.09465, 0.0823), (0, -0.425, -0.39225, 0, 0, 0),
                 0.13585, -0.1197, (0.065, 0.062, 0.054, 0.05, 0.042, 0.042), 0.85),
    "ur10": _spec("ur10", (0.1273, 0, 0, 0.163941, 0.1157, 0.0922), (0, -0.612, -0.5723, 0, 0, 0),
                  0.220941, -0.1719, (0.08, 0.078, 0.065, 0.06, 0.05, 0.048), 1.3),
}


def get_robot(name: str) -> RobotSpec:
    """The :class:`RobotSpec` for ``ur5e`` / ``ur5`` / ``ur10`` (ValueError otherwise)."""
    try:
        return ROBOTS[name]
    except KeyError:
        raise ValueError(f"unknown robot {name!r}; choose one of {sorted(ROBOTS)}") from None


# ------------------------------------------------------------------------------------------------
# surface samples of capsules (shared by head.py and the clearance check)

def sample_capsule_surface(p0, p1, radius: float, spacing: float, kind: str = "capsule") -> np.ndarray:
    """Roughly uniform points on a capsule/cylinder surface (same length unit as the inputs)."""
    p0 = np.asarray(p0, dtype=np.float64)
    p1 = np.asarray(p1, dtype=np.float64)
    axis = p1 - p0
    L = float(np.linalg.norm(axis))
    w = axis / L if L > 1e-12 else np.array([0.0, 0.0, 1.0])
    tmp = np.array([1.0, 0, 0]) if abs(w[0]) < 0.9 else np.array([0, 1.0, 0])
    u = np.cross(w, tmp)
    u /= np.linalg.norm(u)
    v = np.cross(w, u)
    n_ang = max(8, int(np.ceil(2 * np.pi * radius / spacing)))
    ang = np.linspace(0, 2 * np.pi, n_ang, endpoint=False)
    ring = np.cos(ang)[:, None] * u + np.sin(ang)[:, None] * v  # (A, 3)
    n_len = max(2, int(np.ceil(L / spacing)) + 1)
    ts = np.linspace(0.0, L, n_len)
    pts = [(p0 + ts[:, None, None] * w + radius * ring[None]).reshape(-1, 3)]
    flat = {"cylinder": (p0, p1), "half": (p1,), "capsule": ()}[kind]
    round_ = {"cylinder": (), "half": ((p0, -1.0),), "capsule": ((p0, -1.0), (p1, 1.0))}[kind]
    if flat:
        for c in flat:
            n_r = max(1, int(np.ceil(radius / spacing)))
            for rr in np.linspace(0, radius, n_r + 1)[:-1]:
                k = max(1, int(np.ceil(2 * np.pi * rr / spacing)))
                aa = np.linspace(0, 2 * np.pi, k, endpoint=False)
                pts.append(c + rr * (np.cos(aa)[:, None] * u + np.sin(aa)[:, None] * v))
    if round_:
        n_lat = max(2, int(np.ceil(0.5 * np.pi * radius / spacing)))
        for c, sgn in round_:
            for phi in np.linspace(0, 0.5 * np.pi, n_lat + 1)[1:]:
                rr = radius * np.cos(phi)
                k = max(1, int(np.ceil(2 * np.pi * rr / spacing)))
                aa = np.linspace(0, 2 * np.pi, k, endpoint=False)
                ring_k = np.cos(aa)[:, None] * u + np.sin(aa)[:, None] * v
                pts.append(c + sgn * radius * np.sin(phi) * w + rr * ring_k)
    return np.concatenate(pts, axis=0)
