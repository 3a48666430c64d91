"""liapq_ros: ROS 2 multi-robot lock-step learning package."""
