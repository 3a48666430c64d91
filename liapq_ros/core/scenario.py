"""
A whole run's configuration from parameter files, read the way the ROS graph reads them.

The world reads the section(s) matching ``/world``, learner j those matching
``/robot_<j>/learner`` and the coordinator those matching ``/coordinator``; the number of
robots comes from ``starts``. Cross-node checks (one robot per learner, the same game
everywhere) are made here, before anything runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Sequence

from .engine import RunConfig
from .errors import ParameterError
from .parameters import (COORDINATOR, COORDINATOR_NODE, LEARNER, WORLD, WORLD_NODE, ParameterSection,
                         budget_from_parameters, collect_overrides, game_from_parameters, game_signature,
                         learner_config_from_parameters, learner_node, load_parameter_file,
                         resolve_node_parameters, robot_index_of)

DEFAULT_FILES = ("default_game.yaml", "robot_0.yaml", "robot_1.yaml", "coordinator.yaml")


def config_directory() -> Path:
    """
    Return the package's ``config`` directory.

    The source tree's when this code runs from a checkout (so edits to ``config/`` take
    effect), else the installed share directory: the ament index's (colcon install), or
    ``<prefix>/share/liapq_ros/config`` (pip install).
    """
    import sys

    candidates = [Path(__file__).resolve().parents[2] / "config"]
    try:  # A ROS install (colcon): the ament index knows the share directory.
        from ament_index_python.packages import get_package_share_directory  # noqa: PLC0415

        candidates.append(Path(get_package_share_directory("liapq_ros")) / "config")
    except Exception:  # noqa: BLE001 - no index or no such package there: try the next place
        pass
    candidates.append(Path(sys.prefix) / "share" / "liapq_ros" / "config")
    for candidate in candidates:
        if (candidate / DEFAULT_FILES[0]).is_file():
            return candidate
    raise FileNotFoundError("the liapq_ros config directory was not found (looked in: "
                            + ", ".join(map(str, candidates)) + ")")


def default_parameter_files() -> list[Path]:
    directory = config_directory()
    return [directory / name for name in DEFAULT_FILES]


@dataclass(frozen=True)
class Scenario:
    """Resolved parameters of every node, and the run they define."""

    world: dict[str, Any]
    learners: tuple[dict[str, Any], ...]
    coordinator: dict[str, Any]
    run: RunConfig


def load_sections(files: Iterable[str | Path] | None) -> list[ParameterSection]:
    paths = default_parameter_files() if not files else list(files)
    sections: list[ParameterSection] = []
    for path in paths:
        sections.extend(load_parameter_file(path))
    return sections


def scenario_from_files(files: Iterable[str | Path] | None = None,
                        overrides: Sequence[tuple[str, Any]] = ()) -> Scenario:
    """Read parameter files (the package's defaults when none) and ``--set`` overrides."""
    return scenario_from_sections(load_sections(files), overrides)


def scenario_from_sections(sections: Sequence[ParameterSection],
                           overrides: Sequence[tuple[str, Any]] = ()) -> Scenario:
    world = resolve_node_parameters(WORLD, collect_overrides(sections, WORLD_NODE, overrides))
    coordinator = resolve_node_parameters(COORDINATOR, collect_overrides(sections, COORDINATOR_NODE, overrides))
    game = game_from_parameters(world)
    learners = []
    for robot in range(game.num_robots):
        name = learner_node(robot)
        values = resolve_node_parameters(LEARNER, collect_overrides(sections, name, overrides))
        index = robot_index_of(values, f"/robot_{robot}")
        if index != robot:
            raise ParameterError("robot_index", f"{name} has robot_index {index}; the learner in namespace "
                                                f"robot_{robot} must control robot {robot}")
        check_same_game(world, values, name)
        learners.append(values)
    check_same_game(world, coordinator, COORDINATOR_NODE)
    learner_configs = tuple(learner_config_from_parameters(values, robot) for robot, values in enumerate(learners))
    for config in learner_configs:
        config.validate(game.num_robots)
    run = RunConfig(game=game, learners=learner_configs, world_seed=world["seed"],
                    max_trial_steps=world["max_trial_steps"], budget=budget_from_parameters(coordinator),
                    algorithm=coordinator["algorithm"], verification_trials=coordinator["verification_trials"],
                    deployment_episodes=coordinator["deployment_episodes"])
    return Scenario(world, tuple(learners), coordinator, run)


def check_same_game(reference: dict[str, Any], values: dict[str, Any], node: str) -> None:
    """Every node must simulate / learn the same game as the world."""
    mine, theirs = game_signature(reference), game_signature(values)
    for name, value in mine.items():
        if theirs[name] != value:
            raise ParameterError(name, f"{node} has {theirs[name]!r} but {WORLD_NODE} has {value!r}; "
                                       "game parameters must be the same for every node")
