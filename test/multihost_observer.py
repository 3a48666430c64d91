"""
Watch the graph from a host of its own: every status, progress and halt message as a JSON line.

    python test/multihost_observer.py

Run by the multi-host tests on the ``observer`` host (a namespace no fault is applied to,
so it keeps seeing the hosts that are not cut off). Each line on stdout is
``{"t": <wall time>, "topic": ..., "level": ..., "values": {key: value}}``; a halt is
``{"t": ..., "topic": "/coordinator/halt", "data": reason}``. Ends on SIGINT/SIGTERM.
"""

from __future__ import annotations

import json
import signal
import sys
import threading
import time


def main() -> int:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    from diagnostic_msgs.msg import DiagnosticStatus
    from std_msgs.msg import String

    from liapq_ros.nodes.dds import default_fastdds_profile
    from liapq_ros.nodes.topics import LATCHED_SUB_QOS, MONITOR_QOS
    from liapq_ros.observer import BackgroundNode

    default_fastdds_profile()       # the nodes' participant lease and repair timing, as a node would

    lock = threading.Lock()

    def emit(record: dict) -> None:
        with lock:
            print(json.dumps(record), flush=True)

    def on_status(topic):
        def callback(msg):
            emit({"t": time.time(), "topic": topic, "level": int.from_bytes(msg.level, "little")
                  if isinstance(msg.level, bytes) else int(msg.level),
                  "values": {kv.key: kv.value for kv in msg.values}})
        return callback

    observer = BackgroundNode("multihost_observer")
    topics = ["/world/status", "/coordinator/status", "/robot_0/progress", "/robot_1/progress"]
    subscriptions = {topic: observer.node.create_subscription(DiagnosticStatus, topic, on_status(topic), MONITOR_QOS)
                     for topic in topics}
    # Every 2 s, how many writers each subscription is matched with (a post-mortem aid).
    observer.node.create_timer(2.0, lambda: emit({"t": time.time(), "topic": "matched", "values": {
        topic: sub.get_publisher_count() for topic, sub in subscriptions.items()}}))
    observer.node.create_subscription(
        String, "/coordinator/halt", lambda msg: emit({"t": time.time(), "topic": "/coordinator/halt",
                                                       "data": msg.data}), LATCHED_SUB_QOS)
    observer.start()
    emit({"t": time.time(), "topic": "observer", "data": "started"})
    try:
        while not stop.wait(0.1):
            pass
    finally:
        observer.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
