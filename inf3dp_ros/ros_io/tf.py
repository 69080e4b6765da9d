"""Frames of the robot description for ``/tf`` and ``/tf_static``, ROS-free (what ``robot_state_publisher``
computes): joint transforms of a URDF from joint positions, fixed joints once.

The project's URDF (``robot/ur5e_extruder.urdf``) follows the UR DH table: its ``base_link`` is the DH base
frame, which ``ur_description`` calls ``base`` (the controller's base frame, the one its teach pendant
shows); ``ur_description``'s own ``base_link`` is rotated by pi about z from it (REP 103 orientation of
the mounting). :data:`UR_DESCRIPTION_BASE_LINK_IN_BASE` is that transform.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import InputError

REPO_ROOT = Path(__file__).resolve().parents[2]
URDF_PATH = REPO_ROOT / "robot" / "ur5e_extruder.urdf"

UR_DESCRIPTION_BASE_LINK_IN_BASE = np.array([[-1.0, 0, 0, 0], [0, -1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
"""Pose of ``ur_description``'s ``base_link`` in this project's ``base_link`` (= ``ur_description``'s
``base``): a rotation by pi about z."""


def rpy_matrix(r: float, p: float, y: float) -> np.ndarray:
    """URDF rpy (fixed axes x, y, z) -> rotation matrix."""
    return Rotation.from_euler("xyz", [r, p, y]).as_matrix()


def axis_angle(axis: np.ndarray, a: float) -> np.ndarray:
    """Rotation by ``a`` rad about ``axis``."""
    axis = np.asarray(axis, dtype=np.float64)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * a).as_matrix()


@dataclass
class Joint:
    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray  # 4x4
    axis: np.ndarray  # (3,)

    def transform(self, q: float = 0.0) -> np.ndarray:
        T = self.origin.copy()
        if self.type in ("revolute", "continuous") and self.axis[0] == 0 and self.axis[1] == 0 and self.axis[2] > 0:
            c, s = np.cos(q), np.sin(q)  # about z (every UR joint): only the first two columns turn
            a, b = T[:3, 0].copy(), T[:3, 1].copy()
            T[:3, 0], T[:3, 1] = c * a + s * b, c * b - s * a
        elif self.type in ("revolute", "continuous"):
            M = np.eye(4)
            M[:3, :3] = axis_angle(self.axis, q)
            T = T @ M
        elif self.type == "prismatic":
            M = np.eye(4)
            M[:3, 3] = self.axis * q
            T = T @ M
        return T


def parse_joints(urdf: str) -> list[Joint]:
    """The joints of a URDF document (text)."""
    try:
        root = ET.fromstring(urdf)
    except ET.ParseError as e:
        raise InputError(f"the robot description is not valid XML: {e}") from None
    out = []
    for j in root.findall("joint"):
        o = j.find("origin")
        T = np.eye(4)
        if o is not None:
            xyz = [float(v) for v in o.get("xyz", "0 0 0").split()]
            rpy = [float(v) for v in o.get("rpy", "0 0 0").split()]
            T[:3, :3] = rpy_matrix(*rpy)
            T[:3, 3] = xyz
        a = j.find("axis")
        axis = np.array([float(v) for v in a.get("xyz").split()]) if a is not None else np.array([1.0, 0, 0])
        out.append(Joint(j.get("name"), j.get("type"), j.find("parent").get("link"), j.find("child").get("link"),
                         T, axis))
    return out


class RobotFrames:
    """Transforms of a URDF's joints: :meth:`moving` from joint positions, :meth:`fixed` once."""

    def __init__(self, urdf: str | None = None):
        self.urdf = urdf if urdf is not None else URDF_PATH.read_text()
        self.joints = parse_joints(self.urdf)

    def fixed(self) -> list[tuple[str, str, np.ndarray]]:
        """(parent, child, pose of child in parent) of the fixed joints (``/tf_static``)."""
        return [(j.parent, j.child, j.origin.copy()) for j in self.joints if j.type == "fixed"]

    def moving(self, positions: dict[str, float]) -> list[tuple[str, str, np.ndarray]]:
        """(parent, child, pose) of the movable joints at ``positions`` (``/tf``)."""
        return [(j.parent, j.child, j.transform(float(positions.get(j.name, 0.0))))
                for j in self.joints if j.type != "fixed"]

    def pose(self, link: str, positions: dict[str, float], root: str = "base_link") -> np.ndarray:
        """Pose of ``link`` in ``root`` (chains the joints)."""
        by_child = {j.child: j for j in self.joints}
        T = np.eye(4)
        cur = link
        while cur != root:
            j = by_child.get(cur)
            if j is None:
                raise InputError(f"{link} is not below {root} in the robot description")
            T = j.transform(float(positions.get(j.name, 0.0))) @ T
            cur = j.parent
        return T
