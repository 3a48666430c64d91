"""
The ROS nodes of the graph: world, learner (one per robot), coordinator.

One node class per file (``world_node.py``, ``learner_node.py``, ``coordinator_node.py``)
with its ``main()``; what they share is in ``topics.py`` (names and QoS), ``parameters.py``
(declaring the schema's parameters), ``peers.py`` (heartbeats and liveliness),
``runtime.py`` (``main()`` of every node), ``signals.py`` and ``dds.py``.

The executables ``world``, ``learner`` and ``coordinator`` are the functions below (also
``python -m liapq_ros.nodes world|learner|coordinator --ros-args ...``). Each installs the
early signal handlers of :mod:`.signals` first, before Python spends half a second
importing rclpy, so a signal at any moment of the start ends the process quietly.
Importing this package changes nothing.
"""

from __future__ import annotations

import importlib
from typing import Sequence

#: Executable name -> the module of its node.
EXECUTABLES = {"world": "world_node", "learner": "learner_node", "coordinator": "coordinator_node"}


def run_executable(name: str, args: Sequence[str] | None = None) -> int:
    """Run node executable ``name``: quiet signals first, then import the node and run it."""
    from .exit_watchdog import this_process_is_a_node
    from .signals import install_early_handlers

    install_early_handlers()
    this_process_is_a_node()
    module = importlib.import_module(f"{__name__}.{EXECUTABLES[name]}")
    return module.main(args)


def world(args: Sequence[str] | None = None) -> int:
    """Run the ``world`` executable."""
    return run_executable("world", args)


def learner(args: Sequence[str] | None = None) -> int:
    """Run the ``learner`` executable."""
    return run_executable("learner", args)


def coordinator(args: Sequence[str] | None = None) -> int:
    """Run the ``coordinator`` executable."""
    return run_executable("coordinator", args)
