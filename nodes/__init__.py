"""The ROS 2 node suite (rclpy): planner, trajectory, mock hardware, recorder, replay, shell, demo.

Every module imports rclpy only inside its functions, so that ``inf3dp --help`` works without ROS.
"""
