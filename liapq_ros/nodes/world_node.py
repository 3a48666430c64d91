"""
The world node: simulates the grid stochastic game in lock step with the learners.

    ros2 run liapq_ros world --ros-args --params-file game.yaml

Each ``/world/step`` message carries one whole observation (trial, step, joint state,
every robot's action and reward, next state, terminal, trial end). The world advances
only when every learner's action for that (trial, step) is in; duplicates, stale and
malformed actions are dropped and counted. Trials start on the coordinator's
``/coordinator/trial_start`` command; a command for the next trial while a trial is in
progress aborts it (the coordinator does that when a peer restarts). While a learner is
missing (its heartbeat's liveliness lease expired) the world pauses: it neither starts
trials nor repeats observations. RViz markers go to ``/world/markers``.
"""

from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String
from visualization_msgs.msg import MarkerArray

from ..core.errors import ParameterError
from ..core.parameters import WORLD, game_from_parameters
from ..core.protocol import ActionReply, StepObservation
from ..core.world import WorldSimulation
from ..markers import world_markers
from ..messages import (HALT_REASONS, MalformedMessage, WorldHeartbeat, decode_action, decode_trial_start,
                        encode_step, encode_world_heartbeat, new_instance_id)
from .parameters import compare_game_parameters, declare_from_schema
from .peers import PeerPresence, accept_learner_heartbeat
from .runtime import EXIT_BAD_PARAMETER, EXIT_OK, GuardedNode, exit_log, refuse, run_node
from .topics import (GAME_TOPIC, HALT_TOPIC, HEARTBEAT_PERIOD_S, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS,
                     MARKERS_TOPIC, MONITOR_QOS, PROTOCOL_QOS, RESEND_AFTER_S, STEP_TOPIC, TRIAL_START_TOPIC,
                     WORLD_HEARTBEAT_TOPIC, WORLD_STATUS_TOPIC, robot_topic)

MARKER_PERIOD_S = 0.2
STATUS_PERIOD_S = 1.0


class WorldNode(GuardedNode):
    """The environment: samples steps of the game, nothing else."""

    def __init__(self):
        super().__init__("world")
        values = declare_from_schema(self, WORLD)
        self.values = values
        self.game = game_from_parameters(values)
        self.simulation = WorldSimulation(self.game, values["seed"], values["max_trial_steps"])
        n = self.game.num_robots
        self.done = False
        self.exit_code = EXIT_OK
        self.game_checked = False
        self.instance = new_instance_id()
        self.started_ns = time.time_ns()
        self.pending_start: tuple[int, int] | None = None
        self.observation: StepObservation | None = None
        self.replies: list[ActionReply | None] = [None] * n
        self.last_publish = 0.0
        self.dropped_malformed = 0
        self.dropped_out_of_protocol = 0
        self.resent = 0
        self.steps_published = 0
        self.aborted_trials = 0
        self.paused = False

        self.step_pub = self.create_publisher(Float64MultiArray, STEP_TOPIC, PROTOCOL_QOS)
        self.marker_pub = self.create_publisher(MarkerArray, MARKERS_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(DiagnosticStatus, WORLD_STATUS_TOPIC, MONITOR_QOS)
        self.heartbeat_pub = self.create_publisher(Int64MultiArray, WORLD_HEARTBEAT_TOPIC, HEARTBEAT_QOS)
        self.action_subs = [
            self.create_subscription(Int64MultiArray, robot_topic(j, "action"),
                                     lambda msg, j=j: self.on_action(j, msg), PROTOCOL_QOS)
            for j in range(n)]
        self.learners = [PeerPresence(self, Int64MultiArray, robot_topic(j, "heartbeat"),
                                      lambda msg, j=j: self.on_learner_heartbeat(j, msg), self.on_presence)
                         for j in range(n)]
        self.create_subscription(Int64MultiArray, TRIAL_START_TOPIC, self.on_trial_start, LATCHED_SUB_QOS)
        self.create_subscription(String, HALT_TOPIC, self.on_halt, LATCHED_SUB_QOS)
        self.create_subscription(String, GAME_TOPIC, self.on_game_parameters, LATCHED_SUB_QOS)
        self.create_timer(0.1, self.on_timer)
        self.create_timer(MARKER_PERIOD_S, self.publish_markers)
        self.create_timer(STATUS_PERIOD_S, self.publish_status)
        self.create_timer(HEARTBEAT_PERIOD_S, self.publish_heartbeat)
        self.publish_heartbeat()

    # ----------------------------------------------------------------------------------
    def on_game_parameters(self, msg: String) -> None:
        try:
            compare_game_parameters(self.values, msg.data, "/world", "/coordinator")
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        except ParameterError as exc:
            if self.game_checked:
                # Checked at start-up; a different game later is not the coordinator we run with.
                self.dropped_out_of_protocol += 1
                return
            refuse(self, exc)
            return
        if not self.game_checked:
            self.game_checked = True
            self.get_logger().info(f"{self.game.width} x {self.game.height} grid, {self.game.num_robots} robots, "
                                   f"p = {self.game.success_probability}, seed {self.values['seed']}")

    def on_learner_heartbeat(self, robot: int, msg: Int64MultiArray) -> None:
        accept_learner_heartbeat(self, msg, robot)  # presence comes from liveliness; beats are only checked

    def on_presence(self, _peer: PeerPresence) -> None:
        lost = self.lost_learners()
        if lost and not self.paused:
            self.get_logger().warning(f"learner of robot {', '.join(map(str, lost))} missing (liveliness lost): "
                                      "paused")
        elif not lost and self.paused:
            self.get_logger().info("every learner is back: resuming")
        self.paused = bool(lost)
        self.publish_status()
        if not self.missing_learners():
            self.last_publish = min(self.last_publish, time.monotonic() - RESEND_AFTER_S)  # repeat at once
            self.try_start()

    def missing_learners(self) -> list[int]:
        """Robots whose learner is not alive now (not started yet, or lost)."""
        return [j for j, peer in enumerate(self.learners) if not peer.present]

    def lost_learners(self) -> list[int]:
        """Robots whose learner was alive and is not any more: the world pauses."""
        return [j for j, peer in enumerate(self.learners) if peer.seen and not peer.present]

    def learners_matched(self) -> bool:
        n = self.game.num_robots
        return (self.step_pub.get_subscription_count() >= n
                and all(sub.get_publisher_count() >= 1 for sub in self.action_subs))

    # ----------------------------------------------------------------------------------
    def on_trial_start(self, msg: Int64MultiArray) -> None:
        try:
            trial, start_state = decode_trial_start(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        # Trial numbers come from the coordinator and go up by one, also after an aborted
        # trial; a world that has not run a trial yet (a restart) joins at any number.
        current = self.pending_start[0] if self.pending_start is not None else self.simulation.trial
        if current and trial != current + 1:
            self.dropped_out_of_protocol += 1
            return
        if not self.simulation.trial_over or self.pending_start is not None:
            self.aborted_trials += 1
            self.get_logger().warning(f"trial {current} aborted by the coordinator; trial {trial} starts")
        self.observation = None
        self.pending_start = (trial, start_state)
        self.try_start()

    def try_start(self) -> None:
        if (self.pending_start is None or not self.game_checked or self.missing_learners()
                or not self.learners_matched()):
            return
        trial, start_state = self.pending_start
        self.pending_start = None
        self.publish_observation(self.simulation.start_trial(trial, start_state))

    def publish_observation(self, obs: StepObservation) -> None:
        self.observation = obs
        self.replies = [None] * self.game.num_robots
        self.step_pub.publish(encode_step(self.game, obs))
        self.steps_published += 1
        self.last_publish = time.monotonic()

    def on_action(self, robot: int, msg: Int64MultiArray) -> None:
        try:
            reply = decode_action(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        obs = self.observation
        if (reply.robot != robot or obs is None or obs.trial_end
                or (reply.trial, reply.step) != (obs.trial, obs.step) or self.replies[robot] is not None):
            self.dropped_out_of_protocol += 1
            return
        self.replies[robot] = reply
        if all(r is not None for r in self.replies):
            self.publish_observation(self.simulation.advance(self.replies))

    def on_timer(self) -> None:
        self.try_start()
        obs = self.observation
        if (obs is not None and not self.missing_learners()
                and time.monotonic() - self.last_publish > RESEND_AFTER_S):
            # An answer is overdue: say the observation again (learners answer duplicates
            # with their cached reply, so nothing is learned twice).
            self.step_pub.publish(encode_step(self.game, obs))
            self.last_publish = time.monotonic()
            self.resent += 1

    def on_halt(self, msg: String) -> None:
        if msg.data not in HALT_REASONS:
            self.dropped_malformed += 1
            return
        if self.done:
            return
        self.get_logger().info(f"halt ({msg.data}) after {self.simulation.trial} trials, "
                               f"{self.simulation.iterations} steps")
        self.observation = None
        self.publish_status()
        self.done = True

    # ----------------------------------------------------------------------------------
    def publish_markers(self) -> None:
        if self.marker_pub.get_subscription_count() == 0:
            return
        self.marker_pub.publish(world_markers(self.game, self.simulation.state, self.get_clock().now().to_msg()))

    def publish_heartbeat(self) -> None:
        sim = self.simulation
        self.heartbeat_pub.publish(encode_world_heartbeat(WorldHeartbeat(
            self.instance, self.started_ns, sim.trial, sim.step, sim.iterations)))

    def counters(self) -> dict:
        sim = self.simulation
        return {"trial": sim.trial, "step": sim.step, "iterations": sim.iterations,
                "steps_published": self.steps_published, "dropped_malformed": self.dropped_malformed,
                "dropped_out_of_protocol": self.dropped_out_of_protocol, "resent": self.resent,
                "aborted_trials": self.aborted_trials}

    def publish_status(self) -> None:
        sim = self.simulation
        values = dict(self.counters(), learners_matched=self.learners_matched(),
                      missing=" ".join(f"robot_{j}" for j in self.lost_learners()), paused=self.paused)
        self.status_pub.publish(DiagnosticStatus(
            level=DiagnosticStatus.WARN if self.paused else DiagnosticStatus.OK, name="liapq world",
            hardware_id="world", message=json.dumps({"trial": sim.trial, "step": sim.step, "paused": self.paused}),
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))

    def shutdown_hook(self) -> None:
        if self.exit_code != EXIT_BAD_PARAMETER:
            exit_log(self, "counters " + json.dumps(self.counters()))


def main(args=None) -> int:
    return run_node(lambda argv: WorldNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
