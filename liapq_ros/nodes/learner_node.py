"""
The learner node: one per robot, running IAPQ, LIAPQ or APQ on what the world publishes.

    ros2 run liapq_ros learner --ros-args -r __ns:=/robot_0 --params-file game.yaml --params-file robot_0.yaml

It answers every trial command that names it (``/coordinator/trial_start``: the trial's
step 0) and every ``/world/step`` observation with its action on ``/robot_<j>/action`` (or,
at the end of a trial, with its report on ``/robot_<j>/trial_report``), publishes its
"start state solved" flag (latched), its progress, its heartbeat, and its greedy policy at
evaluation checkpoints and at halt. With ``output_dir`` set it saves its tables there every
``checkpoint_interval`` trials, at halt and on SIGINT/SIGTERM (atomically); with
``resume`` it starts from that file. When learning is over and the coordinator deploys
the team (the first ``PLAY`` trial) it saves its tables and publishes its final policy
first. In ``mode: play`` it loads ``robot_<j>_tables.npz`` from ``tables_dir`` (or
``output_dir``) and only plays. What it accepts and answers is
:class:`liapq_ros.lockstep.LearnerProtocol` (docs/reliability.md); this node carries the
messages; :class:`~.learner_tables.LearnerTables` keeps the tables.
"""

from __future__ import annotations

import time

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.duration import Duration
from std_msgs.msg import Bool, Float64MultiArray, Int64MultiArray, String

from ..core.learner import make_learner
from ..core.parameters import LEARNER, game_from_parameters, learner_config_from_parameters, robot_index_of
from ..core.protocol import ActionReply
from ..lockstep.learner import Answer, LearnerProtocol
from ..messages import (LearnerHeartbeat, decode_trial_start, encode_action_raw, encode_learner_heartbeat,
                        encode_policy, encode_report_raw, parse_halt, step_codec)
from .base import STATUS_PERIOD_S, ProtocolNode
from .learner_tables import LearnerTables, check_namespace
from .parameters import declare_from_schema
from .peers import accept_learner_heartbeat
from .runtime import exit_log, run_node
from .topics import (GAME_TOPIC, HALT_TOPIC, HEARTBEAT_PERIOD_S, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS,
                     MONITOR_QOS, PROTOCOL_QOS, STEP_TOPIC, TRIAL_START_TOPIC, robot_topic)

HELLO_PERIOD_S = 0.5
#: How often a learner looks whether its background checkpoint is written (or failed).
CHECKPOINT_POLL_S = 0.2
#: At halt, wait at most this long for the coordinator to acknowledge the final policy.
FINAL_POLICY_ACK_S = 5.0


class LearnerNode(ProtocolNode):
    """Robot j's decentralized learner: it sees only the world's observations."""

    def __init__(self):
        super().__init__("learner")
        values = declare_from_schema(self, LEARNER, self.on_parameter_change)
        self.values = values
        robot = robot_index_of(values, self.get_namespace())
        check_namespace(values["robot_index"], self.get_namespace())
        self.game = game_from_parameters(values)
        self.play_mode = values["mode"] == "play"
        self.tables = LearnerTables(values, robot, self.instance, self.get_logger())   # output_dir checked
        if self.play_mode:
            learner = self.tables.load_for_play(self.game)
        else:
            learner = make_learner(self.game, learner_config_from_parameters(values, robot))
        self.protocol = LearnerProtocol(self.game, learner, values, self.instance, self.started_ns,
                                        self.started_at, self.drops, self.log, self.on_learning_over)
        self.robot, self.learner = robot, learner
        self.solved_flag: bool | None = None
        self.checkpoint_due = False
        self.resumed_from = self.tables.resume(learner) if values["resume"] else None

        j = robot
        self.action_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "action"), PROTOCOL_QOS)
        self.report_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "trial_report"), PROTOCOL_QOS)
        self.solved_pub = self.create_publisher(Bool, robot_topic(j, "start_state_solved"), LATCHED_QOS)
        self.policy_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "policy"), LATCHED_QOS)
        self.progress_pub = self.create_publisher(DiagnosticStatus, robot_topic(j, "progress"), MONITOR_QOS)
        self.heartbeat_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "heartbeat"), HEARTBEAT_QOS)
        # The lock-step messages are read and written as their serialized bytes (messages.RawArray).
        self.step_codec = step_codec(self.game)
        self.step_sub = self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, PROTOCOL_QOS, raw=True)
        self.create_subscription(Int64MultiArray, TRIAL_START_TOPIC, self.on_trial_start, LATCHED_SUB_QOS)
        self.create_subscription(Int64MultiArray, robot_topic(j, "heartbeat"), self.on_heartbeat, HEARTBEAT_QOS)
        self.create_subscription(String, HALT_TOPIC, self.on_halt, LATCHED_SUB_QOS)
        self.create_subscription(String, GAME_TOPIC, self.on_game_parameters, LATCHED_SUB_QOS)
        self.watch_coordinator(values["coordinator_timeout"], lambda: self.protocol.halted)
        self.hello_timer = self.create_timer(HELLO_PERIOD_S, self.send_hello)
        self.create_timer(STATUS_PERIOD_S, self.publish_progress)
        self.create_timer(CHECKPOINT_POLL_S, self.poll_checkpoint)
        self.create_timer(HEARTBEAT_PERIOD_S, self.publish_heartbeat)
        self.publish_heartbeat()
        self.publish_solved_flag()

    def on_parameter_change(self, name: str, value) -> None:
        """Apply a live-tunable parameter (the schema's ``read_only=False`` ones)."""
        if name == "checkpoint_interval":
            self.protocol.checkpoint_interval = value
            self.get_logger().info(f"checkpoint_interval is now {value}")

    def on_learning_over(self, last_trial: int) -> None:
        """Save the learned tables and publish the final policy: the first deployment episode comes."""
        if not self.play_mode:
            self.save_tables(final=True)
        # Tagged with the last trial this learner reported: the one the coordinator halted after.
        self.publish_policy(last_trial)

    # ----------------------------------------------------------------------------------
    # Transport: the game, heartbeats, hello, the lock step, the halt
    # ----------------------------------------------------------------------------------
    def on_game_parameters(self, msg: String) -> None:
        run = self.protocol.run
        self.send(self.guard(self.protocol.on_game_parameters, msg.data, time.monotonic()))
        if self.protocol.run != run:
            self.publish_heartbeat()        # the coordinator takes a learner it hears in its run

    def on_heartbeat(self, msg: Int64MultiArray) -> None:
        """Check heartbeats on this robot's topic for another learner claiming the same robot."""
        beat = accept_learner_heartbeat(self, msg, self.robot)
        if beat is not None and not self.done:
            self.guard(self.protocol.on_own_heartbeat, beat.instance, beat.started_ns, beat.run)

    def send_hello(self) -> None:
        """Say "ready" (a trial-0 report) until the first observation arrives."""
        if self.protocol.started:
            self.hello_timer.cancel()
            return
        matched = (self.report_pub.get_subscription_count() >= 1 and self.step_sub.get_publisher_count() >= 1
                   and self.action_pub.get_subscription_count() >= 1)
        hello = None if self.done else self.protocol.hello(matched, time.monotonic())
        if hello is not None:
            self.report_pub.publish(encode_report_raw(hello, self.instance))

    def on_trial_start(self, msg: Int64MultiArray) -> None:
        command = self.decoded(decode_trial_start, self.game, msg)
        if command is not None and not self.done:
            self.send(self.guard(self.protocol.on_trial_start, command, time.monotonic()))
            self.publish_solved_flag()      # the command may have cost labels (a partner restarted)

    def on_step(self, raw: bytes) -> None:
        if self.protocol.halted or self.done:
            return
        decoded = self.decoded(self.step_codec.decode_raw, raw)
        if decoded is not None:
            self.send(self.guard(self.protocol.on_step, *decoded))

    def send(self, answer: Answer | None) -> None:
        """Publish the protocol's answer; after a report, the flag, policy and checkpoint due."""
        if answer is None or self.done:
            return
        reply = answer.reply
        if isinstance(reply, ActionReply):
            self.action_pub.publish(encode_action_raw(reply, self.instance))
            return
        self.report_pub.publish(encode_report_raw(reply, self.instance))
        if answer.repeated:
            return
        self.publish_solved_flag()
        if answer.publish_policy:
            self.publish_policy(reply.trial)
        if answer.save_tables:
            self.checkpoint_due = True
        if self.checkpoint_due:
            self.checkpoint()

    def publish_solved_flag(self) -> None:
        flag = self.learner.start_state_solved
        if flag != self.solved_flag:
            self.solved_pub.publish(Bool(data=flag))
            self.solved_flag = flag

    def publish_policy(self, trial: int) -> None:
        self.policy_pub.publish(encode_policy(trial, self.robot, self.learner.policy_table(), self.instance))

    def on_halt(self, msg: String) -> None:
        halt = self.decoded(parse_halt, msg.data)
        if halt is None or self.done or not self.protocol.on_halt(*halt):
            return
        if not self.protocol.deploying:
            # No deployment episodes (deployment_episodes 0, or an interrupted run): the tables and
            # the final policy now; before a deployment they were saved and sent at its start.
            self.on_learning_over(self.protocol.last_reported_trial)
        if self.done:
            return          # the tables could not be written (said, status 1)
        self.publish_progress()
        # Stay until the coordinator has the final policy (reliable, acknowledged).
        self.policy_pub.wait_for_all_acked(Duration(seconds=FINAL_POLICY_ACK_S))
        self.done = True

    # ----------------------------------------------------------------------------------
    # Checkpoints, monitoring, shutdown
    # ----------------------------------------------------------------------------------
    def checkpoint(self) -> None:
        """
        Start a periodic checkpoint in the background (``LearnerTables.checkpoint``).

        While the last one is still written, it is due again at the next report; a failed
        one ends the node as a failed save does (:meth:`poll_checkpoint`).
        """
        if self.done:
            return
        if self.guard(self.tables.checkpoint, self.learner, self.protocol.current_trial or 0):
            self.protocol.dirty = False
            self.checkpoint_due = False

    def poll_checkpoint(self) -> None:
        """End the node (one line, status 1) if a background checkpoint could not be written."""
        if not self.done:
            self.guard(self.tables.poll)

    def save_tables(self, final: bool = False) -> None:
        """
        Checkpoint the tables to ``output_dir`` (``final``: the tables learning ended with).

        A file that cannot be written (a full disk) ends the node with one line and status 1;
        the previous checkpoint stays as it was.
        """
        if self.done:
            return
        trial, halted = self.protocol.current_trial or 0, final or self.protocol.halted
        if self.guard(self.tables.save, self.learner, trial, halted):
            self.protocol.dirty = False
            if final:
                self.get_logger().info(f"tables saved to {self.tables.path}")

    def publish_heartbeat(self) -> None:
        stats = self.learner.stats
        self.heartbeat_pub.publish(encode_learner_heartbeat(LearnerHeartbeat(
            self.robot, self.instance, self.started_ns, stats.trials, stats.iterations, self.protocol.run or 0)))

    def counters(self) -> dict:
        return dict(self.protocol.counters(), checkpoints=self.tables.saves, resumed=self.resumed_from is not None)

    def publish_progress(self) -> None:
        message = "halted" if self.protocol.halted else f"trial {self.learner.stats.trials + 1}"
        self.publish_status(self.progress_pub, f"liapq learner robot_{self.robot}", f"robot_{self.robot}", message,
                            warn=self.coordinator_missing and not self.protocol.halted,
                            coordinator_missing=self.coordinator_missing)

    def publish_monitoring(self) -> None:
        self.publish_progress()

    def on_shutdown(self) -> None:
        # SIGINT/SIGTERM, a lost coordinator (or any other end before the halt): keep what was learned.
        protocol = self.protocol
        if not self.tables.wait():  # a background checkpoint (OutputWriteError: status 1) that hung
            protocol.dirty = True
        if (not protocol.halted and not protocol.deploying and protocol.dirty and self.tables.path is not None
                and not self.write_failed):
            self.tables.save(self.learner, protocol.current_trial or 0, False)     # OutputWriteError: status 1
            protocol.dirty = False
            exit_log(self, f"checkpoint saved to {self.tables.path}")


def main(args=None) -> int:
    """Run a learner node (``ros2 run liapq_ros learner``)."""
    return run_node(lambda argv: LearnerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
