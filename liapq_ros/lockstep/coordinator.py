"""The coordinator's side of the lock step: trial 1, each trial's decision, aborts, deployment, the halt."""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

from ..core.deployment import play_summary, summarize_outcomes
from ..core.engine import optimum_if_feasible
from ..core.errors import ParameterError
from ..core.game import GridGame
from ..core.protocol import TrialKind, TrialOutcome, TrialReport
from ..core.referee import (HALT_INTERRUPTED, HALT_MAX_WALL_TIME, HALT_PEER_LOST, HALT_PLAYED, RunSummary,
                            TrialDecision, TrialReferee)
from .checks import MalformedMessage, parse_game_parameters
from .drops import Drops
from .membership import Roster, TrialCommand, drop_foreign, run_of
from .world import Log, no_log

#: At halt, wait this long for every learner's final policy before evaluating what came.
FINAL_POLICY_TIMEOUT_S = 30.0
#: The wall-time budget halts a run whose trial never ends this long after it ran out.
WALL_TIME_GRACE_S = 5.0


class CoordinatorPhase(enum.Enum):
    """Where the coordinator is in the protocol."""

    WAITING_FOR_PEERS = "waiting_for_peers"     # before trial 1: every learner's hello, the world
    IN_TRIAL = "in_trial"                       # collecting the reports of the trial in progress
    DECIDING_WHEN_BACK = "deciding_when_back"   # every report is in; a peer is missing
    EVALUATING = "evaluating"                   # an evaluation checkpoint waits for the learners' policies
    DEPLOYING = "deploying"                     # learning is over (or mode play): deployment episodes
    HALTING = "halting"                         # halted; waiting for the final policies
    DONE = "done"


@dataclass(frozen=True)
class StartTrial:
    """Publish the command of ``trial`` in ``start_state``, of ``kind``."""

    trial: int
    start_state: int
    kind: TrialKind = TrialKind.LEARN


@dataclass(frozen=True)
class Halt:
    """Publish the halt."""

    reason: str


@dataclass(frozen=True)
class Finish:
    """The run is over: write the results (a training run's summary, or mode play's), then end."""

    summary: RunSummary | None
    play: dict | None = None


class CoordinatorProtocol:
    """
    What the coordinator accepts, decides and commands.

    * The run is this coordinator's: ``run`` is its id, in the game parameters, every
      command and the halt. Heartbeats of another run, and reports, policies and trial
      outcomes of processes it did not take (:class:`~.membership.Roster`), are dropped as
      foreign. Another coordinator heard before trial 1 is refused (:class:`ParameterError`:
      one domain, one run); later it is foreign.
    * A report only from robot j on robot j's topic, from the learner process it took
      (``instance``), the first for the trial in progress; a hello only from a process that
      also heartbeats in this run (a report from an unknown process that heartbeats is its
      hello). A new process takes the place of a known one only once that one has gone.
    * With every report of a trial in and every peer alive: the referee decides (halt, an
      evaluation first, or the next trial); with a peer missing, the decision waits.
    * A peer that comes back as a new process aborts the trial in progress: the next trial
      number starts in the same start state.
    * No halt while a peer is missing (also not by the wall-time budget), unless it has
      been missing for ``peer_timeout`` seconds (> 0): then the halt ``peer_lost`` ends the
      run (no deployment) with the results so far.
    * When learning halts (not interrupted) and ``deployment_episodes`` > 0, the team is
      deployed first: that many ``PLAY`` trials from s0 (the learners save their tables and
      publish their final policies before the first), their outcomes from the world; the
      halt follows. In mode ``play`` the whole run is deployment episodes.

    Each event returns the list of outputs (:class:`StartTrial`, :class:`Halt`,
    :class:`Finish`) for the node to carry out. ``missing`` and ``all_present`` are the
    transport's view of the peers' liveliness (:meth:`on_presence`).
    """

    def __init__(self, game: GridGame, referee: TrialReferee, values: Mapping[str, Any], drops: Drops | None = None,
                 log: Log = no_log, run: int = 1):
        self.game = game
        self.referee = referee
        self.values = values
        self.drops = drops if drops is not None else Drops()
        self.log = log
        self.run = run
        self.roster = Roster(game.num_robots, run, self.drops, log)
        self.latest: dict[int, TrialReport] = {}        # robot -> its last report taken (status)
        self.trial = 0                                  # the trial in progress (0: not started)
        self.reports: dict[int, TrialReport] = {}
        self.pending_end = False
        self.last_reports: list[TrialReport] = []
        self.policies: dict[int, tuple[int, dict[int, int]]] = {}
        self.awaiting_policies_for: int | None = None
        self.next_decision: TrialDecision | None = None
        self.halt_reason: str | None = None
        self.halt_time = 0.0
        self.start_time: float | None = None
        self.wall_s = 0.0
        self.aborted_trials = 0
        self.missing: list[str] = []
        self.missing_since: dict[str, float] = {}       # peer -> when it went missing
        self.peer_timeout = float(values.get("peer_timeout", 0.0))
        self.all_present = False
        self.done = False
        self.final_policies_missing: list[int] = []
        self.play_mode = values.get("mode", "train") == "play"
        self.episodes_wanted = values.get("deployment_episodes", 0)
        self.deploying = False
        self.learning_halt: str | None = None          # why learning ended, once it has
        self.played: list[int] = []                    # deployment trials whose reports are all in
        self.outcomes: dict[int, TrialOutcome] = {}    # trial -> the world's outcome (deployment)

    @property
    def phase(self) -> CoordinatorPhase:
        """Return the coordinator's phase."""
        if self.done:
            return CoordinatorPhase.DONE
        if self.halt_reason is not None:
            return CoordinatorPhase.HALTING
        if self.trial == 0:
            return CoordinatorPhase.WAITING_FOR_PEERS
        if self.awaiting_policies_for is not None:
            return CoordinatorPhase.EVALUATING
        if self.pending_end:
            return CoordinatorPhase.DECIDING_WHEN_BACK
        return CoordinatorPhase.DEPLOYING if self.deploying else CoordinatorPhase.IN_TRIAL

    # ----------------------------------------------------------------------------------
    # Peers: presence (liveliness), identity (instance ids)
    # ----------------------------------------------------------------------------------
    def on_presence(self, missing: Sequence[str], all_present: bool, now: float) -> list:
        """Follow the peers' liveliness: ``missing`` were alive and are not any more."""
        self.roster.on_lost(missing)
        if self.halt_reason is None:    # after the halt the peers leave: that is no loss
            for name in missing:
                if name not in self.missing:
                    self.log("warning", f"{name} missing (liveliness lost); no halt while it is")
            for name in self.missing:
                if name not in missing:
                    self.log("info", f"{name} is back")
        if self.halt_reason is None:
            self.missing_since = {name: self.missing_since.get(name, now) for name in missing}
        self.missing, self.all_present = list(missing), all_present
        if self.pending_end and all_present:
            self.pending_end = False
            return self._end_of_trial(now)
        return []

    def on_game_parameters(self, text: str) -> None:
        """Hear ``/coordinator/game_parameters``: another coordinator's before trial 1 is refused."""
        try:
            run = run_of(parse_game_parameters(text))
        except MalformedMessage:
            self.drops.drop_malformed("game parameters")
            return
        if run == self.run:
            return
        if self.trial == 0 and not self.done:
            raise ParameterError("ROS_DOMAIN_ID", f"another coordinator (run {run}) is on this ROS domain; one "
                                                  "domain, one run: give each graph a domain of its own (liapq "
                                                  "launch takes a free one unless told to share)")
        drop_foreign(self.drops, self.log, f"the coordinator of run {run}", "game parameters", self.run)

    def on_learner_heartbeat(self, robot: int, instance: int, now: float, run: int | None = None) -> None:
        """Note that learner process ``instance`` of robot ``robot`` (in run ``run``) is alive."""
        self.roster.heard(f"robot_{robot}", instance, self.run if run is None else run, now)

    def on_world_heartbeat(self, instance: int, now: float, run: int | None = None) -> list:
        """Follow the world's process: the first is taken; a new one once the taken one has gone (a restart)."""
        roster = self.roster
        if not roster.heard("world", instance, self.run if run is None else run, now):
            return []
        known = roster.world
        if known == instance:
            return []
        if not roster.may_take("world", instance, now):
            roster.not_taken("world", instance)
            return []
        return self._take_world(instance)

    def _take_world(self, instance: int) -> list:
        if self.roster.take("world", instance) is None:
            return []
        self.log("warning", f"the world restarted (instance {instance})")
        return self._abort_trial("the world restarted", learner=False)

    @property
    def ready_robots(self) -> list[int]:
        """Return the robots whose learner process the coordinator has taken."""
        return [j for j in range(self.game.num_robots) if self.roster.learner(j) is not None]

    def command(self, start: StartTrial) -> TrialCommand:
        """Return the trial command of ``start``, naming the processes taken for it."""
        return self.roster.command(start.trial, start.start_state, start.kind)

    # ----------------------------------------------------------------------------------
    # Trials
    # ----------------------------------------------------------------------------------
    def on_report(self, robot: int, report: TrialReport, instance: int, now: float) -> list:
        """Take a report heard on robot ``robot``'s topic (trial 0: a hello)."""
        if report.robot != robot:
            self.drops.drop_out_of_protocol("another robot's report")
            return []
        if report.trial == 0:
            return self._on_hello(robot, instance, now)
        if instance != self.roster.learner(robot):
            # A learner process this coordinator has not heard say hello (its hello was
            # dropped, it came before the heartbeat): if it heartbeats it took over.
            if self.roster.learner(robot) is not None and self.roster.heartbeats(f"robot_{robot}", instance):
                self.drops.drop_out_of_protocol("a report before its hello")
                return self._on_hello(robot, instance, now)
            drop_foreign(self.drops, self.log, f"learner instance {instance} of robot {robot}", "reports",
                         self.run)
            return []
        if report.trial != self.trial or robot in self.reports or self.halt_reason is not None:
            self.drops.drop_out_of_protocol("not a report of the trial in progress")
            return []
        self.reports[robot] = report
        self.latest[robot] = report
        if len(self.reports) < self.game.num_robots:
            return []
        if self.all_present:
            return self._end_of_trial(now)
        self.pending_end = True
        self.log("info", f"trial {self.trial} is complete; deciding once {', '.join(self.missing)} is back")
        return []

    def on_policy(self, robot: int, trial: int, sender: int, table: dict[int, int], now: float,
                  instance: int | None = None) -> list:
        """Take learner process ``instance``'s greedy policy (an evaluation checkpoint's, or the final one)."""
        if sender != robot:
            self.drops.drop_out_of_protocol("another robot's policy")
            return []
        if instance is not None and instance != self.roster.learner(robot):
            drop_foreign(self.drops, self.log, f"learner instance {instance} of robot {robot}", "policies",
                         self.run)
            return []
        self.policies[robot] = (trial, table)
        outputs = []
        if self.awaiting_policies_for is not None:
            outputs += self._try_checkpoint()
        if self.halt_reason is not None:
            outputs += self._try_finish(now)
        return outputs

    def on_trial_outcome(self, outcome: TrialOutcome, now: float, world: int | None = None) -> list:
        """Take world process ``world``'s outcome of a trial (deployment episodes are counted from them)."""
        if world is not None and world != self.roster.world:
            drop_foreign(self.drops, self.log, f"world instance {world}", "trial outcomes", self.run)
            return []
        if outcome.kind != TrialKind.PLAY or not self.deploying:
            return []           # the learners' reports decide the other trials
        self.outcomes[outcome.trial] = outcome
        if self.halt_reason is not None:
            return self._try_finish(now)
        return []

    def on_timer(self, can_command: bool, now: float) -> list:
        """
        Start trial 1 when everyone is there, finish a halt, apply the wall-time budget.

        ``can_command``: the trial commands reach someone (a subscriber is matched).
        """
        if self.done:
            return []
        outputs = []
        if (self.trial == 0 and len(self.ready_robots) == self.game.num_robots and self.roster.world is not None
                and self.all_present and can_command):
            self.start_time = now
            if self.play_mode:
                self.deploying = True
                self.log("info", f"every learner is ready: {self.episodes_wanted} deployment episodes")
                outputs.append(self._start_trial(1, self.game.start_state, TrialKind.PLAY))
            else:
                self.log("info", "every learner is ready: trial 1")
                outputs.append(self._start_trial(1, self.game.start_state))
        if self.halt_reason is not None:
            outputs += self._try_finish(now)
        lost = [name for name, since in self.missing_since.items() if now - since >= self.peer_timeout]
        if self.halt_reason is None and self.peer_timeout > 0 and lost:
            self.log("error", f"{', '.join(lost)} missing for {self.peer_timeout:g} s (peer_timeout): the run ends "
                              "with what it has (halt peer_lost)")
            return outputs + self._begin_halt(HALT_PEER_LOST, now)
        budget = self.referee.budget
        if (self.halt_reason is None and not self.deploying and self.start_time is not None and budget.max_wall_time
                and not self.missing and now - self.start_time >= budget.max_wall_time + WALL_TIME_GRACE_S):
            # A trial that never ends cannot hold the wall-time budget hostage (but a missing
            # peer holds the halt: it may come back).
            outputs += self._begin_halt(HALT_MAX_WALL_TIME, now)
        return outputs

    def counters(self) -> dict:
        """Return the coordinator's numbers for the status topic and the exit log."""
        return {"trial": self.trial, "trials_done": self.referee.trials_recorded,
                "iterations": self.referee.iterations, "aborted_trials": self.aborted_trials,
                **self.drops.counters()}

    def _on_hello(self, robot: int, instance: int, now: float) -> list:
        peer = f"robot_{robot}"
        known = self.roster.learner(robot)
        if known == instance:
            return []
        if not self.roster.heartbeats(peer, instance):
            self.drops.drop_out_of_protocol("a hello without a heartbeat")  # its hello comes again
            return []
        if not self.roster.may_take(peer, instance, now):
            self.roster.not_taken(peer, instance)       # a duplicate: robot j's learner lives
            return []
        self.roster.take(peer, instance)
        if known is None:
            self.log("info", f"robot {robot} ready")
            return []
        self.log("warning", f"robot {robot}: a new learner process (instance {instance}) took over")
        return self._abort_trial(f"robot {robot}'s learner restarted", learner=True)

    def _abort_trial(self, reason: str, learner: bool) -> list:
        if self.trial == 0 or self.halt_reason is not None:
            return []
        if len(self.reports) == self.game.num_robots:
            return []       # complete: decided as usual once every peer is present
        if self.awaiting_policies_for is not None:
            if not learner:
                return []   # no trial in progress; the learners still send their policies
            # Between a finished trial and its evaluation: the restarted learner will not send
            # that trial's policy, so this evaluation is skipped.
            self.log("warning", f"evaluation after trial {self.awaiting_policies_for} skipped ({reason})")
            decision = self.next_decision
            self.awaiting_policies_for = self.next_decision = None
            return [self._start_trial(decision.next_trial, decision.start_state, decision.kind)]
        self.aborted_trials += 1
        self.reports = {}
        self.pending_end = False
        if self.deploying:      # a deployment episode starts again (the next number), from s0
            self.log("warning", f"deployment trial {self.trial} aborted ({reason}); trial {self.trial + 1} starts")
            return [self._start_trial(self.trial + 1, self.game.start_state, TrialKind.PLAY)]
        self.log("warning", f"trial {self.trial} aborted ({reason}); trial {self.trial + 1} starts in state "
                            f"{self.referee.next_start}")
        return [self._start_trial(self.trial + 1, self.referee.next_start, self.referee.commanded_kind)]

    def _end_of_trial(self, now: float) -> list:
        reports = [self.reports[j] for j in range(self.game.num_robots)]
        self.reports = {}
        if self.deploying:
            self.played.append(self.trial)
            if len(self.played) < self.episodes_wanted:
                return [self._start_trial(self.trial + 1, self.game.start_state, TrialKind.PLAY)]
            return self._begin_halt(self.learning_halt or HALT_PLAYED, now)
        self.last_reports = reports
        decision = self.referee.decide(reports, now - self.start_time)
        finished = decision.next_trial - 1
        if decision.halt_reason is not None:
            if self.episodes_wanted and decision.halt_reason != HALT_INTERRUPTED:
                # As in the in-process engine: the learned team is deployed before the halt.
                self.learning_halt = decision.halt_reason
                self.wall_s = now - self.start_time
                self.deploying = True
                self.log("info", f"learning over ({decision.halt_reason}) after {self.referee.trials_recorded} "
                                 f"trials, {self.referee.iterations} iterations: {self.episodes_wanted} "
                                 "deployment episodes")
                return [self._start_trial(decision.next_trial, self.game.start_state, TrialKind.PLAY)]
            return self._begin_halt(decision.halt_reason, now)
        if self.referee.wants_evaluation(finished):
            # As in the in-process engine: evaluate this trial's policies before going on.
            self.awaiting_policies_for = finished
            self.next_decision = decision
            return self._try_checkpoint()
        return [self._start_trial(decision.next_trial, decision.start_state, decision.kind)]

    def _start_trial(self, trial: int, start_state: int, kind: TrialKind = TrialKind.LEARN) -> StartTrial:
        self.trial = trial
        return StartTrial(trial, start_state, kind)

    def _policies_missing_for(self, trial: int, final: bool = False) -> list[int]:
        """
        Return the robots whose latest policy is not tagged ``trial``.

        At the halt (``final``) a policy tagged 0 is taken too: a learner restarted since
        the last recorded trial has reported nothing, and says so. So is, at the halt
        ``peer_lost``, one tagged with the trial in progress, which the learners that are
        still there may have finished (it is never recorded: the lost peer did not).
        """
        unrecorded = self.trial if final and self.halt_reason == HALT_PEER_LOST else None
        return [j for j in range(self.game.num_robots)
                if (entry := self.policies.get(j)) is None
                or not (entry[0] == trial or (final and entry[0] == 0) or entry[0] == unrecorded)]

    def _try_checkpoint(self) -> list:
        if self._policies_missing_for(self.awaiting_policies_for):
            return []
        tables = [self.policies[j][1] for j in range(self.game.num_robots)]
        self.referee.record_evaluation(self.referee.evaluate(tables))
        decision = self.next_decision
        self.awaiting_policies_for = self.next_decision = None
        return [self._start_trial(decision.next_trial, decision.start_state, decision.kind)]

    def _begin_halt(self, reason: str, now: float) -> list:
        self.halt_reason = reason
        self.halt_time = now
        if self.learning_halt is None:      # else: the learning's wall time, as in the engine
            self.wall_s = now - (self.start_time if self.start_time is not None else now)
        self.log("info", f"halt: {reason} after {self.referee.trials_recorded} trials, "
                         f"{self.referee.iterations} iterations")
        return [Halt(reason), *self._try_finish(now)]

    def _try_finish(self, now: float) -> list:
        if self.done:
            return []
        records = self.referee.records
        final_trial = records[-1].trial if records else 0     # every learner's last report
        missing = self._policies_missing_for(final_trial, final=True)
        unplayed = [t for t in self.played if t not in self.outcomes]
        gone = set(self.missing_since) if self.halt_reason == HALT_PEER_LOST else set()
        waiting_for = [j for j in missing if f"robot_{j}" not in gone]      # a lost learner sends nothing
        if waiting_for or unplayed:
            if now - self.halt_time < FINAL_POLICY_TIMEOUT_S:
                return []
            if missing:
                self.log("error", f"no final policy from robot {', '.join(map(str, missing))} in "
                                  f"{FINAL_POLICY_TIMEOUT_S:.0f} s; evaluating what arrived (summary: "
                                  "final_policies_missing)")
            if unplayed:
                self.log("error", f"no outcome of deployment trial(s) {unplayed} from the world in "
                                  f"{FINAL_POLICY_TIMEOUT_S:.0f} s; they are not counted")
        tables = [self.policies.get(j, (0, {}))[1] for j in range(self.game.num_robots)]
        evaluation = self.referee.evaluate(tables)
        optimum = optimum_if_feasible(self.game)
        deployment = None
        if self.played:
            deployment = summarize_outcomes([self.outcomes[t] for t in self.played if t in self.outcomes])
        self.done = True
        if self.play_mode:
            return [Finish(None, play_summary(self.values["seed"], deployment, evaluation, optimum))]
        self.referee.record_evaluation(evaluation)
        summary = self.referee.summary(self.values["seed"], self.halt_reason, evaluation, optimum, self.wall_s,
                                       self.last_reports, final_policies_missing=missing)
        if deployment is not None:
            summary.deployment = deployment.to_json_dict()
        self.referee.flush_records()
        return [Finish(summary)]
