"""
The learner node: one per robot, running IAPQ, LIAPQ or APQ on what the world publishes.

    ros2 run liapq_ros learner --ros-args -r __ns:=/robot_0 --params-file game.yaml --params-file robot_0.yaml

It answers every ``/world/step`` observation with its action on ``/robot_<j>/action`` (or,
at the end of a trial, with its report on ``/robot_<j>/trial_report``), publishes its
"start state solved" flag (latched), its progress, its heartbeat, and its greedy policy at
evaluation checkpoints and at halt. With ``output_dir`` set it saves its tables there every
``checkpoint_interval`` trials, at halt and on SIGINT/SIGTERM (atomically); with
``resume`` it starts from that file. When learning is over and the coordinator deploys
the team (the first ``PLAY`` trial) it saves its tables and publishes its final policy
first. In ``mode: play`` it loads ``robot_<j>_tables.npz`` from ``tables_dir`` (or
``output_dir``) and only plays. What it accepts and answers is
:class:`liapq_ros.lockstep.LearnerProtocol` (docs/reliability.md); this node carries the
messages and keeps the tables.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.duration import Duration
from std_msgs.msg import Bool, Float64MultiArray, Int64MultiArray, String

from ..core.errors import ParameterError
from ..core.learner import LabeledAdaptivePlayQLearner, make_learner
from ..core.parameters import (LEARNER, game_from_parameters, game_signature, learner_config_from_parameters,
                               robot_index_of)
from ..core.protocol import ActionReply
from ..core.results import learner_table_path
from ..core.tables import load_learner, remove_stale_temporaries, restore_learner, save_learner
from ..lockstep.learner import Answer, LearnerProtocol
from ..messages import (LearnerHeartbeat, decode_step, decode_trial_start, encode_action, encode_learner_heartbeat,
                        encode_policy, encode_report)
from .base import STATUS_PERIOD_S, ProtocolNode
from .parameters import declare_from_schema
from .peers import accept_learner_heartbeat
from .runtime import exit_log, run_node
from .topics import (GAME_TOPIC, HALT_TOPIC, HEARTBEAT_PERIOD_S, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS,
                     MONITOR_QOS, PROTOCOL_QOS, STEP_TOPIC, TRIAL_START_TOPIC, robot_topic)

HELLO_PERIOD_S = 0.5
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
        output_dir = values["output_dir"]
        if self.play_mode:
            learner = self.load_tables(robot)
            self.checkpoint_path = None          # a deployed team changes no file
        else:
            learner = make_learner(self.game, learner_config_from_parameters(values, robot))
            self.checkpoint_path = learner_table_path(output_dir, robot) if output_dir else None
        self.protocol = LearnerProtocol(self.game, learner, values, self.instance, self.started_ns,
                                        self.started_at, self.drops, self.log, self.on_learning_over)
        self.robot, self.learner = robot, learner
        self.checkpoints = 0
        self.resumed_from: dict | None = None
        self.solved_flag: bool | None = None
        if self.checkpoint_path is not None:
            remove_stale_temporaries(self.checkpoint_path)
            if values["resume"]:
                self.resume_from_checkpoint()

        j = robot
        self.action_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "action"), PROTOCOL_QOS)
        self.report_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "trial_report"), PROTOCOL_QOS)
        self.solved_pub = self.create_publisher(Bool, robot_topic(j, "start_state_solved"), LATCHED_QOS)
        self.policy_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "policy"), LATCHED_QOS)
        self.progress_pub = self.create_publisher(DiagnosticStatus, robot_topic(j, "progress"), MONITOR_QOS)
        self.heartbeat_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "heartbeat"), HEARTBEAT_QOS)
        self.step_sub = self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, PROTOCOL_QOS)
        self.create_subscription(Int64MultiArray, TRIAL_START_TOPIC, self.on_trial_start, LATCHED_SUB_QOS)
        self.create_subscription(Int64MultiArray, robot_topic(j, "heartbeat"), self.on_heartbeat, HEARTBEAT_QOS)
        for k in range(self.game.num_robots):
            if k != j:
                self.create_subscription(Int64MultiArray, robot_topic(k, "heartbeat"),
                                         lambda msg, k=k: self.on_partner_heartbeat(k, msg), HEARTBEAT_QOS)
        self.create_subscription(String, HALT_TOPIC, self.on_halt, LATCHED_SUB_QOS)
        self.create_subscription(String, GAME_TOPIC, lambda msg: self.guard(self.protocol.on_game_parameters,
                                                                            msg.data), LATCHED_SUB_QOS)
        self.hello_timer = self.create_timer(HELLO_PERIOD_S, self.send_hello)
        self.create_timer(STATUS_PERIOD_S, self.publish_progress)
        self.create_timer(HEARTBEAT_PERIOD_S, self.publish_heartbeat)
        self.publish_heartbeat()
        self.publish_solved_flag()

    def on_parameter_change(self, name: str, value) -> None:
        """Apply a live-tunable parameter (the schema's ``read_only=False`` ones)."""
        if name == "checkpoint_interval":
            self.protocol.checkpoint_interval = value
            self.get_logger().info(f"checkpoint_interval is now {value}")

    def load_tables(self, robot: int):
        """Mode play: the learner saved in ``tables_dir`` (else ``output_dir``), or refuse (exit 2)."""
        directory = self.values["tables_dir"] or self.values["output_dir"]
        if not directory:
            raise ParameterError("tables_dir", "mode play needs the trained tables: set tables_dir (or output_dir) "
                                               "to the directory with robot_<index>_tables.npz")
        path = learner_table_path(directory, robot)
        if not Path(path).is_file():
            raise ParameterError("tables_dir", f"{path} does not exist (mode play loads the tables a training run "
                                               "saved there)")
        try:
            learner = load_learner(self.game, path)
        except ValueError as exc:
            raise ParameterError("tables_dir", str(exc)) from None
        if learner.robot != robot:
            raise ParameterError("tables_dir", f"{path} holds robot {learner.robot}'s tables, not robot {robot}'s")
        self.get_logger().info(f"mode play: tables of {learner.stats.trials} trials loaded from {path}")
        return learner

    def on_learning_over(self, last_trial: int) -> None:
        """Save the learned tables and publish the final policy: the first deployment episode comes."""
        if not self.play_mode:
            self.save_tables(final=True)
        # Tagged with the last trial this learner reported: the one the coordinator halted after.
        self.policy_pub.publish(encode_policy(last_trial, self.robot, self.learner.policy_table()))

    def resume_from_checkpoint(self) -> None:
        """Restore the tables saved in ``output_dir`` (``resume: true``)."""
        path = self.checkpoint_path
        if not Path(path).is_file():
            self.get_logger().info(f"resume: no checkpoint at {path}, starting from scratch")
            return
        try:
            meta = restore_learner(self.learner, path)
        except ValueError as exc:
            raise ParameterError("resume", f"checkpoint {exc}") from None
        saved_game = meta.get("node", {}).get("game")
        if saved_game is not None and saved_game != json.loads(json.dumps(game_signature(self.values))):
            raise ParameterError("resume", f"checkpoint {path} was saved for another game ({saved_game})")
        self.resumed_from = meta
        learner = self.learner
        self.get_logger().info(f"resumed from {path}: {learner.stats.trials} trials, {learner.stats.iterations} "
                               f"iterations, {learner.num_solved} solved states")
        # The other learners went on while this one was down: its labels are out of date.
        if isinstance(learner, LabeledAdaptivePlayQLearner) and learner.num_solved:
            learner.forget_labels()
            self.get_logger().info("solved labels dropped: the other robots learned on meanwhile")

    # ----------------------------------------------------------------------------------
    # Transport: heartbeats, hello, the lock step, the halt
    # ----------------------------------------------------------------------------------
    def on_heartbeat(self, msg: Int64MultiArray) -> None:
        """Check heartbeats on this robot's topic for another learner claiming the same robot."""
        beat = accept_learner_heartbeat(self, msg, self.robot)
        if beat is not None and not self.done:
            self.guard(self.protocol.on_own_heartbeat, beat.instance, beat.started_ns)

    def on_partner_heartbeat(self, robot: int, msg: Int64MultiArray) -> None:
        beat = accept_learner_heartbeat(self, msg, robot)
        if beat is not None and not self.done and self.protocol.on_partner_heartbeat(robot, beat.instance):
            self.publish_solved_flag()

    def send_hello(self) -> None:
        """Say "ready" (a trial-0 report) until the first observation arrives."""
        if self.protocol.started:
            self.hello_timer.cancel()
            return
        matched = (self.report_pub.get_subscription_count() >= 1 and self.step_sub.get_publisher_count() >= 1
                   and self.action_pub.get_subscription_count() >= 1)
        hello = None if self.done else self.protocol.hello(matched, time.monotonic())
        if hello is not None:
            self.report_pub.publish(encode_report(hello, self.instance))

    def on_trial_start(self, msg: Int64MultiArray) -> None:
        command = self.decoded(decode_trial_start, self.game, msg)
        if command is not None and not self.done:
            trial, start_state, kind = command
            self.send(self.protocol.on_trial_start(trial, start_state, kind))

    def on_step(self, msg: Float64MultiArray) -> None:
        if self.protocol.halted or self.done:
            return
        obs = self.decoded(decode_step, self.game, msg)
        if obs is not None:
            self.send(self.protocol.on_step(obs))

    def send(self, answer: Answer | None) -> None:
        """Publish the protocol's answer; after a report, the flag, policy and checkpoint due."""
        if answer is None:
            return
        reply = answer.reply
        if isinstance(reply, ActionReply):
            self.action_pub.publish(encode_action(reply))
            return
        self.report_pub.publish(encode_report(reply, self.instance))
        if answer.repeated:
            return
        self.publish_solved_flag()
        if answer.publish_policy:
            self.policy_pub.publish(encode_policy(reply.trial, self.robot, self.learner.policy_table()))
        if answer.save_tables:
            self.save_tables()

    def publish_solved_flag(self) -> None:
        flag = self.learner.start_state_solved
        if flag != self.solved_flag:
            self.solved_pub.publish(Bool(data=flag))
            self.solved_flag = flag

    def on_halt(self, msg: String) -> None:
        if not self.protocol.on_halt(msg.data):
            return
        if not self.protocol.deploying:
            # No deployment episodes (deployment_episodes 0, or an interrupted run): the tables and
            # the final policy now; before a deployment they were saved and sent at its start.
            self.on_learning_over(self.protocol.last_reported_trial)
        self.publish_progress()
        # Stay until the coordinator has the final policy (reliable, acknowledged).
        self.policy_pub.wait_for_all_acked(Duration(seconds=FINAL_POLICY_ACK_S))
        self.done = True

    # ----------------------------------------------------------------------------------
    # Checkpoints, monitoring, shutdown
    # ----------------------------------------------------------------------------------
    def save_tables(self, final: bool = False) -> None:
        """Checkpoint the tables to ``output_dir`` (``final``: the tables learning ended with)."""
        if self.checkpoint_path is None:
            return
        meta = {"game": game_signature(self.values), "robot": self.robot, "instance": self.instance,
                "trial": self.protocol.current_trial or 0, "halted": final or self.protocol.halted}
        save_learner(self.learner, self.checkpoint_path, meta)
        self.protocol.dirty = False
        self.checkpoints += 1
        if final:
            self.get_logger().info(f"tables saved to {self.checkpoint_path}")

    def publish_heartbeat(self) -> None:
        stats = self.learner.stats
        self.heartbeat_pub.publish(encode_learner_heartbeat(LearnerHeartbeat(
            self.robot, self.instance, self.started_ns, stats.trials, stats.iterations)))

    def counters(self) -> dict:
        return dict(self.protocol.counters(), checkpoints=self.checkpoints, resumed=self.resumed_from is not None)

    def publish_progress(self) -> None:
        message = "halted" if self.protocol.halted else f"trial {self.learner.stats.trials + 1}"
        self.publish_status(self.progress_pub, f"liapq learner robot_{self.robot}", f"robot_{self.robot}", message)

    def on_shutdown(self) -> None:
        # SIGINT/SIGTERM (or any other end before the halt): keep what was learned.
        if not self.protocol.halted and not self.protocol.deploying and self.protocol.dirty:
            self.save_tables()
            if self.checkpoint_path is not None:
                exit_log(self, f"checkpoint saved to {self.checkpoint_path}")


def check_namespace(robot_index: int, namespace: str) -> None:
    """Refuse a robot_index that contradicts the namespace ``robot_<k>`` (a learner there controls k)."""
    match = re.fullmatch(r"/?robot_(\d+)/?", namespace)
    if robot_index >= 0 and match is not None and int(match.group(1)) != robot_index:
        raise ParameterError("robot_index", f"is {robot_index} but the learner runs in namespace {namespace}, "
                                            f"which is robot {match.group(1)}'s; each robot has one learner, "
                                            "in its own namespace robot_<index>")


def main(args=None) -> int:
    """Run a learner node (``ros2 run liapq_ros learner``)."""
    return run_node(lambda argv: LearnerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
