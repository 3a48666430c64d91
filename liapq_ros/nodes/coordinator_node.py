"""
The coordinator node: the referee of the trials and the stopping criterion (Definition 3).

    ros2 run liapq_ros coordinator --ros-args --params-file game.yaml --params-file coordinator.yaml

It draws the run id, publishes it with the game parameters (latched) so that every node
checks it runs the same game and belongs to this run, heartbeats on
``/coordinator/heartbeat`` (the world and the learners watch its liveliness), and carries
the messages of :class:`liapq_ros.lockstep.CoordinatorProtocol`: trial 1 once every learner
said it is ready and the world is there, each next trial's start
state or the halt after every trial's reports, aborts when a peer restarts. When learning
halts it deploys the team for ``deployment_episodes`` episodes (their outcomes come from
``/world/trial_outcome``); then it publishes ``/coordinator/halt`` (latched), evaluates the
learned joint policy exactly, writes ``summary.json`` and ``trials.csv`` to ``output_dir``,
and exits 0. In ``mode: play`` the run is the deployment episodes alone, and the result
is ``play_summary.json`` (the keys of ``liapq play --json``). ``trials.csv``
is streamed a row per trial to a temporary file that the halt turns into ``trials.csv``,
so memory does not grow with the number of trials. Every peer's heartbeat is watched (QoS
liveliness): a peer whose lease expired is reported missing (log and
``/coordinator/status``), and no halt is declared while one is, until it has been missing
for ``peer_timeout`` seconds: then the halt ``peer_lost`` ends the run with the results so
far and the coordinator exits with status 3.
"""

from __future__ import annotations

import dataclasses
import json
import time

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.duration import Duration
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String

from ..core.errors import OutputWriteError, ParameterError
from ..core.parameters import COORDINATOR, budget_from_parameters, game_from_parameters
from ..core.referee import HALT_INTERRUPTED, HALT_PEER_LOST, TrialReferee
from ..core.results import PLAY_SUMMARY_JSON, TrialsCsvWriter, write_json, write_summary
from ..lockstep.checks import protocol_parameters_json
from ..lockstep.coordinator import CoordinatorProtocol, Finish, Halt, StartTrial
from ..messages import (CoordinatorHeartbeat, decode_policy, decode_report_raw, decode_trial_outcome,
                        decode_world_heartbeat, encode_coordinator_heartbeat, encode_trial_start, halt_text,
                        new_instance_id)
from .base import STATUS_PERIOD_S, ProtocolNode
from .parameters import declare_from_schema
from .peers import PeerPresence, accept_learner_heartbeat
from .runtime import EXIT_PEER_LOST, run_node
from .topics import (COORDINATOR_HEARTBEAT_TOPIC, COORDINATOR_STATUS_TOPIC, GAME_TOPIC, HALT_TOPIC,
                     HEARTBEAT_PERIOD_S, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS, MONITOR_QOS, PROTOCOL_QOS,
                     TRIAL_OUTCOME_TOPIC, TRIAL_START_TOPIC, WORLD_HEARTBEAT_TOPIC, robot_topic)

#: At the end, wait at most this long for every node to acknowledge the halt.
HALT_ACK_S = 5.0
#: How often the coordinator looks for trial 1's moment, a finished halt, the wall time.
TICK_PERIOD_S = 0.1


class CoordinatorNode(ProtocolNode):
    """Collects the learners' reports and flags; decides each next trial or the halt."""

    def __init__(self):
        super().__init__("coordinator")
        values = declare_from_schema(self, COORDINATOR, self.on_parameter_change)
        self.values = values
        self.game = game_from_parameters(values)
        self.output_dir = values["output_dir"]
        # trials.csv is streamed (a long run's memory stays flat); opened last, below.
        self.trials_csv: TrialsCsvWriter | None = None
        referee = TrialReferee(self.game, values["algorithm"], budget_from_parameters(values),
                               record_sink=self.write_trial_record,
                               verification_trials=values["verification_trials"])
        self.run = new_instance_id()
        self.protocol = CoordinatorProtocol(self.game, referee, values, self.drops, self.log, self.run)
        n = self.game.num_robots
        self.halt_sent = False
        self.trial_start_pub = self.create_publisher(Int64MultiArray, TRIAL_START_TOPIC, LATCHED_QOS)
        self.halt_pub = self.create_publisher(String, HALT_TOPIC, LATCHED_QOS)
        self.game_pub = self.create_publisher(String, GAME_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(DiagnosticStatus, COORDINATOR_STATUS_TOPIC, MONITOR_QOS)
        self.heartbeat_pub = self.create_publisher(Int64MultiArray, COORDINATOR_HEARTBEAT_TOPIC, HEARTBEAT_QOS)
        for j in range(n):
            self.create_subscription(Int64MultiArray, robot_topic(j, "trial_report"),
                                     lambda raw, j=j: self.on_report(j, raw), PROTOCOL_QOS, raw=True)
            self.create_subscription(Int64MultiArray, robot_topic(j, "policy"),
                                     lambda msg, j=j: self.on_policy(j, msg), LATCHED_SUB_QOS)
        self.learners = [PeerPresence(self, Int64MultiArray, robot_topic(j, "heartbeat"),
                                      lambda msg, j=j: self.on_learner_heartbeat(j, msg), self.on_presence)
                         for j in range(n)]
        self.world = PeerPresence(self, Int64MultiArray, WORLD_HEARTBEAT_TOPIC, self.on_world_heartbeat,
                                  self.on_presence)
        self.create_subscription(Float64MultiArray, TRIAL_OUTCOME_TOPIC, self.on_trial_outcome, PROTOCOL_QOS)
        self.game_pub.publish(String(data=protocol_parameters_json(values, self.run)))
        self.create_subscription(String, GAME_TOPIC, lambda msg: self.guard(self.protocol.on_game_parameters,
                                                                            msg.data), LATCHED_SUB_QOS)
        self.create_timer(TICK_PERIOD_S, self.on_timer)
        self.create_timer(STATUS_PERIOD_S, self.publish_coordinator_status)
        self.create_timer(HEARTBEAT_PERIOD_S, self.publish_heartbeat)
        self.publish_heartbeat()
        if self.output_dir and not self.protocol.play_mode:
            try:
                self.trials_csv = TrialsCsvWriter(self.output_dir)
            except OSError as exc:
                raise ParameterError("output_dir", f"cannot write results to {self.output_dir!r}: "
                                                   f"{exc.strerror or exc}") from None
        self.get_logger().info(f"run {self.run}: waiting for {n} learners and the world ({values['algorithm']})")

    def on_parameter_change(self, name: str, value) -> None:
        """Apply a live-tunable parameter (the schema's ``read_only=False`` ones)."""
        if name == "max_trials":
            referee = self.protocol.referee
            referee.budget = dataclasses.replace(referee.budget, max_trials=value)
            self.get_logger().info(f"max_trials is now {value}")

    def write_trial_record(self, record) -> None:
        """Write a row of trials.csv: the referee's record sink (nothing without output_dir)."""
        if self.trials_csv is not None and not self.write_failed:
            self.guard(self.trials_csv.write, record)

    def fail_to_write(self, error: OutputWriteError) -> None:
        """End on a result file that cannot be written: one line, status 1, and the halt for the others."""
        super().fail_to_write(error)
        self.publish_halt(HALT_INTERRUPTED)

    def publish_halt(self, reason: str) -> None:
        if not self.halt_sent:
            self.halt_sent = True
            self.halt_pub.publish(String(data=halt_text(reason, self.run)))

    def carry_out(self, outputs) -> None:
        """Publish the protocol's commands; write the results when the run is over."""
        for output in outputs or ():
            if self.done:
                return
            if isinstance(output, StartTrial):
                self.trial_start_pub.publish(encode_trial_start(self.game, self.protocol.command(output)))
            elif isinstance(output, Halt):
                self.publish_halt(output.reason)
            elif isinstance(output, Finish):
                self.guard(self.write_results, output)

    def write_results(self, finish: Finish) -> None:
        """Write summary.json and trials.csv (mode play: play_summary.json), then end."""
        if finish.play is not None:
            if self.output_dir:
                write_json(self.output_dir, PLAY_SUMMARY_JSON, finish.play)
            self.get_logger().info("play summary " + json.dumps(finish.play))
        else:
            if self.trials_csv is not None:
                self.trials_csv.commit()
                self.trials_csv = None
                write_summary(self.output_dir, finish.summary)
            self.get_logger().info("summary " + json.dumps(finish.summary.to_json_dict()))
            if finish.summary.halt_reason == HALT_PEER_LOST:
                self.exit_code = EXIT_PEER_LOST
        # The halt is latched, but only while this node lives: stay until every reader has it
        # (reliable, acknowledged), or a world that missed its first sending waits for a halt
        # that left with the coordinator.
        if self.halt_sent:
            self.halt_pub.wait_for_all_acked(Duration(seconds=HALT_ACK_S))
        self.done = True

    # ----------------------------------------------------------------------------------
    # Peers: presence (liveliness), identity (instance ids)
    # ----------------------------------------------------------------------------------
    def peers(self) -> list[tuple[str, PeerPresence]]:
        return [("world", self.world)] + [(f"robot_{j}", peer) for j, peer in enumerate(self.learners)]

    def on_presence(self, _peer: PeerPresence) -> None:
        missing = [name for name, peer in self.peers() if peer.lost]
        all_present = all(peer.present for _, peer in self.peers())
        outputs = self.protocol.on_presence(missing, all_present, time.monotonic())
        self.publish_coordinator_status()
        self.carry_out(outputs)

    def on_learner_heartbeat(self, robot: int, msg: Int64MultiArray) -> None:
        beat = accept_learner_heartbeat(self, msg, robot)
        if beat is not None:
            self.protocol.on_learner_heartbeat(robot, beat.instance, time.monotonic(), beat.run)

    def on_world_heartbeat(self, msg: Int64MultiArray) -> None:
        beat = self.decoded(decode_world_heartbeat, msg)
        if beat is not None:
            self.carry_out(self.protocol.on_world_heartbeat(beat.instance, time.monotonic(), beat.run))

    def publish_heartbeat(self) -> None:
        protocol = self.protocol
        self.heartbeat_pub.publish(encode_coordinator_heartbeat(CoordinatorHeartbeat(
            self.run, self.started_ns, protocol.trial, protocol.referee.trials_recorded, protocol.referee.iterations)))

    # ----------------------------------------------------------------------------------
    # Trials
    # ----------------------------------------------------------------------------------
    def on_report(self, robot: int, raw: bytes) -> None:
        decoded = self.decoded(decode_report_raw, self.game, raw)
        if decoded is not None:
            report, instance = decoded
            self.carry_out(self.protocol.on_report(robot, report, instance, time.monotonic()))

    def on_policy(self, robot: int, msg: Int64MultiArray) -> None:
        decoded = self.decoded(decode_policy, self.game, msg)
        if decoded is not None:
            trial, sender, table, instance = decoded
            self.carry_out(self.protocol.on_policy(robot, trial, sender, table, time.monotonic(), instance))

    def on_trial_outcome(self, msg: Float64MultiArray) -> None:
        decoded = self.decoded(decode_trial_outcome, msg)
        if decoded is not None:
            outcome, world = decoded
            self.carry_out(self.protocol.on_trial_outcome(outcome, time.monotonic(), world))

    def on_timer(self) -> None:
        can_command = self.trial_start_pub.get_subscription_count() > 0
        self.carry_out(self.guard(self.protocol.on_timer, can_command, time.monotonic()))

    # ----------------------------------------------------------------------------------
    # Monitoring, shutdown
    # ----------------------------------------------------------------------------------
    def counters(self) -> dict:
        return self.protocol.counters()

    def publish_coordinator_status(self) -> None:
        protocol = self.protocol
        missing, halt = protocol.missing, protocol.halt_reason
        if halt is not None:
            missing = []        # the peers leave at the halt
        message = ("missing: " + " ".join(missing)) if missing else (halt or f"trial {protocol.trial}")
        latest = [protocol.latest.get(j) for j in range(self.game.num_robots)]
        self.publish_status(self.status_pub, "liapq coordinator", "coordinator", message, warn=bool(missing),
                            ready=protocol.ready_robots,
                            start_state_solved=[bool(r and r.start_state_solved) for r in latest],
                            solved_states=[r.solved_states if r else 0 for r in latest],
                            halt=halt or "", missing=" ".join(missing), run=self.run,
                            wall_s=round(time.monotonic() - self.started_at, 1))

    def on_shutdown(self) -> None:
        if self.trials_csv is not None:     # ended before the halt's results: no trials.csv
            self.trials_csv.discard()
            self.trials_csv = None


def main(args=None) -> int:
    """Run the coordinator node (``ros2 run liapq_ros coordinator``)."""
    return run_node(lambda argv: CoordinatorNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
