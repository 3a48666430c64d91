"""
The graph for any number of robots: world, one learner per robot, coordinator.

    ros2 launch liapq_ros liapq.launch.py
    ros2 launch liapq_ros liapq.launch.py game:=three_robots.yaml output_dir:=/tmp/liapq
    ros2 launch liapq_ros liapq.launch.py game:=paper_p099.yaml seed:=3 epsilon:=0.01 max_trials:=50000
    ros2 launch liapq_ros liapq.launch.py robot_config_dir:=$HOME/robots    # $HOME/robots/robot_<j>.yaml

The robots come from the game file (``num_robots`` must agree if given); learner j reads
the game, then ``robot_<j>.yaml``; every file is checked before any node starts. The
arguments and their defaults: ``ros2 launch liapq_ros liapq.launch.py --show-args``; the
whole description: ``liapq_ros/launch_description.py`` and docs/running_on_ros.md.
"""

from liapq_ros.launch_description import generate_launch_description  # noqa: F401
