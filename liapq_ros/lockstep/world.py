"""The world's side of the lock step: trials on command, one step per full set of actions."""

from __future__ import annotations

import enum
import math
from typing import Any, Callable, Mapping, Sequence

from ..core.game import GridGame
from ..core.protocol import ActionReply, StepObservation, TrialKind
from ..core.world import WorldSimulation
from .checks import HALT_REASONS, MalformedMessage, compare_game_parameters, parse_game_parameters
from .drops import Drops
from .membership import RunMembership, TrialCommand, drop_foreign, run_of

#: An observation whose answers have not all come after this many seconds is said again.
RESEND_AFTER_S = 1.0
#: At most this many first actions of a trial not commanded yet are kept per robot.
MAX_EARLY_ACTIONS = 4

Log = Callable[[str, str], None]


def no_log(level: str, text: str) -> None:
    """Log nowhere (the default of the protocol machines)."""


class WorldPhase(enum.Enum):
    """Where the world is in the protocol."""

    WAITING_FOR_GAME = "waiting_for_game"   # the coordinator's game parameters not checked yet
    IDLE = "idle"                           # no trial commanded, or the last one is over
    STARTING = "starting"                   # a trial is commanded; waiting for every learner
    STEPPING = "stepping"                   # a trial runs (step 0 from its command); collecting the actions
    HALTED = "halted"


class WorldProtocol:
    """
    What the world accepts and sends.

    * The run is the coordinator's whose game it accepted (:class:`~.membership.RunMembership`):
      trial commands and the halt of another run are dropped as foreign, and so are
      commands that take another world (this one waits until a command names it).
    * A trial command only for the trial after its last one (any trial once, after a
      restart); a command while a trial is in progress aborts it. The command's kind
      (``core.protocol.TrialKind``) goes with every observation of the trial; the first
      deployment trial switches the world to its deployment stream (``core.deployment``).
    * A trial starts when its command is in, the game is checked and every learner is
      there (``ready``: alive and matched). Its step 0 is not sent: the learners take it
      from the command too and answer it with their first actions, so the first
      observation sent is step 1 (``on_started`` is told of the start, e.g. to pace it, or
      to say the outcome of a trial that starts in the terminal state).
    * An action only from robot j on robot j's topic, from the learner process the trial's
      command names for robot j (else foreign), for the current (trial, step), the first
      for it; with every action in, the next observation (or the trial's end). A first
      action (step 0) of a later trial than the world's can come before the world has
      the command: it is kept (at most :data:`MAX_EARLY_ACTIONS` per robot) and taken
      when the trial starts, if it is of the learner process the command names.
    * An observation whose answers are overdue (:data:`RESEND_AFTER_S`) is said again
      (step 0 too: then it is sent), not while a learner is missing (the world pauses).

    Each method returns the observation to publish, or None.
    """

    def __init__(self, game: GridGame, values: Mapping[str, Any], drops: Drops | None = None, log: Log = no_log,
                 instance: int = 1, on_started: Callable[[StepObservation], None] | None = None):
        self.game = game
        self.values = values
        self.instance = instance
        self.simulation = WorldSimulation(game, values["seed"], values["max_trial_steps"])
        self.drops = drops if drops is not None else Drops()
        self.log = log
        self.membership = RunMembership(self.drops, log)
        self.game_checked = False
        self.halted = False
        self.pending_start: TrialCommand | None = None
        self.unbound: list = []                 # a command or halt heard before the game (replayed)
        self.learners: tuple[int, ...] = ()     # the learner processes of the trial in progress
        self.waiting_to_be_taken = False
        self.deploying = False
        self.observation: StepObservation | None = None
        self.replies: list[ActionReply | None] = [None] * game.num_robots
        self.early: dict[tuple[int, int, int], ActionReply] = {}   # (robot, trial, learner) -> first action
        self.on_started = on_started
        self.last_publish = -math.inf
        self.paused = False
        self.resent = 0
        self.steps_published = 0
        self.aborted_trials = 0

    @property
    def run(self) -> int | None:
        """Return the run this world belongs to (None before it accepted a coordinator's game)."""
        return self.membership.run

    @property
    def phase(self) -> WorldPhase:
        """Return the world's phase."""
        if self.halted:
            return WorldPhase.HALTED
        if not self.game_checked:
            return WorldPhase.WAITING_FOR_GAME
        if self.pending_start is not None:
            return WorldPhase.STARTING
        if self.observation is not None and not self.observation.trial_end:
            return WorldPhase.STEPPING
        return WorldPhase.IDLE

    def on_game_parameters(self, text: str, ready: bool = False, now: float = 0.0) -> StepObservation | None:
        """Check a coordinator's game (:class:`ParameterError`: refuse to run) and belong to its run."""
        try:
            theirs = parse_game_parameters(text)
            run = run_of(theirs)
        except MalformedMessage:
            self.drops.drop_malformed("game parameters")
            return None
        if self.membership.follow(run) != "new":
            return None
        compare_game_parameters(self.values, text, "/world", "/coordinator")
        self.membership.bind(run)
        if not self.game_checked:
            self.game_checked = True
            game = self.game
            self.log("info", f"{game.width} x {game.height} grid, {game.num_robots} robots, "
                             f"p = {game.success_probability}, seed {self.values['seed']}, run {run}")
        started = None
        for kind, message in self.unbound:       # what came before the game: now it can be told
            if kind == "halt":
                self.on_halt(*message)
            else:
                started = self.on_trial_start(message, ready, now) or started
        self.unbound = []
        return started

    def on_trial_start(self, command: TrialCommand, ready: bool, now: float) -> StepObservation | None:
        """Take the coordinator's command (started at once if ``ready``)."""
        ours = self.membership.ours(command.run, "trial commands")
        if ours is None:
            self.unbound = [m for m in self.unbound if m[0] != "command"][-1:] + [("command", command)]
            return None
        if not ours:
            return None
        if command.world != self.instance:
            self._forget_early_before(command.trial)
            self._not_taken(command)
            return None
        # Trial numbers come from the coordinator and go up by one, also after an aborted
        # trial; a world that has not run a trial yet (a restart), or was not taken for the
        # last ones, joins at any number.
        current = self.pending_start.trial if self.pending_start is not None else self.simulation.trial
        if current and not self.waiting_to_be_taken and command.trial != current + 1:
            self.drops.drop_out_of_protocol("not the next trial")
            return None
        self._forget_early_before(command.trial)
        if not self.simulation.trial_over or self.pending_start is not None:
            self.aborted_trials += 1
            self.log("warning", f"trial {current} aborted by the coordinator; trial {command.trial} starts")
        if self.waiting_to_be_taken:
            self.log("info", f"the coordinator takes this world (instance {self.instance}) from trial "
                             f"{command.trial}")
            self.waiting_to_be_taken = False
        self.membership.joined = True
        self.observation = None
        self.pending_start = command
        return self.try_start(ready, now)

    def _forget_early_before(self, trial: int) -> None:
        """Drop the first actions kept for trials before ``trial`` (commanded: they will not start here)."""
        for key in [k for k in self.early if k[1] < trial]:
            del self.early[key]
            self.drops.drop_out_of_protocol("a first action of a trial that did not start here")

    def _not_taken(self, command: TrialCommand) -> None:
        """Stand aside: a command for another world (this one is not, or no longer, part of the trials)."""
        if self.observation is not None and not self.observation.trial_end:
            self.log("warning", f"the coordinator took world instance {command.world} for trial {command.trial}: "
                                f"this world (instance {self.instance}) stops trial {self.observation.trial}")
        elif not self.waiting_to_be_taken:
            self.log("info", f"the coordinator commands world instance {command.world}; this world (instance "
                             f"{self.instance}) waits until a command names it")
        self.waiting_to_be_taken = True
        self.observation = None
        self.pending_start = None

    def try_start(self, ready: bool, now: float) -> StepObservation | None:
        """Start the commanded trial if the game is checked and every learner is ``ready``."""
        if self.pending_start is None or not self.game_checked or not ready or self.halted:
            return None
        command, self.pending_start = self.pending_start, None
        self.learners = tuple(command.learners)
        if command.kind == TrialKind.PLAY and not self.deploying:
            self.deploying = True
            self.simulation.begin_deployment(self.values["seed"])
        # Step 0 is not sent: the learners have it from the command.
        start = self._next(self.simulation.start_trial(command.trial, command.start_state, command.kind), now,
                           sent=False)
        if self.on_started is not None:
            self.on_started(start)
        early, self.early = self.early, {}
        for (robot, trial, learner), reply in early.items():
            if trial != start.trial:
                self.drops.drop_out_of_protocol("a first action of another trial")
            elif robot >= len(self.learners) or learner != self.learners[robot]:
                drop_foreign(self.drops, self.log, f"learner instance {learner} on robot {robot}'s topic",
                             "actions", self.run)
            elif not start.trial_end and self.replies[robot] is None:
                self.replies[robot] = reply
            else:
                self.drops.drop_out_of_protocol("not an answer to the current observation")
        if not start.trial_end and all(r is not None for r in self.replies):
            return self._next(self.simulation.advance(self.replies), now)
        return None

    def on_action(self, robot: int, reply: ActionReply, now: float, instance: int = 0) -> StepObservation | None:
        """Take robot ``robot``'s action (heard on its topic, from learner ``instance``); the next observation."""
        obs = self.observation
        if reply.step == 0 and reply.robot == robot and reply.trial > self.simulation.trial:
            return self._keep_early(robot, reply, instance)
        if obs is not None and robot < len(self.learners) and instance != self.learners[robot]:
            drop_foreign(self.drops, self.log, f"learner instance {instance} on robot {robot}'s topic", "actions",
                         self.run)
            return None
        if (reply.robot != robot or obs is None or obs.trial_end
                or (reply.trial, reply.step) != (obs.trial, obs.step) or self.replies[robot] is not None):
            self.drops.drop_out_of_protocol("not an answer to the current observation")
            return None
        self.replies[robot] = reply
        if all(r is not None for r in self.replies):
            return self._next(self.simulation.advance(self.replies), now)
        return None

    def _keep_early(self, robot: int, reply: ActionReply, instance: int) -> None:
        """Keep the first action of a trial this world has not started (bounded; the lowest trials stay)."""
        key = (robot, reply.trial, instance)
        if key in self.early:
            self.drops.drop_out_of_protocol("a second first action")
            return None
        self.early[key] = reply
        mine = sorted(k for k in self.early if k[0] == robot)
        if len(mine) > MAX_EARLY_ACTIONS:
            del self.early[mine[-1]]
            self.drops.drop_out_of_protocol("too many first actions of trials not started")
        return None

    def on_presence(self, lost: Sequence[int], all_present: bool, ready: bool, now: float) -> StepObservation | None:
        """Follow the learners' liveliness: pause while one is lost, go on when all are back."""
        if self.halted:
            return None     # the run is over: learners leaving is expected
        if lost and not self.paused:
            self.log("warning", f"learner of robot {', '.join(map(str, lost))} missing (liveliness lost): paused")
        elif not lost and self.paused:
            self.log("info", "every learner is back: resuming")
        self.paused = bool(lost)
        if all_present:
            self.last_publish = min(self.last_publish, now - RESEND_AFTER_S)     # repeat at once
            return self.try_start(ready, now)
        return None

    def on_timer(self, ready: bool, all_present: bool, now: float) -> StepObservation | None:
        """Start a commanded trial, or say an overdue observation again."""
        started = self.try_start(ready, now)
        if started is not None:
            return started
        obs = self.observation
        if obs is not None and all_present and not self.halted and now - self.last_publish > RESEND_AFTER_S:
            # Learners answer a repeat with their cached reply, so nothing is learned twice.
            self.last_publish = now
            self.resent += 1
            return obs
        return None

    def on_halt(self, reason: str, run: int) -> bool:
        """Take the coordinator's halt; True the first time (the world then ends)."""
        if reason not in HALT_REASONS:
            self.drops.drop_malformed("unknown halt reason")
            return False
        ours = self.membership.ours(run, "a halt")
        if ours is None:
            self.unbound.append(("halt", (reason, run)))
            return False
        if not ours or self.halted:
            return False
        self.log("info", f"halt ({reason}) after {self.simulation.trial} trials, {self.simulation.iterations} steps")
        self.observation = None
        self.halted = True
        return True

    def counters(self) -> dict:
        """Return the world's numbers for the status topic and the exit log."""
        sim = self.simulation
        return {"trial": sim.trial, "step": sim.step, "iterations": sim.iterations,
                "steps_published": self.steps_published, **self.drops.counters(), "resent": self.resent,
                "aborted_trials": self.aborted_trials}

    def _next(self, obs: StepObservation, now: float, sent: bool = True) -> StepObservation:
        self.observation = obs
        self.replies = [None] * self.game.num_robots
        self.steps_published += sent
        self.last_publish = now
        return obs
