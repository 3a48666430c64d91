"""
Watch a running graph from a Python process: an rclpy node spun in a background thread.

For tests, benchmarks and notebooks that subscribe to the graph's topics while doing
something else (starting and killing nodes, sampling memory)::

    observer = BackgroundNode("my_observer")
    observer.node.create_subscription(DiagnosticStatus, "/world/status", on_status, MONITOR_QOS)
    observer.start()
    ...
    observer.close()

The node has its own rclpy context, so it does not touch a default context the process
may also use.
"""

from __future__ import annotations

import threading

import rclpy
from rclpy.executors import SingleThreadedExecutor


class BackgroundNode:
    """
    An rclpy node in its own context, its callbacks run by a daemon thread once started.

    ``domain_id`` None takes ``ROS_DOMAIN_ID`` from the environment, as a node process would.
    Create the subscriptions on ``node``, then :meth:`start`; :meth:`close` stops the
    thread and shuts the context down (also usable as a context manager).
    """

    def __init__(self, name: str, *, domain_id: int | None = None, spin_timeout_s: float = 0.05):
        self.context = rclpy.Context()
        if domain_id is None:
            rclpy.init(context=self.context)
        else:
            rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.spin_timeout_s = spin_timeout_s
        self._running = False
        self._closed = False
        self._thread: threading.Thread | None = None

    def start(self) -> "BackgroundNode":
        """Run the node's callbacks in a background thread until :meth:`close`."""
        if self._thread is None:
            self._running = True
            self._thread = threading.Thread(target=self._spin, name=f"{self.node.get_name()}_spin", daemon=True)
            self._thread.start()
        return self

    def _spin(self) -> None:
        while self._running:
            try:
                self.executor.spin_once(timeout_sec=self.spin_timeout_s)
            except Exception:  # noqa: BLE001 - the context went down under the executor
                if self._running and self.context.ok():
                    raise
                return

    def close(self) -> None:
        """Stop the thread, destroy the node and shut its context down (once)."""
        if self._closed:
            return
        self._closed = True
        self._running = False
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        self.node.destroy_node()
        self.context.try_shutdown()

    def __enter__(self) -> "BackgroundNode":
        return self.start()

    def __exit__(self, *_exc) -> None:
        self.close()
