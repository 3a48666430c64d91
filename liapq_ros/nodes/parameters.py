"""
Parameters of a node from the core schema: descriptors, declaration, the check of the files.

The schema (``liapq_ros.core.parameters``) says every name, type, range and whether a
parameter is read-only; this module turns it into ROS parameter descriptors and declares
a node's parameters (docs/parameters.md).
"""

from __future__ import annotations

from typing import Any, Callable, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter

from ..core.errors import ParameterError
from ..core.parameters import SPECS, load_parameter_file, specs_for

#: Parameters rclpy itself may receive; never refused as unknown.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")


def descriptor_for(spec) -> ParameterDescriptor:
    """Return the ROS descriptor of ``spec``: type, description, range or choices, read-only."""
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


def declare_from_schema(node: Node, role: str,
                        on_change: Callable[[str, Any], None] | None = None) -> dict[str, Any]:
    """
    Declare every parameter of ``role`` from the schema; return their values, read from ROS.

    The values come from the node's parameter files and ``-p`` arguments as rcl read them
    (checked first by :func:`precheck_parameter_files`), else the schema's defaults. Every
    parameter is read-only (ROS refuses a set with its reason) except the live-tunable
    ones: a set of one of those is checked against the schema and then ``on_change(name,
    value)`` applies it.
    """
    specs = specs_for(role)
    for spec in specs:
        _declare(node, spec)
    values = {spec.name: _python_value(spec, node.get_parameter(spec.name).value) for spec in specs}
    live = {spec.name: spec for spec in specs if not spec.read_only}

    def check(parameters) -> SetParametersResult:
        for parameter in parameters:
            if parameter.name in live:
                try:
                    live[parameter.name].coerce(_python_value(live[parameter.name], parameter.value))
                except ParameterError as exc:
                    return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def apply(parameters) -> None:
        for parameter in parameters:
            if parameter.name in live and on_change is not None:
                on_change(parameter.name, _python_value(live[parameter.name], parameter.value))

    node.add_on_set_parameters_callback(check)
    node.add_post_set_parameters_callback(apply)
    return values


def _python_value(spec, value: Any) -> Any:
    """Return a value rclpy gives as the schema's Python type (an int array as a list)."""
    return [int(v) for v in value] if spec.type == "int_array" else value


def _declare(node: Node, spec) -> None:
    """
    Declare ``spec`` with its descriptor and the value given to the node (or the default).

    Workaround for rcl's type handling, the only place that needs one. rcl types a YAML
    value by how it is written, and rclpy declares statically typed parameters: so
    ``epsilon: 1`` is an INTEGER that a DOUBLE declaration refuses, and ``obstacles: []``
    reaches the node with no type at all (NOT_SET), which a typed declaration keeps as
    "not set", and then rclpy answers every get-parameters request that names it with
    nothing (``ros2 param dump`` shows ``{}``). For doubles and integer arrays the value
    rcl read is taken by a dynamically typed probe, turned into the schema's type, and the
    parameter declared again with it; other types are declared directly (rclpy applies
    the given value itself). rclpy cannot declare an empty typed array with its value, so
    that one is declared unset, set, and made read-only after.
    """
    descriptor = descriptor_for(spec)
    if spec.type not in ("double", "int_array"):
        node.declare_parameter(spec.name, spec.default, descriptor)
        return
    probe = node.declare_parameter(spec.name, spec.default, ParameterDescriptor(dynamic_typing=True))
    given = probe.value
    node.undeclare_parameter(spec.name)
    if given is None:               # an empty YAML list: rcl gives it no type
        given = []
    value = spec.coerce(_python_value(spec, given) if spec.type == "int_array" else given)
    if value != []:
        node.declare_parameter(spec.name, value, descriptor, ignore_override=True)
        return
    writable = descriptor_for(spec)
    writable.read_only = False
    node.declare_parameter(spec.name, Parameter.Type.INTEGER_ARRAY, writable, ignore_override=True)
    node.set_parameters([Parameter(spec.name, Parameter.Type.INTEGER_ARRAY, [])])
    if descriptor.read_only:
        node.set_descriptor(spec.name, descriptor)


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


def built_in_game_note(argv: Sequence[str]) -> str | None:
    """
    Say which game a node runs that was given no parameter file and no game parameter, else None.

    Such a node runs the schema's built-in game (the defaults ``--help`` lists), which is
    not the package's default scenario (``config/default_game.yaml``); the node says so
    at start, once, rather than refusing: every node started that way runs the same game,
    and a node whose game differs from the coordinator's is refused anyway.
    """
    from ..core.schema import GAME_PARAMETERS

    args = list(argv)
    if "--params-file" in args:
        return None
    for i, arg in enumerate(args[:-1]):
        if arg in ("-p", "--param") and args[i + 1].split(":=", 1)[0] in GAME_PARAMETERS:
            return None
    d = {name: SPECS[name].default for name in ("width", "height", "starts", "goals", "seed")}
    return (f"no parameter file and no game parameter given: running the built-in game of --help ({d['width']} x "
            f"{d['height']} grid, starts {d['starts']}, goals {d['goals']}, seed {d['seed']}), not the package's "
            "default scenario; for that, give --params-file $(ros2 pkg prefix liapq_ros)/share/liapq_ros/config/"
            "default_game.yaml to every node")
