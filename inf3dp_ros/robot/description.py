"""The robot stage's name for the arm and extruder descriptions, which live below every stage in
:mod:`inf3dp_ros.printer.arm` (DH tables, joint names and limits, collision capsules, the extruder mount)."""

from ..printer.arm import (  # noqa: F401 - re-exported
    ADAPTER_MM,
    ADAPTER_RADIUS_MM,
    FLANGE_Z_MM,
    HEAD_TOP_MM,
    JOINT_NAMES,
    LINK_NAMES,
    MOUNT_MM,
    NOZZLE_MESH,
    REPO_ROOT,
    ROBOT_DIR,
    ROBOTS,
    Capsule,
    RobotSpec,
    get_robot,
    mount_tool_to_tool0,
    sample_capsule_surface,
)
