"""Robot j's side of the lock step: hello, commanded step 0s, answers, reports, halt."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Callable, Mapping

from ..core.errors import ParameterError
from ..core.game import GridGame
from ..core.protocol import NO_STATE, ActionReply, StepObservation, TrialKind, TrialReport
from .checks import (HALT_REASONS, MalformedMessage, compare_game_parameters, next_observation_problem,
                     start_observation_problem)
from .drops import Drops
from .world import Log, no_log

#: A learner listens this long for another learner of its robot before it says "ready".
CLAIM_PERIOD_S = 1.0
#: At most this many commanded or early step-0 messages are kept (injected ones included).
MAX_PENDING = 8


class LearnerPhase(enum.Enum):
    """Where a learner is in the protocol."""

    JOINING = "joining"                 # before its hello: checking the game, claiming its robot
    READY = "ready"                     # said hello; no observation taken yet
    IN_TRIAL = "in_trial"               # answered an observation of the open trial with an action
    BETWEEN_TRIALS = "between_trials"   # reported the last trial; the next one's step 0 awaited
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

    * Step 0 of a trial only for the trial after the last command read on
      ``/coordinator/trial_start`` and in the commanded start state; a step 0 before its
      command waits for it (bounded by :data:`MAX_PENDING`).
    * Every later step must be the next step of the open trial, start where the previous
      one ended, carry this robot's own action and be a possible outcome of the game.
    * A repeat of the last observation is answered with the cached reply; a different
      observation for the same step is dropped.

    * A trial's kind (``core.protocol.TrialKind``) is the command's, and every observation
      of the trial carries it. The first deployment trial (``PLAY``) ends learning: before
      its step 0 is answered, ``on_learning_over(last reported trial)`` runs (the node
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
        self.game_checked = False
        self.evaluation_interval = 0
        self.said_hello = False
        self.started = False                       # took an observation
        self.halted = False
        self.current_trial: int | None = None      # trial of the last step 0 taken
        self.last_reported_trial = 0               # trial of the last report sent
        self.trial_open = False
        self.last_obs: StepObservation | None = None
        self.last_reply: ActionReply | TrialReport | None = None
        self.last_action = -1
        self.last_in_solved = False
        self.commanded: dict[int, tuple[int, TrialKind]] = {}       # trial -> (start state, kind)
        self.entries: dict[int, int] = {}                           # joint state -> entries in this trial
        self.on_learning_over = on_learning_over
        self.deploying = False
        self.last_command: int | None = None                       # the last trial commanded
        self.early: dict[tuple[int, int, TrialKind], StepObservation] = {}   # step 0 before its command
        self.partner_instances: dict[int, int] = {}
        self.dirty = False                          # learned since the last checkpoint
        self.resent = 0
        self.aborted_trials = 0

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
    def on_game_parameters(self, text: str) -> None:
        """Check the coordinator's game once and take its evaluation interval."""
        try:
            theirs = compare_game_parameters(self.values, text, f"/robot_{self.robot}/learner", "/coordinator")
        except MalformedMessage:
            self.drops.drop_malformed("game parameters")
            return
        except ParameterError:
            if self.game_checked:
                self.drops.drop_out_of_protocol("another game")
                return
            raise
        if self.game_checked:
            return
        mode = self.values.get("mode", "train")
        if theirs.get("mode", "train") != mode:
            raise ParameterError("mode", f"/robot_{self.robot}/learner has {mode!r} but /coordinator has "
                                         f"{theirs.get('mode', 'train')!r}; every node must run the same mode")
        interval = theirs.get("evaluation_interval", 0)
        if not isinstance(interval, int) or isinstance(interval, bool) or interval < 0:
            self.drops.drop_malformed("evaluation_interval")
            return
        self.evaluation_interval = interval
        self.game_checked = True

    def on_own_heartbeat(self, instance: int, started_ns: int) -> None:
        """Refuse to run (:class:`ParameterError`) if an earlier learner heartbeats for this robot."""
        if instance == self.instance or self.halted:
            return
        # Two live learners for one robot: the one that started later gives way.
        if (started_ns, instance) < (self.started_ns, self.instance):
            earlier = (self.started_ns - started_ns) / 1e9
            raise ParameterError("robot_index", f"robot {self.robot} is already controlled by another learner "
                                                f"(instance {instance}, started {earlier:.1f} s earlier); every "
                                                "learner must control a different robot")

    def on_partner_heartbeat(self, robot: int, instance: int) -> int | None:
        """Follow another robot's learner; return how many labels were dropped if it restarted."""
        known = self.partner_instances.get(robot)
        self.partner_instances[robot] = instance
        if known is None or known == instance or self.halted or not hasattr(self.learner, "forget_labels"):
            return None
        # A new process took over (from its checkpoint, or from scratch): the joint behaviour
        # the labels were decided against is gone.
        dropped = self.learner.forget_labels()
        self.log("warning", f"robot {robot}'s learner restarted: {dropped} solved labels dropped")
        return dropped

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
            config = learner.config
            self.log("info", f"robot {self.robot}: {config.algorithm}, seed {config.seed}, {self.game.width} x "
                             f"{self.game.height}, {self.game.num_robots} robots: ready")
        return TrialReport(trial=0, robot=self.robot, steps=0, iterations=learner.stats.iterations,
                           start_state_solved=learner.start_state_solved, proposal=NO_STATE, proposal_updates=0,
                           solved_states=learner.num_solved, known_states=len(learner.records))

    # ----------------------------------------------------------------------------------
    # The lock step
    # ----------------------------------------------------------------------------------
    def on_trial_start(self, trial: int, start_state: int, kind: TrialKind = TrialKind.LEARN) -> Answer | None:
        """Take the coordinator's command for ``trial`` of ``kind``: its step 0 will be accepted."""
        # The coordinator numbers trials one after the other (an aborted trial's successor
        # too), and this learner reads every command: anything else is not the coordinator's.
        # A learner that has seen no command yet (a restart) joins at any number.
        if (self.current_trial is not None and trial <= self.current_trial) or (
                self.last_command is not None and trial != self.last_command + 1):
            self.drops.drop_out_of_protocol("not the next trial command")
            return None
        self.last_command = trial
        self.commanded[trial] = (start_state, TrialKind(kind))
        while len(self.commanded) > MAX_PENDING:
            del self.commanded[max(self.commanded)]
            self.drops.drop_out_of_protocol("too many commands")
        obs = self.early.pop((trial, start_state, TrialKind(kind)), None)
        if obs is not None and not self.halted:
            return self._take_start(obs)
        return None

    def on_step(self, obs: StepObservation) -> Answer | None:
        """Answer an observation of the world, or drop it."""
        if self.halted or not self.game_checked or not self.said_hello:
            return None     # not in the run yet: the coordinator learns of this learner by its hello
        last = self.last_obs
        if last is not None and obs.trial == last.trial and obs.step == last.step:
            if obs == last:
                # The world did not get our answer (start-up race, restart): say it again.
                self.resent += 1
                return Answer(self.last_reply, repeated=True)
            self.drops.drop_out_of_protocol("another observation for the same step")
            return None
        if obs.step == 0:
            if (start_observation_problem(self.game, obs) is not None
                    or (self.current_trial is not None and obs.trial <= self.current_trial)):
                self.drops.drop_out_of_protocol("not a new trial's step 0")
                return None
            return self._take_start(obs)
        entries = self.entries.get(obs.next_state, 0) + 1
        if not self.trial_open or next_observation_problem(
                self.game, self.max_trial_steps, obs, last, self.robot, self.last_action,
                self.last_in_solved, entries) is not None:
            self.drops.drop_out_of_protocol("does not continue the lock step")
            return None
        self.entries[obs.next_state] = entries
        return self._answer(obs)

    def on_halt(self, reason: str) -> bool:
        """Take the coordinator's halt; True the first time (the learner then saves and ends)."""
        if reason not in HALT_REASONS:
            self.drops.drop_malformed("unknown halt reason")
            return False
        if self.halted:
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

    def _take_start(self, obs: StepObservation) -> Answer | None:
        if self.commanded.get(obs.trial) != (obs.state, obs.kind):
            # Another start than commanded: a fake step 0, or a fake command that the real
            # one will replace. Keep it until a command for it comes (bounded).
            self.early[(obs.trial, obs.state, TrialKind(obs.kind))] = obs
            while len(self.early) > MAX_PENDING:
                del self.early[max(self.early)]
                self.drops.drop_out_of_protocol("too many early step 0s")
            return None
        if self.trial_open:
            # The trial in progress was aborted (a peer restarted): what was learned in it
            # stays learned, it is neither labeled nor reported.
            self.aborted_trials += 1
            self.log("info", f"trial {self.current_trial} aborted; trial {obs.trial} starts")
        self.current_trial = obs.trial
        for trial in [t for t in self.commanded if t <= obs.trial]:
            del self.commanded[trial]
        for key in [k for k in self.early if k[0] <= obs.trial]:
            del self.early[key]
            self.drops.drop_out_of_protocol("an early step 0 of a past trial")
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
