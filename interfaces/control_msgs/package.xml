<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>control_msgs</name>
  <version>5.3.0</version>
  <description>control_msgs subset for environments without it: action FollowJointTrajectory, messages JointTolerance, JointComponentTolerance, JointTrajectoryControllerState (ROS 2 Jazzy layout). Built here only where the ROS 2 environment has no control_msgs (the PyPI wheels); a full ROS 2 install already provides the complete package.</description>
  <maintainer email="inf3dp@example.com">inf3dp_ros</maintainer>
  <license>MIT</license>

  <buildtool_depend>ament_cmake</buildtool_depend>
  <buildtool_depend>rosidl_default_generators</buildtool_depend>

  <depend>builtin_interfaces</depend>
  <depend>std_msgs</depend>
  <depend>geometry_msgs</depend>
  <depend>trajectory_msgs</depend>
  <depend>action_msgs</depend>

  <exec_depend>rosidl_default_runtime</exec_depend>
  <member_of_group>rosidl_interface_packages</member_of_group>

  <export>
    <build_type>ament_cmake</build_type>
  </export>
</package>
