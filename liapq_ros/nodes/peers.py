"""Who is there: heartbeats and their QoS liveliness (a dead peer is noticed in one lease)."""

from __future__ import annotations

from typing import Callable

from rclpy.node import Node

from ..messages import LearnerHeartbeat, decode_learner_heartbeat
from .runtime import guarded
from .topics import HEARTBEAT_QOS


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
        """Tell whether a writer on the topic is alive now."""
        return self.alive > 0

    @property
    def lost(self) -> bool:
        """Tell whether a writer was alive and none is any more."""
        return self.seen and not self.present

    def _on_liveliness(self, info) -> None:
        was = self.present
        self.alive = int(info.alive_count)
        if self.alive > 0:
            self.seen = True
        if self.present != was:
            self._on_change(self)
