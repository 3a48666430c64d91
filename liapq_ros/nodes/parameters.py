"""
Parameters of a node from the core schema: descriptors, declaration, the check of the files.

The schema (``liapq_ros.core.parameters``) says every name, type, range and whether a
parameter is read-only; this module turns it into ROS parameter descriptors and declares
a node's parameters (docs/parameters.md).
"""

from __future__ import annotations

import json
from typing import Any, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node

from ..core.errors import ParameterError
from ..core.parameters import SPECS, load_parameter_file, resolve_node_parameters, specs_for
from ..messages import MalformedMessage

#: Parameters rclpy itself may receive; never refused as unknown.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")


def descriptor_for(spec) -> ParameterDescriptor:
    from rcl_interfaces.msg import ParameterType

    types = {"int": ParameterType.PARAMETER_INTEGER, "double": ParameterType.PARAMETER_DOUBLE,
             "string": ParameterType.PARAMETER_STRING, "bool": ParameterType.PARAMETER_BOOL,
             "int_array": ParameterType.PARAMETER_INTEGER_ARRAY}
    text = spec.description
    if spec.choices:
        text += f" (one of: {', '.join(spec.choices)})"
    descriptor = ParameterDescriptor(name=spec.name, type=types[spec.type], description=text,
                                     read_only=spec.read_only, additional_constraints=spec.allowed())
    if spec.type == "int" and (spec.minimum is not None or spec.maximum is not None):
        descriptor.integer_range = [IntegerRange(from_value=int(spec.minimum if spec.minimum is not None else -2**63),
                                                 to_value=int(spec.maximum if spec.maximum is not None else 2**63 - 1),
                                                 step=0)]
    if spec.type == "double" and (spec.minimum is not None or spec.maximum is not None):
        descriptor.floating_point_range = [FloatingPointRange(
            from_value=float(spec.minimum if spec.minimum is not None else -1e308),
            to_value=float(spec.maximum if spec.maximum is not None else 1e308), step=0.0)]
    return descriptor


def declare_from_schema(node: Node, role: str) -> dict[str, Any]:
    """
    Declare every parameter of ``role`` with its descriptor; return the typed values.

    Overrides are validated by the core schema first (so an integer given for a double is
    the number a user meant, and a bad value is refused with its name), then declared with
    the validated value. Names no node of this package knows are refused.
    """
    from rclpy.parameter import Parameter

    overrides = getattr(node, "_parameter_overrides", {})
    raw = {}
    for name, param in overrides.items():
        if name in ROS_OWN_PARAMETERS or name.startswith("qos_overrides."):
            continue
        value = param.value
        if value is None and name in SPECS and SPECS[name].type == "int_array":
            value = []      # rcl reads an empty YAML list as "not set"
        raw[name] = value
    values = resolve_node_parameters(role, raw)
    for spec in specs_for(role):
        value = values[spec.name]
        if spec.type == "int_array":
            value = [int(v) for v in value]
        if value == []:
            # rclpy would infer BYTE_ARRAY from an empty list: declare the type, unset.
            node.declare_parameter(spec.name, Parameter.Type.INTEGER_ARRAY, descriptor_for(spec),
                                   ignore_override=True)
        else:
            node.declare_parameter(spec.name, value, descriptor_for(spec), ignore_override=True)
    return values


def precheck_parameter_files(argv: Sequence[str]) -> None:
    """
    Read every ``--params-file`` and ``-p`` of the ROS arguments with the core reader first.

    rcl would refuse a broken file with a long message; this names the file and the
    problem in one line, and catches unknown parameter names before the node starts. It
    also checks every value's type and range: rcl silently keeps an earlier value when a
    later file or ``-p`` gives the same name a value of another type (``-p epsilon:=abc``
    after a file with ``epsilon: 0.1``), so a wrong type would otherwise go unnoticed.
    """
    from ..core.parameters import parse_set_option

    args = list(argv)
    in_ros_args = False
    for i, arg in enumerate(args):
        if arg == "--ros-args":
            in_ros_args = True
        elif arg == "--":
            in_ros_args = False
        elif arg == "--params-file":
            if i + 1 >= len(args):
                raise ParameterError("--params-file", "needs a file name")
            for section in load_parameter_file(args[i + 1]):
                for name, value in section.values.items():
                    _precheck_value(name, value, f"in {args[i + 1]}")
        elif in_ros_args and arg in ("-p", "--param"):
            if i + 1 >= len(args) or ":=" not in args[i + 1]:
                raise ParameterError(arg, "expects NAME:=VALUE")
            name, value = parse_set_option(args[i + 1].replace(":=", "=", 1))
            _precheck_value(name, value, f"given with {arg}")


def _precheck_value(name: str, value: Any, where: str) -> None:
    if name in ROS_OWN_PARAMETERS or name.startswith("qos_overrides."):
        return
    spec = SPECS.get(name)
    if spec is None:
        raise ParameterError(name, f"{where} is not a parameter of liapq_ros (known: {', '.join(sorted(SPECS))})")
    if value is None and spec.type == "int_array":
        return          # an empty YAML list
    spec.coerce(value)


def game_parameters_json(values: dict[str, Any]) -> str:
    from ..core.parameters import game_signature

    return json.dumps(game_signature(values), sort_keys=True)


def compare_game_parameters(mine: dict[str, Any], theirs_json: str, me: str, them: str) -> None:
    """Refuse to run a game different from the coordinator's (checked before the first step)."""
    from ..core.parameters import game_signature

    try:
        theirs = json.loads(theirs_json)
    except ValueError:
        raise MalformedMessage("game parameters are not JSON") from None
    if not isinstance(theirs, dict):
        raise MalformedMessage("game parameters are not a JSON object")
    for name, value in game_signature(mine).items():
        if name not in theirs:
            raise ParameterError(name, f"{them} does not publish it; nodes of different versions?")
        if theirs[name] != value:
            raise ParameterError(name, f"{me} has {value!r} but {them} has {theirs[name]!r}; the game "
                                       "parameters must be the same for every node")
