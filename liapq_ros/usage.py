"""
``--help`` of the node executables (world, learner, coordinator), without starting ROS.

The text comes from the parameter schema (``core/parameters.py``), so it lists exactly the
parameters a node declares, with their defaults and allowed values. A node's
``run_node`` asks :func:`help_requested` first and, if so, prints :func:`node_usage` and
exits 0 before rclpy is initialized (no DDS participant, nothing on the network).

``--help`` (or ``-h``) counts where a program's own arguments go: before ``--ros-args``,
or after a ``--`` that ends the ROS arguments (``ros2 run liapq_ros world --help``).
"""

from __future__ import annotations

import os
import sys
from typing import Sequence

from .core.parameters import COORDINATOR, LEARNER, WORLD, ParameterSpec, specs_for

HELP_FLAGS = ("-h", "--help")

DOCS = ("README.md: 'Nodes and topics', 'Parameters', 'Reliability'; docs/running_on_ros.md (ros2 run, "
        "ros2 launch, parameter files, domains)")

#: What each executable is, its ROS arguments and an example, by role.
NODES = {
    WORLD: {
        "summary": "The world node: simulates the grid stochastic game in lock step with the learners and "
                   "publishes /world/step (every robot's observation, action and reward).",
        "ros_args": [("--params-file FILE", "a ROS 2 parameter file (repeatable): the game, e.g. default_game.yaml")],
        "example": "ros2 run liapq_ros world --ros-args --params-file $CFG/default_game.yaml",
    },
    LEARNER: {
        "summary": "A learner node, one per robot: runs IAPQ, LIAPQ or APQ for its robot on what the world "
                   "publishes, answers with its actions, reports each trial to the coordinator.",
        "ros_args": [("-r __ns:=/robot_<j>", "the robot's namespace: the learner controls robot j "
                                             "(unless robot_index says so)"),
                     ("--params-file FILE", "a ROS 2 parameter file (repeatable): the game, then robot_<j>.yaml")],
        "example": ("ros2 run liapq_ros learner --ros-args -r __ns:=/robot_0 --params-file $CFG/default_game.yaml "
                    "--params-file $CFG/robot_0.yaml -p output_dir:=/tmp/liapq"),
    },
    COORDINATOR: {
        "summary": "The coordinator node: starts the trials, collects every learner's report, halts when every "
                   "learner has solved the start state (Definition 3) or a budget is spent, then writes "
                   "summary.json and trials.csv to output_dir.",
        "ros_args": [("--params-file FILE", "a ROS 2 parameter file (repeatable): the game, then coordinator.yaml")],
        "example": ("ros2 run liapq_ros coordinator --ros-args --params-file $CFG/default_game.yaml "
                    "--params-file $CFG/coordinator.yaml -p output_dir:=/tmp/liapq"),
    },
}

COMMON_ROS_ARGS = [
    ("-p NAME:=VALUE", "one parameter; a /** entry, so a node's own section in a file (e.g. /coordinator:) "
                       "beats it: to override such a value give a last --params-file"),
    ("--log-level LEVEL", "debug, info, warn, error or fatal"),
]


def help_requested(argv: Sequence[str]) -> bool:
    """Whether ``-h``/``--help`` is among the program's own arguments (not the ROS ones)."""
    in_ros_args = False
    for arg in list(argv)[1:]:
        if arg == "--ros-args":
            in_ros_args = True
        elif arg == "--":
            in_ros_args = False
        elif not in_ros_args and arg in HELP_FLAGS:
            return True
    return False


def executable_role(argv0: str) -> str | None:
    """``world``, ``learner`` or ``coordinator`` from the program name (installed script or module file)."""
    name = os.path.basename(argv0)
    for suffix in (".py", "_node"):
        if name.endswith(suffix):
            name = name[: -len(suffix)]
    return name if name in NODES else None


def format_default(spec: ParameterSpec) -> str:
    value = spec.default
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return repr(value) if value == "" else value
    if isinstance(value, list):
        return "[" + ", ".join(map(str, value)) + "]"
    return str(value)


def parameter_lines(specs: Sequence[ParameterSpec], show_roles: bool = False) -> list[str]:
    """Return one line per parameter: name, default, meaning, allowed values, whether settable live."""
    width = max(len(spec.name) for spec in specs)
    defaults = {spec.name: format_default(spec) for spec in specs}
    dwidth = max(len(d) for d in defaults.values())
    lines = []
    for spec in specs:
        notes = [spec.allowed()]
        if not getattr(spec, "read_only", True):
            notes.append("settable while the node runs")
        if show_roles:
            notes.append("nodes: " + ", ".join(spec.roles))
        lines.append(f"  {spec.name:<{width}}  {defaults[spec.name]:<{dwidth}}  {spec.description} "
                     f"({'; '.join(notes)})")
    return lines


def node_usage(role: str, program: str | None = None) -> str:
    """Return the whole ``--help`` text of one node executable."""
    info = NODES[role]
    program = program or role
    lines = [
        f"usage: {program} [-h] [--ros-args [ROS ARGUMENTS ...]]",
        "",
        info["summary"],
        "",
        "example:",
        "  CFG=$(ros2 pkg prefix liapq_ros)/share/liapq_ros/config",
        f"  {info['example']}",
        "",
        "ROS arguments (after --ros-args):",
    ]
    args = info["ros_args"] + COMMON_ROS_ARGS
    width = max(len(a) for a, _ in args)
    lines += [f"  {a:<{width}}  {text}" for a, text in args]
    lines += ["", f"parameters of the {role} (name, built-in default, meaning; a bad value: exit 2 naming it;",
              "the package's config/*.yaml scenario files set the game, seed and budget; read-only once",
              "the node runs unless marked settable):"]
    lines += parameter_lines(specs_for(role))
    lines += ["", f"more: {DOCS}"]
    return "\n".join(lines) + "\n"


def print_node_help(argv0: str, stream=None) -> int:
    """Print the usage of the executable named by ``argv0`` (all three if unknown); return 0."""
    stream = stream if stream is not None else sys.stdout
    role = executable_role(argv0)
    roles = [role] if role is not None else list(NODES)
    program = os.path.basename(argv0) if role is not None and not argv0.endswith(".py") else None
    stream.write("\n".join(node_usage(r, program) for r in roles))
    stream.flush()
    return 0
