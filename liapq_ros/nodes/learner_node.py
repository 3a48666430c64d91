"""
The learner node: one per robot, running IAPQ, LIAPQ or APQ on what the world publishes.

    ros2 run liapq_ros learner --ros-args -r __ns:=/robot_0 --params-file game.yaml --params-file robot_0.yaml

It answers every ``/world/step`` observation with its action on ``/robot_<j>/action`` (or,
at the end of a trial, with its report on ``/robot_<j>/trial_report``), publishes its
"start state solved" flag (latched), its progress, its heartbeat, and its greedy policy at
evaluation checkpoints and at halt. With ``output_dir`` set it saves its tables there every
``checkpoint_interval`` trials, at halt and on SIGINT/SIGTERM (atomically); with
``resume`` it starts from that file.

It learns only from observations that continue the lock step (docs/reliability.md): a
new trial's step 0 must be one the coordinator commanded, every later step must start
where the previous one ended, carry this robot's own action and be a possible outcome of
the game. Anything else is dropped and counted.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from rclpy.duration import Duration
from std_msgs.msg import Bool, Float64MultiArray, Int64MultiArray, String

from ..core.errors import ParameterError
from ..core.learner import LabeledAdaptivePlayQLearner, make_learner
from ..core.parameters import (LEARNER, game_from_parameters, game_signature, learner_config_from_parameters,
                               robot_index_of)
from ..core.protocol import NO_STATE, ActionReply, StepObservation, TrialReport
from ..core.results import learner_table_path
from ..core.tables import remove_stale_temporaries, restore_learner, save_learner
from ..messages import (HALT_REASONS, LearnerHeartbeat, MalformedMessage, decode_step, decode_trial_start,
                        encode_action, encode_learner_heartbeat, encode_policy, encode_report, new_instance_id,
                        next_observation_problem, start_observation_problem)
from .parameters import compare_game_parameters, declare_from_schema
from .peers import accept_learner_heartbeat
from .runtime import EXIT_BAD_PARAMETER, EXIT_OK, GuardedNode, exit_log, refuse, run_node
from .topics import (GAME_TOPIC, HALT_TOPIC, HEARTBEAT_PERIOD_S, HEARTBEAT_QOS, LATCHED_QOS, LATCHED_SUB_QOS,
                     MONITOR_QOS, PROTOCOL_QOS, STEP_TOPIC, TRIAL_START_TOPIC, robot_topic)

PROGRESS_PERIOD_S = 1.0
HELLO_PERIOD_S = 0.5
#: A learner listens this long for another learner of its robot before it says "ready".
CLAIM_PERIOD_S = 1.0
#: At most this many commanded or early step-0 messages are kept (injected ones included).
MAX_PENDING = 8


class LearnerNode(GuardedNode):
    """Robot j's decentralized learner: it sees only the world's observations."""

    def __init__(self):
        super().__init__("learner")
        values = declare_from_schema(self, LEARNER, self.on_parameter_change)
        self.values = values
        self.robot = robot_index_of(values, self.get_namespace())
        check_namespace(values["robot_index"], self.get_namespace())
        self.game = game_from_parameters(values)
        config = learner_config_from_parameters(values, self.robot)
        self.learner = make_learner(self.game, config)
        self.max_trial_steps = values["max_trial_steps"]
        self.output_dir = values["output_dir"]
        self.checkpoint_interval = values["checkpoint_interval"]
        self.checkpoint_path = learner_table_path(self.output_dir, self.robot) if self.output_dir else None
        self.instance = new_instance_id()
        self.started_ns = time.time_ns()
        self.started_at = time.monotonic()
        self.done = False
        self.exit_code = EXIT_OK
        self.game_checked = False
        self.evaluation_interval = 0
        self.halted = False
        self.started = False
        self.said_hello = False
        self.resumed_from: dict | None = None
        if self.checkpoint_path is not None:
            remove_stale_temporaries(self.checkpoint_path)
            if values["resume"]:
                self.resume_from_checkpoint()
        # The lock step as this learner saw it.
        self.current_trial: int | None = None     # trial of the last step 0 taken
        self.last_reported_trial = 0              # trial of the last report sent
        self.trial_open = False
        self.last_obs: StepObservation | None = None
        self.last_key: tuple[int, int] | None = None
        self.last_reply: Int64MultiArray | None = None
        self.last_reply_topic = None
        self.last_action = -1
        self.last_in_solved = False
        self.commanded: dict[int, int] = {}                          # trial -> start state
        self.last_command: int | None = None                        # the last trial commanded
        self.early: dict[tuple[int, int], StepObservation] = {}     # step 0 before its command
        self.dirty = False
        self.dropped_malformed = 0
        self.dropped_out_of_protocol = 0
        self.resent = 0
        self.aborted_trials = 0
        self.checkpoints = 0
        self.solved_flag: bool | None = None

        j = self.robot
        self.action_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "action"), PROTOCOL_QOS)
        self.report_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "trial_report"), PROTOCOL_QOS)
        self.solved_pub = self.create_publisher(Bool, robot_topic(j, "start_state_solved"), LATCHED_QOS)
        self.policy_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "policy"), LATCHED_QOS)
        self.progress_pub = self.create_publisher(DiagnosticStatus, robot_topic(j, "progress"), MONITOR_QOS)
        self.heartbeat_pub = self.create_publisher(Int64MultiArray, robot_topic(j, "heartbeat"), HEARTBEAT_QOS)
        self.step_sub = self.create_subscription(Float64MultiArray, STEP_TOPIC, self.on_step, PROTOCOL_QOS)
        self.create_subscription(Int64MultiArray, TRIAL_START_TOPIC, self.on_trial_start, LATCHED_SUB_QOS)
        self.create_subscription(Int64MultiArray, robot_topic(j, "heartbeat"), self.on_heartbeat, HEARTBEAT_QOS)
        self.partner_instances: dict[int, int] = {}
        for k in range(self.game.num_robots):
            if k != j:
                self.create_subscription(Int64MultiArray, robot_topic(k, "heartbeat"),
                                         lambda msg, k=k: self.on_partner_heartbeat(k, msg), HEARTBEAT_QOS)
        self.create_subscription(String, HALT_TOPIC, self.on_halt, LATCHED_SUB_QOS)
        self.create_subscription(String, GAME_TOPIC, self.on_game_parameters, LATCHED_SUB_QOS)
        self.hello_timer = self.create_timer(HELLO_PERIOD_S, self.send_hello)
        self.create_timer(PROGRESS_PERIOD_S, self.publish_progress)
        self.create_timer(HEARTBEAT_PERIOD_S, self.publish_heartbeat)
        self.publish_heartbeat()
        self.publish_solved_flag()

    # ----------------------------------------------------------------------------------
    # Start-up: checkpoint, game, identity
    # ----------------------------------------------------------------------------------
    def resume_from_checkpoint(self) -> None:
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

    def on_parameter_change(self, name: str, value) -> None:
        """Apply a live-tunable parameter (the schema's ``read_only=False`` ones)."""
        if name == "checkpoint_interval":
            self.checkpoint_interval = value
            self.get_logger().info(f"checkpoint_interval is now {value}")

    def on_partner_heartbeat(self, robot: int, msg: Int64MultiArray) -> None:
        """Another robot's learner: when a new process takes over, this one's labels go."""
        beat = accept_learner_heartbeat(self, msg, robot)
        if beat is None:
            return
        known = self.partner_instances.get(robot)
        self.partner_instances[robot] = beat.instance
        if known is None or known == beat.instance or self.done:
            return
        # The other learner restarted (from its checkpoint, or from scratch): the joint
        # behaviour the labels were decided against is gone.
        learner = self.learner
        if isinstance(learner, LabeledAdaptivePlayQLearner):
            dropped = learner.forget_labels()
            self.get_logger().warning(f"robot {robot}'s learner restarted: {dropped} solved labels dropped")
            self.publish_solved_flag()

    def on_game_parameters(self, msg: String) -> None:
        try:
            compare_game_parameters(self.values, msg.data, f"/robot_{self.robot}/learner", "/coordinator")
            interval = json.loads(msg.data).get("evaluation_interval", 0)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        except ParameterError as exc:
            if self.game_checked:
                self.dropped_out_of_protocol += 1
            else:
                refuse(self, exc)
            return
        if self.game_checked:
            return
        if not isinstance(interval, int) or isinstance(interval, bool) or interval < 0:
            self.dropped_malformed += 1
            return
        self.evaluation_interval = interval
        self.game_checked = True

    def on_heartbeat(self, msg: Int64MultiArray) -> None:
        """Check heartbeats on this robot's topic for another learner claiming the same robot."""
        beat = accept_learner_heartbeat(self, msg, self.robot)
        if beat is None:
            return
        if beat.instance == self.instance or self.done:
            return
        # Two live learners for one robot: the one that started later gives way.
        if (beat.started_ns, beat.instance) < (self.started_ns, self.instance):
            earlier = (self.started_ns - beat.started_ns) / 1e9
            refuse(self, ParameterError(
                "robot_index", f"robot {self.robot} is already controlled by another learner (instance "
                               f"{beat.instance}, started {earlier:.1f} s earlier); every learner must control "
                               "a different robot"))

    def send_hello(self) -> None:
        """Say "ready" (a trial-0 report) until the first observation arrives."""
        if self.started:
            self.hello_timer.cancel()
            return
        if (not self.game_checked or self.done or time.monotonic() - self.started_at < CLAIM_PERIOD_S
                or self.report_pub.get_subscription_count() < 1
                or self.step_sub.get_publisher_count() < 1 or self.action_pub.get_subscription_count() < 1):
            return
        learner = self.learner
        if not self.said_hello:
            self.said_hello = True
            config = learner.config
            self.get_logger().info(f"robot {self.robot}: {config.algorithm}, seed {config.seed}, "
                                   f"{self.game.width} x {self.game.height}, {self.game.num_robots} robots: ready")
        hello = TrialReport(trial=0, robot=self.robot, steps=0, iterations=learner.stats.iterations,
                            start_state_solved=learner.start_state_solved, proposal=NO_STATE, proposal_updates=0,
                            solved_states=learner.num_solved, known_states=len(learner.records))
        self.report_pub.publish(encode_report(hello, self.instance))

    # ----------------------------------------------------------------------------------
    # The lock step
    # ----------------------------------------------------------------------------------
    def on_trial_start(self, msg: Int64MultiArray) -> None:
        """Return the coordinator's command for a trial: its step 0 will be accepted."""
        try:
            trial, start_state = decode_trial_start(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        # The coordinator numbers trials one after the other (an aborted trial's successor
        # too), and this learner reads every command: anything else is not the coordinator's.
        # A learner that has seen no command yet (a restart) joins at any number.
        if (self.current_trial is not None and trial <= self.current_trial) or (
                self.last_command is not None and trial != self.last_command + 1):
            self.dropped_out_of_protocol += 1
            return
        self.last_command = trial
        self.commanded[trial] = start_state
        while len(self.commanded) > MAX_PENDING:
            del self.commanded[max(self.commanded)]
            self.dropped_out_of_protocol += 1
        obs = self.early.pop((trial, start_state), None)
        if obs is not None and not self.halted and not self.done:
            self.take_start(obs)

    def on_step(self, msg: Float64MultiArray) -> None:
        if self.halted or self.done:
            return
        try:
            obs = decode_step(self.game, msg)
        except MalformedMessage:
            self.dropped_malformed += 1
            return
        if not self.game_checked or not self.said_hello:
            return      # not in the run yet: the coordinator learns of this learner by its hello
        key = (obs.trial, obs.step)
        if key == self.last_key:
            if obs == self.last_obs:
                # The world did not get our answer (start-up race, restart): say it again.
                self.last_reply_topic.publish(self.last_reply)
                self.resent += 1
            else:
                self.dropped_out_of_protocol += 1       # a different observation for the same step
            return
        if obs.step == 0:
            if (start_observation_problem(self.game, obs) is not None
                    or (self.current_trial is not None and obs.trial <= self.current_trial)):
                self.dropped_out_of_protocol += 1
                return
            self.take_start(obs)
            return
        if not self.trial_open or next_observation_problem(
                self.game, self.max_trial_steps, obs, self.last_obs, self.robot, self.last_action,
                self.last_in_solved) is not None:
            self.dropped_out_of_protocol += 1
            return
        self.answer(obs)

    def take_start(self, obs: StepObservation) -> None:
        """Step 0 of a trial: taken if the coordinator commanded that trial in that state."""
        if self.commanded.get(obs.trial) != obs.state:
            # Another start than commanded: a fake step 0, or a fake command that the real
            # one will replace. Keep it until a command for it comes (bounded).
            self.keep_early(obs)
            return
        if self.trial_open:
            # The trial in progress was aborted (a peer restarted): what was learned in it
            # stays learned, it is neither labeled nor reported.
            self.aborted_trials += 1
            self.get_logger().info(f"trial {self.current_trial} aborted; trial {obs.trial} starts")
        self.current_trial = obs.trial
        for trial in [t for t in self.commanded if t <= obs.trial]:
            del self.commanded[trial]
        for key in [k for k in self.early if k[0] <= obs.trial]:
            del self.early[key]
            self.dropped_out_of_protocol += 1
        self.answer(obs)

    def keep_early(self, obs: StepObservation) -> None:
        """Return a step 0 whose command has not come (yet): kept, the latest trials dropped first."""
        self.early[(obs.trial, obs.state)] = obs
        while len(self.early) > MAX_PENDING:
            del self.early[max(self.early)]
            self.dropped_out_of_protocol += 1

    def answer(self, obs: StepObservation) -> None:
        self.started = True
        reply = self.learner.handle(obs)
        self.dirty = True
        if isinstance(reply, ActionReply):
            self.trial_open = True
            self.last_action, self.last_in_solved = reply.action, reply.in_solved_state
            out, topic = encode_action(reply), self.action_pub
        else:
            self.trial_open = False
            out, topic = encode_report(reply, self.instance), self.report_pub
        topic.publish(out)
        self.last_key, self.last_obs, self.last_reply, self.last_reply_topic = (obs.trial, obs.step), obs, out, topic
        if isinstance(reply, TrialReport):
            self.last_reported_trial = reply.trial
            self.publish_solved_flag()
            if self.evaluation_interval and reply.trial % self.evaluation_interval == 0:
                self.policy_pub.publish(encode_policy(reply.trial, self.robot, self.learner.policy_table()))
            if self.checkpoint_interval and self.learner.stats.trials % self.checkpoint_interval == 0:
                self.save_tables()

    def publish_solved_flag(self) -> None:
        flag = self.learner.start_state_solved
        if flag != self.solved_flag:
            self.solved_pub.publish(Bool(data=flag))
            self.solved_flag = flag

    def on_halt(self, msg: String) -> None:
        if msg.data not in HALT_REASONS:
            self.dropped_malformed += 1
            return
        if self.halted:
            return
        self.halted = True
        self.get_logger().info(f"halt ({msg.data}) after {self.learner.stats.trials} trials, "
                               f"{self.learner.stats.iterations} iterations")
        self.save_tables()
        # Tagged with the last trial this learner reported: the one the coordinator halted after.
        self.policy_pub.publish(encode_policy(self.last_reported_trial, self.robot, self.learner.policy_table()))
        self.publish_progress()
        # Stay until the coordinator has the final policy (reliable, acknowledged).
        self.policy_pub.wait_for_all_acked(Duration(seconds=5.0))
        self.done = True

    # ----------------------------------------------------------------------------------
    # Checkpoints, monitoring, shutdown
    # ----------------------------------------------------------------------------------
    def save_tables(self) -> None:
        if self.checkpoint_path is None:
            return
        meta = {"game": game_signature(self.values), "robot": self.robot, "instance": self.instance,
                "trial": self.current_trial or 0, "halted": self.halted}
        save_learner(self.learner, self.checkpoint_path, meta)
        self.dirty = False
        self.checkpoints += 1
        if self.halted:
            self.get_logger().info(f"tables saved to {self.checkpoint_path}")

    def publish_heartbeat(self) -> None:
        stats = self.learner.stats
        self.heartbeat_pub.publish(encode_learner_heartbeat(LearnerHeartbeat(
            self.robot, self.instance, self.started_ns, stats.trials, stats.iterations)))

    def counters(self) -> dict:
        learner = self.learner
        stats = learner.stats
        return {
            "trials": stats.trials, "iterations": stats.iterations, "solved_states": learner.num_solved,
            "known_states": len(learner.records), "start_state_solved": learner.start_state_solved,
            "start_state_value": float(learner.expected_utilities(self.game.start_state).max()),
            "dropped_malformed": self.dropped_malformed, "dropped_out_of_protocol": self.dropped_out_of_protocol,
            "resent": self.resent, "aborted_trials": self.aborted_trials, "checkpoints": self.checkpoints,
            "resumed": self.resumed_from is not None,
        }

    def publish_progress(self) -> None:
        stats = self.learner.stats
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=f"liapq learner robot_{self.robot}",
                                  message="halted" if self.halted else f"trial {stats.trials + 1}",
                                  hardware_id=f"robot_{self.robot}",
                                  values=[KeyValue(key=k, value=str(v)) for k, v in self.counters().items()])
        self.progress_pub.publish(status)

    def shutdown_hook(self) -> None:
        # SIGINT/SIGTERM (or any other end before the halt): keep what was learned.
        if not self.halted and self.dirty:
            self.save_tables()
            if self.checkpoint_path is not None:
                exit_log(self, f"checkpoint saved to {self.checkpoint_path}")
        if self.exit_code != EXIT_BAD_PARAMETER:
            exit_log(self, "counters " + json.dumps(self.counters()))


def check_namespace(robot_index: int, namespace: str) -> None:
    """Return a learner in namespace ``robot_<k>`` controls robot k: a different robot_index is refused."""
    match = re.fullmatch(r"/?robot_(\d+)/?", namespace)
    if robot_index >= 0 and match is not None and int(match.group(1)) != robot_index:
        raise ParameterError("robot_index", f"is {robot_index} but the learner runs in namespace {namespace}, "
                                            f"which is robot {match.group(1)}'s; each robot has one learner, "
                                            "in its own namespace robot_<index>")


def main(args=None) -> int:
    return run_node(lambda argv: LearnerNode(), args)


if __name__ == "__main__":
    raise SystemExit(main())
