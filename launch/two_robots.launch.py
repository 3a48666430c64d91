"""
The graph of the default two-robot scenario (the launch's first name; the same as liapq.launch.py).

    ros2 launch liapq_ros two_robots.launch.py
    ros2 launch liapq_ros two_robots.launch.py game:=paper_p099.yaml output_dir:=/tmp/liapq

It takes the arguments of ``liapq.launch.py`` (the number of robots comes from the game
file, so it launches a three-robot game too); see that file.
"""

from liapq_ros.launch_description import generate_launch_description  # noqa: F401
