"""The ``ros2`` link: geometry_msgs/Twist out and nav_msgs/Odometry back, in CDR on Zenoh."""
