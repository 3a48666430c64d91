"""
The world node: simulates the grid stochastic game in lock step with the learners.

    ros2 run liapq_ros world --ros-args --params-file game.yaml

Each ``/world/step`` message carries one whole observation (trial, step, joint state,
every robot's action and reward, next state, terminal, trial end, the trial's kind); when
a trial ends, ``/world/trial_outcome`` says how it went. What the world accepts and when it
steps, resends or pauses is :class:`liapq_ros.lockstep.WorldProtocol`; this node carries
its messages (at most ``step_rate`` observations a second when it is set, to watch a
deployed team in RViz), watches the learners' liveliness and draws RViz markers on
``/world/markers``.
"""

from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.duration import Duration
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String
from visualization_msgs.msg import MarkerArray

from ..core.parameters import WORLD, game_from_parameters
from ..core.protocol import StepObservation
from ..lockstep.world import WorldProtocol
from ..markers import world_markers
from ..messages import (WorldHeartbeat, decode_action_raw, decode_trial_start, encode_trial_outcome,
                        encode_world_heartbeat, parse_halt, step_codec)
from .base import STATUS_PERIOD_S, ProtocolNode
from .parameters import declare_from_schema
from .peers import PeerPresence, accept_learner_heartbeat
from .runtime import run_node
from .topics import (GAME_TOPIC, HALT_TOPIC, HEARTBEAT_PERIOD_S, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS,
                     MARKERS_TOPIC, MONITOR_QOS, PROTOCOL_QOS, STEP_TOPIC, TRIAL_OUTCOME_TOPIC, TRIAL_START_TOPIC,
                     WORLD_HEARTBEAT_TOPIC, WORLD_STATUS_TOPIC, robot_topic)

MARKER_PERIOD_S = 0.2
#: At the halt, wait at most this long for the coordinator to acknowledge the trial outcomes.
OUTCOME_ACK_S = 5.0
#: How often the world looks for a commanded trial it can start or an overdue answer.
TICK_PERIOD_S = 0.1


class WorldNode(ProtocolNode):
    """The environment: samples steps of the game, nothing else."""

    def __init__(self):
        super().__init__("world")
        values = declare_from_schema(self, WORLD)
        self.game = game_from_parameters(values)
        self.protocol = WorldProtocol(self.game, values, self.drops, self.log, self.instance, self.on_started)
        self.step_codec = step_codec(self.game)
        n = self.game.num_robots
        self.step_pub = self.create_publisher(Float64MultiArray, STEP_TOPIC, PROTOCOL_QOS)
        self.outcome_pub = self.create_publisher(Float64MultiArray, TRIAL_OUTCOME_TOPIC, PROTOCOL_QOS)
        # Pacing: an observation is held until 1 / step_rate s after the previous one went out.
        self.step_period = 1.0 / values["step_rate"] if values["step_rate"] > 0 else 0.0
        self.held: StepObservation | None = None
        self.last_sent = -1e9
        if self.step_period:
            self.create_timer(min(self.step_period, TICK_PERIOD_S), self.release_held)
        self.marker_pub = self.create_publisher(MarkerArray, MARKERS_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(DiagnosticStatus, WORLD_STATUS_TOPIC, MONITOR_QOS)
        self.heartbeat_pub = self.create_publisher(Int64MultiArray, WORLD_HEARTBEAT_TOPIC, HEARTBEAT_QOS)
        # The lock-step messages are read and written as their serialized bytes (messages.RawArray).
        self.action_subs = [
            self.create_subscription(Int64MultiArray, robot_topic(j, "action"),
                                     lambda raw, j=j: self.on_action(j, raw), PROTOCOL_QOS, raw=True)
            for j in range(n)]
        self.learners = [PeerPresence(self, Int64MultiArray, robot_topic(j, "heartbeat"),
                                      lambda msg, j=j: accept_learner_heartbeat(self, msg, j), self.on_presence)
                         for j in range(n)]   # presence comes from liveliness; beats are only checked
        self.create_subscription(Int64MultiArray, TRIAL_START_TOPIC, self.on_trial_start, LATCHED_SUB_QOS)
        self.create_subscription(String, HALT_TOPIC, self.on_halt, LATCHED_SUB_QOS)
        self.create_subscription(String, GAME_TOPIC, self.on_game_parameters, LATCHED_SUB_QOS)
        self.watch_coordinator(values["coordinator_timeout"], lambda: self.protocol.halted)
        self.create_timer(TICK_PERIOD_S, self.on_timer)
        self.create_timer(MARKER_PERIOD_S, self.publish_markers)
        self.create_timer(STATUS_PERIOD_S, self.publish_world_status)
        self.create_timer(HEARTBEAT_PERIOD_S, self.publish_heartbeat)
        self.publish_heartbeat()

    # ----------------------------------------------------------------------------------
    # The learners: alive (liveliness) and matched
    # ----------------------------------------------------------------------------------
    def lost_learners(self) -> list[int]:
        """Return the robots whose learner was alive and is not any more: the world pauses."""
        return [j for j, peer in enumerate(self.learners) if peer.lost]

    def all_present(self) -> bool:
        """Tell whether every robot's learner is alive now."""
        return all(peer.present for peer in self.learners)

    def learners_matched(self) -> bool:
        """Tell whether every learner is matched on the step and action topics."""
        return (self.step_pub.get_subscription_count() >= self.game.num_robots
                and all(sub.get_publisher_count() >= 1 for sub in self.action_subs))

    def ready(self) -> bool:
        """Tell whether every learner is alive and matched: a trial can start."""
        return self.all_present() and self.learners_matched()

    def on_presence(self, _peer: PeerPresence) -> None:
        obs = self.protocol.on_presence(self.lost_learners(), self.all_present(), self.ready(), time.monotonic())
        self.publish_world_status()
        self.publish(obs)

    # ----------------------------------------------------------------------------------
    # The lock step
    # ----------------------------------------------------------------------------------
    def publish(self, obs: StepObservation | None) -> None:
        """Publish the observation the protocol returned, if any (held back to keep ``step_rate``)."""
        if obs is None:
            return
        if self.step_period and time.monotonic() - self.last_sent < self.step_period:
            self.held = obs
            return
        self.send_observation(obs)

    def release_held(self) -> None:
        if self.held is not None and time.monotonic() - self.last_sent >= self.step_period:
            obs, self.held = self.held, None
            self.send_observation(obs)

    def on_started(self, start: StepObservation) -> None:
        """Count a started trial (its step 0 is not sent) as an observation for ``step_rate``; say its end."""
        if self.step_period:
            self.last_sent = max(time.monotonic(), self.last_sent + self.step_period)
        if start.trial_end:     # it started in the terminal state: over at once
            self.publish_outcome(start)

    def publish_outcome(self, obs: StepObservation) -> None:
        outcome = self.protocol.simulation.outcome
        if outcome is not None and outcome.trial == obs.trial:
            self.outcome_pub.publish(encode_trial_outcome(outcome, self.instance))

    def send_observation(self, obs: StepObservation) -> None:
        self.last_sent = time.monotonic()
        self.step_pub.publish(self.step_codec.encode_raw(obs, self.instance))
        if obs.trial_end:
            self.publish_outcome(obs)

    def on_game_parameters(self, msg: String) -> None:
        run = self.protocol.run
        self.publish(self.guard(self.protocol.on_game_parameters, msg.data, self.ready(), time.monotonic()))
        if self.protocol.run != run:
            self.publish_heartbeat()        # the coordinator takes a world it hears in its run

    def on_trial_start(self, msg: Int64MultiArray) -> None:
        command = self.decoded(decode_trial_start, self.game, msg)
        if command is not None:
            self.publish(self.protocol.on_trial_start(command, self.ready(), time.monotonic()))

    def on_action(self, robot: int, raw: bytes) -> None:
        decoded = self.decoded(decode_action_raw, self.game, raw)
        if decoded is not None:
            reply, instance = decoded
            self.publish(self.protocol.on_action(robot, reply, time.monotonic(), instance))

    def on_timer(self) -> None:
        self.publish(self.protocol.on_timer(self.ready(), self.all_present(), time.monotonic()))

    def on_halt(self, msg: String) -> None:
        halt = self.decoded(parse_halt, msg.data)
        if halt is not None and self.protocol.on_halt(*halt) and not self.done:
            self.publish_world_status()
            # The coordinator counts the deployment episodes from their outcomes: stay until they
            # are acknowledged (a lost one is repaired only while this node lives).
            self.outcome_pub.wait_for_all_acked(Duration(seconds=OUTCOME_ACK_S))
            self.done = True

    # ----------------------------------------------------------------------------------
    # Monitoring
    # ----------------------------------------------------------------------------------
    def publish_markers(self) -> None:
        if self.marker_pub.get_subscription_count() == 0:
            return
        state = self.protocol.simulation.state
        self.marker_pub.publish(world_markers(self.game, state, self.get_clock().now().to_msg()))

    def publish_heartbeat(self) -> None:
        sim = self.protocol.simulation
        self.heartbeat_pub.publish(encode_world_heartbeat(WorldHeartbeat(
            self.instance, self.started_ns, sim.trial, sim.step, sim.iterations, self.protocol.run or 0)))

    def counters(self) -> dict:
        return self.protocol.counters()

    def publish_monitoring(self) -> None:
        self.publish_world_status()

    def publish_world_status(self) -> None:
        sim, paused = self.protocol.simulation, self.protocol.paused
        self.publish_status(self.status_pub, "liapq world", "world",
                            json.dumps({"trial": sim.trial, "step": sim.step, "paused": paused}), warn=paused,
                            learners_matched=self.learners_matched(), run=self.protocol.run or 0,
                            missing=" ".join(self.missing_peers()), paused=paused)

    def missing_peers(self) -> list[str]:
        """Return the peers whose liveliness expired: learners (the world pauses) and the coordinator."""
        missing = [f"robot_{j}" for j in self.lost_learners()]
        return missing + (["coordinator"] if self.coordinator_missing and not self.protocol.halted else [])


def main(args=None) -> int:
    """Run the world node (``ros2 run liapq_ros world``)."""
    return run_node(lambda argv: WorldNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
