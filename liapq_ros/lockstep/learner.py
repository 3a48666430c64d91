"""Robot j's side of the lock step: hello, each trial's start from its command, answers, reports, halt."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from ..core.errors import ParameterError
from ..core.game import GridGame
from ..core.protocol import NO_STATE, ActionReply, StepObservation, TrialKind, TrialReport
from .checks import (HALT_REASONS, MalformedMessage, PossibleOutcomes, compare_game_parameters,
                     next_observation_problem, parse_game_parameters, start_observation)
from .drops import Drops
from .membership import NOT_TAKEN_AFTER_S, RunMembership, TrialCommand, drop_foreign, run_of
from .world import Log, no_log

#: A learner listens this long for another learner of its robot before it says "ready".
CLAIM_PERIOD_S = 1.0
#: At most this many commands heard before the game parameters are kept (injected ones included).
MAX_PENDING = 8


class LearnerPhase(enum.Enum):
    """Where a learner is in the protocol."""

    JOINING = "joining"                 # before its hello: checking the game, claiming its robot
    READY = "ready"                     # said hello; no observation taken yet
    IN_TRIAL = "in_trial"               # answered an observation of the open trial with an action
    BETWEEN_TRIALS = "between_trials"   # reported the last trial; the next one's command awaited
    HALTED = "halted"


@dataclass(frozen=True)
class Answer:
    """What a learner sends for an observation, and what follows a report."""

    reply: ActionReply | TrialReport
    repeated: bool = False          # the cached reply to a repeated observation
    publish_policy: bool = False    # an evaluation checkpoint: publish the greedy policy
    save_tables: bool = False       # a checkpoint of the tables is due


class LearnerProtocol:
    """
    What robot j's learner accepts and answers (docs/reliability.md, "Bad messages").

    * The run is the coordinator's whose game it accepted (:class:`~.membership.RunMembership`);
      trial commands and the halt of another run, and observations of a world the trial's
      command did not name, are dropped as foreign.
    * A trial starts with its command on ``/coordinator/trial_start``, only for the trial
      after the last command read that names this learner: its step 0 is the command's
      start state (:func:`~.checks.start_observation`), answered at once with the first
      action (or, in the terminal state, the report); the world does not send step 0
      unless that action is overdue, and then it is a repeat. So a trial costs one
      round less than with a world-sent step 0 (docs/topics.md, "The lock step").
    * Every later step must come from the commanded world, be the next step of the open
      trial, start where the previous one ended, carry this robot's own action and be a
      possible outcome of the game.
    * A repeat of the last observation (step 0 included) is answered with the cached
      reply; a different observation for the same step, or a step 0 that is not the
      commanded start, is dropped.
    * The commands name every robot's learner process: a new one for another robot (the
      coordinator took a restarted learner) makes this learner drop its solved labels, the
      joint behaviour they were decided against is gone. A command that names another
      learner for this robot makes this one give way (:class:`ParameterError`) if it had
      taken part in the run, or if the coordinator has not taken it
      :data:`~.membership.NOT_TAKEN_AFTER_S` after its hello.

    * A trial's kind (``core.protocol.TrialKind``) is the command's, and every observation
      of the trial carries it. The first deployment trial (``PLAY``) ends learning: before
      its command is answered, ``on_learning_over(last reported trial)`` runs (the node
      saves the tables and publishes the final policy) and the learner switches to its
      deployment stream (``core.deployment``).

    ``learner`` is a core learner (``handle``, ``stats``, ``start_state_solved``, ...): a
    learner that acts without learning fits the same place.
    """

    def __init__(self, game: GridGame, learner, values: Mapping[str, Any], instance: int, started_ns: int,
                 started_at: float, drops: Drops | None = None, log: Log = no_log,
                 on_learning_over: Callable[[int], None] | None = None):
        self.game = game
        self.learner = learner
        self.robot = learner.robot
        self.values = values
        self.max_trial_steps = values["max_trial_steps"]
        self.checkpoint_interval = values["checkpoint_interval"]
        self.instance = instance
        self.started_ns = started_ns
        self.started_at = started_at
        self.drops = drops if drops is not None else Drops()
        self.log = log
        self.membership = RunMembership(self.drops, log)
        self.unbound: list = []                     # commands and a halt heard before the game (replayed)
        self.game_checked = False
        self.evaluation_interval = 0
        self.said_hello = False
        self.hello_at: float | None = None
        self.started = False                       # took an observation
        self.halted = False
        self.current_trial: int | None = None      # trial of the last command taken
        self.trial_world = 0                       # the world process of the open trial
        self.last_reported_trial = 0               # trial of the last report sent
        self.trial_open = False
        self.last_obs: StepObservation | None = None
        self.last_reply: ActionReply | TrialReport | None = None
        self.last_action = -1
        self.last_in_solved = False
        self.outcomes = PossibleOutcomes(game)      # the observation checks' memory
        self.entries: dict[int, int] = {}                           # joint state -> entries in this trial
        self.on_learning_over = on_learning_over
        self.deploying = False
        self.last_command: int | None = None                       # the last trial commanded
        self.partner_instances: dict[int, int] = {}                # robot -> learner process (commands)
        self.dirty = False                          # learned since the last checkpoint
        self.resent = 0
        self.aborted_trials = 0

    @property
    def run(self) -> int | None:
        """Return the run this learner belongs to (None before it accepted a coordinator's game)."""
        return self.membership.run

    @property
    def phase(self) -> LearnerPhase:
        """Return the learner's phase."""
        if self.halted:
            return LearnerPhase.HALTED
        if not self.said_hello:
            return LearnerPhase.JOINING
        if not self.started:
            return LearnerPhase.READY
        return LearnerPhase.IN_TRIAL if self.trial_open else LearnerPhase.BETWEEN_TRIALS

    # ----------------------------------------------------------------------------------
    # Joining: the game, the robot, the hello
    # ----------------------------------------------------------------------------------
    def on_game_parameters(self, text: str, now: float = 0.0) -> Answer | None:
        """Check a coordinator's game, belong to its run and take its evaluation interval."""
        try:
            theirs = parse_game_parameters(text)
            run = run_of(theirs)
        except MalformedMessage:
            self.drops.drop_malformed("game parameters")
            return None
        if self.membership.follow(run) != "new":
            return None
        theirs = compare_game_parameters(self.values, text, f"/robot_{self.robot}/learner", "/coordinator")
        mode = self.values.get("mode", "train")
        if theirs.get("mode", "train") != mode:
            raise ParameterError("mode", f"/robot_{self.robot}/learner has {mode!r} but /coordinator has "
                                         f"{theirs.get('mode', 'train')!r}; every node must run the same mode")
        interval = theirs.get("evaluation_interval", 0)
        if not isinstance(interval, int) or isinstance(interval, bool) or interval < 0:
            self.drops.drop_malformed("evaluation_interval")
            return None
        self.membership.bind(run)
        self.evaluation_interval = interval
        self.game_checked = True
        answer = None
        unbound, self.unbound = self.unbound, []
        for kind, message in unbound:           # what came before the game: now it can be told
            if kind == "halt":
                self.on_halt(*message)
            else:
                answer = self.on_trial_start(message, now) or answer
        return answer

    def on_own_heartbeat(self, instance: int, started_ns: int, run: int = 0) -> None:
        """Refuse to run (:class:`ParameterError`) if an earlier learner of this run heartbeats for this robot."""
        if instance == self.instance or self.halted:
            return
        if run and self.run is not None and run != self.run:
            drop_foreign(self.drops, self.log, f"learner instance {instance} of run {run}", "heartbeats", self.run)
            return
        # Two live learners for one robot: the one that started later gives way.
        if (started_ns, instance) < (self.started_ns, self.instance):
            earlier = (self.started_ns - started_ns) / 1e9
            raise ParameterError("robot_index", f"robot {self.robot} is already controlled by another learner "
                                                f"(instance {instance}, started {earlier:.1f} s earlier); every "
                                                "learner must control a different robot")

    def hello(self, matched: bool, now: float) -> TrialReport | None:
        """
        Return the "ready" report (trial 0), sent until the first observation is taken.

        Only once the game is checked, the claim period is over and the peers are
        ``matched`` (the report, step and action topics).
        """
        if self.started or not self.game_checked or self.halted or now - self.started_at < CLAIM_PERIOD_S \
                or not matched:
            return None
        learner = self.learner
        if not self.said_hello:
            self.said_hello = True
            self.hello_at = now
            config = learner.config
            self.log("info", f"robot {self.robot}: {config.algorithm}, seed {config.seed}, {self.game.width} x "
                             f"{self.game.height}, {self.game.num_robots} robots: ready")
        return TrialReport(trial=0, robot=self.robot, steps=0, iterations=learner.stats.iterations,
                           start_state_solved=learner.start_state_solved, proposal=NO_STATE, proposal_updates=0,
                           solved_states=learner.num_solved, known_states=len(learner.records))

    # ----------------------------------------------------------------------------------
    # The lock step
    # ----------------------------------------------------------------------------------
    def on_trial_start(self, command: TrialCommand, now: float = 0.0) -> Answer | None:
        """Take the coordinator's command, if it names this learner: its step 0, answered (the first action)."""
        ours = self.membership.ours(command.run, "trial commands")
        if ours is None:
            self.unbound = self.unbound[-MAX_PENDING:] + [("command", command)]
            return None
        if not ours:
            return None
        taken = command.learners[self.robot] if self.robot < len(command.learners) else 0
        if taken != self.instance:
            self._not_taken(command, taken, now)
            return None
        # The coordinator numbers trials one after the other (an aborted trial's successor
        # too), and this learner reads every command: anything else is not the coordinator's.
        # A learner that has seen no command yet (a restart) joins at any number.
        trial = command.trial
        if (self.current_trial is not None and trial <= self.current_trial) or (
                self.last_command is not None and trial != self.last_command + 1):
            self.drops.drop_out_of_protocol("not the next trial command")
            return None
        self.membership.joined = True
        self._follow_partners(command.learners)
        self.last_command = trial
        if self.halted or not self.said_hello:
            return None     # (a command names only a learner whose hello the coordinator heard)
        return self._take_start(start_observation(self.game, trial, command.start_state, command.kind),
                                command.world)

    def _not_taken(self, command: TrialCommand, taken: int, now: float) -> None:
        """Give way (:class:`ParameterError`) to the learner a command takes for this robot, if this one is out."""
        if self.halted:
            return
        if self.membership.joined:
            raise ParameterError("robot_index", f"the coordinator took another learner (instance {taken}) for "
                                                f"robot {self.robot} from trial {command.trial}; this one "
                                                f"(instance {self.instance}) leaves the run")
        if self.hello_at is not None and now - self.hello_at > NOT_TAKEN_AFTER_S:
            raise ParameterError("robot_index", f"robot {self.robot} is controlled by another learner (instance "
                                                f"{taken}), which the coordinator took; every learner must "
                                                "control a different robot")

    def _follow_partners(self, learners: tuple[int, ...]) -> None:
        """Drop the solved labels when the command names a new process for another robot (a restart)."""
        for robot, instance in enumerate(learners):
            if robot == self.robot:
                continue
            known = self.partner_instances.get(robot)
            self.partner_instances[robot] = instance
            if known is None or known == instance or self.halted or not hasattr(self.learner, "forget_labels"):
                continue
            # A new process took over (from its checkpoint, or from scratch): the joint behaviour
            # the labels were decided against is gone.
            dropped = self.learner.forget_labels()
            self.log("warning", f"robot {robot}'s learner restarted (the coordinator took instance {instance}): "
                                f"{dropped} solved labels dropped")

    def on_step(self, obs: StepObservation, world: int = 0) -> Answer | None:
        """Answer an observation of world process ``world``, or drop it."""
        if self.halted or not self.game_checked or not self.said_hello:
            return None     # not in the run yet: the coordinator learns of this learner by its hello
        last = self.last_obs
        if last is not None and obs.trial == last.trial and obs.step == last.step and world == self.trial_world:
            if obs == last:
                # The world did not get our answer (start-up race, restart): say it again.
                self.resent += 1
                return Answer(self.last_reply, repeated=True)
            self.drops.drop_out_of_protocol("another observation for the same step")
            return None
        if world != self.trial_world:
            drop_foreign(self.drops, self.log, f"world instance {world}", "observations", self.run)
            return None
        if obs.step == 0:
            self.drops.drop_out_of_protocol("a step 0 that is not the commanded start")
            return None
        entries = self.entries.get(obs.next_state, 0) + 1
        if not self.trial_open or next_observation_problem(
                self.game, self.max_trial_steps, obs, last, self.robot, self.last_action,
                self.last_in_solved, entries, self.outcomes) is not None:
            self.drops.drop_out_of_protocol("does not continue the lock step")
            return None
        self.entries[obs.next_state] = entries
        return self._answer(obs)

    def on_halt(self, reason: str, run: int) -> bool:
        """Take the coordinator's halt; True the first time (the learner then saves and ends)."""
        if reason not in HALT_REASONS:
            self.drops.drop_malformed("unknown halt reason")
            return False
        ours = self.membership.ours(run, "a halt")
        if ours is None:
            self.unbound.append(("halt", (reason, run)))
            return False
        if not ours or self.halted:
            return False
        self.halted = True
        stats = self.learner.stats
        self.log("info", f"halt ({reason}) after {stats.trials} trials, {stats.iterations} iterations")
        return True

    def counters(self) -> dict:
        """Return the learner's numbers for the progress topic and the exit log."""
        learner = self.learner
        stats = learner.stats
        return {
            "trials": stats.trials, "iterations": stats.iterations, "solved_states": learner.num_solved,
            "known_states": len(learner.records), "start_state_solved": learner.start_state_solved,
            "start_state_value": float(learner.expected_utilities(self.game.start_state).max()),
            **self.drops.counters(), "resent": self.resent, "aborted_trials": self.aborted_trials,
        }

    def _take_start(self, obs: StepObservation, world: int) -> Answer:
        if self.trial_open:
            # The trial in progress was aborted (a peer restarted): what was learned in it
            # stays learned, it is neither labeled nor reported.
            self.aborted_trials += 1
            self.log("info", f"trial {self.current_trial} aborted; trial {obs.trial} starts")
        self.current_trial = obs.trial
        self.trial_world = world
        self.entries = {obs.state: 1}
        if obs.kind == TrialKind.PLAY and not self.deploying:
            self.deploying = True
            if self.on_learning_over is not None:
                self.on_learning_over(self.last_reported_trial)
            self.learner.begin_deployment(self.values["seed"])
        return self._answer(obs)

    def _answer(self, obs: StepObservation) -> Answer:
        self.started = True
        reply = self.learner.handle(obs)
        self.dirty = True
        self.last_obs, self.last_reply = obs, reply
        if isinstance(reply, ActionReply):
            self.trial_open = True
            self.last_action, self.last_in_solved = reply.action, reply.in_solved_state
            return Answer(reply)
        self.trial_open = False
        if self.deploying:      # a deployment episode: nothing learned, nothing to save
            return Answer(reply)
        self.last_reported_trial = reply.trial
        return Answer(reply,
                      publish_policy=bool(self.evaluation_interval) and reply.trial % self.evaluation_interval == 0,
                      save_tables=bool(self.checkpoint_interval)
                      and self.learner.stats.trials % self.checkpoint_interval == 0)
