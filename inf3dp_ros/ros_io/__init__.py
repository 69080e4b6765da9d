"""ROS-free helpers of the ROS 2 node suite.

- :mod:`.msgdefs`: rosbag2-style concatenated ``.msg`` definitions (MCAP ``ros2msg`` schemas).
- :mod:`.mcap_io`: crash-tolerant MCAP writer in rosbag2's layout, tolerant reader, recovery.
- :mod:`.stream`: trajectory resampling at the controller rate, chunking, command validation, UR5e FK.
- :mod:`.options`: JSON request options -> library config dataclasses, with validation.
- :mod:`.topics`: the suite's topic names, types and QoS (shared by nodes, recorder, tests).

Nothing here imports rclpy: these modules are tested and usable without ROS.
"""
