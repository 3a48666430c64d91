"""What the three nodes share: topic names, QoS, parameters from the core schema, main()."""

from __future__ import annotations

import json
import os
import sys
from typing import Any, Callable, Sequence

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

from ..core.errors import ParameterError
from ..core.parameters import SPECS, load_parameter_file, resolve_node_parameters, specs_for
from ..messages import LearnerHeartbeat, MalformedMessage, decode_learner_heartbeat

# Topic names (absolute, so a node's namespace does not move the shared ones).
STEP_TOPIC = "/world/step"
MARKERS_TOPIC = "/world/markers"
WORLD_STATUS_TOPIC = "/world/status"
TRIAL_START_TOPIC = "/coordinator/trial_start"
HALT_TOPIC = "/coordinator/halt"
GAME_TOPIC = "/coordinator/game_parameters"
COORDINATOR_STATUS_TOPIC = "/coordinator/status"
WORLD_HEARTBEAT_TOPIC = "/world/heartbeat"


def robot_topic(robot: int, name: str) -> str:
    """``/robot_<j>/<name>``: a learner's own topics live in its namespace."""
    return f"/robot_{robot}/{name}"


#: The lock-step traffic: reliable, volatile, a short queue (one message in flight per peer).
PROTOCOL_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
#: Latched state (halt, solved flags, trial commands, policies): a late subscriber gets the last one.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
#: Progress and markers: best effort is enough for monitoring.
MONITOR_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

#: Subscriptions to latched topics: transient local (a late joiner gets the publisher's
#: last message), with a queue, so that a message is not overwritten before the node has
#: read it: by the next trial command, or by a bad message another publisher sends on the
#: same topic (a depth-1 queue once let an injected policy replace a learner's final one).
LATCHED_SUB_QOS = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)

#: A dead peer is noticed this long after its process died: the heartbeat topics carry QoS
#: liveliness AUTOMATIC with this lease (Fast DDS reports the loss one lease after a
#: SIGKILL, benchmarks/bench_dead_peer_detection.py; the matched count would take 20 s).
#: The DDS middleware asserts liveliness from its own threads every 2/3 of the lease, so a
#: busy Python process is not mistaken for a dead one.
LIVELINESS_LEASE_S = 1.5
HEARTBEAT_PERIOD_S = 0.5
#: Heartbeats: latched (a newcomer learns at once who is there), with liveliness.
HEARTBEAT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST,
                           liveliness=LivelinessPolicy.AUTOMATIC,
                           liveliness_lease_duration=Duration(seconds=LIVELINESS_LEASE_S))

EXIT_OK, EXIT_ERROR, EXIT_BAD_PARAMETER = 0, 1, 2


def _halt_reasons() -> tuple[str, ...]:
    from ..core import referee

    return (referee.HALT_SOLVED, referee.HALT_MAX_TRIALS, referee.HALT_MAX_ITERATIONS, referee.HALT_MAX_WALL_TIME,
            referee.HALT_INTERRUPTED)


#: What ``/coordinator/halt`` may say; anything else is dropped as malformed.
HALT_REASONS = _halt_reasons()

#: Parameters rclpy itself may receive; never refused as unknown.
ROS_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service")

#: Resend a message of the protocol when its answer has not come after this many seconds.
RESEND_AFTER_S = 1.0


def default_discovery_range() -> None:
    """Keep discovery on this machine unless the user chose otherwise (docs/reliability.md: several machines)."""
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")


#: Fast DDS participant discovery: announce every 0.5 s (default 3 s) and drop a silent
#: participant after 5 s (default 20 s). A node that misses the first announcements of a
#: peer (it happens on a loaded machine) then finds it within 0.5 s, not 3 s; the
#: endpoints of a killed process leave the matched counts after 5 s.
FASTDDS_PROFILE = """<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="liapq_ros_discovery" is_default_profile="true">
    <rtps>
      <builtin>
        <discovery_config>
          <leaseDuration><sec>5</sec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


def default_fastdds_profile() -> None:
    """
    Use :data:`FASTDDS_PROFILE` unless the user gave Fast DDS a profile or another RMW.

    Fast DDS 2.x reads profiles only from a file named by FASTRTPS_DEFAULT_PROFILES_FILE,
    so the profile is written once to the temporary directory (named by its content).
    """
    import hashlib
    import tempfile

    if os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE") or os.environ.get("FASTDDS_DEFAULT_PROFILES_FILE"):
        return
    if os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp") not in ("", "rmw_fastrtps_cpp"):
        return
    digest = hashlib.sha256(FASTDDS_PROFILE.encode()).hexdigest()[:12]
    path = os.path.join(tempfile.gettempdir(), f"liapq_ros_fastdds_{digest}.xml")
    if not os.path.isfile(path):
        try:
            fd, tmp = tempfile.mkstemp(prefix=".liapq_ros_fastdds_", suffix=".xml", dir=tempfile.gettempdir())
            with os.fdopen(fd, "w") as handle:
                handle.write(FASTDDS_PROFILE)
            os.chmod(tmp, 0o644)        # other users' nodes read the same file
            os.replace(tmp, path)
        except OSError:
            return      # no profile: Fast DDS defaults
    os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = path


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


def guarded(node: Node, callback: Callable) -> Callable:
    """
    Wrap ``callback`` so that it ends quietly when a signal shuts ROS down while it runs.

    SIGINT/SIGTERM shut the context down at once; a callback that publishes then raises
    (the publisher's context is invalid), and the executor would print that as an error.
    The node is ending anyway, so the exception is dropped; with ROS up it propagates.
    """
    def run(*args):
        try:
            return callback(*args)
        except Exception as exc:
            # rcl invalidates the context before rclpy's ok() says so: "... context is invalid".
            if node.context.ok() and "context is invalid" not in str(exc):
                raise
            return None
    return run


def accept_learner_heartbeat(node: Node, msg, robot: int) -> LearnerHeartbeat | None:
    """
    Decode a heartbeat heard on robot ``robot``'s topic, or count why it is dropped.

    ``node`` has ``game``, ``dropped_malformed`` and ``dropped_out_of_protocol``; a beat
    that does not decode, or names another robot than its topic's, returns None.
    """
    try:
        beat = decode_learner_heartbeat(node.game, msg)
    except MalformedMessage:
        node.dropped_malformed += 1
        return None
    if beat.robot != robot:
        node.dropped_out_of_protocol += 1
        return None
    return beat


class GuardedNode(Node):
    """A node whose subscription and timer callbacks are :func:`guarded`."""

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        return super().create_subscription(msg_type, topic, guarded(self, callback), qos_profile, **kwargs)

    def create_timer(self, timer_period_sec, callback, *args, **kwargs):
        return super().create_timer(timer_period_sec, guarded(self, callback), *args, **kwargs)


class PeerPresence:
    """
    Whether some live writer publishes on a heartbeat topic (QoS liveliness events).

    ``alive`` is the number of writers whose liveliness lease has not expired; a writer
    of a SIGKILLed process drops out one lease later. ``on_change(self)`` is called when
    ``present`` changes. ``seen`` stays true once a writer was alive.
    """

    def __init__(self, node: Node, msg_type, topic: str, on_message: Callable, on_change: Callable):
        from rclpy.event_handler import SubscriptionEventCallbacks

        self.topic = topic
        self.alive = 0
        self.seen = False
        self._on_change = on_change
        self.subscription = node.create_subscription(
            msg_type, topic, on_message, HEARTBEAT_QOS,
            event_callbacks=SubscriptionEventCallbacks(liveliness=guarded(node, self._on_liveliness)))

    @property
    def present(self) -> bool:
        return self.alive > 0

    def _on_liveliness(self, info) -> None:
        was = self.present
        self.alive = int(info.alive_count)
        if self.alive > 0:
            self.seen = True
        if self.present != was:
            self._on_change(self)


def exit_log(node: Node, text: str) -> None:
    """
    Log ``text`` while the node shuts down, also after a signal has shut ROS down.

    Once the context is shut down the ROS logger cannot publish to /rosout (it complains);
    then the line goes to stderr in the same format.
    """
    if node.context.ok():
        node.get_logger().info(text)
    else:
        import time

        print(f"[INFO] [{time.time():.9f}] [{node.get_logger().name}]: {text}", file=sys.stderr, flush=True)


def refuse(node: Node, error: Exception) -> None:
    """Stop ``node`` on a configuration mistake found at run time: one line, exit status 2."""
    print(f"[{node.get_fully_qualified_name()}] error: {error}", file=sys.stderr, flush=True)
    node.exit_code = EXIT_BAD_PARAMETER
    node.done = True


def security_requested() -> str | None:
    """Return the DDS security the environment asks for (``ROS_SECURITY_*``), or None."""
    if os.environ.get("ROS_SECURITY_ENABLE", "").strip().lower() != "true":
        return None
    return os.environ.get("ROS_SECURITY_STRATEGY", "Permissive").strip() or "Permissive"


def ros_start_error(exc: Exception) -> str:
    """One line for an error of rcl while starting (init, node creation)."""
    text = " ".join(str(exc).split())
    strategy = security_requested()
    if strategy is not None:
        return (f"ROS_SECURITY_ENABLE=true (ROS_SECURITY_STRATEGY={strategy}) asks for DDS security, which "
                f"could not be set up (this ROS build from PyPI wheels has no SROS2 / Fast DDS security "
                f"libraries); refusing to run unprotected. rcl said: {text}")
    return f"ROS could not start: {text}"


def _quiet_signals() -> None:
    """While a node shuts down, a second SIGINT/SIGTERM must not interrupt it with a traceback."""
    import signal

    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            signal.signal(sig, signal.SIG_IGN)
        except (ValueError, OSError):   # not the main thread
            pass


def run_node(make_node: Callable[[list[str]], Node], argv: Sequence[str] | None = None) -> int:
    """
    Run a node as its main(): init, spin until the node is done, shut down, exit code.

    A user mistake (ParameterError) prints one line and exits 2 at once; Ctrl-C and
    SIGTERM stop the spin loop (rclpy's own signal handlers are off) and end the node
    cleanly with 0 after its ``shutdown_hook``.
    """
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.experimental import EventsExecutor
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    argv = list(sys.argv if argv is None else argv)
    default_discovery_range()
    default_fastdds_profile()
    node = None
    code = EXIT_OK
    try:
        precheck_parameter_files(argv)
        from . import release_early_handlers

        # Our own SIGINT/SIGTERM handlers only ask the loop below to stop: rclpy's would shut
        # the context down under a running callback or a message take, which then fails
        # with a traceback. The loop wakes at least every 0.1 s, so the node ends promptly.
        # They replace the early handlers with no gap in between, before ROS starts.
        import signal

        from rclpy.signals import SignalHandlerOptions

        stop_requested: list[int] = []
        release_early_handlers()
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda signum, _frame: stop_requested.append(signum))
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        node = make_node(argv)
        # The events executor turns a lock-step round around 2-4 times faster than the
        # SingleThreadedExecutor here (benchmarks/bench_ros_lockstep_baseline.py). It must
        # always be spun with a finite timeout: without one it cannot be interrupted.
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.done and not stop_requested:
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
    except _rclpy.RCLError as exc:
        # rcl refused to start (a parameter file it cannot parse, security it cannot provide).
        print(f"[{os.path.basename(argv[0])}] error: {ros_start_error(exc)}", file=sys.stderr, flush=True)
        code = EXIT_ERROR
    except (KeyboardInterrupt, ExternalShutdownException):
        code = EXIT_OK
    finally:
        _quiet_signals()
        if node is not None:
            try:
                node.shutdown_hook()
            except Exception as exc:  # noqa: BLE001 - report, never hide the exit
                print(f"error while shutting down: {exc}", file=sys.stderr, flush=True)
                code = code or EXIT_ERROR
            node.destroy_node()
        rclpy.try_shutdown()
    return code
