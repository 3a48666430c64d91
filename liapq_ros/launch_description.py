"""
The ROS 2 launch description of the graph: world, n learners, coordinator.

Used by ``launch/liapq.launch.py`` and ``launch/two_robots.launch.py`` (the older name,
the same launch)::

    ros2 launch liapq_ros liapq.launch.py
    ros2 launch liapq_ros liapq.launch.py game:=three_robots.yaml output_dir:=/tmp/liapq
    ros2 launch liapq_ros liapq.launch.py game:=paper_p099.yaml seed:=3 epsilon:=0.01 max_trials:=50000
    ros2 launch liapq_ros liapq.launch.py robot_config_dir:=$HOME/my_robots   # my_robots/robot_<j>.yaml

The number of robots comes from the game file (``starts``), or ``num_robots`` (which must
agree with it). Every node reads the game file; learner j (namespace ``robot_<j>``) then
reads the package's ``config/robot_<j>.yaml`` if there is one and ``robot_<j>.yaml`` of
``robot_config_dir`` if given; the coordinator reads ``coordinator_config``. The arguments
``seed``, ``epsilon``, ``algorithm``, ``max_trials`` and ``output_dir`` (empty: as the files
say) go into a last parameter file with one section per node, so they win over every
file's own sections (a ``-p``-like ``/**`` value would not: rcl lets a file's
``/coordinator:`` section beat it).

Everything is checked before any node starts, with the reader the nodes and ``liapq``
use: a missing, unreadable or empty file, a bad value, files that do not fit together,
an ``output_dir`` that cannot be written: the launch stops with one line naming it
(``ros2 launch`` prints it as "Caught exception in launch ...") and starts nothing. The
launch ends when the coordinator exits (at the halt).

:func:`plan_graph` does the checking and returns what to start; it needs no ROS and is
what ``test/test_launch_file.py`` exercises. The ``launch`` modules are imported only by
:func:`generate_launch_description` and the setup it runs.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from .core.errors import OutputWriteError, ParameterError

PACKAGE = "liapq_ros"

#: (name, default, description) of every launch argument.
LAUNCH_ARGUMENTS = (
    ("game", "default_game.yaml", "the game's parameter file: a name in the package's config directory, or a path"),
    ("num_robots", "", "number of robots (default: from the game file's starts; if given, it must agree)"),
    ("robot_config_dir", "", "a directory of per-robot files robot_<j>.yaml, read by learner j after the "
                             "package's own (optional)"),
    ("coordinator_config", "coordinator.yaml", "the coordinator's parameter file (a name in config/ or a path; "
                                               "empty: none)"),
    ("seed", "", "seed of the run (empty: as the files say)"),
    ("epsilon", "", "LIAPQ's labeling error for every learner (empty: as the files say)"),
    ("algorithm", "", "liapq, iapq or apq (empty: as the files say)"),
    ("max_trials", "", "the coordinator's trial budget, 0 for none (empty: as the files say)"),
    ("output_dir", "", "where the learners and the coordinator write their results (empty: nowhere)"),
)
#: Launch arguments that set a parameter of the same name.
PARAMETER_ARGUMENTS = ("seed", "epsilon", "algorithm", "max_trials", "output_dir")


class LaunchRefused(RuntimeError):
    """A launch argument or file that cannot be used; nothing was started."""


@dataclass(frozen=True)
class NodePlan:
    """One node to start: its executable, name, namespace and parameter files in order."""

    executable: str
    name: str
    namespace: str
    parameter_files: tuple[str, ...]


@dataclass(frozen=True)
class GraphPlan:
    num_robots: int
    nodes: tuple[NodePlan, ...]
    overrides: dict[str, Any]


def _resolve_file(value: str, config_dir: Path, argument: str) -> Path:
    """Find a file named by a launch argument: a name in ``config_dir``, or a path."""
    candidates = [Path(value).expanduser()]
    if not Path(value).is_absolute():
        candidates.insert(0, config_dir / value)
    for candidate in candidates:
        if candidate.is_file():
            return candidate.resolve()
    tried = " or ".join(str(c) for c in candidates)
    raise LaunchRefused(f"{argument}:={value}: no such file ({tried})")


def _argument_value(name: str, text: str) -> Any:
    from .core.parameters import SPECS, parse_set_option

    _, value = parse_set_option(f"{name}={text}")
    if SPECS[name].type == "string" and not isinstance(value, str):
        value = text
    return value


def plan_graph(arguments: Mapping[str, str], config_dir: str | Path) -> GraphPlan:
    """
    Check the launch arguments and every file, and say which nodes to start with what.

    Raises :class:`LaunchRefused` (one line naming the argument or file) on anything the
    nodes would refuse, so that the launch starts no node at all.
    """
    from .core.results import check_output_dir
    from .core.scenario import scenario_from_files

    config_dir = Path(config_dir)
    values = {name: str(arguments.get(name, default)).strip() for name, default, _ in LAUNCH_ARGUMENTS}
    game = _resolve_file(values["game"], config_dir, "game")
    coordinator_file = (_resolve_file(values["coordinator_config"], config_dir, "coordinator_config")
                        if values["coordinator_config"] else None)
    robot_dir = None
    if values["robot_config_dir"]:
        robot_dir = Path(values["robot_config_dir"]).expanduser()
        if not robot_dir.is_dir():
            raise LaunchRefused(f"robot_config_dir:={values['robot_config_dir']}: no such directory")
    overrides: dict[str, Any] = {}
    try:
        for name in PARAMETER_ARGUMENTS:
            if values[name]:
                overrides[name] = _argument_value(name, values[name])
        # The number of robots: from the game as every node reads it (first pass: the game only).
        num_robots = scenario_from_files([game], list(overrides.items())).run.game.num_robots
        if values["num_robots"]:
            if not values["num_robots"].isdigit() or int(values["num_robots"]) != num_robots:
                raise LaunchRefused(f"num_robots:={values['num_robots']}: the game file {game} has {num_robots} "
                                    "robots (its starts); give a game file for that many robots")

        def robot_files(j: int) -> list[Path]:
            files = [config_dir / f"robot_{j}.yaml"]
            if robot_dir is not None:
                files.append(robot_dir / f"robot_{j}.yaml")
            return [f.resolve() for f in files if f.is_file()]

        files = [game, *(f for j in range(num_robots) for f in robot_files(j))]
        if coordinator_file is not None:
            files.append(coordinator_file)
        scenario_from_files(files, list(overrides.items()))       # the whole graph, as the nodes read it
        if overrides.get("output_dir"):
            check_output_dir(overrides["output_dir"])
    except (ParameterError, OutputWriteError) as exc:
        raise LaunchRefused(str(exc)) from None
    nodes = [NodePlan("world", "world", "/", (str(game),))]
    for j in range(num_robots):
        nodes.append(NodePlan("learner", "learner", f"/robot_{j}",
                              (str(game), *(str(f) for f in robot_files(j)))))
    nodes.append(NodePlan("coordinator", "coordinator", "/",
                          (str(game), *([str(coordinator_file)] if coordinator_file else []))))
    return GraphPlan(num_robots, tuple(nodes), overrides)


def overrides_parameter_file(plan: GraphPlan, directory: str | Path | None = None) -> str | None:
    """Write the launch arguments as a last parameter file (a section per node); None without any."""
    if not plan.overrides:
        return None
    from .bringup import overrides_file

    directory = Path(directory) if directory is not None else Path(tempfile.mkdtemp(prefix="liapq-launch-"))
    overrides = [(k, v) for k, v in plan.overrides.items() if k != "output_dir"]
    output_dir = str(Path(plan.overrides["output_dir"]).resolve()) if plan.overrides.get("output_dir") else None
    path = overrides_file(directory / "launch_arguments.yaml", overrides, plan.num_robots, output_dir)
    return str(path)


def config_directory() -> Path:
    from ament_index_python.packages import get_package_share_directory

    return Path(get_package_share_directory(PACKAGE)) / "config"


def launch_setup(context, *_args, **_kwargs):
    """Check everything, then return the node actions (the launch's OpaqueFunction)."""
    from launch.actions import EmitEvent, RegisterEventHandler
    from launch.event_handlers import OnProcessExit
    from launch.events import Shutdown
    from launch.substitutions import LaunchConfiguration
    from launch_ros.actions import Node

    arguments = {name: LaunchConfiguration(name).perform(context) for name, _, _ in LAUNCH_ARGUMENTS}
    try:
        plan = plan_graph(arguments, config_directory())
    except LaunchRefused as exc:
        raise LaunchRefused(f"liapq_ros: {exc}; no node was started") from None
    last = overrides_parameter_file(plan)
    actions = []
    for node in plan.nodes:
        files = [*node.parameter_files, *([last] if last else [])]
        actions.append(Node(package=PACKAGE, executable=node.executable, name=node.name, namespace=node.namespace,
                            output="screen", parameters=files))
    coordinator = actions[-1]
    actions.append(RegisterEventHandler(OnProcessExit(target_action=coordinator,
                                                      on_exit=[EmitEvent(event=Shutdown(reason="halt"))])))
    return actions


def generate_launch_description():
    """Declare the launch arguments, then run :func:`launch_setup` (it starts nothing on a bad input)."""
    from launch import LaunchDescription
    from launch.actions import DeclareLaunchArgument, OpaqueFunction

    return LaunchDescription([
        *(DeclareLaunchArgument(name, default_value=default, description=description)
          for name, default, description in LAUNCH_ARGUMENTS),
        OpaqueFunction(function=launch_setup),
    ])
