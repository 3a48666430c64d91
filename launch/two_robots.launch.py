"""
Two robots: world, one learner per robot (namespaces robot_0, robot_1) and coordinator.

    ros2 launch liapq_ros two_robots.launch.py
    ros2 launch liapq_ros two_robots.launch.py game:=paper_p099.yaml output_dir:=/tmp/liapq

``game`` names a file in the package's ``config`` directory (or any path); every node
reads it, each learner also reads its ``robot_<j>.yaml`` and the coordinator its
``coordinator.yaml``. The launch ends when the coordinator halts.
"""

import os

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, EmitEvent, RegisterEventHandler
from launch.event_handlers import OnProcessExit
from launch.events import Shutdown
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node

NUM_ROBOTS = 2


def generate_launch_description():
    config = os.path.join(get_package_share_directory("liapq_ros"), "config")
    game = PathJoinSubstitution([config, LaunchConfiguration("game")])
    output_dir = {"output_dir": LaunchConfiguration("output_dir")}
    world = Node(package="liapq_ros", executable="world", name="world", output="screen",
                 parameters=[game])
    learners = [
        Node(package="liapq_ros", executable="learner", name="learner", namespace=f"robot_{j}",
             output="screen", parameters=[game, os.path.join(config, f"robot_{j}.yaml"), output_dir])
        for j in range(NUM_ROBOTS)]
    coordinator = Node(package="liapq_ros", executable="coordinator", name="coordinator", output="screen",
                       parameters=[game, os.path.join(config, "coordinator.yaml"), output_dir])
    stop_at_halt = RegisterEventHandler(OnProcessExit(target_action=coordinator,
                                                      on_exit=[EmitEvent(event=Shutdown(reason="halt"))]))
    return LaunchDescription([
        DeclareLaunchArgument("game", default_value="default_game.yaml",
                              description="game parameter file in the package's config directory"),
        DeclareLaunchArgument("output_dir", default_value="",
                              description="where learners and coordinator write their results"),
        world, *learners, coordinator, stop_at_halt,
    ])
