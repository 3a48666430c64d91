"""
The coordinator node: the referee of the trials and the stopping criterion (Definition 3).

    ros2 run liapq_ros coordinator --ros-args --params-file game.yaml --params-file coordinator.yaml

It publishes the game parameters (latched) so that every node checks it runs the same
game, starts trial 1 once every learner said it is ready and the world is there, and
after each trial collects every learner's report: it halts when every learner has solved
s0 (Definition 3) or a budget is spent, and otherwise commands the next trial's start
state (rule in ``liapq_ros.core.referee``). At halt it publishes ``/coordinator/halt``
(latched), evaluates the learned joint policy exactly, writes ``summary.json`` and
``trials.csv`` to ``output_dir``, and exits 0. ``trials.csv`` is streamed a row per trial
to a temporary file that the halt turns into ``trials.csv``, so memory does not grow with
the number of trials.

It watches every peer's heartbeat (QoS liveliness): a peer whose lease expired is
reported missing (log and ``/coordinator/status``), and no halt is declared while one
is. A peer that comes back as a new process (a restarted learner or world) aborts the
trial in progress; the next trial gets the next number and the same start state.
"""

from __future__ import annotations

import dataclasses
import json
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from std_msgs.msg import Bool, Int64MultiArray, String

from ..core.engine import optimum_if_feasible
from ..core.errors import ParameterError
from ..core.parameters import COORDINATOR, budget_from_parameters, game_from_parameters, game_signature
from ..core.protocol import TrialReport
from ..core.referee import TrialDecision, TrialReferee
from ..core.results import TrialsCsvWriter, write_summary
from ..messages import MalformedMessage, decode_policy, decode_report, decode_world_heartbeat, encode_trial_start
from .parameters import declare_from_schema
from .peers import PeerPresence, accept_learner_heartbeat
from .runtime import EXIT_BAD_PARAMETER, EXIT_OK, GuardedNode, exit_log, refuse, run_node
from .topics import (COORDINATOR_STATUS_TOPIC, GAME_TOPIC, HALT_TOPIC, LATCHED_QOS, LATCHED_SUB_QOS, MONITOR_QOS,
                     PROTOCOL_QOS, TRIAL_START_TOPIC, WORLD_HEARTBEAT_TOPIC, robot_topic)

#: At halt, wait this long for every learner's final policy before evaluating what came.
FINAL_POLICY_TIMEOUT_S = 30.0
#: Two processes heartbeating for one robot this long (each within the last second) are
#: two learners claiming it; a restarted learner's predecessor stops heartbeating at once.
DUPLICATE_AFTER_S = 3.0
ALIVE_WITHIN_S = 1.0


class CoordinatorNode(GuardedNode):
    """Collects the learners' reports and flags; decides each next trial or the halt."""

    def __init__(self):
        super().__init__("coordinator")
        values = declare_from_schema(self, COORDINATOR, self.on_parameter_change)
        self.values = values
        self.game = game_from_parameters(values)
        self.output_dir = values["output_dir"]
        # trials.csv is streamed (a long run's memory stays flat); opened last, below.
        self.trials_csv: TrialsCsvWriter | None = None
        self.referee = TrialReferee(self.game, values["algorithm"], budget_from_parameters(values),
                                    record_sink=self.write_trial_record)
        n = self.game.num_robots
        self.done = False
        self.exit_code = EXIT_OK
        self.learner_instance: dict[int, int] = {}     # robot -> the learner process taking part
        self.beats: list[dict[int, list[float]]] = [{} for _ in range(n)]   # instance -> [first, last] seen
        self.world_instance: int | None = None
        self.trial = 0                     # the trial in progress (0: not started)
        self.reports: dict[int, TrialReport] = {}
        self.pending_end = False           # every report is in, a peer is missing: decide when it is back
        self.last_reports: list[TrialReport] = []
        self.flags = [False] * n
        self.policies: dict[int, tuple[int, dict[int, int]]] = {}
        self.awaiting_policies_for: int | None = None
        self.next_decision: TrialDecision | None = None
        self.halt_reason: str | None = None
        self.halt_time = 0.0
        self.start_time: float | None = None
        self.wall_s = 0.0
        self.dropped_malformed = 0
        self.dropped_out_of_protocol = 0
        self.aborted_trials = 0
        self.reported_missing: list[str] = []

        self.trial_start_pub = self.create_publisher(Int64MultiArray, TRIAL_START_TOPIC, LATCHED_QOS)
        self.halt_pub = self.create_publisher(String, HALT_TOPIC, LATCHED_QOS)
        self.game_pub = self.create_publisher(String, GAME_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(DiagnosticStatus, COORDINATOR_STATUS_TOPIC, MONITOR_QOS)
        for j in range(n):
            self.create_subscription(Int64MultiArray, robot_topic(j, "trial_report"),
                                     lambda msg, j=j: self.on_report(j, msg), PROTOCOL_QOS)
            self.create_subscription(Bool, robot_topic(j, "start_state_solved"),
                                     lambda msg, j=j: self.on_flag(j, msg), LATCHED_SUB_QOS)
            self.create_subscription(Int64MultiArray, robot_topic(j, "policy"),
                                     lambda msg, j=j: self.on_policy(j, msg), LATCHED_SUB_QOS)
        self.learners = [PeerPresence(self, Int64MultiArray, robot_topic(j, "heartbeat"),
                                      lambda msg, j=j: self.on_learner_heartbeat(j, msg), self.on_presence)
                         for j in range(n)]
        self.world = PeerPresence(self, Int64MultiArray, WORLD_HEARTBEAT_TOPIC, self.on_world_heartbeat,
                                  self.on_presence)
        protocol = dict(game_signature(values), evaluation_interval=values["evaluation_interval"])
        self.game_pub.publish(String(data=json.dumps(protocol, sort_keys=True)))
        self.create_timer(0.1, self.on_timer)
        self.create_timer(1.0, self.publish_status)
        if self.output_dir:
            try:
                self.trials_csv = TrialsCsvWriter(self.output_dir)
            except OSError as exc:
                raise ParameterError("output_dir", f"cannot write results to {self.output_dir!r}: "
                                                   f"{exc.strerror or exc}") from None
        self.get_logger().info(f"waiting for {n} learners and the world ({values['algorithm']})")

    def on_parameter_change(self, name: str, value) -> None:
        """Apply a live-tunable parameter (the schema's ``read_only=False`` ones)."""
        if name == "max_trials":
            self.referee.budget = dataclasses.replace(self.referee.budget, max_trials=value)
            self.get_logger().info(f"max_trials is now {value}")

    def write_trial_record(self, record) -> None:
        """Return the referee's record sink: a row of trials.csv (or nothing without output_dir)."""
        if self.trials_csv is not None:
            self.trials_csv.write(record)

    # ----------------------------------------------------------------------------------
    # Peers: presence (liveliness), identity (instance ids)
    # ----------------------------------------------------------------------------------
    def peers(self) -> list[tuple[str, PeerPresence]]:
        return [("world", self.world)] + [(f"robot_{j}", peer) for j, peer in enumerate(self.learners)]

    def missing_peers(self) -> list[str]:
        """Peers that were alive and are not any more (liveliness lease expired)."""
        return [name for name, peer in self.peers() if peer.seen and not peer.present]

    def all_present(self) -> bool:
        return all(peer.present for _, peer in self.peers())

    def on_presence(self, _peer: PeerPresence) -> None:
        missing = self.missing_peers()
        for name in missing:
            if name not in self.reported_missing:
                self.get_logger().warning(f"{name} missing (liveliness lost); no halt while it is")
        for name in self.reported_missing:
            if name not in missing:
                self.get_logger().info(f"{name} is back")
        self.reported_missing = missing
        self.publish_status()
        if self.pending_end and self.all_present():
            self.pending_end = False
            self.end_of_trial()

    def on_learner_heartbeat(self, robot: int, msg: Int64MultiArray) -> None:
        beat = accept_learner_heartbeat(self, msg, robot)
        if beat is None:
            return
        now = time.monotonic()
        seen = self.beats[robot].setdefault(beat.instance, [now, now])
        seen[1] = now

    def on_world_heartbeat(self, msg: Int64MultiArray) -> None:
        try:
            beat = decode_world_heartbeat(msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        if self.world_instance is None:
            self.world_instance = beat.instance
        elif beat.instance != self.world_instance:
            self.get_logger().warning(f"the world restarted (instance {beat.instance})")
            self.world_instance = beat.instance
            self.abort_trial("the world restarted", learner=False)

    def check_duplicates(self) -> None:
        now = time.monotonic()
        for robot, beats in enumerate(self.beats):
            for instance in [i for i, (_, last) in beats.items() if now - last > 30.0]:
                del beats[instance]
            alive = [i for i, (first, last) in beats.items() if now - last < ALIVE_WITHIN_S]
            if len(alive) >= 2 and all(now - beats[i][0] > DUPLICATE_AFTER_S for i in alive):
                refuse(self, ParameterError(
                    "robot_index", f"robot {robot} is claimed by {len(alive)} learners at once (instances "
                                   f"{', '.join(map(str, sorted(alive)))}); every learner must control a "
                                   "different robot"))
                return

    # ----------------------------------------------------------------------------------
    # Trials
    # ----------------------------------------------------------------------------------
    def on_flag(self, robot: int, msg: Bool) -> None:
        self.flags[robot] = bool(msg.data)

    def on_report(self, robot: int, msg: Int64MultiArray) -> None:
        try:
            report, instance = decode_report(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        if report.robot != robot:
            self.dropped_out_of_protocol += 1
            return
        if report.trial == 0:
            self.on_hello(robot, instance)
            return
        if instance != self.learner_instance.get(robot):
            # A learner process this coordinator has not heard say hello (its hello was
            # dropped, it came before the heartbeat): if it heartbeats it took over.
            self.dropped_out_of_protocol += 1
            if robot in self.learner_instance and instance in self.beats[robot]:
                self.on_hello(robot, instance)
            return
        if report.trial != self.trial or robot in self.reports or self.halt_reason is not None:
            self.dropped_out_of_protocol += 1
            return
        self.reports[robot] = report
        if len(self.reports) == self.game.num_robots:
            if self.all_present():
                self.end_of_trial()
            else:
                self.pending_end = True
                self.get_logger().info(f"trial {self.trial} is complete; deciding once "
                                       f"{', '.join(self.missing_peers())} is back")

    def on_hello(self, robot: int, instance: int) -> None:
        """Return a learner says it is ready: the first one for its robot, a repeat, or a restarted one."""
        known = self.learner_instance.get(robot)
        if known == instance:
            return
        if instance not in self.beats[robot]:
            # Only a learner that also heartbeats takes part (its hello comes again).
            self.dropped_out_of_protocol += 1
            return
        self.learner_instance[robot] = instance
        if known is None:
            self.get_logger().info(f"robot {robot} ready")
            return
        self.get_logger().warning(f"robot {robot}: a new learner process (instance {instance}) took over")
        self.abort_trial(f"robot {robot}'s learner restarted", learner=True)

    def abort_trial(self, reason: str, learner: bool) -> None:
        """Return a peer restarted: the trial in progress cannot go on; start the next number in its state."""
        if self.trial == 0 or self.halt_reason is not None:
            return
        if len(self.reports) == self.game.num_robots:
            return      # complete: decided as usual once every peer is present
        if self.awaiting_policies_for is not None:
            if not learner:
                return      # no trial in progress; the learners still send their policies
            # Between a finished trial and its evaluation: the restarted learner will not send
            # that trial's policy, so this evaluation is skipped.
            self.get_logger().warning(f"evaluation after trial {self.awaiting_policies_for} skipped ({reason})")
            decision = self.next_decision
            self.awaiting_policies_for = self.next_decision = None
            self.start_trial(decision.next_trial, decision.start_state)
            return
        self.aborted_trials += 1
        self.reports = {}
        self.pending_end = False
        self.get_logger().warning(f"trial {self.trial} aborted ({reason}); trial {self.trial + 1} starts in "
                                  f"state {self.referee.next_start}")
        self.start_trial(self.trial + 1, self.referee.next_start)

    def end_of_trial(self) -> None:
        reports = [self.reports[j] for j in range(self.game.num_robots)]
        self.reports = {}
        self.last_reports = reports
        elapsed = time.monotonic() - self.start_time
        decision = self.referee.decide(reports, elapsed)
        finished = decision.next_trial - 1
        if decision.halt_reason is not None:
            self.begin_halt(decision.halt_reason)
        elif self.referee.wants_evaluation(finished):
            # As in the in-process engine: evaluate this trial's policies before going on.
            self.awaiting_policies_for = finished
            self.next_decision = decision
            self.try_checkpoint()
        else:
            self.start_trial(decision.next_trial, decision.start_state)

    def start_trial(self, trial: int, start_state: int) -> None:
        self.trial = trial
        self.trial_start_pub.publish(encode_trial_start(self.game, trial, start_state))

    def on_policy(self, robot: int, msg: Int64MultiArray) -> None:
        try:
            trial, sender, table = decode_policy(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        if sender != robot:
            self.dropped_out_of_protocol += 1
            return
        self.policies[robot] = (trial, table)
        if self.awaiting_policies_for is not None:
            self.try_checkpoint()
        if self.halt_reason is not None:
            self.try_finish()

    def policies_for(self, trial: int, final: bool = False) -> list[dict[int, int]] | None:
        """
        Every learner's policy tagged with ``trial``, or None while one is missing.

        At the halt (``final``) a policy tagged 0 is taken too: a learner restarted since
        the last recorded trial has reported nothing, and says so.
        """
        if self.robots_without_policy_for(trial, final):
            return None
        return [self.policies[j][1] for j in range(self.game.num_robots)]

    def robots_without_policy_for(self, trial: int, final: bool = False) -> list[int]:
        """Return the robots whose latest policy is not the one :meth:`policies_for` needs."""
        missing = []
        for j in range(self.game.num_robots):
            entry = self.policies.get(j)
            if entry is None or not (entry[0] == trial or (final and entry[0] == 0)):
                missing.append(j)
        return missing

    def try_checkpoint(self) -> None:
        tables = self.policies_for(self.awaiting_policies_for)
        if tables is None:
            return
        self.referee.record_evaluation(self.referee.evaluate(tables))
        decision = self.next_decision
        self.awaiting_policies_for = self.next_decision = None
        self.start_trial(decision.next_trial, decision.start_state)

    def begin_halt(self, reason: str) -> None:
        self.halt_reason = reason
        self.halt_time = time.monotonic()
        self.wall_s = self.halt_time - (self.start_time or self.halt_time)
        self.halt_pub.publish(String(data=reason))
        self.get_logger().info(f"halt: {reason} after {self.referee.trials_recorded} trials, "
                               f"{self.referee.iterations} iterations")
        self.try_finish()

    def try_finish(self) -> None:
        if self.done:
            return
        records = self.referee.records
        final_trial = records[-1].trial if records else 0     # every learner's last report
        tables = self.policies_for(final_trial, final=True)
        missing: list[int] = []
        if tables is None:
            if time.monotonic() - self.halt_time < FINAL_POLICY_TIMEOUT_S:
                return
            missing = self.robots_without_policy_for(final_trial, final=True)
            self.get_logger().error(f"no final policy from robot {', '.join(map(str, missing))} in "
                                    f"{FINAL_POLICY_TIMEOUT_S:.0f} s; evaluating what arrived "
                                    "(summary: final_policies_missing)")
            tables = [self.policies.get(j, (0, {}))[1] for j in range(self.game.num_robots)]
        evaluation = self.referee.evaluate(tables)
        self.referee.record_evaluation(evaluation)
        summary = self.referee.summary(self.values["seed"], self.halt_reason, evaluation,
                                       optimum_if_feasible(self.game), self.wall_s, self.last_reports,
                                       final_policies_missing=missing)
        self.referee.flush_records()
        if self.trials_csv is not None:
            self.trials_csv.commit()
            self.trials_csv = None
            write_summary(self.output_dir, summary)
        self.get_logger().info("summary " + json.dumps(summary.to_json_dict()))
        self.done = True

    def on_timer(self) -> None:
        self.check_duplicates()
        if self.done:
            return
        n = self.game.num_robots
        if (self.trial == 0 and len(self.learner_instance) == n and self.all_present()
                and self.trial_start_pub.get_subscription_count()):
            self.start_time = time.monotonic()
            self.get_logger().info("every learner is ready: trial 1")
            self.start_trial(1, self.game.start_state)
        if self.halt_reason is not None:
            self.try_finish()
        budget = self.referee.budget
        if (self.halt_reason is None and self.start_time is not None and budget.max_wall_time
                and not self.missing_peers()
                and time.monotonic() - self.start_time >= budget.max_wall_time + 5.0):
            # A trial that never ends cannot hold the wall-time budget hostage (but a missing
            # peer holds the halt: it may come back).
            self.begin_halt("max_wall_time")

    def counters(self) -> dict:
        return {"trial": self.trial, "trials_done": self.referee.trials_recorded, "iterations": self.referee.iterations,
                "aborted_trials": self.aborted_trials, "dropped_malformed": self.dropped_malformed,
                "dropped_out_of_protocol": self.dropped_out_of_protocol}

    def publish_status(self) -> None:
        missing = self.missing_peers()
        values = dict(self.counters(), ready=sorted(self.learner_instance), start_state_solved=self.flags,
                      halt=self.halt_reason or "", missing=" ".join(missing))
        if missing:
            message = "missing: " + " ".join(missing)
        else:
            message = self.halt_reason or f"trial {self.trial}"
        self.status_pub.publish(DiagnosticStatus(
            level=DiagnosticStatus.WARN if missing else DiagnosticStatus.OK, name="liapq coordinator",
            hardware_id="coordinator", message=message,
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))

    def shutdown_hook(self) -> None:
        if self.trials_csv is not None:     # ended before the halt's results: no trials.csv
            self.trials_csv.discard()
            self.trials_csv = None
        if self.exit_code != EXIT_BAD_PARAMETER:
            exit_log(self, "counters " + json.dumps(self.counters()))


def main(args=None) -> int:
    return run_node(lambda argv: CoordinatorNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
