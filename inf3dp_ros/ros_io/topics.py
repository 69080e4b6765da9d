"""Names, types and QoS of the suite's topics and services (one table shared by nodes, recorder and tests)."""

from __future__ import annotations

from ..printer.arm import JOINT_NAMES  # noqa: F401 - the UR driver's joint names, in the suite's table
from .mcap_io import QosSpec

CONTROL_RATE_HZ = 500.0
"""The UR controller's cycle (robot-facts.md)."""

PLANNER_NODE = "/inf3dp/planner"
TRAJECTORY_NODE = "/inf3dp/trajectory"
MOCK_HARDWARE_NODE = "/inf3dp/mock_hardware"

CONTROLLER = "/scaled_joint_trajectory_controller"
"""The UR driver's trajectory controller (ros2_control JointTrajectoryController with speed scaling)."""
JOINT_TRAJECTORY_TOPIC = CONTROLLER + "/joint_trajectory"
CONTROLLER_STATE_TOPIC = CONTROLLER + "/controller_state"
FOLLOW_JOINT_TRAJECTORY_ACTION = CONTROLLER + "/follow_joint_trajectory"
SPEED_SCALING_TOPIC = "/speed_scaling_state_broadcaster/speed_scaling"
"""The UR driver's speed scaling (``std_msgs/Float64``, percent)."""
EXTRUSION_TRAJECTORY_TOPIC = "/inf3dp/extruder/trajectory"
EXECUTION_TOPIC = MOCK_HARDWARE_NODE + "/execution"

RELIABLE_DEEP = QosSpec(depth=1000)
LATCHED = QosSpec(durability="transient_local", depth=1)
STREAM = QosSpec(depth=100)
DEFAULT = QosSpec(depth=10)

# topic -> (type, QoS offered by the suite's publisher)
SUITE_TOPICS: dict[str, tuple[str, QosSpec]] = {
    "/joint_states": ("sensor_msgs/msg/JointState", RELIABLE_DEEP),
    "/clock": ("rosgraph_msgs/msg/Clock", RELIABLE_DEEP),
    JOINT_TRAJECTORY_TOPIC: ("trajectory_msgs/msg/JointTrajectory", STREAM),
    EXTRUSION_TRAJECTORY_TOPIC: ("inf3dp_msgs/msg/ExtrusionTrajectory", STREAM),
    "/inf3dp/extruder/command": ("inf3dp_msgs/msg/ExtruderCommand", RELIABLE_DEEP),
    "/inf3dp/extruder/state": ("inf3dp_msgs/msg/ExtruderState", RELIABLE_DEEP),
    "/inf3dp/tool_pose": ("geometry_msgs/msg/PoseStamped", RELIABLE_DEEP),
    EXECUTION_TOPIC: ("inf3dp_msgs/msg/ExecutionState", RELIABLE_DEEP),
    "/robot_description": ("std_msgs/msg/String", LATCHED),
    "/tf": ("tf2_msgs/msg/TFMessage", QosSpec(depth=100)),
    "/tf_static": ("tf2_msgs/msg/TFMessage", QosSpec(durability="transient_local", depth=10)),
    CONTROLLER_STATE_TOPIC: ("control_msgs/msg/JointTrajectoryControllerState", DEFAULT),
    SPEED_SCALING_TOPIC: ("std_msgs/msg/Float64", DEFAULT),
    PLANNER_NODE + "/progress": ("inf3dp_msgs/msg/Progress", STREAM),
    TRAJECTORY_NODE + "/progress": ("inf3dp_msgs/msg/Progress", STREAM),
    PLANNER_NODE + "/toolpath": ("geometry_msgs/msg/PoseArray", LATCHED),
    PLANNER_NODE + "/toolpath_markers": ("visualization_msgs/msg/MarkerArray", LATCHED),
    "/rosout": ("rcl_interfaces/msg/Log", QosSpec(depth=1000)),
}
