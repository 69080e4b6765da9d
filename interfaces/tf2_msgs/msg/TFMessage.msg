# Transforms as published on /tf and /tf_static (tf2_msgs/msg/TFMessage).
geometry_msgs/TransformStamped[] transforms
