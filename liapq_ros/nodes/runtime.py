"""
A node process from start to exit: ``main()`` of every node, exit codes, quiet endings.

:func:`run_node` sets the DDS environment up, checks the parameter files, takes SIGINT
and SIGTERM over from the early handlers (:mod:`liapq_ros.nodes.signals`), starts ROS,
spins the node until it is done, and shuts down: status 0 at a halt or on a signal, 2 on
a configuration mistake (one line, no traceback), 1 when ROS cannot start or a result
cannot be written (one line naming the file), 3 when a world or learner gave up waiting
for a missing coordinator.
"""

from __future__ import annotations

import os
import sys
from typing import Callable, Sequence

from rclpy.node import Node

from ..core.errors import ParameterError
from . import signals
from .dds import default_discovery_range, default_fastdds_profile, ros_start_error
from .exit_watchdog import arm_if_node_process
from .parameters import built_in_game_note, precheck_parameter_files

#: Exit statuses of every node: 0 at the halt or on a signal, 1 when ROS cannot start or a
#: result cannot be written, 2 on a configuration mistake, 3 when a peer it needs was missing
#: too long: the coordinator for ``coordinator_timeout`` (a world or learner; a learner saved
#: its tables first), or the world or a learner for the coordinator's ``peer_timeout`` (the
#: coordinator wrote the results so far).
EXIT_OK, EXIT_ERROR, EXIT_BAD_PARAMETER, EXIT_COORDINATOR_LOST = 0, 1, 2, 3
EXIT_PEER_LOST = EXIT_COORDINATOR_LOST
#: The spin loop wakes at least this often, to see a stop request or the node's end.
SPIN_TIMEOUT_S = 0.1
#: The executor's own teardown waits at most this long for a spin to end (none is running then).
EXECUTOR_SHUTDOWN_S = 2.0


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


class GuardedNode(Node):
    """
    A node whose subscription and timer callbacks are :func:`guarded`, and whose ``done`` ends the spin.

    Setting ``done`` to True in a callback stops :func:`run_node`'s spin right after that
    callback: no further callback runs.
    """

    _done = False
    _spin_future = None         # the future run_node's current spin waits for

    @property
    def done(self) -> bool:
        """Tell whether the node has finished (run_node then stops spinning and shuts it down)."""
        return self._done

    @done.setter
    def done(self, value: bool) -> None:
        self._done = value
        future = self._spin_future
        if value and future is not None and not future.done():
            future.set_result(True)

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        return super().create_subscription(msg_type, topic, guarded(self, callback), qos_profile, **kwargs)

    def create_timer(self, timer_period_sec, callback, *args, **kwargs):
        return super().create_timer(timer_period_sec, guarded(self, callback), *args, **kwargs)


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
    from rclpy.task import Future

    argv = list(sys.argv if argv is None else argv)
    from ..usage import help_requested, print_node_help
    if help_requested(argv):            # usage from the schema; ROS is not started
        return print_node_help(argv[0])
    default_discovery_range()
    default_fastdds_profile()
    node = None
    executor = None
    code = EXIT_OK
    stop_requested: list[int] = []      # the signals received (appended by our handlers)
    interrupted = False
    try:
        precheck_parameter_files(argv)
        from rclpy.signals import SignalHandlerOptions

        # Our own handlers only ask the loop below to stop (rclpy's are off); the loop wakes
        # every SPIN_TIMEOUT_S, so the node ends promptly.
        signals.stop_on_signals(stop_requested)
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
        node = make_node(argv)
        note = built_in_game_note(argv)
        if note is not None:
            node.get_logger().warning(note)
        # The events executor turns a lock-step round around 2-4 times faster than the
        # SingleThreadedExecutor here (benchmarks/bench_ros_lockstep_baseline.py). It must
        # always be spun with a finite timeout: without one it cannot be interrupted. Each
        # spin runs callbacks in C++ for up to SPIN_TIMEOUT_S (one spin_once per callback,
        # back in Python between them, made the graph's rounds ~10% slower) and ends early
        # when a callback sets node.done (it completes the future of the spin).
        executor = EventsExecutor()
        executor.add_node(node)
        while rclpy.ok() and not node.done and not stop_requested:
            node._spin_future = Future()
            try:
                executor.spin_until_future_complete(node._spin_future, timeout_sec=SPIN_TIMEOUT_S)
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
        interrupted = True
    finally:
        signals.ignore_further_signals()
        if node is not None:
            try:
                node.shutdown_hook()
                code = code or node.exit_code       # e.g. the last checkpoint could not be written
            except Exception as exc:  # noqa: BLE001 - report, never hide the exit
                print(f"error while shutting down: {exc}", file=sys.stderr, flush=True)
                code = code or EXIT_ERROR
            # Everything is written: ROS clean-up may not hang the exit (the shorter watchdog
            # after a signal: whoever sent it is waiting, and escalates after 2 s to 5 s).
            arm_if_node_process(code, stopped=bool(stop_requested) or interrupted)
            if executor is not None:
                # Tear the executor's callbacks down while every entity is still alive: left to
                # the executor's destructor (after destroy_node), it finalizes the QoS event
                # handlers from inside its own teardown, holding the GIL, which hung a world's
                # exit once on the CI machine (rclpy/event_handler.py __exit__).
                try:
                    executor.shutdown(timeout_sec=EXECUTOR_SHUTDOWN_S)
                except Exception as exc:  # noqa: BLE001 - clean-up only: say it, destroy the node anyway
                    print(f"error while shutting the executor down: {exc}", file=sys.stderr, flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
