"""The coordinator node: the referee of the trials and the stopping criterion (Definition 3).

    ros2 run liapq_ros coordinator --ros-args --params-file game.yaml --params-file coordinator.yaml

It publishes the game parameters (latched) so that every node checks it runs the same
game, starts trial 1 once every learner said it is ready, and after each trial collects
every learner's report: it halts when every learner has solved s0 (Definition 3) or a
budget is spent, and otherwise commands the next trial's start state (rule in
``liapq_ros.core.referee``). At halt it publishes ``/coordinator/halt`` (latched),
evaluates the learned joint policy exactly, writes ``summary.json`` and ``trials.csv``
to ``output_dir``, and exits 0.
"""

from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.node import Node
from std_msgs.msg import Bool, Int64MultiArray, String

from ..core.engine import optimum_if_feasible
from ..core.parameters import COORDINATOR, budget_from_parameters, game_from_parameters, game_signature
from ..core.protocol import TrialReport
from ..core.referee import TrialDecision, TrialReferee
from ..core.results import write_run_outputs
from ..messages import MalformedMessage, decode_policy, decode_report, encode_trial_start
from .common import (COORDINATOR_STATUS_TOPIC, EXIT_OK, GAME_TOPIC, HALT_TOPIC, LATCHED_QOS, MONITOR_QOS,
                     PROTOCOL_QOS, TRIAL_START_TOPIC, declare_from_schema, robot_topic, run_node)

FINAL_POLICY_TIMEOUT_S = 10.0


class CoordinatorNode(Node):
    """Collects the learners' reports and flags; decides each next trial or the halt."""

    def __init__(self):
        super().__init__("coordinator")
        values = declare_from_schema(self, COORDINATOR)
        self.values = values
        self.game = game_from_parameters(values)
        self.referee = TrialReferee(self.game, values["algorithm"], budget_from_parameters(values))
        self.output_dir = values["output_dir"]
        n = self.game.num_robots
        self.done = False
        self.exit_code = EXIT_OK
        self.ready: set[int] = set()
        self.trial = 0                     # the trial in progress (0: not started)
        self.reports: dict[int, TrialReport] = {}
        self.last_reports: list[TrialReport] = []
        self.flags = [False] * n
        self.policies: dict[int, tuple[int, dict[int, int]]] = {}
        self.awaiting_policies_for: int | None = None
        self.next_decision: TrialDecision | None = None
        self.halt_reason: str | None = None
        self.halt_time = 0.0
        self.start_time: float | None = None
        self.dropped_malformed = 0
        self.dropped_out_of_protocol = 0

        self.trial_start_pub = self.create_publisher(Int64MultiArray, TRIAL_START_TOPIC, LATCHED_QOS)
        self.halt_pub = self.create_publisher(String, HALT_TOPIC, LATCHED_QOS)
        self.game_pub = self.create_publisher(String, GAME_TOPIC, LATCHED_QOS)
        self.status_pub = self.create_publisher(DiagnosticStatus, COORDINATOR_STATUS_TOPIC, MONITOR_QOS)
        for j in range(n):
            self.create_subscription(Int64MultiArray, robot_topic(j, "trial_report"), self.on_report, PROTOCOL_QOS)
            self.create_subscription(Bool, robot_topic(j, "start_state_solved"),
                                     lambda msg, j=j: self.on_flag(j, msg), LATCHED_QOS)
            self.create_subscription(Int64MultiArray, robot_topic(j, "policy"), self.on_policy, LATCHED_QOS)
        protocol = dict(game_signature(values), evaluation_interval=values["evaluation_interval"])
        self.game_pub.publish(String(data=json.dumps(protocol, sort_keys=True)))
        self.create_timer(0.1, self.on_timer)
        self.create_timer(1.0, self.publish_status)
        self.get_logger().info(f"waiting for {n} learners and the world ({values['algorithm']})")

    # ----------------------------------------------------------------------------------
    def on_flag(self, robot: int, msg: Bool) -> None:
        self.flags[robot] = bool(msg.data)

    def on_report(self, msg: Int64MultiArray) -> None:
        try:
            report = decode_report(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        if report.trial == 0:
            if self.trial == 0 and report.robot not in self.ready:
                self.ready.add(report.robot)
                self.get_logger().info(f"robot {report.robot} ready")
            return
        if report.trial != self.trial or report.robot in self.reports or self.halt_reason is not None:
            self.dropped_out_of_protocol += 1
            return
        self.reports[report.robot] = report
        if len(self.reports) == self.game.num_robots:
            self.end_of_trial()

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

    def on_policy(self, msg: Int64MultiArray) -> None:
        try:
            trial, robot, table = decode_policy(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        self.policies[robot] = (trial, table)
        if self.awaiting_policies_for is not None:
            self.try_checkpoint()
        if self.halt_reason is not None:
            self.try_finish()

    def policies_for(self, trial: int) -> list[dict[int, int]] | None:
        tables = []
        for j in range(self.game.num_robots):
            entry = self.policies.get(j)
            if entry is None or entry[0] != trial:
                return None
            tables.append(entry[1])
        return tables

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
        self.get_logger().info(f"halt: {reason} after {len(self.referee.records)} trials, "
                               f"{self.referee.iterations} iterations")
        self.try_finish()

    def try_finish(self) -> None:
        final_trial = len(self.referee.records)
        tables = self.policies_for(final_trial)
        if tables is None:
            if time.monotonic() - self.halt_time < FINAL_POLICY_TIMEOUT_S:
                return
            self.get_logger().error("not every learner sent its final policy; evaluating what arrived")
            tables = [self.policies.get(j, (0, {}))[1] for j in range(self.game.num_robots)]
        evaluation = self.referee.evaluate(tables)
        self.referee.record_evaluation(evaluation)
        summary = self.referee.summary(self.values["seed"], self.halt_reason, evaluation,
                                       optimum_if_feasible(self.game), self.wall_s, self.last_reports)
        if self.output_dir:
            write_run_outputs(self.output_dir, summary, self.referee.records)
        self.get_logger().info("summary " + json.dumps(summary.to_json_dict()))
        self.done = True

    def on_timer(self) -> None:
        if self.trial == 0 and len(self.ready) == self.game.num_robots and self.trial_start_pub.get_subscription_count():
            self.start_time = time.monotonic()
            self.get_logger().info("every learner is ready: trial 1")
            self.start_trial(1, self.game.start_state)
        if self.halt_reason is not None and not self.done:
            self.try_finish()
        budget = self.referee.budget
        if (self.halt_reason is None and self.start_time is not None and budget.max_wall_time
                and time.monotonic() - self.start_time >= budget.max_wall_time + 5.0):
            # A trial that never ends (a lost peer) cannot hold the wall-time budget hostage.
            self.begin_halt("max_wall_time")

    def publish_status(self) -> None:
        values = {"trial": self.trial, "trials_done": len(self.referee.records),
                  "iterations": self.referee.iterations, "ready": sorted(self.ready),
                  "start_state_solved": self.flags, "halt": self.halt_reason or "",
                  "dropped_malformed": self.dropped_malformed, "dropped_out_of_protocol": self.dropped_out_of_protocol}
        self.status_pub.publish(DiagnosticStatus(
            level=DiagnosticStatus.OK, name="liapq coordinator", hardware_id="coordinator",
            message=self.halt_reason or f"trial {self.trial}",
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))

    def shutdown_hook(self) -> None:
        pass


def main(args=None) -> int:
    return run_node(lambda argv: CoordinatorNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
