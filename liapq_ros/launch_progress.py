"""
``liapq launch``'s progress on a terminal: one line under the nodes' logs, from the coordinator's status.

A :class:`~liapq_ros.observer.BackgroundNode` on the run's domain listens to
``/coordinator/status`` (1 Hz) and shows trials, iterations, steps per second, each
robot's solved states and who has solved s0, as ``liapq train`` does
(:func:`liapq_ros.console.progress_text`), plus the peers the coordinator misses.
"""

from __future__ import annotations

import ast
import time
from typing import IO

from .console import progress_text, terminal_columns
from .launcher import StatusLine


def _as_list(text: str) -> list:
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return []
    return list(value) if isinstance(value, (list, tuple)) else []


class LaunchProgress:
    """The progress line of a running graph on ``stream`` (a terminal); :meth:`close` ends it."""

    def __init__(self, domain: int, stream: IO[str]):
        from diagnostic_msgs.msg import DiagnosticStatus

        from .nodes.dds import default_discovery_range, default_fastdds_profile
        from .nodes.topics import COORDINATOR_STATUS_TOPIC, MONITOR_QOS
        from .observer import BackgroundNode

        default_discovery_range()
        default_fastdds_profile()
        self.line = StatusLine(stream)
        self.rate: tuple[float, int] | None = None       # (time, iterations) of the last status
        self.observer = BackgroundNode("liapq_launch_progress", domain_id=domain)
        self.observer.node.create_subscription(DiagnosticStatus, COORDINATOR_STATUS_TOPIC, self.on_status,
                                               MONITOR_QOS)
        self.observer.start()

    def on_status(self, msg) -> None:
        """Show the coordinator's numbers (nothing before trial 1)."""
        values = {kv.key: kv.value for kv in msg.values}
        try:
            trials, iterations = int(values["trials_done"]), int(values["iterations"])
            elapsed = float(values.get("wall_s", 0.0))
        except (KeyError, ValueError):
            return
        if int(values.get("trial", 0) or 0) == 0:
            return
        now = time.monotonic()
        steps_per_s = None
        if self.rate is not None and now > self.rate[0]:
            steps_per_s = (iterations - self.rate[1]) / (now - self.rate[0])
        self.rate = (now, iterations)
        text = progress_text(trials, iterations, _as_list(values.get("solved_states", "")),
                             _as_list(values.get("start_state_solved", "")), steps_per_s, elapsed)
        if values.get("missing"):
            text += f" | missing: {values['missing']}"
        self.line.show(text[:terminal_columns(self.line.stream) - 1])

    def close(self) -> None:
        """Stop listening and end the line."""
        self.observer.close()
        self.line.close()
