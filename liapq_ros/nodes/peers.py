"""Who is there: heartbeats and their QoS liveliness (a dead peer is noticed in one lease)."""

from __future__ import annotations

import time
from typing import Callable

from rclpy.node import Node

from ..messages import LearnerHeartbeat, decode_learner_heartbeat
from .runtime import guarded
from .topics import HEARTBEAT_QOS, LIVELINESS_LEASE_S


def accept_learner_heartbeat(node, msg, robot: int) -> LearnerHeartbeat | None:
    """
    Decode a heartbeat heard on robot ``robot``'s topic, or count why it is dropped.

    ``node`` is a :class:`~.base.ProtocolNode` with a ``game``; a beat that does not
    decode, or names another robot than its topic's, returns None.
    """
    beat = node.decoded(decode_learner_heartbeat, node.game, msg)
    if beat is not None and beat.robot != robot:
        node.drops.drop_out_of_protocol("another robot's heartbeat")
        return None
    return beat


class PeerPresence:
    """
    Whether some live writer publishes on a heartbeat topic.

    A peer is present while QoS liveliness says one of the topic's writers is alive
    (``alive``: writers whose lease has not expired; a writer of a SIGKILLed process drops
    out one lease later, and a busy peer stays alive: the middleware asserts it), or while
    its heartbeat messages arrive (one came within the last lease). The messages count
    too: over real networks the first liveliness event of a matched writer sometimes never
    reaches the node although the writer's messages do (seen at start-up in 3 of 24 graphs
    spread over network namespaces, none in 60 since; issue 14), and the world or the
    coordinator then waited for a peer that was there. ``on_change(self)`` is called when
    ``present`` changes. ``seen`` stays true once the peer was present.
    """

    #: How often the age of the last message is checked: a peer whose messages stopped and
    #: whose liveliness expired is reported at most this much after the later of the two.
    CHECK_PERIOD_S = 0.1

    def __init__(self, node: Node, msg_type, topic: str, on_message: Callable, on_change: Callable):
        from rclpy.event_handler import SubscriptionEventCallbacks

        self.topic = topic
        self.alive = 0
        self.last_message: float | None = None
        self.seen = False
        self._present = False
        self._on_message = on_message
        self._on_change = on_change
        self.subscription = node.create_subscription(
            msg_type, topic, self._on_heartbeat, HEARTBEAT_QOS,
            event_callbacks=SubscriptionEventCallbacks(liveliness=guarded(node, self._on_liveliness)))
        self.timer = node.create_timer(self.CHECK_PERIOD_S, self._update)

    @property
    def present(self) -> bool:
        """Tell whether a writer on the topic is alive now, or its messages still arrive."""
        return self._present

    @property
    def lost(self) -> bool:
        """Tell whether the peer was present and is not any more."""
        return self.seen and not self.present

    def _on_heartbeat(self, msg) -> None:
        self.last_message = time.monotonic()
        self._on_message(msg)
        self._update()

    def _on_liveliness(self, info) -> None:
        self.alive = int(info.alive_count)
        self._update()

    def _update(self) -> None:
        recent = self.last_message is not None and time.monotonic() - self.last_message < LIVELINESS_LEASE_S
        present = self.alive > 0 or recent
        if present:
            self.seen = True
        if present != self._present:
            self._present = present
            self._on_change(self)
