"""
Parameters: one schema for the ROS nodes and the ``liapq`` command.

Also the reading of ROS 2 parameter YAML files without ROS.

A parameter file has one section per node name pattern, each with ``ros__parameters``::

    /**:                      # every node
      ros__parameters:
        width: 8
    /robot_0/learner:         # robot 0's learner (namespace robot_0, node learner)
      ros__parameters:
        seed: 7

Patterns follow rcl: ``*`` matches one name token, ``**`` any number of them. Values are
resolved exactly as rcl resolves them (see :func:`collect_overrides`): within one node-name
key later files win, and keys apply in the order they first appear. ``--set NAME=VALUE``
applies to every node after every file, so it always wins.

The node names of the graph are ``/world``, ``/coordinator`` and ``/robot_<j>/learner``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

from .errors import ParameterError
from .game import GridGame
from .learner import LearnerConfig
from .referee import Budget
from .schema import (ALGORITHMS, ALL_ROLES, COORDINATOR, GAME_PARAMETERS, LEARNER, RELAXATIONS, SCHEMA,  # noqa: F401
                     SPECS, WORLD, ParameterSpec, specs_for)

WORLD_NODE = "/world"
COORDINATOR_NODE = "/coordinator"


def learner_node(robot: int) -> str:
    """Fully qualified name of robot ``robot``'s learner node."""
    return f"/robot_{robot}/learner"


# --------------------------------------------------------------------------------------
# Parameter files
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ParameterSection:
    """One ``<node pattern>: ros__parameters:`` section of a file."""

    pattern: str
    values: dict[str, Any]
    source: str


def load_parameter_file(path: str | Path) -> list[ParameterSection]:
    """
    Read a ROS 2 parameter YAML file; :class:`ParameterError` names the file on any problem.

    A file that sets no parameter at all (empty, only comments, ``{}``, only empty
    sections) is refused: rcl reads it as "nothing", so a node given only that file would
    silently run on the schema's built-in defaults (an 8 x 8 grid, seed 0, no budget),
    which is neither the package's default scenario nor what the user meant.
    """
    import yaml

    path = Path(path)
    label = f"params file {path}"
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ParameterError(label, "no such file") from None
    except OSError as exc:
        raise ParameterError(label, f"cannot be read ({exc.strerror})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        raise ParameterError(label, f"is not valid YAML{where}") from None
    sections = parse_parameter_sections(data, str(path)) if data is not None else []
    if not any(section.values for section in sections):
        raise ParameterError(label, "sets no parameter (empty, or no 'ros__parameters' section with a value): "
                                    "the nodes would run on built-in defaults (8 x 8, seed 0) instead of a "
                                    "scenario; give a scenario file such as default_game.yaml")
    return sections


def parse_parameter_sections(data: Any, source: str) -> list[ParameterSection]:
    label = f"params file {source}"
    if not isinstance(data, Mapping):
        raise ParameterError(label, "must map node names to 'ros__parameters:' sections")
    sections = []
    for node, body in data.items():
        if not isinstance(node, str):
            raise ParameterError(label, f"node name {node!r} is not a string")
        sections.extend(_sections_of(node, body, label, source))
    return sections


def _sections_of(node: str, body: Any, label: str, source: str) -> list[ParameterSection]:
    if not isinstance(body, Mapping):
        raise ParameterError(label, f"section {node!r} must contain 'ros__parameters:'")
    if "ros__parameters" in body:
        params = body["ros__parameters"]
        if params is None:      # rcl refuses it too ("Cannot have a value before ros__parameters")
            raise ParameterError(label, f"'{node}: ros__parameters:' has no value; give its parameters "
                                        "(or '{{}}' for none)")
        if not isinstance(params, Mapping):
            raise ParameterError(label, f"'{node}: ros__parameters' must be a mapping of parameter names")
        others = [k for k in body if k != "ros__parameters"]
        if others:
            raise ParameterError(label, f"section {node!r} has {others[0]!r} beside 'ros__parameters'")
        return [ParameterSection(_normalize(node), _flatten(params), source)]
    # Nested form: a namespace key holding node keys (rcl accepts it too).
    sections = []
    for child, child_body in body.items():
        if not isinstance(child, str):
            raise ParameterError(label, f"node name {child!r} is not a string")
        sections.extend(_sections_of(f"{node.rstrip('/')}/{child.lstrip('/')}", child_body, label, source))
    return sections


def _normalize(pattern: str) -> str:
    return pattern if pattern.startswith("/") else "/" + pattern


def _flatten(params: Mapping, prefix: str = "") -> dict[str, Any]:
    out = {}
    for key, value in params.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            out.update(_flatten(value, name + "."))
        else:
            out[name] = value
    return out


def node_pattern_matches(pattern: str, node_name: str) -> bool:
    """Match a node name as rcl does: ``*`` is one token, ``**`` any number of tokens."""
    regex = ""
    for token in pattern.strip("/").split("/"):
        if token == "**":
            regex += r"(/[^/]+)*"
        else:
            regex += "/" + re.escape(token).replace(r"\*", "[^/]*")
    return re.fullmatch(regex or "/", node_name) is not None


def parse_set_option(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` with VALUE read as YAML (``3``, ``0.5``, ``[1, 2]``, ``liapq``)."""
    import yaml

    if "=" not in text:
        raise ParameterError("--set", f"expects NAME=VALUE, got {text!r}")
    name, raw = text.split("=", 1)
    name = name.strip()
    if not name:
        raise ParameterError("--set", f"expects NAME=VALUE, got {text!r}")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        raise ParameterError(name, f"value {raw!r} given with --set is not valid YAML") from None
    return name, value


def collect_overrides(sections: Sequence[ParameterSection], node_name: str,
                      extra: Iterable[tuple[str, Any]] = ()) -> dict[str, Any]:
    """
    Return the raw parameter values that apply to ``node_name``, resolved exactly as rcl does.

    rcl merges the sections of all files by node-name key (a later value for the same key
    and name wins) and then applies the keys that match the node in the order each key
    first appeared; so ``/**`` from the first file, then ``/coordinator`` from a later one
    lets the latter win even over a ``/**`` that comes after it. ``extra`` (``--set``)
    comes last and wins over every file.
    """
    merged: dict[str, dict[str, Any]] = {}
    for section in sections:
        merged.setdefault(section.pattern, {}).update(section.values)
    values: dict[str, Any] = {}
    for pattern, section_values in merged.items():
        if node_pattern_matches(pattern, node_name):
            values.update(section_values)
    values.update(dict(extra))
    return values


def resolve_node_parameters(role: str, raw: Mapping[str, Any]) -> dict[str, Any]:
    """
    Typed values of every parameter of ``role``: defaults, then ``raw``.

    Unknown names (read by no node of this package) are refused; names that another node
    reads are ignored here, as ROS ignores overrides a node does not declare.
    """
    for name in raw:
        if name not in SPECS:
            known = ", ".join(sorted(SPECS))
            raise ParameterError(name, f"is not a parameter of liapq_ros (known: {known})")
    values = {}
    for spec in specs_for(role):
        values[spec.name] = spec.coerce(raw[spec.name]) if spec.name in raw else spec.default
    return values


# --------------------------------------------------------------------------------------
# From parameter values to the core's objects
# --------------------------------------------------------------------------------------
def game_from_parameters(values: Mapping[str, Any]) -> GridGame:
    return GridGame.from_flat(
        width=values["width"], height=values["height"], starts=values["starts"], goals=values["goals"],
        obstacles=values["obstacles"], success_probability=values["success_probability"],
        step_reward=values["step_reward"], collision_reward=values["collision_reward"],
        discount=values["discount"])


def learner_config_from_parameters(values: Mapping[str, Any], robot_index: int) -> LearnerConfig:
    """Return robot ``robot_index``'s :class:`LearnerConfig` (checked by its ``validate``)."""
    return LearnerConfig(
        robot_index=robot_index, algorithm=values["algorithm"], epsilon=values["epsilon"],
        delta=values["delta"], smoothing=values["smoothing"], learning_rate=values["learning_rate"],
        learning_rate_decay=values["learning_rate_decay"], exploration=values["exploration"],
        memory=values["memory"], sample_size=values["sample_size"], relaxation=values["relaxation"],
        relaxation_episodes=values["relaxation_episodes"], seed=values["seed"], labeling=values["labeling"],
        verification_value_check=values["verification_value_check"], coordination=values["coordination"],
        confidence=values["confidence"])


def budget_from_parameters(values: Mapping[str, Any]) -> Budget:
    return Budget(max_trials=values["max_trials"], max_iterations=values["max_iterations"],
                  max_wall_time=values["max_wall_time"], evaluation_interval=values["evaluation_interval"])


def robot_index_of(values: Mapping[str, Any], namespace: str) -> int:
    """Return the learner's robot index: its parameter, or the number in a ``robot_<index>`` namespace."""
    if values["robot_index"] >= 0:
        return int(values["robot_index"])
    match = re.fullmatch(r"/?robot_(\d+)/?", namespace)
    if match is None:
        raise ParameterError("robot_index", f"is not set and the namespace {namespace!r} is not robot_<index>; "
                                            "set robot_index to 0, 1, ...")
    return int(match.group(1))


def game_signature(values: Mapping[str, Any]) -> dict[str, Any]:
    """Return the game parameters that every node must agree on (checked at start-up)."""
    return {name: values[name] for name in GAME_PARAMETERS}
