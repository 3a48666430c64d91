"""What the three nodes share: identity, the end (done, exit code), drops, status, the coordinator, shutdown."""

from __future__ import annotations

import json
import time
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from std_msgs.msg import Int64MultiArray

from ..core.errors import OutputWriteError, ParameterError
from ..lockstep.checks import MalformedMessage
from ..lockstep.drops import Drops
from ..lockstep.membership import CoordinatorWatch
from ..messages import decode_coordinator_heartbeat, new_instance_id
from .peers import PeerPresence
from .runtime import EXIT_BAD_PARAMETER, EXIT_COORDINATOR_LOST, EXIT_ERROR, EXIT_OK, GuardedNode, exit_log, refuse
from .topics import COORDINATOR_HEARTBEAT_TOPIC

#: Status and progress topics are published this often (and at once on a change).
STATUS_PERIOD_S = 1.0
#: How often a world or learner looks whether a missing coordinator's time is up.
COORDINATOR_CHECK_PERIOD_S = 0.5


class ProtocolNode(GuardedNode):
    """
    A node of the graph: transport around a protocol machine of ``liapq_ros.lockstep``.

    It owns what every node has: its process's ``instance`` id and start time, ``done``
    and ``exit_code`` (read by :func:`~.runtime.run_node`), the :class:`Drops` counters,
    the decoding of messages (a malformed one is counted), the refusal of a configuration
    mistake found at run time (exit 2), status messages, and the exit log of its counters.
    Subclasses give :meth:`counters` and may extend :meth:`on_shutdown`.
    """

    def __init__(self, name: str):
        super().__init__(name)
        self.instance = new_instance_id()
        self.started_ns = time.time_ns()
        self.started_at = time.monotonic()
        self.done = False
        self.exit_code = EXIT_OK
        self.write_failed = False
        self.drops = Drops()

    def log(self, level: str, text: str) -> None:
        """Log ``text`` at ``level`` ("info", "warning", "error"): the protocol machines' log."""
        # One call per severity: rclpy ties a call site to one severity and raises otherwise
        # (in an event callback of the EventsExecutor, that ends the process).
        logger = self.get_logger()
        if level == "info":
            logger.info(text)
        elif level == "warning":
            logger.warning(text)
        else:
            logger.error(text)

    def decoded(self, decode: Callable, *args) -> Any:
        """Return ``decode(*args)``, or None for a malformed message (counted)."""
        try:
            return decode(*args)
        except MalformedMessage:
            self.drops.drop_malformed(getattr(decode, "__name__", "message"))
            return None

    def guard(self, event: Callable, *args) -> Any:
        """
        Return ``event(*args)``; end the node on what it raises that is the user's to fix.

        A :class:`ParameterError` ends it with status 2, an :class:`OutputWriteError` (a
        full disk, a read-only file system) with status 1; both print one line, no traceback.
        """
        try:
            return event(*args)
        except ParameterError as exc:
            refuse(self, exc)
        except OutputWriteError as exc:
            self.fail_to_write(exc)
        return None

    def fail_to_write(self, error: OutputWriteError) -> None:
        """End the node on a result file it cannot write: one line naming the file and errno, status 1."""
        import sys

        if not self.write_failed:
            print(f"[{self.get_fully_qualified_name()}] error: {error}", file=sys.stderr, flush=True)
        self.write_failed = True
        self.exit_code = EXIT_ERROR
        self.done = True

    def watch_coordinator(self, timeout_s: float, halted: Callable[[], bool]) -> None:
        """
        Follow the coordinator's heartbeat liveliness (``/coordinator/heartbeat``).

        A missing coordinator is logged (within one lease of its death) and, once it has been
        missing for ``timeout_s`` (0: never), ends the node with status 3; ``halted()`` says
        the run is over (its coordinator leaving then is no loss).
        """
        self.coordinator_watch = CoordinatorWatch(timeout_s, self.log)
        self._run_over = halted
        self.coordinator = PeerPresence(self, Int64MultiArray, COORDINATOR_HEARTBEAT_TOPIC,
                                        lambda msg: self.decoded(decode_coordinator_heartbeat, msg),
                                        self._on_coordinator_presence)
        self.create_timer(COORDINATOR_CHECK_PERIOD_S, self._check_coordinator)

    def _on_coordinator_presence(self, peer: PeerPresence) -> None:
        self.coordinator_watch.on_presence(peer.present, time.monotonic(), self._run_over())
        self.publish_monitoring()

    def publish_monitoring(self) -> None:
        """Publish the node's status or progress now (a peer went missing or came back)."""

    def _check_coordinator(self) -> None:
        watch = self.coordinator_watch
        if not self.done and not self._run_over() and watch.expired(time.monotonic()):
            self.log("error", f"the coordinator has been missing for {watch.timeout_s:g} s (coordinator_timeout): "
                              f"exiting with status {EXIT_COORDINATOR_LOST}")
            self.exit_code = EXIT_COORDINATOR_LOST
            self.done = True

    @property
    def coordinator_missing(self) -> bool:
        """Tell whether the coordinator was alive and is not any more."""
        return self.coordinator.lost

    def counters(self) -> dict:
        """Return the node's numbers for its status topic and its exit log."""
        raise NotImplementedError

    def publish_status(self, publisher, name: str, hardware_id: str, message: str, warn: bool = False,
                       **extra) -> None:
        """Publish a ``DiagnosticStatus`` with the counters and ``extra`` as key/values."""
        values = dict(self.counters(), **extra)
        publisher.publish(DiagnosticStatus(
            level=DiagnosticStatus.WARN if warn else DiagnosticStatus.OK, name=name, hardware_id=hardware_id,
            message=message, values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))

    def on_shutdown(self) -> None:
        """Keep what must be kept before the node ends (nothing here)."""

    def shutdown_hook(self) -> None:
        """End the node: :meth:`on_shutdown`, then the ``counters {...}`` exit line."""
        try:
            self.on_shutdown()
        except OutputWriteError as exc:         # the last checkpoint cannot be written: say so, status 1
            self.fail_to_write(exc)
        if self.exit_code != EXIT_BAD_PARAMETER:
            exit_log(self, "counters " + json.dumps(self.counters()))
