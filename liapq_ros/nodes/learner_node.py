"""The learner node: one per robot, running IAPQ, LIAPQ or APQ on what the world publishes.

    ros2 run liapq_ros learner --ros-args -r __ns:=/robot_0 --params-file game.yaml --params-file robot_0.yaml

It answers every ``/world/step`` observation with its action on ``/robot_<j>/action`` (or,
at the end of a trial, with its report on ``/robot_<j>/trial_report``), publishes its
"start state solved" flag (latched), its progress, and its greedy policy at evaluation
checkpoints and at halt, when it also saves its tables to ``output_dir``.
"""

from __future__ import annotations

import json
import time

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from rclpy.node import Node
from std_msgs.msg import Bool, Float64MultiArray, Int64MultiArray, String

from ..core.learner import make_learner
from ..core.parameters import (LEARNER, game_from_parameters, learner_config_from_parameters,
                               robot_index_of)
from ..core.protocol import NO_STATE, ActionReply, TrialReport
from ..core.results import learner_table_path
from ..core.tables import save_learner
from ..messages import MalformedMessage, decode_step, encode_action, encode_policy, encode_report
from .common import (EXIT_BAD_PARAMETER, EXIT_OK, GAME_TOPIC, HALT_TOPIC, LATCHED_QOS, MONITOR_QOS,
                     PROTOCOL_QOS, STEP_TOPIC, compare_game_parameters, declare_from_schema, robot_topic,
                     run_node)
from ..core.errors import ParameterError

PROGRESS_PERIOD_S = 1.0
HELLO_PERIOD_S = 0.5


class LearnerNode(Node):
    """Robot j's decentralized learner: it sees only the world's observations."""

    def __init__(self):
        super().__init__("learner")
        values = declare_from_schema(self, LEARNER)
        self.values = values
        self.robot = robot_index_of(values, self.get_namespace())
        self.game = game_from_parameters(values)
        config = learner_config_from_parameters(values, self.robot)
        self.learner = make_learner(self.game, config)
        self.output_dir = values["output_dir"]
        self.done = False
        self.exit_code = EXIT_OK
        self.game_checked = False
        self.evaluation_interval = 0
        self.halted = False
        self.started = False
        self.last_key: tuple[int, int] | None = None
        self.last_reply: Int64MultiArray | None = None
        self.last_reply_topic = None
        self.trial_open = False
        self.dropped_malformed = 0
        self.dropped_out_of_protocol = 0
        self.resent = 0
        self.solved_flag: bool | None = None

        j = self.robot
        self.action_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "action"), PROTOCOL_QOS)
        self.report_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "trial_report"), PROTOCOL_QOS)
        self.solved_pub = self.create_publisher(Bool, robot_topic(j, "start_state_solved"), LATCHED_QOS)
        self.policy_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "policy"), LATCHED_QOS)
        self.progress_pub = self.create_publisher(DiagnosticStatus, robot_topic(j, "progress"), MONITOR_QOS)
        self.step_sub = self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, PROTOCOL_QOS)
        self.create_subscription(String, HALT_TOPIC, self.on_halt, LATCHED_QOS)
        self.create_subscription(String, GAME_TOPIC, self.on_game_parameters, LATCHED_QOS)
        self.hello_timer = self.create_timer(HELLO_PERIOD_S, self.send_hello)
        self.create_timer(PROGRESS_PERIOD_S, self.publish_progress)
        self.publish_solved_flag()
        self.get_logger().info(f"robot {j}: {config.algorithm}, seed {config.seed}, "
                               f"{self.game.width} x {self.game.height}, {self.game.num_robots} robots")

    # ----------------------------------------------------------------------------------
    def on_game_parameters(self, msg: String) -> None:
        try:
            compare_game_parameters(self.values, msg.data, f"/robot_{self.robot}/learner", "/coordinator")
            self.evaluation_interval = int(json.loads(msg.data).get("evaluation_interval", 0))
        except ParameterError as exc:
            self.get_logger().fatal(str(exc))
            self.exit_code, self.done = EXIT_BAD_PARAMETER, True
            return
        self.game_checked = True

    def send_hello(self) -> None:
        """Say "ready" (a trial-0 report) until the first observation arrives."""
        if self.started:
            self.hello_timer.cancel()
            return
        if (not self.game_checked or self.report_pub.get_subscription_count() < 1
                or self.step_sub.get_publisher_count() < 1 or self.action_pub.get_subscription_count() < 1):
            return
        learner = self.learner
        hello = TrialReport(trial=0, robot=self.robot, steps=0, iterations=learner.stats.iterations,
                            start_state_solved=learner.start_state_solved, proposal=NO_STATE, proposal_updates=0,
                            solved_states=learner.num_solved, known_states=len(learner.records))
        self.report_pub.publish(encode_report(hello))

    def on_step(self, msg: Float64MultiArray) -> None:
        if self.halted or not self.game_checked:
            return
        try:
            obs = decode_step(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        key = (obs.trial, obs.step)
        if key == self.last_key:
            # The world did not get our answer (start-up race, restart): say it again.
            self.last_reply_topic.publish(self.last_reply)
            self.resent += 1
            return
        if not self.in_sequence(obs):
            self.dropped_out_of_protocol += 1
            return
        self.started = True
        reply = self.learner.handle(obs)
        if isinstance(reply, ActionReply):
            self.trial_open = True
            out, topic = encode_action(reply), self.action_pub
        else:
            self.trial_open = False
            out, topic = encode_report(reply), self.report_pub
        topic.publish(out)
        self.last_key, self.last_reply, self.last_reply_topic = key, out, topic
        if isinstance(reply, TrialReport):
            self.publish_solved_flag()
            if self.evaluation_interval and reply.trial % self.evaluation_interval == 0:
                self.policy_pub.publish(encode_policy(reply.trial, self.robot, self.learner.policy_table()))

    def in_sequence(self, obs) -> bool:
        """The next observation of the protocol: a new trial's step 0 or this trial's next step."""
        completed = self.learner.stats.trials
        if obs.step == 0:
            return not self.trial_open and obs.trial == completed + 1
        return (self.trial_open and self.last_key is not None and obs.trial == self.last_key[0]
                and obs.step == self.last_key[1] + 1)

    def publish_solved_flag(self) -> None:
        flag = self.learner.start_state_solved
        if flag != self.solved_flag:
            self.solved_pub.publish(Bool(data=flag))
            self.solved_flag = flag

    def on_halt(self, msg: String) -> None:
        if self.halted:
            return
        self.halted = True
        self.get_logger().info(f"halt ({msg.data}) after {self.learner.stats.trials} trials, "
                               f"{self.learner.stats.iterations} iterations")
        self.save_tables()
        self.policy_pub.publish(encode_policy(self.learner.stats.trials, self.robot, self.learner.policy_table()))
        self.publish_progress()
        # Stay until the coordinator has the final policy (reliable, acknowledged).
        self.policy_pub.wait_for_all_acked(Duration(seconds=5.0))
        self.done = True

    def save_tables(self) -> None:
        if self.output_dir:
            path = save_learner(self.learner, learner_table_path(self.output_dir, self.robot))
            self.get_logger().info(f"tables saved to {path}")

    def publish_progress(self) -> None:
        learner = self.learner
        stats = learner.stats
        values = {
            "trials": stats.trials, "iterations": stats.iterations, "solved_states": learner.num_solved,
            "known_states": len(learner.records), "start_state_solved": learner.start_state_solved,
            "start_state_value": float(learner.expected_utilities(self.game.start_state).max()),
            "dropped_malformed": self.dropped_malformed, "dropped_out_of_protocol": self.dropped_out_of_protocol,
            "resent": self.resent,
        }
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"liapq learner robot_{self.robot}",
                                  message="halted" if self.halted else f"trial {stats.trials + 1}",
                                  hardware_id=f"robot_{self.robot}",
                                  values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
        self.progress_pub.publish(status)

    def shutdown_hook(self) -> None:
        if not self.halted and self.started:
            self.save_tables()


def main(args=None) -> int:
    return run_node(lambda argv: LearnerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
