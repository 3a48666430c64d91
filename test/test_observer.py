"""liapq_ros.observer.BackgroundNode: a node of this process whose callbacks run in a thread."""

from __future__ import annotations

import time

import pytest

pytestmark = pytest.mark.ros


def test_a_background_node_receives_while_the_caller_waits_and_closes_once(monkeypatch, ros_env):
    from std_msgs.msg import Int64

    from liapq_ros.nodes.topics import PROTOCOL_QOS
    from liapq_ros.observer import BackgroundNode

    env = ros_env
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = int(env["ROS_DOMAIN_ID"])
    received: list[int] = []
    listener = BackgroundNode("observer_listener", domain_id=domain)
    listener.node.create_subscription(Int64, "/observer_test", lambda msg: received.append(msg.data), PROTOCOL_QOS)
    talker = BackgroundNode("observer_talker", domain_id=domain)
    publisher = talker.node.create_publisher(Int64, "/observer_test", PROTOCOL_QOS)
    with listener, talker:
        deadline = time.monotonic() + 10
        while publisher.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert publisher.get_subscription_count() == 1, "the listener was not matched within 10 s"
        for value in range(5):
            publisher.publish(Int64(data=value))
        while len(received) < 5 and time.monotonic() < deadline:
            time.sleep(0.05)  # nothing spins here: the listener's thread delivers
    assert received == [0, 1, 2, 3, 4]
    assert not listener.context.ok() and not talker.context.ok()
    listener.close()  # a second close is harmless
