"""What the three nodes share: topic names, QoS, parameters from the core schema, main()."""

from __future__ import annotations

import json
import os
import sys
from typing import Any, Callable, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..core.errors import ParameterError
from ..core.parameters import SPECS, load_parameter_file, resolve_node_parameters, specs_for

# Topic names (absolute, so a node's namespace does not move the shared ones).
STEP_TOPIC = "/world/step"
MARKERS_TOPIC = "/world/markers"
WORLD_STATUS_TOPIC = "/world/status"
TRIAL_START_TOPIC = "/coordinator/trial_start"
HALT_TOPIC = "/coordinator/halt"
GAME_TOPIC = "/coordinator/game_parameters"
COORDINATOR_STATUS_TOPIC = "/coordinator/status"


def robot_topic(robot: int, name: str) -> str:
    """``/robot_<j>/<name>``: a learner's own topics live in its namespace."""
    return f"/robot_{robot}/{name}"


#: The lock-step traffic: reliable, volatile, a short queue (one message in flight per peer).
PROTOCOL_QOS = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
#: Latched state (halt, solved flags, trial commands, policies): a late subscriber gets the last one.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
#: Progress and markers: best effort is enough for monitoring.
MONITOR_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

EXIT_OK, EXIT_ERROR, EXIT_BAD_PARAMETER = 0, 1, 2

#: Parameters rclpy itself may receive; never refused as unknown.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")

#: Resend a message of the protocol when its answer has not come after this many seconds.
RESEND_AFTER_S = 1.0


def default_discovery_range() -> None:
    """Keep discovery on this machine unless the user chose otherwise (README: multi-machine)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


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
    """Declare every parameter of ``role`` with its descriptor; return the typed values.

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
    """Read every ``--params-file`` of the ROS arguments with the core reader first.

    rcl would refuse a broken file with a long message; this names the file and the
    problem in one line, and catches unknown parameter names before the node starts.
    """
    args = list(argv)
    for i, arg in enumerate(args):
        if arg == "--params-file":
            if i + 1 >= len(args):
                raise ParameterError("--params-file", "needs a file name")
            sections = load_parameter_file(args[i + 1])
            for section in sections:
                for name in section.values:
                    if name not in SPECS and name not in ROS_OWN_PARAMETERS and not name.startswith("qos_overrides."):
                        raise ParameterError(name, f"in {args[i + 1]} is not a parameter of liapq_ros "
                                                   f"(known: {', '.join(sorted(SPECS))})")


def game_parameters_json(values: dict[str, Any]) -> str:
    from ..core.parameters import game_signature

    return json.dumps(game_signature(values), sort_keys=True)


def compare_game_parameters(mine: dict[str, Any], theirs_json: str, me: str, them: str) -> None:
    """Refuse to run a game different from the coordinator's (checked before the first step)."""
    from ..core.parameters import game_signature

    theirs = json.loads(theirs_json)
    for name, value in game_signature(mine).items():
        if name not in theirs:
            raise ParameterError(name, f"{them} does not publish it; nodes of different versions?")
        if theirs[name] != value:
            raise ParameterError(name, f"{me} has {value!r} but {them} has {theirs[name]!r}; the game "
                                       "parameters must be the same for every node")


def run_node(make_node: Callable[[list[str]], Node], argv: Sequence[str] | None = None) -> int:
    """main() of every node: init, spin until the node is done, shut down, exit code.

    A user mistake (ParameterError) prints one line and exits 2 at once; Ctrl-C and
    SIGTERM (rclpy's default signal handlers shut the context down) end the node cleanly
    with 0 after its ``shutdown_hook``.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor

    argv = list(sys.argv if argv is None else argv)
    default_discovery_range()
    node = None
    code = EXIT_OK
    try:
        precheck_parameter_files(argv)
        rclpy.init(args=argv)
        node = make_node(argv)
        # The events executor turns a lock-step round around 2-4 times faster than the
        # SingleThreadedExecutor here (benchmarks/bench_ros_lockstep_baseline.py). It must
        # always be spun with a finite timeout: without one it cannot be interrupted.
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.done:
            try:
                executor.spin_once(timeout_sec=0.1)
            except Exception:
                if rclpy.ok():
                    raise
                break   # the context was shut down (signal) while a callback was running
        code = node.exit_code
    except ParameterError as exc:
        print(f"[{os.path.basename(argv[0])}] error: {exc}", file=sys.stderr, flush=True)
        code = EXIT_BAD_PARAMETER
    except (KeyboardInterrupt, ExternalShutdownException):
        code = EXIT_OK
    finally:
        if node is not None:
            try:
                node.shutdown_hook()
            except Exception as exc:  # noqa: BLE001 - report, never hide the exit
                print(f"error while shutting down: {exc}", file=sys.stderr, flush=True)
                code = code or EXIT_ERROR
            node.destroy_node()
        rclpy.try_shutdown()
    return code
