"""What the three nodes share: identity, the end (done, exit code), drops, status, shutdown."""

from __future__ import annotations

import json
import time
from typing import Any, Callable

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from ..core.errors import ParameterError
from ..lockstep.checks import MalformedMessage
from ..lockstep.drops import Drops
from ..messages import new_instance_id
from .runtime import EXIT_BAD_PARAMETER, EXIT_OK, GuardedNode, exit_log, refuse

#: Status and progress topics are published this often (and at once on a change).
STATUS_PERIOD_S = 1.0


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
        """Return ``event(*args)``; a :class:`ParameterError` it raises ends the node with status 2."""
        try:
            return event(*args)
        except ParameterError as exc:
            refuse(self, exc)
            return None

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
        self.on_shutdown()
        if self.exit_code != EXIT_BAD_PARAMETER:
            exit_log(self, "counters " + json.dumps(self.counters()))
