"""
Topic names and QoS profiles of the graph (docs/topics.md).

Names are absolute, so a node's namespace does not move the shared ones; a learner's own
topics are in ``/robot_<j>``.
"""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

STEP_TOPIC = "/world/step"
MARKERS_TOPIC = "/world/markers"
WORLD_STATUS_TOPIC = "/world/status"
WORLD_HEARTBEAT_TOPIC = "/world/heartbeat"
TRIAL_OUTCOME_TOPIC = "/world/trial_outcome"
TRIAL_START_TOPIC = "/coordinator/trial_start"
HALT_TOPIC = "/coordinator/halt"
GAME_TOPIC = "/coordinator/game_parameters"
COORDINATOR_STATUS_TOPIC = "/coordinator/status"
COORDINATOR_HEARTBEAT_TOPIC = "/coordinator/heartbeat"


def robot_topic(robot: int, name: str) -> str:
    """Return ``/robot_<j>/<name>``: a learner's own topics live in its namespace."""
    return f"/robot_{robot}/{name}"


#: The lock-step traffic (observations, actions, reports): reliable, volatile. The protocol
#: has one message in flight per peer; the deep queue (1000) is for a slow monitoring
#: subscriber such as ``ros2 topic echo``, which gets a second of slack before it loses one.
PROTOCOL_QOS = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)
#: Latched state (halt, solved flags, trial commands, policies, game parameters, markers):
#: reliable, transient local, the last message kept for a late subscriber.
LATCHED_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
#: Subscriptions to latched topics: transient local (a late joiner gets the publisher's
#: last message), with a queue, so that a message is not overwritten before the node has
#: read it: by the next trial command, or by a bad message another publisher sends on the
#: same topic (a depth-1 queue once let an injected policy replace a learner's final one).
LATCHED_SUB_QOS = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST)
#: Status and progress (1 Hz): reliable, volatile, a short queue; nothing depends on them.
MONITOR_QOS = QoSProfile(depth=5, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE, history=HistoryPolicy.KEEP_LAST)

#: A dead peer is noticed this long after its process died: the heartbeat topics carry QoS
#: liveliness AUTOMATIC with this lease (Fast DDS reports the loss one lease after a
#: SIGKILL, benchmarks/bench_dead_peer_detection.py; the matched count would take 20 s).
#: The DDS middleware asserts liveliness from its own threads every 2/3 of the lease, so a
#: busy Python process is not mistaken for a dead one.
LIVELINESS_LEASE_S = 1.5
HEARTBEAT_PERIOD_S = 0.5
#: Resend a message of the protocol when its answer has not come after this many seconds.
RESEND_AFTER_S = 1.0
#: Heartbeats: latched (a newcomer learns at once who is there), with liveliness.
HEARTBEAT_QOS = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL, history=HistoryPolicy.KEEP_LAST,
                           liveliness=LivelinessPolicy.AUTOMATIC,
                           liveliness_lease_duration=Duration(seconds=LIVELINESS_LEASE_S))
